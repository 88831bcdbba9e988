"""Hand-back: how a run that drove the motors gives them back to the autopilot's own controllers.

Why a relay. PX4 drives an output with the function "Peripheral via Actuator Set" from the last
DO_SET_ACTUATOR for ever (no timeout), and its mixer takes a new output function only while disarmed
(``MixingOutput::updateSubscriptions`` returns early when armed; measured against PX4 SITL: PWM_MAIN_FUNC1..4
set back to Motor 1..4 in flight are echoed by PARAM_VALUE and change nothing). A forced disarm to let them
apply stops the motors and re-arming starts PX4's take-off logic from idle (measured: the vehicle falls).
What does work armed: PX4's controllers run the whole flight and mix onto the outputs that keep a Motor
function, so the vehicle is set up with Motor 1..n on spare outputs (``mirror_first_output``, default n+1:
PWM_MAIN_FUNC5..8 = 101..104 for a quadrotor) and the hand-back

1. commands the autopilot's safe mode (DO_SET_MODE; PX4 custom modes AUTO_LOITER "hold" / AUTO_LAND "land";
   for hold first Land then Hold, so the hold point is taken where the vehicle is now, not where it armed),
2. relays every ACTUATOR_OUTPUT_STATUS's Motor outputs onto the rotors (the same PWM, through the output
   profile: DO_SET_ACTUATOR on px4, HIL_ACTUATOR_CONTROLS on hil), so the autopilot's own mixer flies,
3. is "in control" once the mode is ACKed and ACTUATOR_OUTPUT_STATUS shows the rotor outputs equal to the
   Motor outputs (within ``follow_tolerance_us``); the HEARTBEAT's custom_mode confirms the mode,
4. after ``hold_s`` commands Land and keeps relaying until the autopilot disarms (asking for a disarm once a
   second, which PX4 accepts once its land detector says landed), at most ``relay_s``. Unconfirmed (the mode
   ACKed but the rotor outputs never equal to the relay, e.g. an output still on PX4's Motor function shows
   PX4's own value through another mapping), Land comes ``UNCONFIRMED_LAND_GRACE_NS`` + ``hold_s`` after the
   ACK: relaying in Hold until ``relay_s`` and leaving the vehicle armed on frozen outputs would be worse.

PX4's position controller holds the motors at idle until it has taken off itself (its take-off state machine
waits in "ready for take-off" while its land detector says landed), so a vehicle the companion lifted would
be handed to a mixer at idle (measured in PX4 SITL: the vehicle fell 1.4-2.6 m before PX4 caught it). The loop
therefore commands PX4's own take-off (MAV_CMD_NAV_TAKEOFF) right after arming on the px4 profile: PX4's
controllers are then in flight, their outputs go nowhere until a hand-back (measured: 0.8-1.0 m altitude lost
after the hand-back, PX4's thrust coming up from the low value it had while its own setpoint lay elsewhere).

Every milestone's time since the stop decision is recorded (``/handback``). This module is pure: frames and
ACK outcomes in, commands and relay signals out; :class:`vtol_companion.runtime.loop.ControlLoop` (and the
watchdog) drive it over the link.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vtol_companion.runtime.config import HandbackSection
from vtol_companion.telemetry import MAV_LANDED_STATE_ON_GROUND, ActuatorOutputStatus, Heartbeat
from vtol_companion.topics import TOPIC_HANDBACK

PROFILES = ("hil", "px4")  # output profiles with a relay path (px4-legacy has none)
MAV_CMD_NAV_TAKEOFF = 22
SHADOW_TAKEOFF = [0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan]  # PX4's own take-off altitude
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MSG_ID_HEARTBEAT = 0
MSG_ID_ACTUATOR_OUTPUT_STATUS = 375
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
PX4_MAIN_AUTO = 4
PX4_SUB = {"hold": 3, "land": 6}  # AUTO_LOITER, AUTO_LAND
PWM_MIN_US, PWM_RANGE_US = 1000.0, 1000.0  # a Motor output's PWM for 0 .. 1 (PWM_MAIN_MIN/MAX defaults)
MODE_RETRY_NS = 500_000_000  # a refused or unanswered mode command is sent again this often
DISARM_ASK_NS = 1_000_000_000  # in Land: ask for a (normal, not forced) disarm this often
AOS_SILENCE_NS = 500_000_000  # no ACTUATOR_OUTPUT_STATUS this long during the relay: said once
# the mode ACKed but the rotor outputs never shown equal to the relay (an output still on a Motor function shows
# PX4's own value, not the relayed one, through another mapping): Land anyway this long after hold_s would have
# ended, as staying in Hold until relay_s and leaving the vehicle armed on frozen outputs is worse
UNCONFIRMED_LAND_GRACE_NS = 1_000_000_000


def px4_custom_mode(mode: str) -> int:
    return PX4_MAIN_AUTO << 16 | PX4_SUB[mode] << 24


def mode_params(mode: str) -> list[float]:
    return [float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(PX4_MAIN_AUTO), float(PX4_SUB[mode])]


@dataclass
class Step:
    """What the driver sends this tick."""

    commands: list[tuple[int, list[float]]] = field(default_factory=list)
    relay: np.ndarray | None = None  # Motor-output signals in [0, 1], one per rotor
    records: list[dict[str, Any]] = field(default_factory=list)  # /handback payloads
    done: bool = False


class Handback:
    """One hand-back, from the stop decision (``stop_ns``, the driver's clock) to the autopilot's disarm.

    ``rotor_pwm_for``: the rotor output's PWM that a relayed Motor signal x gives (the output profile's
    mapping), for the "outputs follow" check.
    """

    def __init__(
        self,
        cfg: HandbackSection,
        n_rotors: int,
        stop_ns: int,
        reason: str,
        rotor_pwm_for: Callable[[np.ndarray], np.ndarray],
        aos_rate_hz: float,
    ) -> None:
        self.cfg = cfg
        self.n = n_rotors
        first = cfg.mirror_first_output or n_rotors + 1
        self._mirror = slice(first - 1, first - 1 + n_rotors)
        self.stop_ns = stop_ns
        self.reason = reason
        self._rotor_pwm_for = rotor_pwm_for
        self._aos_rate_hz = aos_rate_hz
        self.phase = "start"
        # the mode sequence still to be ACKed: hold goes through Land so that Hold captures the current position
        self._modes = ["land", "hold"] if cfg.mode == "hold" else ["land"]
        self._mode_sent_ns: int | None = None
        self.final_mode = cfg.mode
        self.t: dict[str, int] = {}  # milestone -> ns since stop
        self._relay: np.ndarray | None = None
        self._sent: deque[np.ndarray] = deque(maxlen=16)  # the signals relayed lately (the outputs lag them)
        self._relay_pending = False
        self._last_aos_ns: int | None = None
        self._aos_silence_said = False
        self._land_sent_ns: int | None = None
        self._disarm_asked_ns: int | None = None
        self.relayed = 0
        self.hold_command: np.ndarray | None = None  # sent as the relay until the first Motor outputs arrive
        self.result = ""
        self.notes: list[str] = []

    # ---- inputs ---------------------------------------------------------------------------------
    def _mark(self, name: str, now_ns: int, step: Step, **extra: Any) -> None:
        if name in self.t:
            return
        self.t[name] = now_ns - self.stop_ns
        step.records.append(self.payload(event=name, **extra))

    def observe(self, telemetry: Any, now_ns: int, step: Step) -> None:
        if isinstance(telemetry, ActuatorOutputStatus):
            self._observe_aos(telemetry, now_ns, step)
        elif isinstance(telemetry, Heartbeat):
            if telemetry.custom_mode == px4_custom_mode(self.final_mode) and "mode_acked" in self.t:
                self._mark("heartbeat_mode", now_ns, step)
            if not telemetry.armed and self.phase != "start":
                self._mark("disarmed", now_ns, step)
                self.result = self.result or "landed and disarmed"
                self.phase = "done"

    def _observe_aos(self, aos: ActuatorOutputStatus, now_ns: int, step: Step) -> None:
        pwm = np.asarray(aos.actuator, dtype=float)
        if aos.active < self._mirror.stop or len(pwm) < self._mirror.stop:
            return
        mirror = pwm[self._mirror]
        self._last_aos_ns = now_ns
        self._aos_silence_said = False
        if np.any(mirror < PWM_MIN_US):  # disarmed values (900 us): nothing to relay
            self._relay = None
            return
        x = np.clip((mirror - PWM_MIN_US) / PWM_RANGE_US, 0.0, 1.0)
        if self._sent and "mode_acked" in self.t and "outputs_follow" not in self.t:
            tol = self.cfg.follow_tolerance_us
            if any(np.max(np.abs(pwm[: self.n] - self._rotor_pwm_for(x))) <= tol for x in self._sent):
                self._mark("outputs_follow", now_ns, step)
        self._relay = x
        self._relay_pending = True

    def on_outcome(self, command: int, result: int | None, now_ns: int, step: Step) -> None:
        if command == MAV_CMD_DO_SET_MODE and self._modes:
            if result == 0:
                done = self._modes.pop(0)
                if not self._modes:
                    self._mark("mode_acked", now_ns, step, mode=done)
                    step.commands.append((MAV_CMD_REQUEST_MESSAGE, [float(MSG_ID_HEARTBEAT)]))
                else:
                    step.commands.append((MAV_CMD_DO_SET_MODE, mode_params(self._modes[0])))
                    self._mode_sent_ns = now_ns
            else:
                what = "no COMMAND_ACK" if result is None else f"result {result}"
                self.notes.append(f"mode {self._modes[0]}: {what}; sent again")
                step.records.append(
                    self.payload(event="mode_refused", mode=self._modes[0], result=-1 if result is None else result)
                )
                self._mode_sent_ns = None  # retried by step()

    # ---- the tick -------------------------------------------------------------------------------
    def advance(self, now_ns: int, st: Step, landed_state: int | None = None) -> Step:
        """One tick. ``landed_state``: the vehicle's MAV_LANDED_STATE (EXTENDED_SYS_STATE) if recent, else None."""
        since = now_ns - self.stop_ns
        if self.phase == "start":
            self.phase = "relay"
            st.commands.append(
                (MAV_CMD_SET_MESSAGE_INTERVAL, [float(MSG_ID_ACTUATOR_OUTPUT_STATUS), 1e6 / self._aos_rate_hz])
            )
            st.commands.append((MAV_CMD_DO_SET_MODE, mode_params(self._modes[0])))
            self._mode_sent_ns = now_ns
            st.records.append(self.payload(event="stop"))
        if self.phase == "done":
            st.done = True
            st.records.append(self.payload(event="end"))
            return st
        if self._modes and (self._mode_sent_ns is None or now_ns - self._mode_sent_ns > MODE_RETRY_NS):
            st.commands.append((MAV_CMD_DO_SET_MODE, mode_params(self._modes[0])))
            self._mode_sent_ns = now_ns
        if "mode_acked" in self.t and "outputs_follow" in self.t:
            self._mark("in_control", now_ns, st)
        if self._relay is not None and self._relay_pending:
            self._sent.append(self._relay)
            self._relay_pending = False
            self.relayed += 1
            self._mark("first_relay", now_ns, st)
        # a motor command every tick, as during control (the newest Motor outputs; the last command before
        # the first ACTUATOR_OUTPUT_STATUS): a lockstep plant advances per command, PX4 just keeps the value
        st.relay = self._relay if self._relay is not None else self.hold_command
        if self._last_aos_ns is not None and now_ns - self._last_aos_ns > AOS_SILENCE_NS and not self._aos_silence_said:
            self._aos_silence_said = True
            self.notes.append(f"no ACTUATOR_OUTPUT_STATUS for {AOS_SILENCE_NS / 1e9:g} s: nothing to relay")
            st.records.append(self.payload(event="aos_silent"))
        in_ctl = self.t.get("in_control")
        if in_ctl is None and "mode_acked" in self.t:
            # unconfirmed: the hold counts from the ACK, plus a grace for the confirmation that did not come
            unconfirmed_from = self.t["mode_acked"] + UNCONFIRMED_LAND_GRACE_NS
            if since - unconfirmed_from >= self.cfg.hold_s * 1e9:
                in_ctl = unconfirmed_from
                if "land_unconfirmed" not in self.t:
                    self._mark("land_unconfirmed", now_ns, st)
                    self.notes.append("the rotor outputs never showed the relay: Land commanded without that check")
        if in_ctl is not None:
            if self._land_sent_ns is None and (self.cfg.mode == "land" or since - in_ctl >= self.cfg.hold_s * 1e9):
                self._land_sent_ns = now_ns
                if self.cfg.mode == "hold":
                    self.final_mode = "land"
                    st.commands.append((MAV_CMD_DO_SET_MODE, mode_params("land")))
                    self._mark("land_commanded", now_ns, st)
            ask_due = self._disarm_asked_ns is None or now_ns - self._disarm_asked_ns >= DISARM_ASK_NS
            # PX4 accepts a plain disarm once its land detector says on the ground, and answers each earlier one
            # with a critical "Disarming denied: not landed" on the pilot's ground station: ask only then, where
            # the vehicle streams its landed state (without it, once a second as before)
            ask_due = ask_due and (landed_state is None or landed_state == MAV_LANDED_STATE_ON_GROUND)
            if self._land_sent_ns is not None and ask_due and now_ns - self._land_sent_ns >= DISARM_ASK_NS:
                st.commands.append((MAV_CMD_COMPONENT_ARM_DISARM, [0.0]))
                self._disarm_asked_ns = now_ns
        if since > self.cfg.relay_s * 1e9:
            self.result = self.result or f"relay_s {self.cfg.relay_s:g} s reached before the autopilot disarmed"
            self.phase = "done"
        return st

    def payload(self, **extra: Any) -> dict[str, Any]:
        def ms(name: str) -> float:
            v = self.t.get(name)
            return math.nan if v is None else v / 1e6

        return {
            "reason": self.reason,
            "phase": self.phase,
            "mode": self.cfg.mode,
            "stop_ns": self.stop_ns,
            "mode_acked_ms": ms("mode_acked"),
            "first_relay_ms": ms("first_relay"),
            "outputs_follow_ms": ms("outputs_follow"),
            "in_control_ms": ms("in_control"),
            "heartbeat_mode_ms": ms("heartbeat_mode"),
            "land_commanded_ms": ms("land_commanded"),
            "disarmed_ms": ms("disarmed"),
            "relayed": self.relayed,
            "result": self.result,
            "notes": "; ".join(self.notes[-5:]),
            **extra,
        }


