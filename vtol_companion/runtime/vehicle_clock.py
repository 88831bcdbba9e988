"""The vehicle's clock on the companion's: TIMESYNC round trips give the offset and the rate, so each
ATTITUDE's ``time_boot_ms`` says how old the sample is when a tick uses it. Pure (the core feeds it frames).

A TIMESYNC reply carries ``tc1`` (the vehicle's time when it answered, ns) and ``ts1`` (our send time, echoed).
With the reply seen at ``arrival``, the round trip is ``arrival - ts1`` and, splitting it evenly, the offset
``vehicle - companion = tc1 - (ts1 + rtt / 2)`` at the instant ``ts1 + rtt / 2``. The even split is an
assumption (no one-way clock exists); its error cancels in the quantity the controller needs, the round trip:
the age it overstates by the asymmetry is what the command latency (``rtt / 2``) understates.

The two clocks need not run at the same rate: PX4 SITL's clock is driven by its simulator and ran 1.3 %
slower than the wall clock here (13 ms of drift per second), so an offset held for a second was an age error
of 13 ms. The offset is therefore a line, ``offset(t) = offset_a + drift * (t - t_a)``: the drift is the
least-squares slope of the window's offsets against their instants (exchanges of at most the median round
trip only, once they span ``MIN_DRIFT_SPAN_NS``), and the anchor is the exchange of least round trip with
the drift removed (the NTP rule: queueing only ever adds delay, so the fastest exchange splits most evenly).
A jump of the vehicle's clock (a reboot) starts again.
"""

from __future__ import annotations

from collections import deque

WINDOW = 16  # TIMESYNC exchanges remembered (3.2 s at the adapter's 5 Hz)
RTT_WINDOW = 5  # the round trip reported is the median of the last five exchanges (1 s): jitter averaged
RTT_MIN_EXCHANGES = 3  # and only from three on: a reply that waited in a buffer (start-up, a stall) is outvoted
MAX_RTT_NS = 2_000_000_000  # an answer later than this is stale (or not an answer to us)
MIN_DRIFT_SPAN_NS = 1_000_000_000  # the drift is fitted once the exchanges used span this long
MAX_DRIFT = 0.2  # |rate - 1| beyond this is not a clock rate but a fit gone wrong: clamped


class VehicleClock:
    """``observe(tc1_ns, ts1_ns, arrival_ns)`` per TIMESYNC reply; ``age_ns(t_boot_ns, now_ns)`` per sample."""

    def __init__(self) -> None:
        self._samples: deque[tuple[int, int, int]] = deque(maxlen=WINDOW)  # (instant, rtt, offset)
        self.offset_ns: int | None = None  # the offset at the anchor instant
        self.anchor_ns: int | None = None  # companion time at which offset_ns holds
        self.drift = 0.0  # d(offset)/dt: the vehicle's clock rate is 1 + drift of ours
        self.rtt_ns: int | None = None  # median round trip of the last RTT_WINDOW exchanges
        self.exchanges = 0

    def offset_at(self, t_ns: int) -> int | None:
        """vehicle - companion at companion time ``t_ns`` (None before any exchange)."""
        if self.offset_ns is None or self.anchor_ns is None:
            return None
        return self.offset_ns + round(self.drift * (t_ns - self.anchor_ns))

    def observe(self, tc1_ns: int, ts1_ns: int, arrival_ns: int) -> None:
        rtt = arrival_ns - ts1_ns
        if tc1_ns <= 0 or not 0 <= rtt <= MAX_RTT_NS:
            return
        instant = ts1_ns + rtt // 2
        offset = tc1_ns - instant
        predicted = self.offset_at(instant)
        if predicted is not None and abs(offset - predicted) > MAX_RTT_NS:
            self._samples.clear()  # the vehicle's clock jumped (it rebooted): start again
            self.drift = 0.0
        self._samples.append((instant, rtt, offset))
        self._fit(instant)
        recent = sorted(s[1] for s in list(self._samples)[-RTT_WINDOW:])
        if len(recent) >= RTT_MIN_EXCHANGES:
            self.rtt_ns = recent[len(recent) // 2]
        self.exchanges += 1

    def _fit(self, now_ns: int) -> None:
        samples = list(self._samples)
        rtts = sorted(s[1] for s in samples)
        cut = rtts[len(rtts) // 2]
        used = [s for s in samples if s[1] <= cut]
        if len(used) >= 3 and used[-1][0] - used[0][0] >= MIN_DRIFT_SPAN_NS:
            n = len(used)
            ts = [(s[0] - now_ns) / 1e9 for s in used]  # seconds, relative: no precision lost on 1e18 ns
            os_ = [(s[2] - used[-1][2]) / 1e9 for s in used]
            mt, mo = sum(ts) / n, sum(os_) / n
            stt = sum((t - mt) ** 2 for t in ts)
            if stt > 0.0:
                slope = sum((t - mt) * (o - mo) for t, o in zip(ts, os_, strict=True)) / stt
                self.drift = max(-MAX_DRIFT, min(MAX_DRIFT, slope))
        # the anchor: the fastest exchange, carried to now along the drift
        best = min(samples, key=lambda s: s[1])
        self.anchor_ns = now_ns
        self.offset_ns = best[2] + round(self.drift * (now_ns - best[0]))

    def age_ns(self, t_boot_ns: int, now_ns: int) -> int | None:
        """How old a sample stamped ``t_boot_ns`` (vehicle clock) is at ``now_ns`` (ours); None before any
        exchange."""
        if self.offset_ns is None or self.anchor_ns is None:
            return None
        # t_boot = t_s + offset(t_s), offset linear in t: solve for the sample's companion time t_s
        x = t_boot_ns - self.offset_ns - self.anchor_ns
        t_s_rel = x / (1.0 + self.drift)
        return round((now_ns - self.anchor_ns) - t_s_rel)
