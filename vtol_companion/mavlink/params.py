"""Reading and setting the vehicle's parameters: PARAM_REQUEST_READ / PARAM_SET, each verified by the
PARAM_VALUE the vehicle answers with, retried a bounded number of times.

:class:`ParamProtocol` is the state (no socket, no clock: the adapter feeds it every PARAM_VALUE and calls
:meth:`ParamProtocol.service` with its own time), so it works inside the control loop without blocking.
A set counts as done only when a PARAM_VALUE for that name echoes the requested value and type (integers
exactly, REAL32 to float32 precision); a missing or different echo is retried after ``timeout_ns``, and after
``retries`` attempts the outcome says what was last seen. One outstanding operation per name.

:func:`get_param` and :func:`set_param` wrap it in a blocking drain/service loop for set-up tools
(``vtol-companion px4-setup``); the control loop uses the adapter's non-blocking ``request_param`` /
``send_param_set`` and ``take_param_outcomes`` instead.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from vtol_companion.errors import LinkError
from vtol_companion.mavlink.codec import PARAM_TYPE_NAMES, PARAM_TYPES
from vtol_companion.telemetry import ParamValue

REAL32 = PARAM_TYPES["REAL32"]
INT32 = PARAM_TYPES["INT32"]


@dataclass
class _PendingParam:
    name: str
    value: float | None  # None: a read
    param_type: int
    first_sent_ns: int
    last_sent_ns: int
    attempts: int = 1
    last_seen: ParamValue | None = None


@dataclass(frozen=True)
class ParamOutcome:
    """How one read or set ended. ``ok``: read answered, or set echoed as requested."""

    name: str
    kind: str  # "read" or "set"
    ok: bool
    value: int | float | None  # as the vehicle last reported it (None: never answered)
    param_type: int | None
    attempts: int
    elapsed_ns: int
    requested: float | None = None  # set: the value asked for

    def describe(self) -> str:
        if self.ok:
            what = "read" if self.kind == "read" else "set to"
            return f"{self.name} {what} {_fmt(self.value)} ({PARAM_TYPE_NAMES.get(self.param_type or 0, '?')})"
        if self.value is None:
            return f"{self.name}: no PARAM_VALUE after {self.attempts} attempts"
        return (
            f"{self.name}: asked {_fmt(self.requested)}, the vehicle reports {_fmt(self.value)} "
            f"after {self.attempts} attempts"
        )


def _fmt(v: Any) -> str:
    return "?" if v is None else f"{v:g}" if isinstance(v, float) else str(v)


def echo_matches(requested: float, param_type: int, reported: ParamValue) -> bool:
    """Whether a PARAM_VALUE confirms a set: same type, integers exactly, REAL32 to float32 precision."""
    if reported.param_type != param_type:
        return False
    if param_type == REAL32:
        return math.isclose(float(reported.value), float(requested), rel_tol=1e-6, abs_tol=1e-7)
    return int(reported.value) == int(requested)


class ParamProtocol:
    """Outstanding parameter reads and sets, their retries and outcomes (see the module docstring)."""

    def __init__(self, timeout_ns: int = 500_000_000, retries: int = 5) -> None:
        if retries < 1:
            raise LinkError(f"parameter retries: must be >= 1, got {retries}")
        self.timeout_ns = timeout_ns
        self.retries = retries
        self.pending: dict[str, _PendingParam] = {}
        self.values: dict[str, ParamValue] = {}  # the latest PARAM_VALUE of each name seen
        self.outcomes: list[ParamOutcome] = []

    def start(self, name: str, value: float | None, param_type: int, now_ns: int) -> None:
        self.pending[name] = _PendingParam(name, value, param_type, now_ns, now_ns)

    def observe(self, pv: ParamValue, now_ns: int) -> None:
        self.values[pv.name] = pv
        pend = self.pending.get(pv.name)
        if pend is None:
            return
        pend.last_seen = pv
        if pend.value is None or echo_matches(pend.value, pend.param_type, pv):
            del self.pending[pv.name]
            self.outcomes.append(self._outcome(pend, True, now_ns))

    def service(self, now_ns: int, resend: Callable[[_PendingParam], None]) -> None:
        """Resend what timed out (or was echoed differently), give up after ``retries`` attempts."""
        for name, pend in list(self.pending.items()):
            if now_ns - pend.last_sent_ns < self.timeout_ns:
                continue
            if pend.attempts >= self.retries:
                del self.pending[name]
                self.outcomes.append(self._outcome(pend, False, now_ns))
                continue
            pend.attempts += 1
            pend.last_sent_ns = now_ns
            resend(pend)

    def _outcome(self, pend: _PendingParam, ok: bool, now_ns: int) -> ParamOutcome:
        seen = pend.last_seen
        return ParamOutcome(
            name=pend.name,
            kind="read" if pend.value is None else "set",
            ok=ok,
            value=None if seen is None else seen.value,
            param_type=None if seen is None else seen.param_type,
            attempts=pend.attempts,
            elapsed_ns=now_ns - pend.first_sent_ns,
            requested=pend.value,
        )

    def take_outcomes(self) -> list[ParamOutcome]:
        out, self.outcomes = self.outcomes, []
        return out


def param_type_code(param_type: int | str) -> int:
    """A MAV_PARAM_TYPE code from its code or its name ("INT32", "REAL32", ...)."""
    if isinstance(param_type, str):
        if param_type.upper() not in PARAM_TYPES:
            raise LinkError(f"parameter type {param_type!r}: use one of {', '.join(PARAM_TYPES)}")
        return PARAM_TYPES[param_type.upper()]
    if param_type not in PARAM_TYPE_NAMES:
        raise LinkError(f"parameter type {param_type!r}: not a MAV_PARAM_TYPE")
    return param_type


def _wait(adapter: Any, name: str, timeout_s: float, clock_ns: Callable[[], int], period_s: float) -> ParamOutcome:
    t_end = clock_ns() + round(timeout_s * 1e9)
    while True:
        now = clock_ns()
        adapter.drain(now)
        adapter.service(now)
        adapter.take_tx()
        for o in adapter.params.outcomes:
            if o.name == name:
                adapter.params.outcomes.remove(o)
                return o
        if now > t_end:
            raise LinkError(f"parameter {name}: no outcome within {timeout_s:g} s")
        time.sleep(period_s)


def get_param(
    adapter: Any, name: str, *, timeout_s: float = 10.0, clock_ns: Callable[[], int] = time.monotonic_ns
) -> ParamValue:
    """Blocking read (set-up tools only): the vehicle's PARAM_VALUE for ``name``; LinkError if none came."""
    adapter.request_param(name, clock_ns())
    outcome = _wait(adapter, name, timeout_s, clock_ns, 0.005)
    if not outcome.ok:
        raise LinkError(f"parameter {outcome.describe()}")
    return adapter.params.values[name]


def set_param(
    adapter: Any,
    name: str,
    value: float,
    param_type: int | str,
    *,
    timeout_s: float = 10.0,
    clock_ns: Callable[[], int] = time.monotonic_ns,
) -> ParamOutcome:
    """Blocking set (set-up tools only), verified by the echo; the outcome says whether it took."""
    adapter.send_param_set(name, value, param_type_code(param_type), clock_ns())
    return _wait(adapter, name, timeout_s, clock_ns, 0.005)
