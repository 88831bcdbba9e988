"""The pure control core: telemetry in, one motor command out, per tick. No socket, no clock, no logging.

:meth:`ControlCore.tick` is called once per control period with the tick instant (integer ns, any fixed
epoch) and every frame received since the previous tick. It keeps the latest ATTITUDE and
LOCAL_POSITION_NED from the vehicle (other senders and rejected telemetry are ignored), evaluates the
reference schedule (and the take-off/landing phases), sets the collective thrust (altitude hold from
LOCAL_POSITION_NED at hover thrust), and runs the supervisor (MPC with LQR fallback, or LQR) on the latest
attitude and the rotor speeds estimated from the commands sent. When no ATTITUDE has arrived for longer
than the failsafe timeout it holds a level hover command for ``hold_s``, then commands idle and asks for a
disarm; fresh ATTITUDE resumes control. Everything depends only on the arguments, so log replay that feeds
the recorded frames with the recorded tick instants reproduces the commands exactly.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from vtol_companion import topics
from vtol_companion.airframe import GRAVITY_MPS2, Airframe
from vtol_companion.control.rotor_estimator import RotorEstimator
from vtol_companion.control.types import (
    Command,
    Reference,
    SolveResult,
    VehicleState,
    float_array,
    float_list,
    replaced,
)
from vtol_companion.errors import ConfigError
from vtol_companion.fastinit import frozen_init
from vtol_companion.runtime.config import AltitudeHoldSection, FailsafeSection
from vtol_companion.runtime.phases import (
    LOW_COLLECTIVE_FRACTION,
    PHASE_CLIMB,
    PHASE_FLY,
    FlightPhases,
    PhaseOutput,
)
from vtol_companion.runtime.reference import ReferenceSchedule
from vtol_companion.runtime.vehicle_clock import VehicleClock
from vtol_companion.telemetry import AUTOPILOT_COMPID, Attitude, DecodedFrame, Heartbeat, LocalPosition, Timesync
from vtol_companion.topics import TOPIC_COMMAND, TOPIC_MODE, TOPIC_REFERENCE, TOPIC_SOLVE, TOPIC_STATE

MODE_FAILSAFE = "failsafe"  # stale telemetry: level hover command
MODE_IDLE = "idle"  # stale for longer than hold_s: idle command, disarm requested
MODE_LANDED = "landed"  # touched down (runtime/phases.py): idle command, disarm requested
MAX_CATCH_UP_TICKS = 1000  # beyond a few tau (0.1 s) more steps change nothing; bound the work after a stall
HOVER_CORR_TAU_S = 2.0  # averaging time of the altitude hold's correction in level flight (its hover thrust)
HOVER_CLIMB_MAX_MPS = 0.2  # level flight for that average: climbing or sinking slower than this


class _Once:
    """``functools.cached_property`` without Python 3.11's per-instance lock (an RLock round trip on every first
    access, i.e. every tick for :attr:`TickOutput.records`): the value lands in the instance dict under the
    same name, where later reads find it. Only the loop thread (or replay's) reads a tick's records."""

    def __init__(self, func: Callable[[Any], Any]) -> None:
        self.func = func
        self.name = func.__name__
        self.__doc__ = func.__doc__

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, instance: Any, owner: type | None = None) -> Any:
        if instance is None:
            return self
        value = instance.__dict__[self.name] = self.func(instance)
        return value


class Controller(Protocol):
    def update(self, state: VehicleState, ref: Reference) -> Command: ...


@frozen_init
@dataclass(frozen=True)
class TickOutput:
    """What one tick decided, plus the controller-topic payloads to record (in order)."""

    tick: int
    tick_ns: int
    motor_cmd_norm: np.ndarray
    command: Command
    state: VehicleState | None
    reference: Reference  # as handed to the controller (thrust after altitude hold)
    mode: str
    reason: str
    mode_changed: bool
    request_disarm: bool
    attitude_fresh: bool  # a new ATTITUDE arrived with this tick's frames
    phase: str  # flight phase (runtime/phases.py): spool_up, climb, fly, descend, landed
    # Builds the controller-topic payloads. Deferred because the loop sends the motor command first and only
    # then records: building the five dicts costs ~20-40 us of a 500 Hz tick's rx->tx path. Everything the
    # builder reads is immutable or was made fresh for this tick, so building later gives the same payloads.
    build_records: Callable[[], tuple[tuple[str, dict], ...]] = field(repr=False, compare=False)
    # non-empty: the run hands back (the loop's stop reason, "failsafe: ..."): the failsafe's hold expired
    # (instead of idle), or the attitude went beyond the envelope
    hand_back_reason: str = ""

    @property
    def hand_back(self) -> bool:
        return bool(self.hand_back_reason)

    @_Once
    def records(self) -> tuple[tuple[str, dict], ...]:
        """The controller-topic payloads to record, in order (built once, on first access)."""
        return self.build_records()


def _vehicle_state(
    att: Attitude,
    rotor_omega_radps: np.ndarray,
    fresh: bool = True,
    age_s: float | None = None,
    command_latency_s: float | None = None,
) -> VehicleState:
    return VehicleState(
        att.roll_rad, att.pitch_rad, att.yaw_rad, att.p_radps, att.q_radps, att.r_radps, rotor_omega_radps,
        age_s=age_s, command_latency_s=command_latency_s, fresh=fresh,
    )


class ControlCore:
    def __init__(
        self,
        airframe: Airframe,
        rate_hz: float,
        controller: Controller,
        schedule: ReferenceSchedule,
        *,
        failsafe: FailsafeSection | None = None,
        altitude_hold: AltitudeHoldSection | None = None,
        vehicle_sysid: int = 0,
        vehicle_compid: int = AUTOPILOT_COMPID,
        initial_rotor_omega_radps: float | None = None,
        controller_name: str = "mpc",
        phases: FlightPhases | None = None,
        hand_back_on_expiry: bool = False,
    ) -> None:
        self.airframe = airframe
        # with a hand-back to the autopilot, an expired failsafe hold keeps the level hover (never idle in the
        # air) and asks the loop to hand back; without one it idles and asks for a disarm
        self.hand_back_on_expiry = hand_back_on_expiry
        self.rate_hz = float(rate_hz)
        self.controller = controller
        self.controller_name = controller_name
        self.schedule = schedule
        self.phases = phases or FlightPhases()  # take-off / landing around the schedule
        self.failsafe = failsafe or FailsafeSection()
        self.alt = altitude_hold or AltitudeHoldSection()
        self.vehicle_sysid = vehicle_sysid
        self.vehicle_compid = vehicle_compid
        self._rotor = RotorEstimator.for_airframe(airframe, self.rate_hz, initial_rotor_omega_radps)
        self._unsettled_u: list[float] | None = None  # the command the rotor estimate has not taken yet (settle)
        self._timeout_ns = round(self.failsafe.telemetry_timeout_s * 1e9)
        lim_deg = self.failsafe.attitude_limit_deg
        if 0 < lim_deg <= math.degrees(airframe.attitude_max_rad):
            raise ConfigError(
                f"failsafe.attitude_limit_deg: must be above the airframe's attitude limit "
                f"({math.degrees(airframe.attitude_max_rad):g} deg), got {lim_deg!r}"
            )
        self._attitude_limit_rad = math.radians(lim_deg)  # 0: off
        self._attitude_limit_ns = round(self.failsafe.attitude_limit_s * 1e9)
        self._attitude_over_since_ns: int | None = None
        self._hold_ns = round(self.failsafe.hold_s * 1e9)
        self._pos_timeout_ns = round(self.alt.position_timeout_s * 1e9)
        n = airframe.n_rotors
        self._u_hover = np.full(n, airframe.hover_omega_radps**2)
        self._u_idle = np.zeros(n)
        self._cos_tilt_min = math.cos(airframe.attitude_max_rad) ** 2
        self._thrust_to_weight = airframe.thrust_to_weight  # (a chain of four properties: read once)
        self.tick_index = -1
        self.t0_ns: int | None = None
        self.attitude: Attitude | None = None
        self.attitude_tick_ns: int | None = None
        self.position: LocalPosition | None = None
        self.position_tick_ns: int | None = None
        self.altitude_setpoint_m: float | None = None
        self._collective_low = False  # the altitude hold asked for a low collective (a touchdown sign: phases.py)
        self._hover_corr = 0.0  # the altitude hold's correction in level flight (0: the airframe file is right)
        self._hover_corr_weight = 1.0 / (HOVER_CORR_TAU_S * self.rate_hz)
        self._hover_n = 0  # level-flight ticks in that average
        self._hover_min_samples = round(HOVER_CORR_TAU_S * self.rate_hz)
        self.mode = ""
        self._failsafe_since_ns: int | None = None
        self._disarm_requested = False
        self._period_ns = 1e9 / self.rate_hz
        self.vehicle_clock = VehicleClock()  # TIMESYNC: each ATTITUDE's age at the tick
        self._last_tick_ns: int | None = None
        self._last_u: list[float] | None = None
        self.counters: dict[str, int] = {
            "ticks": 0,
            "failsafe_entries": 0,
            "rejected_frames": 0,
            "foreign_frames": 0,  # another system's autopilot (sysid is not the vehicle's)
            "other_component_frames": 0,  # not an autopilot (a GCS, a camera, a spoofer on another compid)
            "skipped_ticks": 0,
            "attitude_limit_entries": 0,  # the measured roll or pitch went beyond failsafe.attitude_limit_deg
        }

    @property
    def estimator(self) -> RotorEstimator:
        """The rotor-speed estimate, settled (advanced with every command returned so far)."""
        self.settle()
        return self._rotor

    def settle(self) -> None:
        """The bookkeeping a tick leaves for after its command went out: the rotor estimate advances with the
        command, and the controller records it in its filter's input history (``settle()`` of the controller,
        when it has one). The next tick needs both, the command does not: the loop calls this right after the
        send, off the rx -> tx path. :meth:`tick` (and every reader of that state) does it first when the
        caller did not, so replay, the evaluation and the tests get the same numbers without calling it."""
        u = self._unsettled_u
        if u is not None:
            self._rotor.update(u)
            self._unsettled_u = None  # (only once taken: a settle that raises raises again at the next tick)
        settle = getattr(self.controller, "settle", None)
        if settle is not None:
            settle()

    # ---- telemetry ------------------------------------------------------------------------------
    def _ingest(self, tick_ns: int, items: Iterable[Any]) -> bool:
        fresh = False
        for item in items:
            tel = item
            if isinstance(item, DecodedFrame):
                if item.rejected:
                    self.counters["rejected_frames"] += 1
                    continue
                if item.compid != self.vehicle_compid:
                    self.counters["other_component_frames"] += 1  # ignored, but visible in /link/status
                    continue
                if not self.vehicle_sysid and isinstance(item.telemetry, Heartbeat):
                    self.vehicle_sysid = item.sysid  # the same rule the adapter uses to learn the vehicle
                if item.sysid != self.vehicle_sysid:
                    self.counters["foreign_frames"] += 1
                    continue
                tel = item.telemetry
            if isinstance(tel, Attitude):
                prev = self.attitude
                # newest sample wins (a jittery link reorders); a much older stamp is a vehicle that rebooted
                if prev is None or tel.t_boot_ns >= prev.t_boot_ns or prev.t_boot_ns - tel.t_boot_ns > 1_000_000_000:
                    self.attitude, self.attitude_tick_ns, fresh = tel, tick_ns, True
            elif isinstance(tel, Timesync) and tel.tc1 != 0:
                # our request answered; it arrived since the last drain, on average half a period ago
                self.vehicle_clock.observe(tel.tc1, tel.ts1, tick_ns - round(self._period_ns / 2))
            elif isinstance(tel, LocalPosition):
                self.position, self.position_tick_ns = tel, tick_ns
        return fresh

    # ---- thrust ---------------------------------------------------------------------------------
    def _thrust(self, tick_ns: int, ref: Reference, ph: PhaseOutput, flown: bool = True) -> tuple[float, dict]:
        thrust = ref.thrust_frac
        info: dict[str, Any] = {"altitude_hold": False, "altitude_m": None, "altitude_setpoint_m": None}
        pos_ok = self.position is not None and tick_ns - (self.position_tick_ns or 0) <= self._pos_timeout_ns
        if pos_ok:
            assert self.position is not None
            info["altitude_m"] = -self.position.z_m
        if self.alt.enabled and pos_ok and ref.thrust_frac == 1.0:
            assert self.position is not None
            alt_m, climb_mps = -self.position.z_m, -self.position.vz_mps
            if ph.altitude_setpoint_m is not None:  # take-off / landing ramps
                self.altitude_setpoint_m = ph.altitude_setpoint_m
            if self.altitude_setpoint_m is None:
                self.altitude_setpoint_m = alt_m
            wn, zeta = self.alt.natural_frequency_radps, self.alt.damping
            climb_error = climb_mps - ph.climb_setpoint_mps
            accel = wn * wn * (self.altitude_setpoint_m - alt_m) - 2.0 * zeta * wn * climb_error
            corr = max(-self.alt.max_correction, min(self.alt.max_correction, accel / GRAVITY_MPS2))
            thrust = 1.0 + corr
            ground = self.phases.ground_altitude_m
            airborne = ground is None or alt_m > ground + self.phases.s.touchdown_height_m
            if flown and airborne and ph.phase in (PHASE_CLIMB, PHASE_FLY) and abs(climb_mps) < HOVER_CLIMB_MAX_MPS:
                # what holding this vehicle up takes (PX4's hover-thrust estimate), from level flight in the air
                # (not the lift-off's ticks): a vehicle lighter than its file flies with a negative correction
                self._hover_n += 1
                self._hover_corr += self._hover_corr_weight * (corr - self._hover_corr)
            # (the next tick's phase reads it: a descent held up by the ground with the collective low is landed.)
            # Only once HOVER_CORR_TAU_S of level flight taught the estimate (bias-corrected: it starts at 0); until
            # then the height alone decides, as a light vehicle braking at its apex also looks "held up and low"
            # against the file's hover (measured in process: a 20 %-light F450 idled 4-5 m up)
            learnt = self._hover_n >= self._hover_min_samples
            if flown and learnt:
                hover = self._hover_corr / (1.0 - (1.0 - self._hover_corr_weight) ** self._hover_n)
                self._collective_low = corr - hover <= -LOW_COLLECTIVE_FRACTION * self.alt.max_correction
            else:
                self._collective_low = False
            info.update(altitude_hold=True, altitude_setpoint_m=self.altitude_setpoint_m)
        elif ref.thrust_frac != 1.0:
            self.altitude_setpoint_m = None  # re-captured when the reference returns to hover
        if not info["altitude_hold"]:
            self._collective_low = False
        if self.alt.enabled and self.alt.tilt_compensation and self.attitude is not None:
            tilt = math.cos(self.attitude.roll_rad) * math.cos(self.attitude.pitch_rad)
            thrust /= max(tilt, self._cos_tilt_min)
        thrust = max(0.0, min(thrust, self._thrust_to_weight))
        return thrust, info

    def _phase(self, tick_ns: int) -> PhaseOutput:
        pos_ok = self.position is not None and tick_ns - (self.position_tick_ns or 0) <= self._pos_timeout_ns
        if not pos_ok:
            return self.phases.step(tick_ns, None, None)
        assert self.position is not None
        return self.phases.step(tick_ns, -self.position.z_m, -self.position.vz_mps, self._collective_low)

    # ---- the tick -------------------------------------------------------------------------------
    def _catch_up(self, tick_ns: int) -> None:
        """Advance the rotor estimate over ticks the loop skipped (a stalled machine), holding the last
        command as the vehicle did, so the estimate stays on wall time and the controller's rotor states
        stay right."""
        if self._last_tick_ns is not None and self._last_u is not None:
            missed = round((tick_ns - self._last_tick_ns) / self._period_ns) - 1
            for _ in range(min(max(missed, 0), MAX_CATCH_UP_TICKS)):
                self._rotor.update(self._last_u)  # (settled at the start of the tick)
            if missed > 0:
                self.counters["skipped_ticks"] += missed
                skip = getattr(self.controller, "skip_ticks", None)
                if skip is not None:
                    skip(min(missed, MAX_CATCH_UP_TICKS))  # the estimator's timeline follows the clock too
        self._last_tick_ns = tick_ns

    def _fixed_command(self, u: np.ndarray, mode: str, reason: str) -> Command:
        c = np.sqrt(u) / self.airframe.omega_max_radps
        solve = SolveResult(u_radps2=u.copy(), ok=False, status="not_run")
        return Command(u_radps2=u.copy(), motor_cmd_norm=c, mode=mode, reason=reason, solve=solve)

    def _commit(self, cmd: Command) -> tuple[str, bool]:
        """The command is going out: the rotor estimate advances with it at :meth:`settle`; keep it for catch-up
        after a stall, take its mode. Returns (previous mode, whether it changed)."""
        u = float_list(cmd.u_radps2)  # a copy as Python floats: the estimator's input, and kept for catch-up
        self._unsettled_u = u
        self._last_u = u
        previous = self.mode
        self.mode = cmd.mode
        return previous, cmd.mode != previous

    def link_timing(self) -> dict[str, float]:
        """The round trip as measured and estimated, for ``/link/status`` (-1: not known yet)."""
        clk = self.vehicle_clock
        out = {
            "timesync_rtt_ns": float(clk.rtt_ns) if clk.rtt_ns is not None else -1.0,
            "vehicle_clock_offset_ns": float(clk.offset_ns) if clk.offset_ns is not None else -1.0,
            "vehicle_clock_rate": 1.0 + clk.drift,  # the vehicle's seconds per companion second (TIMESYNC)
        }
        snap_fn = getattr(self.controller, "estimate_snapshot", None)
        snap = snap_fn() if snap_fn is not None else None
        if snap is not None:
            period_s = 1.0 / self.rate_hz
            out.update(
                delay_estimate_s=float(snap[0]) * period_s,
                telemetry_age_s=float(snap[1]) * period_s if snap[1] >= 0 else -1.0,
                command_latency_s=float(snap[2]) * period_s if snap[2] >= 0 else -1.0,
            )
        return out

    def fault_tick(self, tick_ns: int, error: str) -> TickOutput:
        """The output for a tick whose normal path raised (a bug, never expected): the level hover command
        of the failsafe, recorded with the error as the reason, so the vehicle is never left uncommanded."""
        # (a command the failed tick already committed, as the estimate would have taken it there; the settle
        # may be the bug itself, whose error the caller counts: the hover goes out anyway)
        with contextlib.suppress(Exception):
            self.settle()
        cmd = self._fixed_command(self._u_hover, MODE_FAILSAFE, f"core_error: {error}"[:200])
        self._last_tick_ns = tick_ns
        previous, changed = self._commit(cmd)
        k = self.tick_index

        def build_records() -> tuple[tuple[str, dict], ...]:
            records: list[tuple[str, dict]] = [(TOPIC_COMMAND, topics.command_payload(k, cmd))]
            if changed:
                records.append((TOPIC_MODE, topics.mode_payload(k, cmd.mode, previous, cmd.reason)))
            return tuple(records)

        return TickOutput(
            tick=k,
            tick_ns=tick_ns,
            motor_cmd_norm=np.asarray(cmd.motor_cmd_norm, dtype=float),
            command=cmd,
            state=None,
            reference=Reference(),
            mode=cmd.mode,
            reason=cmd.reason,
            mode_changed=changed,
            request_disarm=False,
            attitude_fresh=False,
            phase=self.phases.phase,
            build_records=build_records,
        )

    def _attitude_check(self, tick_ns: int) -> str:
        """The hand-back's reason once the measured roll or pitch has been beyond ``failsafe.attitude_limit_deg``
        for ``attitude_limit_s`` (the controller has lost the vehicle: the autopilot's own attitude loop is the
        better pilot from there), else "". A single sample beyond it (a glitch) does not end the run."""
        att = self.attitude
        assert att is not None
        lim = self._attitude_limit_rad
        if abs(att.roll_rad) <= lim and abs(att.pitch_rad) <= lim:
            self._attitude_over_since_ns = None
            return ""
        if self._attitude_over_since_ns is None:
            self._attitude_over_since_ns = tick_ns
            self.counters["attitude_limit_entries"] += 1
        if tick_ns - self._attitude_over_since_ns < self._attitude_limit_ns:
            return ""
        return (
            f"failsafe: attitude beyond {self.failsafe.attitude_limit_deg:g} deg for "
            f"{self.failsafe.attitude_limit_s:g} s (roll {math.degrees(att.roll_rad):.0f}, pitch "
            f"{math.degrees(att.pitch_rad):.0f} deg)"
        )

    def tick(self, tick_ns: int, telemetry: Iterable[Any] = ()) -> TickOutput:
        """One control period. ``telemetry``: DecodedFrames (or bare Attitude/LocalPosition values)."""
        self.settle()  # (the last tick's bookkeeping, if the caller did not settle after its send)
        self.tick_index += 1
        k = self.tick_index
        self.counters["ticks"] += 1
        if self.t0_ns is None:
            self.t0_ns = tick_ns
        t_s = (tick_ns - self.t0_ns) / 1e9
        fresh = self._ingest(tick_ns, telemetry)
        self._catch_up(tick_ns)
        ph = self._phase(tick_ns)
        ref = Reference(thrust_frac=ph.thrust_frac if ph.thrust_frac is not None else 1.0, roll_rad=0.0, pitch_rad=0.0)
        if not ph.level:
            ref = self.schedule.at(ph.reference_time_s if ph.reference_time_s is not None else t_s)
        age_ns = None if self.attitude_tick_ns is None else tick_ns - self.attitude_tick_ns
        stale = age_ns is None or age_ns > self._timeout_ns
        # (a stale tick flies the failsafe's hover, a landed one idle: their altitude-hold thrust is not flown)
        thrust, alt_info = self._thrust(tick_ns, ref, ph, flown=not (stale or ph.idle))
        ref_ctrl = replaced(ref, thrust_frac=thrust)
        request_disarm = False
        hand_back_reason = ""
        state: VehicleState | None = None
        omega_est = self._rotor.omega_radps
        if ph.idle:  # on the ground after a landing: idle whatever the telemetry (never a hover command)
            cmd = self._fixed_command(self._u_idle, MODE_LANDED, "landed: idle on the ground")
            request_disarm = ph.request_disarm
        elif stale:
            if self._failsafe_since_ns is None:
                self._failsafe_since_ns = tick_ns
                self.counters["failsafe_entries"] += 1
            if tick_ns - self._failsafe_since_ns < self._hold_ns:
                what = "no ATTITUDE yet" if age_ns is None else f"no ATTITUDE for {age_ns / 1e6:.0f} ms"
                cmd = self._fixed_command(self._u_hover, MODE_FAILSAFE, f"telemetry_stale: {what}, level hover")
            elif self.hand_back_on_expiry:
                cmd = self._fixed_command(self._u_hover, MODE_FAILSAFE, "telemetry_stale: hold expired, hand-back")
                hand_back_reason = "failsafe: telemetry stale for the whole hold"
            else:
                cmd = self._fixed_command(self._u_idle, MODE_IDLE, "telemetry_stale: hold expired, idle")
                if self.failsafe.disarm and not self._disarm_requested:
                    self._disarm_requested = request_disarm = True
        else:
            resumed = self._failsafe_since_ns is not None
            self._failsafe_since_ns = None
            self._disarm_requested = False
            assert self.attitude is not None
            sample_age_ns = self.vehicle_clock.age_ns(self.attitude.t_boot_ns, tick_ns)
            rtt_ns = self.vehicle_clock.rtt_ns
            state = _vehicle_state(  # not fresh: the estimator only predicts
                self.attitude,
                omega_est,
                fresh,
                age_s=None if sample_age_ns is None else max(sample_age_ns, 0) / 1e9,
                command_latency_s=None if rtt_ns is None else rtt_ns / 2e9,
            )
            restart = getattr(self.controller, "restart_estimate", None)
            if resumed and restart is not None:
                restart()  # the failsafe flew its own commands meanwhile: the estimator starts again from here
            cmd = self.controller.update(state, ref_ctrl)
            if resumed and cmd.reason == "ok":
                cmd = replaced(cmd, reason="telemetry_resumed")
            if self._attitude_limit_rad:
                beyond = self._attitude_check(tick_ns)  # counted either way
                if self.hand_back_on_expiry:
                    hand_back_reason = beyond
        previous, changed = self._commit(cmd)

        # the closure below must not read self: the next tick replaces self.attitude
        attitude = self.attitude
        snapshot_fn = getattr(self.controller, "estimate_snapshot", None)
        est_snapshot = snapshot_fn() if snapshot_fn is not None else None
        controller_name = self.controller_name if state else "none"

        def build_records() -> tuple[tuple[str, dict], ...]:
            extra_state = {
                "t_s": t_s,
                "valid": state is not None,
                "attitude_age_ns": -1 if age_ns is None else int(age_ns),
                "altitude_m": alt_info["altitude_m"],
            }
            if est_snapshot is not None:
                extra_state.update(self.controller.estimate_record(est_snapshot))  # type: ignore[attr-defined]
            # what the controller saw, or (stale) the last ATTITUDE it would have seen, or zeros before any
            shown = state or (
                _vehicle_state(attitude, omega_est) if attitude is not None else VehicleState(*(0.0,) * 6, omega_est)
            )
            records: list[tuple[str, dict]] = [
                (TOPIC_STATE, topics.state_payload(k, shown, **extra_state)),
                (
                    TOPIC_REFERENCE,
                    topics.reference_payload(
                        k,
                        ref_ctrl,
                        t_s=t_s,
                        thrust_ref_frac=float(ref.thrust_frac),
                        altitude_hold=alt_info["altitude_hold"],
                        altitude_setpoint_m=alt_info["altitude_setpoint_m"],
                        phase=ph.phase,
                        reference_t_s=ph.reference_time_s,
                    ),
                ),
                (TOPIC_COMMAND, topics.command_payload(k, cmd, t_s=t_s)),
                (TOPIC_SOLVE, topics.solve_payload(k, cmd.solve, controller_name, t_s=t_s)),
            ]
            if changed:
                records.append((TOPIC_MODE, topics.mode_payload(k, cmd.mode, previous, cmd.reason, t_s=t_s)))
            return tuple(records)

        return TickOutput(
            tick=k,
            tick_ns=tick_ns,
            motor_cmd_norm=float_array(cmd.motor_cmd_norm),
            command=cmd,
            state=state,
            reference=ref_ctrl,
            mode=cmd.mode,
            reason=cmd.reason,
            mode_changed=changed,
            request_disarm=request_disarm,
            hand_back_reason=hand_back_reason,
            attitude_fresh=fresh,
            phase=ph.phase,
            build_records=build_records,
        )
