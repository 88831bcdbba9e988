"""The vehicle's clock on the companion's: TIMESYNC round trips give the offset, so each ATTITUDE's
``time_boot_ms`` says how old the sample is when a tick uses it. Pure (the core feeds it the frames it sees).

A TIMESYNC reply carries ``tc1`` (the vehicle's time when it answered, ns) and ``ts1`` (our send time, echoed).
With the reply seen at ``arrival``, the round trip is ``arrival - ts1`` and, splitting it evenly, the offset
``vehicle - companion = tc1 - (ts1 + rtt / 2)``. The even split is an assumption (no one-way clock exists);
its error cancels in the quantity the controller needs, the round trip: the age it overstates by the
asymmetry is what the command latency (``rtt / 2``) understates. The offset is taken from the sample of
least round trip among the last ``WINDOW`` (the NTP rule: queueing only ever adds delay, so the fastest
exchange splits most evenly), and re-anchored when the vehicle's clock jumps (a reboot).
"""

from __future__ import annotations

from collections import deque

WINDOW = 8  # TIMESYNC exchanges remembered for the offset (1.6 s at the adapter's 5 Hz)
RTT_WINDOW = 5  # the round trip reported is the median of the last five exchanges (1 s): jitter averaged
RTT_MIN_EXCHANGES = 3  # and only from three on: a reply that waited in a buffer (start-up, a stall) is outvoted
MAX_RTT_NS = 2_000_000_000  # an answer later than this is stale (or not an answer to us)


class VehicleClock:
    """``observe(tc1_ns, ts1_ns, arrival_ns)`` per TIMESYNC reply; ``age_ns(t_boot_ns, now_ns)`` per sample."""

    def __init__(self) -> None:
        self._samples: deque[tuple[int, int]] = deque(maxlen=WINDOW)  # (rtt, offset)
        self.offset_ns: int | None = None
        self.rtt_ns: int | None = None  # median round trip of the last RTT_WINDOW exchanges
        self.exchanges = 0

    def observe(self, tc1_ns: int, ts1_ns: int, arrival_ns: int) -> None:
        rtt = arrival_ns - ts1_ns
        if tc1_ns <= 0 or not 0 <= rtt <= MAX_RTT_NS:
            return
        offset = tc1_ns - (ts1_ns + rtt // 2)
        if self.offset_ns is not None and abs(offset - self.offset_ns) > MAX_RTT_NS:
            self._samples.clear()  # the vehicle's clock jumped (it rebooted): start again
        self._samples.append((rtt, offset))
        self.offset_ns = min(self._samples)[1]
        recent = sorted(r for r, _ in list(self._samples)[-RTT_WINDOW:])
        if len(recent) >= RTT_MIN_EXCHANGES:
            self.rtt_ns = recent[len(recent) // 2]
        self.exchanges += 1

    def age_ns(self, t_boot_ns: int, now_ns: int) -> int | None:
        """How old a sample stamped ``t_boot_ns`` (vehicle clock) is at ``now_ns`` (ours); None before any
        exchange."""
        if self.offset_ns is None:
            return None
        return now_ns - (t_boot_ns - self.offset_ns)
