"""Take-off and landing under the companion's own control: the flight phases around the reference schedule.

Pure (no clock, no I/O): :meth:`FlightPhases.step` is called by the control core once per tick with the tick
instant and the latest altitude, and says what the tick flies: ``spool_up`` (take-off: on the ground, level,
the collective ramps to ``spool_thrust`` of hover; a vehicle that sinks meanwhile goes straight to the
climb), ``climb`` (the altitude setpoint ramps to ``altitude_m`` at ``climb_rate_mps`` with feed-forward,
then holds for ``settle_s``), ``fly`` (the reference schedule, timed from the end of the climb),
``descend`` (after :meth:`begin_landing`: level, the setpoint ramps down at ``descent_rate_mps``) and
``landed`` (idle command, one disarm request). Touchdown needs all three for ``touchdown_s``: slower than
``touchdown_speed_mps``, held more than ``touchdown_lag_m`` above the descending setpoint, and either within
``touchdown_height_m`` of the ground or asking for a low collective (the altitude hold's thrust correction
``LOW_COLLECTIVE_FRACTION`` of its largest downward one or more below the correction that held the vehicle in
level flight: the core learns that and says when it is low), so a vehicle that merely stalls in the
air is never taken for landed. The low collective is PX4's own ground-contact rule (its land detector: low
thrust, a commanded descent, no vertical movement; the height only from a distance sensor): the estimated
height alone is not enough, because an autopilot's altitude estimate drifts (PX4 SITL's EKF2 read 0.8-1.3 m
for 24 s with the vehicle on the ground, and the descent went on until it drifted back). The settings are
the run config's ``[takeoff]`` table; without take-off and landing the phase is ``fly`` throughout.
"""

from __future__ import annotations

from dataclasses import dataclass

from vtol_companion.fastinit import frozen_init
from vtol_companion.runtime.config import TakeoffSection

PHASE_SPOOL_UP = "spool_up"
PHASE_CLIMB = "climb"
PHASE_FLY = "fly"
PHASE_DESCEND = "descend"
PHASE_LANDED = "landed"
SINK_ABORT_M = 0.3  # spool-up: the vehicle sank this much below where it started -> it is flying, hold altitude
# a collective this far towards the altitude hold's floor counts as low (PX4's land detector: 30 % of the way from
# its minimum thrust to hover, i.e. 70 % of the largest downward correction)
LOW_COLLECTIVE_FRACTION = 0.7


@frozen_init
@dataclass(frozen=True)
class PhaseOutput:
    phase: str
    reference_time_s: float | None  # time for the reference schedule (fly only)
    altitude_setpoint_m: float | None  # altitude hold setpoint to use (None: the core's own)
    climb_setpoint_mps: float  # feed-forward climb rate of the altitude loop
    thrust_frac: float | None  # open-loop collective (spool-up) instead of altitude hold
    level: bool  # fly level attitude targets instead of the schedule
    idle: bool  # command idle (landed)
    request_disarm: bool  # this tick asks for the disarm (once)


