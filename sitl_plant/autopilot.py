"""The plant's own autopilot: what PX4's position and attitude controllers do for the bundled SITL.

PX4 keeps running its own controllers the whole time a companion drives the motors through Actuator-Set
outputs; their motor commands reach only the outputs that still carry a Motor function. The bundled SITL
does the same with this small cascaded controller, written for the plant alone (it shares only the airframe
file with the companion, never its model or controllers):

    position/velocity PD -> acceleration -> thrust and tilt -> attitude P -> rate P -> torques -> rotor speeds

Modes are PX4's (HEARTBEAT custom_mode = main << 16 | sub << 24): Hold (AUTO_LOITER) holds the position and
heading it had when the mode was entered; Land (AUTO_LAND) holds the horizontal position and descends at
``LAND_SPEED_MPS``. Pure: no sockets and no clock; :meth:`Autopilot.command` maps a plant state to commands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl_plant.dynamics import PlantState
from sitl_plant.rotation import euler_zyx_from_quat
from vtol_companion.airframe import GRAVITY_MPS2, Airframe

# PX4 custom modes (px4_custom_mode.h): main mode in bits 16-23, AUTO sub mode in bits 24-31
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_LAND = 6
MODE_HOLD = "hold"
MODE_LAND = "land"
LAND_SPEED_MPS = 0.7  # PX4's MPC_LAND_SPEED default
TILT_MAX_RAD = math.radians(30.0)
ACCEL_XY_MAX_MPS2 = 3.0


def custom_mode(mode: str) -> int:
    sub = PX4_AUTO_LAND if mode == MODE_LAND else PX4_AUTO_LOITER
    return PX4_MAIN_AUTO << 16 | sub << 24


def mode_from_custom(main: int, sub: int) -> str | None:
    """The autopilot mode a DO_SET_MODE asks for (None: a mode this autopilot does not fly)."""
    if main == PX4_MAIN_AUTO and sub == PX4_AUTO_LAND:
        return MODE_LAND
    if (main == PX4_MAIN_AUTO and sub in (PX4_AUTO_LOITER, PX4_AUTO_TAKEOFF)) or main == PX4_MAIN_POSCTL:
        return MODE_HOLD
    return None


@dataclass(frozen=True)
class Gains:
    pos_xy: float = 1.0  # 1/s^2
    vel_xy: float = 2.0  # 1/s
    pos_z: float = 2.0
    vel_z: float = 3.0
    att: float = 6.0  # rad/s per rad
    yaw: float = 2.5
    rate: float = 18.0  # rad/s^2 per rad/s


class Autopilot:
    """Hold or Land the plant; :meth:`enter` captures the setpoint, :meth:`command` gives c per rotor."""

    def __init__(self, airframe: Airframe, gains: Gains | None = None) -> None:
        self.af = airframe
        self.g = gains or Gains()
        self.mode = MODE_HOLD
        self._hold_ned = np.zeros(3)
        self._yaw = 0.0
        n = airframe.n_rotors
        kT, kQ = airframe.k_thrust_N_per_radps2, airframe.k_torque_Nm_per_radps2
        # rotor thrusts f_i -> [total thrust, roll, pitch, yaw torque] (FRD; thrust along -z_b)
        alloc = np.zeros((4, n))
        for i, r in enumerate(airframe.rotors):
            x, y, _ = r.position_m_frd
            alloc[:, i] = [1.0, -y, x, -r.spin_sign_z_frd * kQ / kT]
        self._pinv = np.linalg.pinv(alloc)
        self._f_max = kT * airframe.omega_max_radps**2
        self._kT = kT

    def enter(self, mode: str, state: PlantState) -> None:
        """Switch mode; the hold point and heading are where the vehicle is now."""
        self.mode = mode
        self._hold_ned = np.array(state.position_ned_m, dtype=float)
        self._yaw = state.euler_zyx_rad[2]

    def command(self, state: PlantState) -> list[float]:
        g = self.g
        p, v = state.position_ned_m, state.velocity_ned_mps
        err = self._hold_ned - p
        v_sp_z = LAND_SPEED_MPS if self.mode == MODE_LAND else g.pos_z / g.vel_z * err[2]
        a = np.array(
            [
                g.pos_xy * err[0] - g.vel_xy * v[0],
                g.pos_xy * err[1] - g.vel_xy * v[1],
                g.vel_z * (v_sp_z - v[2]),
            ]
        )
        a_xy = math.hypot(a[0], a[1])
        if a_xy > ACCEL_XY_MAX_MPS2:
            a[:2] *= ACCEL_XY_MAX_MPS2 / a_xy
        w, x, y, z = (float(c) for c in state.quat_wxyz)
        roll, pitch, yaw = euler_zyx_from_quat(w, x, y, z)
        up = max(GRAVITY_MPS2 - a[2], 0.2 * GRAVITY_MPS2)  # never ask for less than 20 % of weight
        c_y, s_y = math.cos(yaw), math.sin(yaw)
        a_fwd, a_right = c_y * a[0] + s_y * a[1], -s_y * a[0] + c_y * a[1]
        pitch_sp = max(-TILT_MAX_RAD, min(TILT_MAX_RAD, math.atan2(-a_fwd, up)))
        roll_sp = max(-TILT_MAX_RAD, min(TILT_MAX_RAD, math.atan2(a_right, up)))
        thrust = self.af.mass_kg * up / max(math.cos(roll) * math.cos(pitch), 0.5)
        yaw_err = math.atan2(math.sin(self._yaw - yaw), math.cos(self._yaw - yaw))
        rate_sp = np.array([g.att * (roll_sp - roll), g.att * (pitch_sp - pitch), g.yaw * yaw_err])
        torque = self.af.inertia @ (g.rate * (rate_sp - np.asarray(state.omega_body_radps, dtype=float)))
        f = self._pinv @ np.array([thrust, *torque])
        # clipped to [0, f_max] on Python floats exactly as np.clip does it (NaN and -0.0 stay)
        hi, kT, w_max = self._f_max, self._kT, self.af.omega_max_radps
        return [math.sqrt((0.0 if fi < 0.0 else hi if fi > hi else fi) / kT) / w_max for fi in f.tolist()]
