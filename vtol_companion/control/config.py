"""Controller configuration: one frozen dataclass, validated once at the edge.

The runtime embeds :meth:`ControllerConfig.to_dict` as the ``[controller]`` table of the run config, and
:meth:`ControllerConfig.from_dict` turns that table back into a validated value. Every bad field raises one
:class:`~vtol_companion.errors.ConfigError` naming the field and the value.

Weights are in *scaled units*: rates in rad/s, thrust as a fraction of hover thrust, and the input
``u = Omega^2`` divided by ``omega_max^2`` (so a rotor's whole range is 1). That keeps ``Q`` and ``R`` of
similar magnitude, so the Riccati equations and the QP are well conditioned.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from vtol_companion.errors import ConfigError

FORMULATIONS = ("blocked", "sparse")  # the default QP layout and the oracle the tests compare it with
QP_SOLVERS = ("osqp", "daqp")  # daqp: the optional package of that name (docs/control.md: solver timing)
ESTIMATOR_KERNELS = ("auto", "c", "numpy")  # estimator_kernel (docs/control.md: the estimator's cost)
MPC_KERNELS = ("auto", "c", "numpy")  # mpc_kernel (docs/control.md: the MPC's cost per tick)


@dataclass(frozen=True)
class ControllerConfig:
    """Parameters of the LQR, the MPC, the supervisor and the outer attitude loop.

    The defaults are the tuned values documented in ``docs/control.md`` (F450 at 250 Hz): the paper's
    ``Q = C^T C, R = I`` start, re-weighted per output until a 0.5 rad/s rate step is critically damped.
    """

    # --- cost (shared by LQR and MPC, so that the unconstrained MPC equals the LQR) ---
    q_roll_rate: float = 100.0  # weight on (p - p_ref)^2, (rad/s)^-2
    q_pitch_rate: float = 100.0  # weight on (q - q_ref)^2
    q_yaw_rate: float = 200.0  # weight on (r - r_ref)^2 (200: the yaw step as fast as with r_input = 1)
    q_thrust: float = 100.0  # weight on (thrust fraction - reference)^2
    q_rotor: float = 0.0  # weight on each scaled rotor-speed deviation from its target (damps the response)
    q_accel: float = 0.01  # weight on the angular accelerations (rad/s^2)^-2 the state implies (damping)
    # weight on the torque the rotors' commanded slew (speed a command settles at - the speed) produces, per
    # axis over the largest axis's authority: spreads a torque over several periods, so that a command the link
    # shifts or merges changes little; the collective and most of the yaw mode stay free (docs/control.md)
    q_rotor_slew: float = 0.0
    r_input: float = 2.0  # weight on each scaled input deviation (u - u_ss) / omega_max^2 (docs/control.md: why 2)
    # --- LQR ---
    integral_action: bool = False  # LQR only: integrate the rate errors (removes model-mismatch offsets)
    q_integral: float = 1.0  # weight on the integrated rate errors, (rad)^-2
    # --- MPC ---
    horizon: int = 20  # prediction steps H_N
    formulation: str = "blocked"  # QP layout: "blocked" or "sparse" (the tests' oracle; docs/control.md)
    # "blocked" only (pre-stabilised with move blocking; each count capped at the horizon): fewer variables and
    # rows than a free input at every step, and still equal to the LQR when unconstrained
    input_blocks: int = 4  # free input moves (block lengths grow; the rotor box at each block's first step)
    angle_constraint_steps: int = 5  # horizon steps with the attitude limit (step 1 always, the last always)
    rotor_lag: bool = True  # predict with the rotor lag (must match the plant: the paper's eq. 14)
    slack_l1_weight: float = 1.0e2  # exact-penalty weight on the attitude slack (per scaled unit, dt*rad)
    slack_l2_weight: float = 1.0  # quadratic weight on the slack (per scaled unit^2)
    time_limit_fraction: float = 0.5  # OSQP time limit as a fraction of the control period
    qp_solver: str = "osqp"  # the MPC's QP solver: "osqp" or "daqp" (dual active set, exact; optional package)
    osqp_eps_abs: float = 1.0e-3  # scaled units: 1e-3 of the rotor range
    osqp_eps_rel: float = 1.0e-3
    osqp_max_iter: int = 400
    osqp_polish: bool = False  # polish the ADMM solution on the active set (exact, but costs a factorisation)
    osqp_check_termination: int = 5  # check convergence every k ADMM iterations (OSQP's default is 25)
    osqp_rho: float = 0.1  # ADMM step size (fixed unless adaptive; fewest iterations of 0.03/0.1/0.3/1)
    osqp_adaptive_rho: bool = False  # OSQP re-tuning rho re-factorises the KKT: ms-long outliers
    osqp_sigma: float = 1e-6  # ADMM primal regularisation
    osqp_alpha: float = 1.6  # ADMM over-relaxation, in (0, 2)
    unconstrained_shortcut: bool = True  # skip OSQP when the QP's unconstrained minimiser is feasible (exact)
    # what computes the MPC's tick around OSQP (reference, shortcut, OSQP's vectors): "c" (control/mpc_kernel.py,
    # compiled at start-up; an error where it cannot be), "numpy" (the reference), "auto" (c where it builds and
    # the start-up check agrees)
    mpc_kernel: str = "auto"
    # --- supervisor ---
    recovery_solves: int = 10  # consecutive good MPC solves needed to leave the LQR fallback
    # round-trip delay (telemetry age + command latency) in control periods, predicted out: "auto" measures and
    # identifies it online (control/delay.py); a number (fractions allowed) fixes it
    delay_ticks: str | float = "auto"
    delay_max_ticks: int = 12  # largest round trip "auto" considers (48 ms at 250 Hz)
    delay_smoothing_s: float = 0.5  # averaging time of the measured age and of the identification scores
    # --- state estimator (control/estimator.py): Kalman filter with an input-disturbance state ---
    estimator: bool = True  # false: raw measured rates and the open-loop rotor estimate (no disturbance, no filter)
    # what computes the estimate each tick: "c" (control/estimator_kernel.py, compiled at start-up; an error where it
    # cannot be), "numpy" (the reference), "auto" (c where a compiler builds it and the start-up check agrees)
    estimator_kernel: str = "auto"
    gyro_noise_std_radps: float = 0.1  # measured-rate noise (PX4 SITL's ATTITUDE in hover: 0.05-0.1 rad/s)
    attitude_noise_std_rad: float = 0.005  # measured roll/pitch noise
    accel_process_std_radps2: float = 1.0  # unmodelled angular acceleration (model error, gusts), per axis
    rotor_process_std: float = 0.001  # unmodelled rotor-speed change per period, fraction of omega_max
    disturbance_process_std_radps2: float = 0.1  # random walk of the disturbance estimate per period
    # the yaw disturbance's random walk over roll's and pitch's: a filter that trusts its model learns a yaw
    # offset (rotor drag, damping) only as fast as this lets it, while roll's sensor noise wants it slow
    yaw_disturbance_scale: float = 2.0
    # when the innovations stop fitting the model the filter blends to the gain of this unmodelled angular
    # acceleration (control/estimator.py); accel_process_std_radps2 turns the adaptation off
    adaptive_accel_std_radps2: float = 120.0
    adaptive_rotor_scale: float = 1.0  # likewise for the rotor-speed process noise (a rotor lag that is not the file's)
    # --- outer attitude loop (only when a Reference carries roll/pitch/yaw targets) ---
    attitude_kp_per_s: float = 4.0  # roll/pitch angle error (rad) -> rate reference (rad/s)
    yaw_kp_per_s: float = 2.0  # yaw angle error -> yaw-rate reference
    max_rate_ref_radps: float = 2.0  # clamp of the outer loop's rate references

    def __post_init__(self) -> None:
        _validate(self)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> ControllerConfig:
        """Validate a ``[controller]`` table; missing fields take their defaults, unknown ones are errors."""
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise ConfigError(f"controller: must be a table, got {d!r}")
        known = {f.name: f for f in fields(cls)}
        for key in d:
            if key not in known:
                raise ConfigError(f"controller.{key}: is not a known field (known: {', '.join(known)})")
        defaults = cls.__dataclass_fields__
        values: dict[str, Any] = {}
        for key, value in d.items():
            default = defaults[key].default
            values[key] = _coerce(key, value, default)
        return cls(**values)


def layered_controller_config(airframe_tuning: dict[str, Any], airframe_origin: str,
                              table: dict[str, Any] | None) -> ControllerConfig:
    """The controller of a run on an airframe: the defaults, then the airframe file's ``[controller]`` table
    (the tuning that vehicle flies with), then ``table`` (the run config's own ``[controller]`` fields) on top.
    A bad field of the airframe's table is a ConfigError naming the airframe file."""
    try:
        ControllerConfig.from_dict(dict(airframe_tuning))
    except ConfigError as exc:
        raise ConfigError(f"airframe {airframe_origin}: [controller] table: {exc}") from None
    return ControllerConfig.from_dict({**airframe_tuning, **(table or {})})


_BLOCKED_DEFAULTS = {
    name: ControllerConfig.__dataclass_fields__[name].default
    for name in ("input_blocks", "angle_constraint_steps")
}


def _coerce(key: str, value: Any, default: Any) -> Any:
    """Type-check one field against the type of its default (TOML gives int for whole floats)."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"controller.{key}: must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"controller.{key}: must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"controller.{key}: must be a number, got {value!r}")
        return float(value)
    if key == "delay_ticks":
        if value == "auto":
            return value
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f'controller.{key}: must be "auto" or a number of control periods, got {value!r}')
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"controller.{key}: must be a string, got {value!r}")
        return value
    raise ConfigError(f"controller.{key}: unsupported value {value!r}")  # pragma: no cover - all fields typed


def _validate(c: ControllerConfig) -> None:
    def bad(name: str, why: str) -> ConfigError:
        return ConfigError(f"controller.{name}: {why}, got {getattr(c, name)!r}")

    for f in fields(c):
        v = getattr(c, f.name)
        if isinstance(v, float) and not math.isfinite(v):
            raise bad(f.name, "must be finite")
    nonneg = ("q_roll_rate", "q_pitch_rate", "q_yaw_rate", "q_thrust", "q_rotor", "q_accel", "q_rotor_slew",
              "q_integral")
    for name in (*nonneg, "slack_l2_weight"):
        if getattr(c, name) < 0:
            raise bad(name, "must not be negative")
    for name in ("r_input", "slack_l1_weight", "attitude_kp_per_s", "yaw_kp_per_s", "max_rate_ref_radps"):
        if getattr(c, name) <= 0:
            raise bad(name, "must be positive")
    for name in ("osqp_eps_abs", "osqp_eps_rel"):
        if not 0 < getattr(c, name) < 1:
            raise bad(name, "must be in (0, 1)")
    if min(c.q_roll_rate, c.q_pitch_rate, c.q_yaw_rate) <= 0:
        name = next(n for n in ("q_roll_rate", "q_pitch_rate", "q_yaw_rate") if getattr(c, n) <= 0)
        raise bad(name, "must be positive (an unweighted rate cannot be regulated)")
    if not isinstance(c.horizon, int) or isinstance(c.horizon, bool) or not 1 <= c.horizon <= 400:
        raise bad("horizon", "must be an integer in [1, 400]")
    if c.formulation not in FORMULATIONS:
        raise bad("formulation", f"must be one of {', '.join(FORMULATIONS)}")
    if c.q_rotor_slew > 0 and not c.rotor_lag:
        raise bad("q_rotor_slew", "needs rotor_lag = true (it weighs the rotors' slew, which only the lag models)")
    if c.qp_solver not in QP_SOLVERS:
        raise bad("qp_solver", f"must be one of {', '.join(QP_SOLVERS)}")
    if c.estimator_kernel not in ESTIMATOR_KERNELS:
        raise bad("estimator_kernel", f"must be one of {', '.join(ESTIMATOR_KERNELS)}")
    if c.mpc_kernel not in MPC_KERNELS:
        raise bad("mpc_kernel", f"must be one of {', '.join(MPC_KERNELS)}")
    for name in ("input_blocks", "angle_constraint_steps"):
        v = getattr(c, name)
        if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= 400:
            raise bad(name, "must be an integer in [1, 400]")
        if c.formulation != "blocked" and v != _BLOCKED_DEFAULTS[name]:
            raise bad(name, f'is only used by formulation = "blocked" (formulation is {c.formulation!r})')
    if not 0 < c.time_limit_fraction <= 1:
        raise bad("time_limit_fraction", "must be in (0, 1]")
    if not isinstance(c.osqp_max_iter, int) or isinstance(c.osqp_max_iter, bool) or c.osqp_max_iter < 1:
        raise bad("osqp_max_iter", "must be a positive integer")
    dmax = c.delay_max_ticks
    if not isinstance(dmax, int) or isinstance(dmax, bool) or not 1 <= dmax <= 50:
        raise bad("delay_max_ticks", "must be an integer in [1, 50]")
    if c.delay_ticks != "auto" and (
        isinstance(c.delay_ticks, bool)
        or not isinstance(c.delay_ticks, int | float)
        or not 0 <= c.delay_ticks <= c.delay_max_ticks
    ):
        raise bad("delay_ticks", f'must be "auto" or a number in [0, delay_max_ticks = {c.delay_max_ticks}]')
    for name in ("delay_smoothing_s", "gyro_noise_std_radps", "attitude_noise_std_rad", "accel_process_std_radps2",
                 "rotor_process_std", "disturbance_process_std_radps2", "yaw_disturbance_scale",
                 "adaptive_accel_std_radps2", "adaptive_rotor_scale"):
        if getattr(c, name) <= 0:
            raise bad(name, "must be positive")
    if not isinstance(c.recovery_solves, int) or isinstance(c.recovery_solves, bool) or c.recovery_solves < 1:
        raise bad("recovery_solves", "must be a positive integer")
    if (
        not isinstance(c.osqp_check_termination, int)
        or isinstance(c.osqp_check_termination, bool)
        or c.osqp_check_termination < 1
    ):
        raise bad("osqp_check_termination", "must be a positive integer")
    for name in ("osqp_rho", "osqp_sigma"):
        if getattr(c, name) <= 0:
            raise bad(name, "must be positive")
    if not 0 < c.osqp_alpha < 2:
        raise bad("osqp_alpha", "must be in (0, 2)")
    for name in ("integral_action", "rotor_lag", "osqp_polish", "osqp_adaptive_rho", "unconstrained_shortcut",
                 "estimator"):
        if not isinstance(getattr(c, name), bool):
            raise bad(name, "must be true or false")
