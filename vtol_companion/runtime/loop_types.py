"""What the control loop is given and gives back: its clock and recorder interfaces, its settings, the
per-tick statistics it keeps (bounded: the newest ``SAMPLE_WINDOW`` ticks) and the result of a run.
"""

from __future__ import annotations

import time
from array import array
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from vtol_companion.runtime.config import HandbackSection
from vtol_companion.runtime.core import TickOutput


class Clock(Protocol):
    def monotonic_ns(self) -> int: ...

    def sleep_ns(self, duration_ns: int) -> None: ...

    def unix_ns(self) -> int: ...


class SystemClock:
    """The real clocks. ``unix_ns`` is only used to compare with kernel receive stamps (CLOCK_REALTIME)."""

    monotonic_ns = staticmethod(time.monotonic_ns)
    unix_ns = staticmethod(time.time_ns)

    @staticmethod
    def sleep_ns(duration_ns: int) -> None:
        time.sleep(duration_ns / 1e9)


class Recorder(Protocol):
    def raw(self, direction: str, frame: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None: ...

    def decoded(
        self,
        sysid: int,
        compid: int,
        msg_name: str,
        message: dict,
        seq: int,
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None: ...

    def record(self, topic: str, payload: dict, log_time_ns: int, publish_time_ns: int | None = None) -> None: ...

    def stats(self) -> dict: ...


@dataclass(frozen=True)
class LoopSettings:
    rate_hz: float = 250.0
    spin_margin_ns: int = 300_000
    max_late_ticks: int = 2
    timer_slack_ns: int = 0  # 0: leave the thread's timer slack alone (runtime/realtime.py)
    realtime_priority: int = 0  # 0: normal scheduling; 1-99: SCHED_FIFO for the whole run()
    duration_ns: int = 0  # 0: until stop()
    arm: bool = True
    connect_timeout_ns: int = 10_000_000_000
    disarm_timeout_ns: int = 2_000_000_000
    core_error_hold_ns: int = 2_000_000_000  # a core that keeps raising this long ends the run (then disarm)
    handback: HandbackSection | None = None  # None: end with a disarm request (no hand-back)

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)


SAMPLE_WINDOW = 1 << 16  # per-tick samples kept for the summary percentiles: 131 s at 500 Hz, 262 s at 250 Hz


class TickSamples:
    """The last ``capacity`` per-tick samples (ns) in a preallocated ring buffer: constant memory however long
    the flight. (Plain lists grew ~6.5 MB a minute at 500 Hz, found by tools/soak.py.) Iterates oldest
    first, converts to a numpy array; ``total`` counts every sample ever appended."""

    __slots__ = ("_buf", "_i", "_n", "_size", "total")

    def __init__(self, capacity: int = SAMPLE_WINDOW) -> None:
        # array("q"), not a numpy array: storing a sample into numpy is a numpy call (six a tick, ~1 us each after
        # the loop's sleep), into an array a plain C slot. Allocated filled, so the pages are paid for at
        # start-up, not a few at a time during the flight.
        self._buf = array("q", bytes(8 * capacity))
        self._size = capacity
        self._i = 0
        self._n = 0
        self.total = 0

    def append(self, value: int) -> None:
        self._buf[self._i] = value
        self._i = (self._i + 1) % self._size
        if self._n < self._size:
            self._n += 1
        self.total += 1

    def values(self) -> np.ndarray:
        buf = np.frombuffer(self._buf, dtype=np.int64)
        if self._n < self._size:
            return buf[: self._n].copy()
        return np.concatenate((buf[self._i :], buf[: self._i]))

    def __len__(self) -> int:
        return self._n

    def __iter__(self):
        return iter(self.values().tolist())

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        v = self.values()
        return v if dtype is None else v.astype(dtype)


@dataclass
class LoopStats:
    """Per-tick timing of the control phase (ns) for the summary and the benchmark.

    The sample series keep the last :data:`SAMPLE_WINDOW` ticks (so the percentiles of a long flight describe
    its last minutes; every tick is in ``/ctrl/loop`` of the log for exact offline figures); the counters
    cover the whole run.
    """

    period_ns: TickSamples = field(default_factory=TickSamples)
    jitter_ns: TickSamples = field(default_factory=TickSamples)
    compute_ns: TickSamples = field(default_factory=TickSamples)
    rx_to_tx_ns: TickSamples = field(default_factory=TickSamples)
    telemetry_age_ns: TickSamples = field(default_factory=TickSamples)
    cpu_ns: TickSamples = field(default_factory=TickSamples)
    ticks: int = 0
    deadline_misses: int = 0
    skipped_ticks: int = 0
    motor_commands: int = 0
    core_errors: int = 0
    modes: dict[str, int] = field(default_factory=dict)

    def miss_fraction(self, empty: float = 0.0) -> float:
        """Deadline misses over the periods that passed: the ticks run plus the ticks skipped after a stall
        (each skipped tick is also a miss, so this stays within [0, 1]); ``empty`` before the first period."""
        periods = self.ticks + self.skipped_ticks
        return self.deadline_misses / periods if periods else empty

    def summary(self) -> dict[str, Any]:
        def pct(xs, q: float) -> float:
            return float(np.percentile(np.asarray(xs, dtype=float), q)) if len(xs) else float("nan")

        return {
            "ticks": self.ticks,
            "motor_commands": self.motor_commands,
            "deadline_misses": self.deadline_misses,
            "skipped_ticks": self.skipped_ticks,
            "core_errors": self.core_errors,
            "miss_fraction": self.miss_fraction(),
            "jitter_abs_p50_us": pct(np.abs(self.jitter_ns.values()), 50) / 1e3,
            "jitter_abs_p99_us": pct(np.abs(self.jitter_ns.values()), 99) / 1e3,
            "period_p50_us": pct(self.period_ns, 50) / 1e3,
            "compute_p50_us": pct(self.compute_ns, 50) / 1e3,
            "compute_p99_us": pct(self.compute_ns, 99) / 1e3,
            "rx_to_tx_p50_us": pct(self.rx_to_tx_ns, 50) / 1e3,
            "rx_to_tx_p99_us": pct(self.rx_to_tx_ns, 99) / 1e3,
            "telemetry_age_p50_us": pct(self.telemetry_age_ns, 50) / 1e3,
            "telemetry_age_p99_us": pct(self.telemetry_age_ns, 99) / 1e3,
            "cpu_per_tick_p50_us": pct(self.cpu_ns, 50) / 1e3,
            "modes": dict(self.modes),
        }


@dataclass
class RunResult:
    stats: LoopStats
    stopped_by: str  # "duration", "stop", "link", "landed", "landing_timeout", "autopilot_disarmed", ...
    outcomes: list[str]
    ticks: list[TickOutput] = field(default_factory=list)  # only when keep_ticks=True
