"""The plant: nonlinear 6-DOF multirotor dynamics, integrated with RK4 at the physics rate.

Pure: no sockets, no clock; time is the simulated ``t_ns`` the caller advances with :meth:`Plant.step`.
This is an implementation of THE PHYSICS of the project independent of ``vtol_companion.model`` (it
shares only the airframe file). State: NED position and velocity, quaternion [w, x, y, z] body->NED,
body rates (FRD), rotor speeds.

Everything works on Python floats in lists: for a 17-element state numpy's per-call overhead costs more
than the arithmetic, and the plant must run many times faster than real time. ``sitl_plant.equations`` is the
readable statement of the equations; the step actually integrated is the same equations generated
straight-line for the airframe (``sitl_plant.codegen``), checked against it by a test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sitl_plant.attitude_drift import AttitudeDrift
from sitl_plant.codegen import KernelFactory, make_python_kernel
from sitl_plant.equations import N_RIGID as _N_RIGID
from sitl_plant.equations import make_derivative
from sitl_plant.plant_config import PlantConfig
from sitl_plant.rotation import euler_zyx_from_quat, quat_from_euler_zyx, rotation_body2ned
from vtol_companion.airframe import GRAVITY_MPS2, Airframe
from vtol_companion.errors import ConfigError

_SENSOR_BLOCK = 256  # sensor-noise samples drawn at once (one per physics step)
_NOISE_BLOCK = 256  # process-noise steps drawn at once: the same numbers as one draw of 6 per step, ~10x cheaper
_new, _setattr = object.__new__, object.__setattr__
_INTEGER = (int, np.integer)  # what a duration in ns may be (bool excluded separately); built once, not per call
_EXT_OFFSET = {"torque_body_Nm": 0, "force_ned_N": 3, "wind_ned_mps": 6}  # disturbance kind -> index in ext


def _butterworth2(cutoff_hz: float, rate_hz: float) -> tuple[float, float, float, float, float] | None:
    """(b0, b1, b2, a1, a2) of a 2nd-order Butterworth low-pass by the bilinear transform (prewarped); None at 0."""
    if cutoff_hz <= 0.0:
        return None
    k = math.tan(math.pi * cutoff_hz / rate_hz)
    q = 1.0 / math.sqrt(2.0)
    norm = 1.0 / (1.0 + k / q + k * k)
    b0 = k * k * norm
    return b0, 2.0 * b0, b0, 2.0 * (k * k - 1.0) * norm, (1.0 - k / q + k * k) * norm


@dataclass(frozen=True, eq=False)
class PlantState:
    """A snapshot of the plant (copies; mutating the arrays does not touch the plant)."""

    t_ns: int
    position_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    quat_wxyz: np.ndarray  # body -> NED, unit norm
    omega_body_radps: np.ndarray  # p, q, r
    rotor_omega_radps: np.ndarray

    @property
    def euler_zyx_rad(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) in rad."""
        w, x, y, z = (float(v) for v in self.quat_wxyz)
        return euler_zyx_from_quat(w, x, y, z)

    @property
    def altitude_m(self) -> float:
        return -float(self.position_ned_m[2])

    @classmethod
    def from_euler(
        cls,
        *,
        t_ns: int = 0,
        position_ned_m: Any = (0.0, 0.0, 0.0),
        velocity_ned_mps: Any = (0.0, 0.0, 0.0),
        euler_zyx_rad: tuple[float, float, float] = (0.0, 0.0, 0.0),
        omega_body_radps: Any = (0.0, 0.0, 0.0),
        rotor_omega_radps: Any = (),
    ) -> PlantState:
        """Build a state from (roll, pitch, yaw) instead of a quaternion."""
        return cls(
            t_ns=int(t_ns),
            position_ned_m=np.array(position_ned_m, dtype=float),
            velocity_ned_mps=np.array(velocity_ned_mps, dtype=float),
            quat_wxyz=np.array(quat_from_euler_zyx(*euler_zyx_rad), dtype=float),
            omega_body_radps=np.array(omega_body_radps, dtype=float),
            rotor_omega_radps=np.array(rotor_omega_radps, dtype=float),
        )


