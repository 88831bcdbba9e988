"""Injectable input disturbances and their text spec.

A spec is a comma-separated list of ``NAME=VALUE@T`` (a step: from T seconds of simulated time on) or
``NAME=VALUE@T~D`` (a pulse lasting D seconds; a short pulse is an impulse of VALUE*D). Several entries
of the same name add up. Names and units:

- ``torque_roll``, ``torque_pitch``, ``torque_yaw``: external torque about body x, y, z (FRD), N*m.
- ``force_north``, ``force_east``, ``force_down``: external force in NED, N.
- ``gust_north``, ``gust_east``, ``gust_down``: wind velocity in NED, m/s. Wind acts only through the
  air-relative velocity seen by the hub force of each rotor and by the linear airframe drag (so with
  ``linear_drag = 0`` a gust pushes through the rotors' hub force only).

Example: ``torque_roll=0.05@1.0,torque_yaw=0.2@1.0~0.02,gust_north=3@2.0~1.0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vtol_companion.errors import ConfigError

# name -> (kind, axis index); kind decides which input the value is added to.
DISTURBANCE_NAMES: dict[str, tuple[str, int]] = {
    "torque_roll": ("torque_body_Nm", 0),
    "torque_pitch": ("torque_body_Nm", 1),
    "torque_yaw": ("torque_body_Nm", 2),
    "force_north": ("force_ned_N", 0),
    "force_east": ("force_ned_N", 1),
    "force_down": ("force_ned_N", 2),
    "gust_north": ("wind_ned_mps", 0),
    "gust_east": ("wind_ned_mps", 1),
    "gust_down": ("wind_ned_mps", 2),
}


@dataclass(frozen=True)
class Disturbance:
    """One disturbance: ``value`` (unit by name) from ``start_ns`` for ``duration_ns`` (None: for ever)."""

    name: str
    value: float
    start_ns: int
    duration_ns: int | None = None

    def __post_init__(self) -> None:
        if self.name not in DISTURBANCE_NAMES:
            raise ConfigError(f"disturbance name {self.name!r} is not known (known: {', '.join(DISTURBANCE_NAMES)})")
        if not math.isfinite(self.value):
            raise ConfigError(f"disturbance {self.name}: value must be finite, got {self.value!r}")
        if self.start_ns < 0:
            raise ConfigError(f"disturbance {self.name}: start time must be >= 0, got {self.start_ns} ns")
        if self.duration_ns is not None and self.duration_ns <= 0:
            raise ConfigError(f"disturbance {self.name}: duration must be > 0, got {self.duration_ns} ns")

    @property
    def kind(self) -> str:
        return DISTURBANCE_NAMES[self.name][0]

    @property
    def axis(self) -> int:
        return DISTURBANCE_NAMES[self.name][1]

    def active(self, t_ns: int) -> bool:
        if t_ns < self.start_ns:
            return False
        return self.duration_ns is None or t_ns < self.start_ns + self.duration_ns

    def to_spec(self) -> str:
        s = f"{self.name}={self.value!r}@{self.start_ns / 1e9!r}"
        return s if self.duration_ns is None else f"{s}~{self.duration_ns / 1e9!r}"


def _seconds(text: str, what: str, entry: str) -> int:
    try:
        v = float(text)
    except ValueError:
        raise ConfigError(f"disturbance {entry!r}: {what} {text!r} is not a number of seconds") from None
    if not math.isfinite(v):
        raise ConfigError(f"disturbance {entry!r}: {what} {text!r} must be finite")
    return round(v * 1e9)


def parse_disturbances(spec: str) -> tuple[Disturbance, ...]:
    """Parse a spec (see the module docstring). An empty spec gives no disturbances."""
    out: list[Disturbance] = []
    for raw in spec.split(","):
        entry = raw.strip()
        if not entry:
            continue
        name, eq, rest = entry.partition("=")
        if not eq:
            raise ConfigError(f"disturbance {entry!r}: expected NAME=VALUE@T or NAME=VALUE@T~D")
        name = name.strip()
        if name not in DISTURBANCE_NAMES:
            raise ConfigError(f"disturbance {entry!r}: unknown name {name!r} (known: {', '.join(DISTURBANCE_NAMES)})")
        value_s, at, when = rest.partition("@")
        if not at:
            raise ConfigError(f"disturbance {entry!r}: missing '@T' (start time in seconds)")
        try:
            value = float(value_s)
        except ValueError:
            raise ConfigError(f"disturbance {entry!r}: value {value_s!r} is not a number") from None
        start_s, tilde, dur_s = when.partition("~")
        start_ns = _seconds(start_s, "start time", entry)
        duration_ns = _seconds(dur_s, "duration", entry) if tilde else None
        try:
            out.append(Disturbance(name, value, start_ns, duration_ns))
        except ConfigError as exc:
            raise ConfigError(f"disturbance {entry!r}: {exc}") from None
    return tuple(out)
