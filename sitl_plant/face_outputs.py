"""The output side of the SITL face as PX4 has it: output functions, parameters, modes and the autopilot.

Measured against PX4 SITL and mirrored here: output i (1-based) has the function ``PWM_MAIN_FUNCi``
(PARAM_SET / PARAM_REQUEST_READ / PARAM_REQUEST_LIST; INT32 values byte-encoded in the float field).

- 301-306 ("Peripheral via Actuator Set 1-6") carry what the companion sent last (DO_SET_ACTUATOR, or for
  the bundled SITL's other two profiles HIL_ACTUATOR_CONTROLS / SET_ACTUATOR_CONTROL_TARGET) and keep it
  with no timeout;
- 101-112 (Motor 1-12) carry the plant's own autopilot (``sitl_plant.autopilot``), which runs all the time
  in the mode shown in HEARTBEAT's custom_mode (Hold after start; DO_SET_MODE, NAV_LAND and NAV_TAKEOFF
  change it);
- physical rotor i is driven by output i; a function change takes effect only while disarmed (PX4's mixer
  ignores it armed).

Defaults: outputs 1..n Actuator Set 1..n (the companion drives the rotors), outputs n+1..2n Motor 1..n (the
autopilot's commands visible in ACTUATOR_OUTPUT_STATUS, as on a PX4 vehicle set up for the px4 profile). In
Land the land detector disarms ``COM_DISARM_LAND`` s after touching down (-1: never), whoever drives.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from typing import Any

from sitl_plant.autopilot import MODE_LAND, Autopilot, mode_from_custom
from sitl_plant.dynamics import Plant
from sitl_plant.wire import mavlink

FUNC_ACTUATOR_SET_1 = 301  # PX4 output functions (PWM_MAIN_FUNCn): Peripheral via Actuator Set 1-6
FUNC_MOTOR_1 = 101  # Motor 1-12
AUTOPILOT_PERIOD_NS = 4_000_000  # the autopilot's command is held this long (PX4's rate loop: 250-400 Hz)
PWM_DISARMED_US = 900.0  # ACTUATOR_OUTPUT_STATUS while disarmed (PX4's PWM_MAIN_DISx default)
PWM_MIN_US = 1000.0  # c = 0 while armed (idle)
PWM_MAX_US = 2000.0  # c = 1
_INT32 = mavlink.MAV_PARAM_TYPE_INT32


def _is_motor(func: int) -> bool:
    return FUNC_MOTOR_1 <= func < FUNC_MOTOR_1 + 12


def scalar_signal(mapping: Any) -> Callable[[float], float]:
    """An airframe's ``output`` mapping's ``signal`` of one command on Python floats: the same IEEE operations
    as its numpy form (clip, square, sqrt, the minimum with 1; NaN kept), so the same floats (a test checks it
    bit for bit)."""
    f = mapping.factor
    one_f = 1.0 - f
    a, b, d = one_f**2, 4.0 * f, 2.0 * f

    def signal(c: float) -> float:
        c = 0.0 if c < 0.0 else 1.0 if c > 1.0 else c
        t = c * c
        if f == 0.0:
            return t
        if f == 1.0:
            return c
        x = (math.sqrt(a + b * t) - one_f) / d
        return 1.0 if x > 1.0 else x

    return signal


class FaceOutputs:
    """Output functions, parameters and modes; the face provides the state below."""

    plant: Plant
    n: int
    armed: bool
    motor_cmd: list[float]
    stats: Any
    log: Callable[[str], None]
    statustext: Callable[..., None]
    _send: Callable[..., None]
    _disarm: Callable[[str], None]

    def _init_outputs(self) -> None:
        self.actuator_set: list[float] = [0.0] * self.n  # the companion's last command (normalised c)
        self.autopilot = Autopilot(self.plant.airframe)
        self.autopilot.enter("hold", self.plant.state)
        self._autopilot_cmd: list[float] = [0.0] * self.n
        self._autopilot_t_ns: int | None = None
        self._landed_since_ns: int | None = None
        self.params: dict[str, tuple[float, int]] = {"COM_DISARM_LAND": (2.0, mavlink.MAV_PARAM_TYPE_REAL32)}
        for i in range(2 * self.n):
            func = FUNC_ACTUATOR_SET_1 + i if i < self.n else FUNC_MOTOR_1 + i - self.n
            self.params[f"PWM_MAIN_FUNC{i + 1}"] = (float(func), _INT32)
        self.functions: list[int] = []
        self._apply_functions(force=True)
        mapping = self.plant.airframe.output
        self._signal = scalar_signal(mapping)
        self._value_lo, self._value_span = mapping.range_lo, mapping.range_hi - mapping.range_lo

    # -- modes ---------------------------------------------------------------------------------------------

    def enter_mode(self, mode: str) -> int:
        self.autopilot.enter(mode, self.plant.state)
        self._autopilot_t_ns = None
        self._landed_since_ns = None
        self.log(f"mode {mode}")
        return mavlink.MAV_RESULT_ACCEPTED

    def _mode_command(self, cmd: int, p: list[float]) -> int | None:
        """DO_SET_MODE / NAV_LAND / NAV_TAKEOFF -> the MAV_RESULT (None: not a mode command)."""
        R = mavlink
        if cmd == R.MAV_CMD_DO_SET_MODE:
            ok = math.isfinite(p[1]) and math.isfinite(p[2])
            mode = mode_from_custom(int(p[1]), int(p[2])) if ok else None
            return R.MAV_RESULT_DENIED if mode is None else self.enter_mode(mode)
        if cmd == R.MAV_CMD_NAV_LAND:
            return self.enter_mode(MODE_LAND)
        if cmd == R.MAV_CMD_NAV_TAKEOFF:  # holds where it is (this autopilot does not climb to an altitude)
            return self.enter_mode("hold")
        return None

    # -- parameters ----------------------------------------------------------------------------------------

    def _apply_functions(self, force: bool = False) -> None:
        """PX4's mixer takes new output functions only while disarmed (it ignores them armed)."""
        if force or not self.armed:
            self.functions = [int(self.params[f"PWM_MAIN_FUNC{i + 1}"][0]) for i in range(2 * self.n)]
            # what the functions imply, found once here rather than per physics chunk and telemetry frame
            self._motor_on_rotor = any(_is_motor(f) for f in self.functions[: self.n])
            self._motor_on_any = any(_is_motor(f) for f in self.functions)
            self._rotors_from_set = self.functions[: self.n] == [FUNC_ACTUATOR_SET_1 + i for i in range(self.n)]
            # per output, what _output_value reads: (0, -1) no function, (1, k) Actuator Set k, (2, k) Motor k
            # (k = -1: beyond this vehicle's rotors, the value 0)
            plan = []
            for f in self.functions:
                if FUNC_ACTUATOR_SET_1 <= f < FUNC_ACTUATOR_SET_1 + 6:
                    k = f - FUNC_ACTUATOR_SET_1
                    plan.append((1, k if k < self.n else -1))
                elif _is_motor(f):
                    k = f - FUNC_MOTOR_1
                    plan.append((2, k if k < self.n else -1))
                else:
                    plan.append((0, -1))
            self._output_plan = plan

    def _param_message(self, msg: Any, client: Any) -> None:
        mtype = msg.get_type()
        name = str(msg.param_id).rstrip("\0")
        if mtype == "PARAM_SET":
            self._param_set(name, float(msg.param_value), client)
        elif mtype == "PARAM_REQUEST_READ":
            names = list(self.params)
            index = int(msg.param_index)
            if index >= 0:
                name = names[index] if index < len(names) else ""
            if name in self.params:
                self._send_param(name, client)
        else:  # PARAM_REQUEST_LIST
            for p in self.params:
                self._send_param(p, client)

    def _param_set(self, name: str, value: float, client: Any) -> None:
        entry = self.params.get(name)
        if entry is None:
            return  # PX4 ignores an unknown name (no PARAM_VALUE: the sender's echo check notices)
        ptype = entry[1]
        if ptype == _INT32:
            value = float(struct.unpack("<i", struct.pack("<f", value))[0])  # the int's bytes in the float
        if not math.isfinite(value):
            return
        self.stats.param_sets += 1
        self.params[name] = (value, ptype)
        self._apply_functions()
        self._send_param(name, client)

    def _send_param(self, name: str, client: Any) -> None:
        value, ptype = self.params[name]
        wire = struct.unpack("<f", struct.pack("<i", int(value)))[0] if ptype == _INT32 else value
        names = list(self.params)
        msg = mavlink.MAVLink_param_value_message(name.encode(), wire, ptype, len(names), names.index(name))
        self._send(msg, [client.addr])

    # -- outputs -------------------------------------------------------------------------------------------

    def _output_value(self, func: int) -> float | None:
        """The normalised command c an output with this function carries (None: no function)."""
        if FUNC_ACTUATOR_SET_1 <= func < FUNC_ACTUATOR_SET_1 + 6:
            k = func - FUNC_ACTUATOR_SET_1
            return self.actuator_set[k] if k < self.n else 0.0
        if _is_motor(func):
            k = func - FUNC_MOTOR_1
            return self._autopilot_cmd[k] if k < self.n else 0.0
        return None

    def autopilot_drives(self) -> bool:
        """Whether a rotor's output carries a Motor function (the plant must then step the autopilot)."""
        return self.armed and self._motor_on_rotor

    def _refresh_autopilot(self) -> None:
        t = self.plant.t_ns
        if self._autopilot_t_ns is not None and t - self._autopilot_t_ns < AUTOPILOT_PERIOD_NS:
            return
        self._autopilot_t_ns = t
        self._autopilot_cmd = self.autopilot.command_x(self.plant.state_vector())

    def update_outputs(self) -> None:
        """Set :attr:`motor_cmd` (what rotor i is told) from output i's function; land-disarm in Land."""
        if not self.armed:
            self.motor_cmd = [0.0] * self.n
            return
        if self.autopilot.mode == MODE_LAND and self.plant.on_ground:
            # PX4's land detector: on the ground in Land, whoever drives the motors
            t = self.plant.t_ns
            self._landed_since_ns = self._landed_since_ns if self._landed_since_ns is not None else t
            delay_s = self.params["COM_DISARM_LAND"][0]
            if delay_s >= 0 and t - self._landed_since_ns >= delay_s * 1e9:
                self.statustext("Disarmed by landing", mavlink.MAV_SEVERITY_INFO)
                self._disarm("disarmed by landing")
                return
        if self._rotors_from_set:  # the default: rotor i carries Actuator Set i
            self.motor_cmd = [v or 0.0 for v in self.actuator_set]
            return
        if self._motor_on_rotor:
            self._refresh_autopilot()
        self.motor_cmd = [self._output_value(f) or 0.0 for f in self.functions[: self.n]]

    def actuator_outputs_us(self) -> list[float]:
        """PX4-style PWM of the 2n outputs (32 entries): 900 us disarmed, 0 without a function; armed, for an
        Actuator-Set output the PWM PX4 makes of the value v the airframe's command mapping gives for the rotor
        command c (1500 + 500 v), for a Motor output PX4's mixer signal x (1000 + 1000 x, x the mapping's
        curve signal for the autopilot's c). Relaying x as the value lo + (hi - lo) x gives the same rotor c."""
        if not self.armed:
            return [PWM_DISARMED_US] * (2 * self.n) + [0.0] * (32 - 2 * self.n)
        if self._motor_on_any:
            self._refresh_autopilot()
        signal = self._signal
        lo, span = self._value_lo, self._value_span
        mid, half = (PWM_MIN_US + PWM_MAX_US) / 2.0, (PWM_MAX_US - PWM_MIN_US) / 2.0
        aset, acmd = self.actuator_set, self._autopilot_cmd
        vals = []
        for kind, k in self._output_plan:  # _output_value's reading of each output's function, planned once
            if kind == 0:
                vals.append(0.0)
            elif kind == 2:
                vals.append(PWM_MIN_US + (PWM_MAX_US - PWM_MIN_US) * signal(acmd[k] if k >= 0 else 0.0))
            else:
                vals.append(mid + half * (lo + span * signal(aset[k] if k >= 0 else 0.0)))
        return vals + [0.0] * (32 - 2 * self.n)

    def landed_state(self) -> int:
        R = mavlink
        if self.plant.on_ground or not self.armed:
            return R.MAV_LANDED_STATE_ON_GROUND
        return R.MAV_LANDED_STATE_LANDING if self.autopilot.mode == MODE_LAND else R.MAV_LANDED_STATE_IN_AIR
