"""Reference schedules: a ``NAME=VALUE@T,...`` spec -> a piecewise-constant :class:`Reference`.

``roll_rate=0.5@1.0,roll_rate=0@1.5`` means: from 1.0 s after the start of control the roll-rate reference is
0.5 rad/s, from 1.5 s it is 0 again. Names: ``roll_rate``, ``pitch_rate``, ``yaw_rate`` (rad/s, body axes),
``thrust`` (fraction of hover thrust), ``roll``, ``pitch``, ``yaw`` (rad, attitude targets; the value
``none`` releases a target so the axis goes back to its rate reference). Before any entry, rates are 0,
thrust is 1 (hover) and there are no attitude targets.
"""

from __future__ import annotations

import bisect
import math
import re
from dataclasses import dataclass, replace

from vtol_companion.control.types import REFERENCE_NAMES, Reference
from vtol_companion.errors import ConfigError

_FIELD = {
    "roll_rate": "roll_rate_radps",
    "pitch_rate": "pitch_rate_radps",
    "yaw_rate": "yaw_rate_radps",
    "thrust": "thrust_frac",
    "roll": "roll_rad",
    "pitch": "pitch_rad",
    "yaw": "yaw_rad",
}
assert set(_FIELD) == set(REFERENCE_NAMES)
_ATTITUDE = {"roll", "pitch", "yaw"}
_ENTRY = re.compile(r"^\s*(?P<name>[a-z_]+)\s*=\s*(?P<value>[^@\s]+)\s*@\s*(?P<time>[^@\s]+)\s*$")
MAX_RATE_RADPS = 20.0  # a rate reference beyond this is a typo, not an experiment (F450 rotors cannot reach it)
MAX_THRUST_FRAC = 3.0
MAX_TILT_RAD = math.pi / 2


@dataclass(frozen=True)
class ReferenceEntry:
    name: str
    value: float | None
    time_s: float


def _number(text: str, what: str, entry: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ConfigError(f"reference {entry!r}: {what} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise ConfigError(f"reference {entry!r}: {what} {text!r} is not finite")
    return v


def parse_reference_spec(spec: str) -> tuple[ReferenceEntry, ...]:
    """Parse a spec into entries sorted by time (stable: for the same name and time the last one wins)."""
    if not isinstance(spec, str):
        raise ConfigError(f"reference: expected a string, got {spec!r}")
    entries: list[ReferenceEntry] = []
    if not spec.strip():
        return ()
    for part in spec.split(","):
        if not part.strip():
            raise ConfigError(f"reference {spec!r}: empty entry (stray comma)")
        m = _ENTRY.match(part)
        if not m:
            raise ConfigError(f"reference {part.strip()!r}: expected NAME=VALUE@T (e.g. roll_rate=0.5@1.0)")
        name, value_s, time_s = m.group("name"), m.group("value"), m.group("time")
        entry = part.strip()
        if name not in _FIELD:
            raise ConfigError(f"reference {entry!r}: unknown name {name!r} (known: {', '.join(REFERENCE_NAMES)})")
        t = _number(time_s, "time", entry)
        if t < 0:
            raise ConfigError(f"reference {entry!r}: time {t} s is negative")
        value: float | None
        if value_s.lower() == "none":
            if name not in _ATTITUDE:
                raise ConfigError(f"reference {entry!r}: only roll, pitch and yaw targets can be 'none'")
            value = None
        else:
            value = _number(value_s, "value", entry)
            if name.endswith("_rate") and abs(value) > MAX_RATE_RADPS:
                raise ConfigError(f"reference {entry!r}: |{name}| {value} rad/s exceeds {MAX_RATE_RADPS}")
            if name == "thrust" and not 0.0 <= value <= MAX_THRUST_FRAC:
                raise ConfigError(f"reference {entry!r}: thrust {value} must be in [0, {MAX_THRUST_FRAC}]")
            if name in ("roll", "pitch") and abs(value) >= MAX_TILT_RAD:
                raise ConfigError(f"reference {entry!r}: |{name}| {value} rad must be below pi/2")
        entries.append(ReferenceEntry(name, value, t))
    entries.sort(key=lambda e: e.time_s)
    return tuple(entries)


class ReferenceSchedule:
    """Piecewise-constant reference over time since the start of control. Pure and cheap per tick."""

    def __init__(self, entries: tuple[ReferenceEntry, ...] = ()) -> None:
        self.entries = tuple(sorted(entries, key=lambda e: e.time_s))
        self._times: list[float] = []
        self._refs: list[Reference] = []
        ref = Reference()
        for e in self.entries:
            ref = replace(ref, **{_FIELD[e.name]: e.value})
            if self._times and self._times[-1] == e.time_s:
                self._refs[-1] = ref
            else:
                self._times.append(e.time_s)
                self._refs.append(ref)

    @classmethod
    def from_spec(cls, spec: str) -> ReferenceSchedule:
        return cls(parse_reference_spec(spec))

    def at(self, t_s: float) -> Reference:
        i = bisect.bisect_right(self._times, t_s)
        return self._refs[i - 1] if i else Reference()

    @property
    def end_s(self) -> float:
        """Time of the last change (0 for an empty schedule)."""
        return self._times[-1] if self._times else 0.0

    def spec(self) -> str:
        def fmt(e: ReferenceEntry) -> str:
            return f"{e.name}={'none' if e.value is None else repr(e.value)}@{e.time_s!r}"

        return ",".join(fmt(e) for e in self.entries)

    def steps(self, name: str) -> list[tuple[float, float, float]]:
        """(time_s, value_before, value_after) for every change of one rate/thrust reference."""
        out = []
        prev = Reference()
        for t, ref in zip(self._times, self._refs, strict=True):
            a, b = getattr(prev, _FIELD[name]), getattr(ref, _FIELD[name])
            if a != b:
                out.append((t, a, b))
            prev = ref
        return out
