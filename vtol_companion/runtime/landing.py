"""How a run with ``--land`` ends: the loop's side of the landing (runtime/phases.py flies it)."""

from __future__ import annotations

from collections.abc import Callable

from vtol_companion.mavlink.adapter import CommandOutcome
from vtol_companion.mavlink.codec import MAV_CMD_COMPONENT_ARM_DISARM
from vtol_companion.runtime.phases import PHASE_CLIMB, PHASE_SPOOL_UP, FlightPhases
from vtol_companion.telemetry import MAV_LANDED_STATE_ON_GROUND

FORCE_DISARM_MAGIC = 21196.0  # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even when not landed (PX4, ArduPilot)


class LandingExit:
    """The loop's side of ``--land``: a stop or the end of the duration starts the descent instead of ending the
    run (a stop that comes during the descent ends it, as do a core error and outputs that never followed); a
    refused disarm on the ground is asked again every second, forced after 5 s on the ground with idle motors;
    the run ends once the disarm is accepted."""

    RETRY_NS = 1_000_000_000
    FORCE_AFTER_NS = 5_000_000_000

    def __init__(self, phases: FlightPhases, check_outputs: bool = False) -> None:
        self.phases = phases
        self.check_outputs = check_outputs  # the profile has an output-follow check (px4)
        self._climb_checked = False
        self._landed_ns: int | None = None
        self.since_ns: int | None = None
        self._disarm_asked_ns: int | None = None
        self._waiting_said = False
        self._timeout_ns = round(phases.s.landing_timeout_s * 1e9)

    def takeoff_blocked(self, phase: str, outputs_following: bool | None, distinct: bool | None = None) -> bool:
        """A take-off must not leave the ground unless the vehicle's outputs follow the commands: False during
        the spool-up (the follow check timed out), or at the first tick of the climb anything but outputs that
        showed the spool-up's latest commands (``distinct``: well above idle and recent; a rotor output still
        driven by the autopilot shows idle on the ground, as the spool-up's first commands do). None (a profile
        without the check, e.g. hil) never blocks."""
        if phase == PHASE_SPOOL_UP:
            return outputs_following is False
        if phase == PHASE_CLIMB and not self._climb_checked:
            self._climb_checked = True
            if not self.check_outputs:
                return outputs_following is False
            return distinct is not True
        return False

    @property
    def active(self) -> bool:
        return self.since_ns is not None

    def instead_of(self, reason: str, now_ns: int, on_event: Callable[[str], None]) -> bool:
        """True when this stop (``reason``) starts a landing instead of ending the run."""
        # blind (stale telemetry) or broken (core error): the hand-back to the autopilot, not our own landing
        stays = reason in ("core_error", "outputs_not_following") or reason.startswith("failsafe")
        if not self.phases.s.land or self.phases.landing or stays:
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

    def disarm_params(self, now_ns: int) -> list[float]:
        """MAV_CMD_COMPONENT_ARM_DISARM's params: a plain disarm, or once the vehicle has sat touched down with
        idle motors for FORCE_AFTER_NS and the autopilot still refuses (PX4's land detector may never agree
        while its own mode thinks it is flying), the forced disarm (param2 21196)."""
        if self._landed_ns is None:
            self._landed_ns = now_ns
        if now_ns - self._landed_ns >= self.FORCE_AFTER_NS:
            return [0.0, FORCE_DISARM_MAGIC]
        return [0.0]

    def autopilot_disagrees(self, landed_state: int | None, on_event: Callable[[str], None]) -> bool:
        """On the ground after our touchdown, while the vehicle's own land detector (EXTENDED_SYS_STATE, PX4 and
        the bundled SITL stream it) says it is not on the ground: a plain disarm would be refused (PX4 answers
        TEMPORARILY_REJECTED with a critical "Disarming denied: not landed" for the pilot's ground station each
        time), so it waits for the land detector, and the forced disarm still comes after FORCE_AFTER_NS. False
        without a landed state (not streamed: ask as before) and off the ground (the failsafe's own disarm)."""
        if not self.phases.landed or landed_state is None or landed_state == MAV_LANDED_STATE_ON_GROUND:
            return False
        if not self._waiting_said:
            self._waiting_said = True
            on_event(
                f"landed: waiting for the autopilot's land detector (landed_state {landed_state}) before the disarm; "
                f"forced after {self.FORCE_AFTER_NS / 1e9:g} s on the ground"
            )
        return True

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
