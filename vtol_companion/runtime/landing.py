"""How a run with ``--land`` ends: the loop's side of the landing (runtime/phases.py flies it)."""

from __future__ import annotations

from collections.abc import Callable

from vtol_companion.mavlink.adapter import CommandOutcome
from vtol_companion.mavlink.codec import MAV_CMD_COMPONENT_ARM_DISARM
from vtol_companion.runtime.phases import FlightPhases


class LandingExit:
    """The loop's side of ``--land``: a stop or the end of the duration starts the descent instead of ending the
    run (a stop that comes during the descent ends it, as does a core error); a refused disarm on the ground is
    asked again every second; the run ends once the disarm is accepted."""

    RETRY_NS = 1_000_000_000

    def __init__(self, phases: FlightPhases) -> None:
        self.phases = phases
        self.since_ns: int | None = None
        self._disarm_asked_ns: int | None = None
        self._timeout_ns = round(phases.s.landing_timeout_s * 1e9)

    @property
    def active(self) -> bool:
        return self.since_ns is not None

    def instead_of(self, reason: str, now_ns: int, on_event: Callable[[str], None]) -> bool:
        """True when this stop (``reason``) starts a landing instead of ending the run."""
        if not self.phases.s.land or self.phases.landing or reason == "core_error":
            return False
        self.phases.begin_landing()
        self.since_ns = now_ns
        on_event(f"landing ({reason})")
        return True

    def timed_out(self, now_ns: int) -> bool:
        return (
            self.since_ns is not None and not self.phases.landed and now_ns - self.since_ns > self._timeout_ns
        )

    def retry_disarm_due(self, now_ns: int) -> bool:
        if not self.phases.landed:
            return False
        if self._disarm_asked_ns is None:
            self._disarm_asked_ns = now_ns  # the core's own request goes out this tick
            return False
        if now_ns - self._disarm_asked_ns >= self.RETRY_NS:
            self._disarm_asked_ns = now_ns
            return True
        return False

    def disarmed(self, outcomes: list[CommandOutcome], now_ns: int, on_event: Callable[[str], None]) -> bool:
        if not self.phases.landed:
            return False
        for o in outcomes:
            if o.command == MAV_CMD_COMPONENT_ARM_DISARM:
                if o.accepted:
                    on_event("landed and disarmed")
                    return True
                on_event(f"disarm on the ground: {o.describe()}; asking again")
        return False