_SAID = {
    "in_control": "autopilot in control",
    "heartbeat_mode": "HEARTBEAT shows the mode",
    "land_unconfirmed": "the rotor outputs never showed the relay: Land anyway",
    "land_commanded": "Land commanded",
    "disarmed": "autopilot disarmed",
}


def run_handback(loop: Any, reason: str, stop_mono_ns: int) -> Handback:
    """Drive one hand-back over ``loop``'s link and recorder (a :class:`~vtol_companion.runtime.loop.ControlLoop`)
    at the loop's rate until it is done; returns it (its ``t`` holds the milestones)."""
    ad, rec = loop.adapter, loop.rec
    cfg: HandbackSection = loop.s.handback
    hb = Handback(cfg, ad.airframe.n_rotors, loop.log_ns(stop_mono_ns), reason, ad.relay_rotor_pwm_us, loop.s.rate_hz)
    hb.hold_command = loop.last_motor_cmd
    loop.on_event(f"hand-back ({reason}): autopilot mode {cfg.mode}, relaying its Motor outputs")
    deadline = loop.clock.monotonic_ns()
    while True:
        now = loop._wait_until(deadline)
        deadline += loop.s.period_ns
        if getattr(loop, "watchdog", None) is not None:
            loop.watchdog.tick(now)  # alive: the watchdog steps in only if this process dies mid-hand-back
        log_now = loop.log_ns(now)
        st = Step()
        for rx in loop._drain(now):
            if ad.is_vehicle(rx.frame):
                hb.observe(rx.frame.telemetry, log_now, st)
        for o in loop._service(now):
            hb.on_outcome(o.command, o.result, log_now, st)
        hb.advance(log_now, st, ad.landed_state(log_now))
        for command, params in st.commands:
            ad.send_command(command, params, log_now)
        if st.relay is not None and st.relay is hb.hold_command:
            ad.send_motor_command(st.relay, log_now)
        elif st.relay is not None:
            ad.send_relay(st.relay, log_now)
        loop._flush_tx(log_now)
        for payload in st.records:
            if rec is not None:
                rec.record(TOPIC_HANDBACK, payload, log_now, log_now)
            said = _SAID.get(payload.get("event", ""))
            if said:
                loop.on_event(f"hand-back: {said} {hb.t[payload['event']] / 1e6:.1f} ms after the stop")
        if st.done:
            loop.on_event(f"hand-back ended: {hb.result}" + (f" ({'; '.join(hb.notes)})" if hb.notes else ""))
            return hb