class FlightPhases:
    def __init__(self, settings: TakeoffSection | None = None) -> None:
        self.s = settings or TakeoffSection()
        self.takeoff = self.s.altitude_m > 0
        self.phase = PHASE_SPOOL_UP if self.takeoff else PHASE_FLY
        self._phase_start_ns: int | None = None
        self.fly_start_ns: int | None = None  # when the reference schedule's time 0 is
        self.ground_altitude_m: float | None = None
        self._start_altitude_m: float | None = None
        self._ramp_from_m = 0.0
        self._touch_since_ns: int | None = None
        self._collective_low = False
        self.sank_in_spool_up = False  # the spool-up ended because the vehicle sank: it was flying, not on the ground
        self._disarm_requested = False
        self._handlers = {  # per phase, built once (a dict of five bound methods per tick cost ~1.5 us)
            PHASE_SPOOL_UP: self._spool_up,
            PHASE_CLIMB: self._climb,
            PHASE_FLY: self._fly,
            PHASE_DESCEND: self._descend,
            PHASE_LANDED: self._landed,
        }

    @property
    def landing(self) -> bool:
        return self.phase in (PHASE_DESCEND, PHASE_LANDED)

    @property
    def landed(self) -> bool:
        return self.phase == PHASE_LANDED

    def begin_landing(self) -> None:
        """Start the descent at the next tick (idempotent; only with ``land``)."""
        if self.s.land and not self.landing:
            self._enter(PHASE_DESCEND, None)

    def _enter(self, phase: str, tick_ns: int | None) -> None:
        self.phase = phase
        self._phase_start_ns = tick_ns
        self._touch_since_ns = None
        if phase == PHASE_FLY:
            self.fly_start_ns = tick_ns

    def step(
        self, tick_ns: int, altitude_m: float | None, climb_mps: float | None, collective_low: bool = False
    ) -> PhaseOutput:
        """``collective_low``: the last tick's altitude hold asked for a low collective (see the module doc)."""
        self._collective_low = collective_low
        if self._phase_start_ns is None:
            self._phase_start_ns = tick_ns
            if self.phase == PHASE_FLY:
                self.fly_start_ns = tick_ns
            if self.phase == PHASE_DESCEND and altitude_m is not None:
                self._ramp_from_m = altitude_m
        elapsed_s = (tick_ns - self._phase_start_ns) / 1e9
        return self._handlers[self.phase](tick_ns, elapsed_s, altitude_m, climb_mps)

    def _out(
        self,
        reference_time_s: float | None = None,
        altitude_setpoint_m: float | None = None,
        climb_setpoint_mps: float = 0.0,
        thrust_frac: float | None = None,
        level: bool = True,
        idle: bool = False,
        request_disarm: bool = False,
    ) -> PhaseOutput:
        return PhaseOutput(
            self.phase, reference_time_s, altitude_setpoint_m, climb_setpoint_mps, thrust_frac, level, idle,
            request_disarm,
        )  # fmt: skip

    def _spool_up(self, tick_ns, elapsed_s, alt, _climb) -> PhaseOutput:
        if alt is not None and self._start_altitude_m is None:
            self._start_altitude_m = alt
            self.ground_altitude_m = alt
        sank = alt is not None and self._start_altitude_m is not None and alt < self._start_altitude_m - SINK_ABORT_M
        if elapsed_s >= self.s.spool_up_s or sank:
            self.sank_in_spool_up = sank
            if self.ground_altitude_m is None:
                self.ground_altitude_m = alt if alt is not None else 0.0
            self._ramp_from_m = alt if (sank and alt is not None) else self.ground_altitude_m
            self._enter(PHASE_CLIMB, tick_ns)
            return self._climb(tick_ns, 0.0, alt, _climb)
        frac = self.s.spool_thrust * min(1.0, elapsed_s / self.s.spool_up_s) if self.s.spool_up_s > 0 else 0.0
        return self._out(thrust_frac=frac)

    def _climb(self, tick_ns, elapsed_s, _alt, _climb) -> PhaseOutput:
        assert self.ground_altitude_m is not None
        target = self.ground_altitude_m + self.s.altitude_m
        ramp_s = max(0.0, (target - self._ramp_from_m) / self.s.climb_rate_mps)
        if elapsed_s < ramp_s:
            sp = self._ramp_from_m + self.s.climb_rate_mps * elapsed_s
            return self._out(altitude_setpoint_m=sp, climb_setpoint_mps=self.s.climb_rate_mps)
        if elapsed_s >= ramp_s + self.s.settle_s:
            self._enter(PHASE_FLY, tick_ns)
            return self._fly(tick_ns, 0.0, _alt, _climb, setpoint=target)
        return self._out(altitude_setpoint_m=target)

    def _fly(self, tick_ns, _elapsed_s, _alt, _climb, setpoint: float | None = None) -> PhaseOutput:
        assert self.fly_start_ns is not None
        return self._out(
            reference_time_s=(tick_ns - self.fly_start_ns) / 1e9, altitude_setpoint_m=setpoint, level=False
        )

    def _descend(self, tick_ns, elapsed_s, alt, climb) -> PhaseOutput:
        sp = self._ramp_from_m - self.s.descent_rate_mps * elapsed_s
        # without a take-off in this run the local frame's origin is the ground (PX4: where its estimator
        # started, the bundled SITL: the ground plane)
        ground = self.ground_altitude_m if self.ground_altitude_m is not None else 0.0
        touching = (
            alt is not None
            and climb is not None
            and abs(climb) < self.s.touchdown_speed_mps  # not moving...
            # ...at the ground, or held there with little thrust (an estimate that reads high on the ground)...
            and (alt < ground + self.s.touchdown_height_m or self._collective_low)
            and alt > sp + self.s.touchdown_lag_m  # ...although the setpoint has gone on down: held up
        )
        if touching:
            if self._touch_since_ns is None:
                self._touch_since_ns = tick_ns
            if (tick_ns - self._touch_since_ns) / 1e9 >= self.s.touchdown_s:
                self._enter(PHASE_LANDED, tick_ns)
                return self._landed(tick_ns, 0.0, alt, climb)
        else:
            self._touch_since_ns = None
        return self._out(altitude_setpoint_m=sp, climb_setpoint_mps=-self.s.descent_rate_mps)

    def _landed(self, _tick_ns, _elapsed_s, _alt, _climb) -> PhaseOutput:
        first = not self._disarm_requested
        self._disarm_requested = True
        return self._out(idle=True, request_disarm=first)
