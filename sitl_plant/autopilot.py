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
        self._hold = [0.0, 0.0, 0.0]  # NED position held
        self._yaw = 0.0
        self._inertia = airframe.inertia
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
        self._hold = [float(v) for v in state.position_ned_m]
        self._yaw = state.euler_zyx_rad[2]

    def command(self, state: PlantState) -> list[float]:
        x = [*state.position_ned_m.tolist(), *state.velocity_ned_mps.tolist(), *state.quat_wxyz.tolist()]
        return self.command_x(x + state.omega_body_radps.tolist())

    def command_x(self, x: list[float]) -> list[float]:
        """:meth:`command` of the plant's state vector (position, velocity, quaternion, body rates; rotor
        speeds after them are not read), as :meth:`Plant.state_vector` gives it: no snapshot built.

        Python floats where numpy did elementwise work (the same IEEE operations, so the same floats); the two
        matrix products stay numpy's (its BLAS rounds them differently from a sum written out)."""
        g = self.g
        hold = self._hold
        e0, e1, e2 = hold[0] - x[0], hold[1] - x[1], hold[2] - x[2]
        v_sp_z = LAND_SPEED_MPS if self.mode == MODE_LAND else g.pos_z / g.vel_z * e2
        a0 = g.pos_xy * e0 - g.vel_xy * x[3]
        a1 = g.pos_xy * e1 - g.vel_xy * x[4]
        a2 = g.vel_z * (v_sp_z - x[5])
        a_xy = math.hypot(a0, a1)
        if a_xy > ACCEL_XY_MAX_MPS2:
            k = ACCEL_XY_MAX_MPS2 / a_xy
            a0, a1 = a0 * k, a1 * k
        roll, pitch, yaw = euler_zyx_from_quat(x[6], x[7], x[8], x[9])
        up = max(GRAVITY_MPS2 - a2, 0.2 * GRAVITY_MPS2)  # never ask for less than 20 % of weight
        c_y, s_y = math.cos(yaw), math.sin(yaw)
        a_fwd, a_right = c_y * a0 + s_y * a1, -s_y * a0 + c_y * a1
        pitch_sp = max(-TILT_MAX_RAD, min(TILT_MAX_RAD, math.atan2(-a_fwd, up)))
        roll_sp = max(-TILT_MAX_RAD, min(TILT_MAX_RAD, math.atan2(a_right, up)))
        thrust = self.af.mass_kg * up / max(math.cos(roll) * math.cos(pitch), 0.5)
        yaw_err = math.atan2(math.sin(self._yaw - yaw), math.cos(self._yaw - yaw))
        kr = g.rate
        rate_err = [
            kr * (g.att * (roll_sp - roll) - x[10]),
            kr * (g.att * (pitch_sp - pitch) - x[11]),
            kr * (g.yaw * yaw_err - x[12]),
        ]
        # ndarray.dot: the same BLAS product as @ on these C-contiguous float64 operands, without the matmul
        # ufunc's dispatch (~1 us each; equal to @ float for float over 1e5 random vectors per airframe here)
        tx, ty, tz = self._inertia.dot(np.array(rate_err)).tolist()
        f = self._pinv.dot(np.array([thrust, tx, ty, tz]))
        # clipped to [0, f_max] on Python floats exactly as np.clip does it (NaN and -0.0 stay)
        hi, kT, w_max = self._f_max, self._kT, self.af.omega_max_radps
        return [math.sqrt((0.0 if fi < 0.0 else hi if fi > hi else fi) / kT) / w_max for fi in f.tolist()]