@dataclass(frozen=True)
class Measurement:
    """What the plant's sensors report: attitude and rates with sensor noise; position/velocity exact."""

    t_ns: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    p_radps: float
    q_radps: float
    r_radps: float
    quat_wxyz: tuple[float, float, float, float]  # consistent with the (noisy) Euler angles
    position_ned_m: tuple[float, float, float]
    velocity_ned_mps: tuple[float, float, float]


class Plant:
    """The simulated vehicle. Drive it with :meth:`step`; read :attr:`state` or :meth:`measure`."""

    def __init__(
        self, airframe: Airframe, config: PlantConfig | None = None, kernel_factory: KernelFactory | None = None
    ) -> None:
        """``kernel_factory(airframe, linear_drag)`` builds the generated RK4 steps the plant integrates with:
        the generated Python by default; the SITL passes ``sitl_plant.ckernel``'s, the same steps compiled
        (bit-identical, checked when loaded)."""
        self.airframe = airframe
        self.config = config if config is not None else PlantConfig()
        drag = airframe.linear_drag_N_per_mps if self.config.linear_drag is None else self.config.linear_drag
        self.linear_drag_N_per_mps = float(drag)
        self.n_rotors = airframe.n_rotors
        self.physics_step_ns = self.config.physics_step_ns
        # One seed, two independent streams: process noise must not depend on how often the sensors are
        # read (telemetry rates differ between runs), so sensor noise draws from its own spawned stream.
        process_ss, sensor_ss = np.random.SeedSequence(self.config.seed).spawn(2)
        self.rng = np.random.default_rng(process_ss)
        self.sensor_rng = np.random.default_rng(sensor_ss)
        self._gyro_std = self.config.gyro_noise_pqr_radps
        self._sensor_on = max(self._gyro_std) > 0.0 or self.config.attitude_noise_std_rad > 0.0
        self._sensor_block: list[list[float]] = self._draw_sensor_block()
        self._sensor_index = 0
        self._lpf = _butterworth2(self.config.gyro_lowpass_hz, self.config.physics_rate_hz)
        self._lpf_state: list[list[float]] = []  # per axis: x[k-1], x[k-2], y[k-1], y[k-2]
        tau = self.config.attitude_drift_tau_s
        self._alt_drift = self.config.altitude_drift_mps * 1e-9  # m of reported altitude per ns (NED z: minus)
        self._drift = AttitudeDrift(tau, self.physics_step_ns * 1e-9) if tau > 0 and max(self._gyro_std) > 0 else None
        self._reset_gyro_filter((0.0, 0.0, 0.0))
        self._f = make_derivative(airframe, self.linear_drag_N_per_mps)  # readable reference
        kernel = (kernel_factory or make_python_kernel)(airframe, self.linear_drag_N_per_mps)
        self.kernel_name = kernel.name  # 'python' or 'c'
        self._rk4 = kernel.step  # the same equations, generated
        self._rk4_no_ext = kernel.step_no_ext  # for ext = 0
        self._rk4_steps = kernel.steps  # several of those in one call
        self._omega_max = airframe.omega_max_radps
        self._kT = airframe.k_thrust_N_per_radps2
        self._sigma = float(self.config.process_noise_std)
        self._noise_block: list[list[float]] = []  # process noise of the next physics steps, drawn ahead
        self._noise_index = 0
        self._disturbances = self.config.disturbances
        self._zero_ext = (0.0,) * 15
        # nothing to evaluate between physics steps (ext always zero, no gyro filter): they can run in one call
        self._plain_steps = (
            not self._disturbances and self._sigma == 0.0 and self._lpf is None and self._drift is None
        )
        self._x: list[float] = []
        self._t_ns = 0
        self._w_sp: list[float] = [0.0] * self.n_rotors  # rotor-speed setpoints of the last step
        self.on_ground = False
        self.reset_ground()

    @property
    def seed(self) -> int:
        return self.config.seed

    @property
    def t_ns(self) -> int:
        return self._t_ns

    def _draw_sensor_block(self) -> list[list[float]]:
        # standard normals for _SENSOR_BLOCK physics steps x 6 axes (gyro p, q, r; roll, pitch, yaw)
        if not self._sensor_on:
            return [[0.0] * 6]
        return self.sensor_rng.standard_normal((_SENSOR_BLOCK, 6)).tolist()

    def _advance_sensors(self, n_steps: int) -> None:
        if not self._sensor_on:
            return
        i = self._sensor_index + n_steps
        while i >= _SENSOR_BLOCK:
            i -= _SENSOR_BLOCK
            self._sensor_block = self._draw_sensor_block()
        self._sensor_index = i

    def _filter_gyro(self, rates: list[float]) -> None:
        """One step of the gyro low-pass on the rates this physics step's sensor would read."""
        b0, b1, b2, a1, a2 = self._lpf
        g = self._gyro_std
        n = self._sensor_block[self._sensor_index] if self._sensor_on else (0.0, 0.0, 0.0)
        for i in range(3):
            st = self._lpf_state[i]
            x0 = rates[i] + g[i] * n[i]
            y0 = b0 * x0 + b1 * st[0] + b2 * st[1] - a1 * st[2] - a2 * st[3]
            st[1], st[0], st[3], st[2] = st[0], x0, st[2], y0

    def _reset_gyro_filter(self, rates: tuple[float, float, float]) -> None:
        """Steady state at ``rates`` (a reset or a new state: no start-up transient), and no attitude drift."""
        self._lpf_state = [[r, r, r, r] for r in rates]
        if self._drift is not None:
            self._drift.reset()

    def _drift_step(self) -> None:
        # one physics step of drift, also for a shorter remainder step: the sensors sample once per step
        n, g = self._sensor_block[self._sensor_index], self._gyro_std
        self._drift.step((g[0] * n[0], g[1] * n[1], g[2] * n[2]))

    def hover_command(self) -> np.ndarray:
        """Normalised command c per rotor that holds level hover (Omega_sp = hover speed)."""
        return np.full(self.n_rotors, self.airframe.hover_omega_radps / self._omega_max)

    # -- resets and state access ---------------------------------------------------------------------------

    def reset_ground(self, yaw_rad: float = 0.0) -> None:
        """At rest on the ground (z = 0), level, rotors stopped; simulated time back to 0."""
        qw, qx, qy, qz = quat_from_euler_zyx(0.0, 0.0, yaw_rad)
        self._x = [0.0] * 6 + [qw, qx, qy, qz] + [0.0] * 3 + [0.0] * self.n_rotors
        self._w_sp = [0.0] * self.n_rotors
        self._t_ns = 0
        self.on_ground = True
        self._reset_gyro_filter((0.0, 0.0, 0.0))

    def reset_hover(self, altitude_m: float = 10.0, yaw_rad: float = 0.0) -> None:
        """Level hover at ``altitude_m`` above ground, at rest, rotors at hover speed; time back to 0."""
        if not math.isfinite(altitude_m) or altitude_m <= 0:
            raise ConfigError(f"hover altitude must be a positive number of metres, got {altitude_m!r}")
        qw, qx, qy, qz = quat_from_euler_zyx(0.0, 0.0, yaw_rad)
        w_h = self.airframe.hover_omega_radps
        self._x = [0.0, 0.0, -float(altitude_m), 0.0, 0.0, 0.0, qw, qx, qy, qz, 0.0, 0.0, 0.0]
        self._x += [w_h] * self.n_rotors
        self._w_sp = [w_h] * self.n_rotors
        self._t_ns = 0
        self.on_ground = False
        self._reset_gyro_filter((0.0, 0.0, 0.0))

    @property
    def state(self) -> PlantState:
        x = self._x
        return PlantState(
            t_ns=self._t_ns,
            position_ned_m=np.array(x[0:3]),
            velocity_ned_mps=np.array(x[3:6]),
            quat_wxyz=np.array(x[6:10]),
            omega_body_radps=np.array(x[10:13]),
            rotor_omega_radps=np.array(x[_N_RIGID:]),
        )

    def state_vector(self) -> list[float]:
        """A copy of the state as one list: NED position, velocity, quaternion [w, x, y, z], body rates (FRD),
        rotor speeds (the layout of :class:`PlantState`'s fields, in that order), without building a snapshot."""
        return list(self._x)

    def set_state(self, state: PlantState) -> None:
        """Replace the whole state (the quaternion is normalised; rotor speeds must be within limits)."""
        parts = {
            "position_ned_m": 3,
            "velocity_ned_mps": 3,
            "quat_wxyz": 4,
            "omega_body_radps": 3,
            "rotor_omega_radps": self.n_rotors,
        }
        vals: dict[str, list[float]] = {}
        for name, n in parts.items():
            arr = np.asarray(getattr(state, name), dtype=float).ravel()
            if arr.shape != (n,):
                raise ConfigError(f"PlantState.{name} must have {n} elements, got shape {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ConfigError(f"PlantState.{name} must be finite, got {arr.tolist()}")
            vals[name] = arr.tolist()
        qn = math.sqrt(sum(v * v for v in vals["quat_wxyz"]))
        if qn < 1e-9:
            raise ConfigError(f"PlantState.quat_wxyz must be non-zero, got {vals['quat_wxyz']}")
        w = vals["rotor_omega_radps"]
        if min(w) < 0 or max(w) > self._omega_max:
            raise ConfigError(f"PlantState.rotor_omega_radps must be within [0, {self._omega_max}], got {w}")
        if isinstance(state.t_ns, bool) or not isinstance(state.t_ns, _INTEGER) or state.t_ns < 0:
            raise ConfigError(f"PlantState.t_ns must be an integer >= 0, got {state.t_ns!r}")
        self._x = (
            vals["position_ned_m"]
            + vals["velocity_ned_mps"]
            + [v / qn for v in vals["quat_wxyz"]]
            + vals["omega_body_radps"]
            + w
        )
        self._t_ns = int(state.t_ns)
        self.on_ground = self._x[2] >= 0.0
        self._reset_gyro_filter(tuple(self._x[10:13]))

    # -- integration ---------------------------------------------------------------------------------------

    def step(self, motor_cmd_norm: Any, duration_ns: int) -> PlantState:
        """Hold the normalised motor commands c (clamped to [0, 1]) for ``duration_ns``; return the state.

        The time is integrated in physics steps of ``physics_step_ns``; a remainder shorter than one step
        is integrated as one shorter step, so ``t_ns`` advances by exactly ``duration_ns``.
        """
        self.advance(motor_cmd_norm, duration_ns)
        return self.state

    def advance(self, motor_cmd_norm: Any, duration_ns: int) -> None:
        """:meth:`step` without building the returned snapshot (the SITL loop's fast path)."""
        w_sp = self._setpoints(motor_cmd_norm)
        if isinstance(duration_ns, bool) or not isinstance(duration_ns, _INTEGER) or duration_ns < 0:
            raise ConfigError(f"step duration_ns must be an integer >= 0, got {duration_ns!r}")
        self._w_sp = w_sp
        remaining = int(duration_ns)
        h_ns = self.physics_step_ns
        while remaining > 0:
            if self._plain_steps and remaining >= h_ns and not self.on_ground:
                # the whole steps in one generated call: the floats of _physics_step one step at a time
                xn, done = self._rk4_steps(self._x, w_sp, h_ns * 1e-9, remaining // h_ns)
                self._x = xn
                self._t_ns += done * h_ns
                remaining -= done * h_ns
                if self._sensor_on:
                    self._advance_sensors(done)
                if xn[2] >= 0.0:  # it stopped at the ground
                    self._ground_contact(self._zero_ext)
                continue
            dt = h_ns if remaining >= h_ns else remaining
            self._physics_step(w_sp, dt)
            remaining -= dt

    def hold(self, duration_ns: int) -> PlantState:
        """Advance time by ``duration_ns`` with the state frozen: the vehicle clamped on a test stand."""
        if isinstance(duration_ns, bool) or not isinstance(duration_ns, _INTEGER) or duration_ns < 0:
            raise ConfigError(f"hold duration_ns must be an integer >= 0, got {duration_ns!r}")
        self._t_ns += int(duration_ns)
        steps = int(duration_ns) // self.physics_step_ns
        if self._lpf is None and self._drift is None:
            self._advance_sensors(steps)  # the sensors keep sampling
        else:
            for _ in range(steps):  # and the gyro filter and the attitude drift with them
                self._advance_sensors(1)
                if self._lpf is not None:
                    self._filter_gyro(self._x[10:13])
                if self._drift is not None:
                    self._drift_step()
        return self.state

    @property
    def motor_setpoints_radps(self) -> tuple[float, ...]:
        """Rotor-speed setpoints Omega_sp held during the last step (what the motors were told)."""
        return tuple(self._w_sp)

    def specific_force_body_mps2(self) -> tuple[float, float, float]:
        """What an accelerometer at the CG reads (body FRD, m/s^2): (a - g) in body axes, -g z_b at rest.

        Evaluated with the last motor setpoints and no process noise or disturbance force (an IMU model).
        """
        x = self._x
        qw, qx, qy, qz = x[6:10]
        g = GRAVITY_MPS2
        if self.on_ground:
            a_n, a_e, a_d = 0.0, 0.0, 0.0
        else:
            dx = self._f(x, self._w_sp, self._zero_ext)
            a_n, a_e, a_d = dx[3], dx[4], dx[5]
        f_n, f_e, f_d = a_n, a_e, a_d - g
        # R_ned2body = R_body2ned^T: body components are the columns of R_body2ned dotted with f
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rotation_body2ned(qw, qx, qy, qz)
        return (
            r00 * f_n + r10 * f_e + r20 * f_d,
            r01 * f_n + r11 * f_e + r21 * f_d,
            r02 * f_n + r12 * f_e + r22 * f_d,
        )

    def _setpoints(self, motor_cmd_norm: Any) -> list[float]:
        try:
            cmd = [float(c) for c in motor_cmd_norm]
        except (TypeError, ValueError):
            raise ConfigError(f"motor command must be a sequence of numbers, got {motor_cmd_norm!r}") from None
        if len(cmd) != self.n_rotors:
            raise ConfigError(f"motor command must have {self.n_rotors} entries (one per rotor), got {len(cmd)}")
        om = self._omega_max
        out = []
        for c in cmd:
            if not math.isfinite(c):
                raise ConfigError(f"motor command must be finite, got {cmd}")
            out.append((0.0 if c < 0.0 else 1.0 if c > 1.0 else c) * om)
        return out

    def _external(self, t_ns: int) -> tuple[float, ...]:
        """Disturbances active at t_ns and this step's process noise, as the 15 ext floats."""
        if not self._disturbances and self._sigma == 0.0:
            return self._zero_ext
        ext = [0.0] * 15
        for d in self._disturbances:
            if d.active(t_ns):
                ext[_EXT_OFFSET[d.kind] + d.axis] += d.value
        if self._sigma > 0.0:
            if self._noise_index == len(self._noise_block):
                # one (block, 6) draw gives exactly the numbers of `block` successive draws of 6
                self._noise_block = self.rng.normal(0.0, self._sigma, (_NOISE_BLOCK, 6)).tolist()
                self._noise_index = 0
            ext[9:15] = self._noise_block[self._noise_index]
            self._noise_index += 1
        return tuple(ext)

    def _physics_step(self, w_sp: list[float], dt_ns: int) -> None:
        ext = self._external(self._t_ns)
        # the generated step also renormalises the quaternion and clamps the rotor speeds (see project())
        rk4 = self._rk4_no_ext if ext is self._zero_ext else self._rk4  # the same floats, fewer operations
        xn = rk4(self._x, w_sp, ext, dt_ns * 1e-9)
        self._x = xn
        self._t_ns += dt_ns
        if self._sensor_on:
            self._advance_sensors(1)
        if self._lpf is not None:
            self._filter_gyro(xn[10:13])
        if self._drift is not None:
            self._drift_step()
        if xn[2] >= 0.0 or self.on_ground:
            self._ground_contact(ext)

    def _ground_contact(self, ext: tuple[float, ...]) -> None:
        """The ground (z = 0) is a floor: no penetration; resting (no bounce) while thrust cannot lift."""
        x = self._x
        if x[2] < 0.0:
            self.on_ground = False
            return
        x[2] = 0.0
        if x[5] > 0.0:
            x[5] = 0.0
        qw, qx, qy, qz = x[6:10]
        r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
        thrust = self._kT * sum(w * w for w in x[_N_RIGID:])
        down_accel = GRAVITY_MPS2 + (ext[5] - thrust * r22) / self.airframe.mass_kg
        if down_accel >= 0.0:
            # Resting on the landing gear: the ground's reaction stops all motion and levels the frame
            # (keeping the heading), as skids do; this is what "on the ground, disarmed" looks like.
            _, _, yaw = euler_zyx_from_quat(qw, qx, qy, qz)
            x[3:6] = [0.0, 0.0, 0.0]
            x[6:10] = list(quat_from_euler_zyx(0.0, 0.0, yaw))
            x[10:13] = [0.0, 0.0, 0.0]
            self.on_ground = True
        else:
            self.on_ground = False

    # -- sensors -------------------------------------------------------------------------------------------

    def measure(self) -> Measurement:
        """Attitude and body rates with sensor noise; exact position (but for ``altitude_drift_mps``) and
        velocity.

        The sensors sample once per physics step (a new i.i.d. N(0, std^2) draw per axis each step, from
        its own stream ``sensor_rng``); reading them twice within a step gives the same sample. So how
        often telemetry reads the sensors changes neither the trajectory nor the noise sequence, and a
        lockstep run is reproducible whatever its message intervals.
        """
        x = self._x
        roll, pitch, yaw = euler_zyx_from_quat(*x[6:10])
        p, q, r = x[10:13]
        cfg = self.config
        if self._lpf is not None:
            p, q, r = (st[2] for st in self._lpf_state)  # the filtered reading (noise already inside)
        if self._sensor_on:
            n = self._sensor_block[self._sensor_index]
            g, a = self._gyro_std, cfg.attitude_noise_std_rad
            if self._lpf is None:
                p, q, r = p + g[0] * n[0], q + g[1] * n[1], r + g[2] * n[2]
        if self._drift is not None:
            e = self._drift.error_rad
            roll, pitch, yaw = roll + e[0], pitch + e[1], math.remainder(yaw + e[2], 2.0 * math.pi)
        if cfg.attitude_noise_std_rad > 0.0:
            roll, pitch = roll + a * n[3], pitch + a * n[4]
            yaw = math.remainder(yaw + a * n[5], 2.0 * math.pi)
        if cfg.attitude_noise_std_rad > 0.0 or self._drift is not None:
            quat = quat_from_euler_zyx(roll, pitch, yaw)
        else:
            quat = (x[6], x[7], x[8], x[9])
        # the frozen dataclass filled in one step (its __init__ sets each field through object.__setattr__)
        m = _new(Measurement)
        _setattr(m, "__dict__", {
            "t_ns": self._t_ns, "roll_rad": roll, "pitch_rad": pitch, "yaw_rad": yaw,
            "p_radps": p, "q_radps": q, "r_radps": r, "quat_wxyz": quat,
            "position_ned_m": (x[0], x[1], x[2] - self._alt_drift * self._t_ns), "velocity_ned_mps": (x[3], x[4], x[5]),
        })  # fmt: skip
        return m


__all__ = ["Measurement", "Plant", "PlantConfig", "PlantState"]
