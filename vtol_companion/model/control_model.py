"""The controllers' model: the hover linearisation restricted to the attitude-rate subsystem.

At hover the angular-rate and rotor states do not depend on position, velocity or yaw, so the rate
subsystem (``psi_dot, theta_dot, phi_dot`` and the rotor speeds) plus the two tilt angles (integrators of
the rates, kept only for the +-35 deg constraint of eq. 27a) is an exact block of the full linear model.
:func:`control_model` checks that numerically on the full A, B, C rather than assuming it.

At hover ``W(0)`` maps Euler rates to body rates as p = phi_dot, q = theta_dot, r = psi_dot, so to first
order the rate outputs ``roll_rate, pitch_rate, yaw_rate`` (body p, q, r) are the Euler-rate states.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vtol_companion.airframe import Airframe
from vtol_companion.errors import ModelError
from vtol_companion.model.numeric import LinearModel, build_model, discretize_zoh

RATE_STATES = ("theta", "phi", "psi_dot", "theta_dot", "phi_dot")
# Relative size (to the largest entry of the matrix) below which a coupling counts as zero: the generated
# code evaluates sums like k_H*Omega*(x1 + x2 + x3 + x4) for symmetric arms, which cancel to rounding.
DECOUPLING_RTOL = 1e-9


@dataclass(frozen=True)
class ControlModel:
    """Linear rate model about hover: ``dx' = A_c dx + B_c du``, ``y - y0 = C dx + D du`` (deviations).

    States ``theta, phi, psi_dot, theta_dot, phi_dot`` then ``omega1..omegaN`` (rad/s) when the rotor lag
    is modelled; inputs ``omega1_sq..omegaN_sq`` ((rad/s)^2); outputs ``roll_rate, pitch_rate, yaw_rate``
    (body rates, rad/s; equal to phi_dot, theta_dot, psi_dot to first order at hover) and ``thrust``
    (collective thrust as a fraction of hover weight; 1.0 at trim). ``A_d, B_d`` are the exact ZOH
    discretisation at ``dt_s``.
    """

    states: tuple[str, ...]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    A_c: np.ndarray
    B_c: np.ndarray
    A_d: np.ndarray
    B_d: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt_s: float
    x_trim: np.ndarray
    u_trim: np.ndarray
    y_trim: np.ndarray
    angle_states: tuple[int, int]  # indices of phi and theta in `states`
    u_min: np.ndarray
    u_max: np.ndarray
    attitude_max_rad: float
    omega_max_radps: float
    rotor_lag: bool

    def __post_init__(self) -> None:
        # Frozen means frozen: one ControlModel is shared by the MPC, the LQR and the estimator, so its
        # arrays are made read-only rather than trusting every user not to modify them in place.
        for name in ("A_c", "B_c", "A_d", "B_d", "C", "D", "x_trim", "u_trim", "y_trim", "u_min", "u_max"):
            getattr(self, name).flags.writeable = False

    @property
    def n_x(self) -> int:
        return len(self.states)

    @property
    def n_u(self) -> int:
        return len(self.inputs)


def _assert_decoupled(lin: LinearModel, keep: list[int]) -> None:
    """Raise ModelError if a kept state's derivative or an output depends on a dropped state at hover."""
    drop = [j for j in range(len(lin.states)) if j not in keep]
    for name, M in (("A", lin.A[np.ix_(keep, drop)]), ("C", lin.C[:, drop])):
        full = lin.A if name == "A" else lin.C
        scale = max(float(np.max(np.abs(full))), 1e-300)
        if M.size and np.max(np.abs(M)) > DECOUPLING_RTOL * scale:
            i, j = np.unravel_index(int(np.argmax(np.abs(M))), M.shape)
            row = lin.states[keep[i]] if name == "A" else lin.outputs[i]
            raise ModelError(
                f"rate subsystem is not decoupled at hover: {name}[{row}, {lin.states[drop[j]]}] = {M[i, j]!r} "
                "(rotors off the body x-y plane or an asymmetric layout couple rates to velocities)"
            )


def rate_subsystem(lin: LinearModel, rotor_lag: bool) -> tuple[list[int], LinearModel]:
    """Indices into the full state of the rate subsystem, and the restricted continuous model."""
    names = list(RATE_STATES) + ([s for s in lin.states if s.startswith("omega")] if rotor_lag else [])
    keep = [lin.states.index(n) for n in names]
    _assert_decoupled(lin, keep)
    sub = LinearModel(
        A=lin.A[np.ix_(keep, keep)].copy(),
        B=lin.B[keep, :].copy(),
        C=lin.C[:, keep].copy(),
        D=lin.D.copy(),
        states=tuple(names),
        inputs=lin.inputs,
        outputs=lin.outputs,
        x0=lin.x0[keep].copy(),
        u0=lin.u0.copy(),
        y0=lin.y0.copy(),
        xdot0=lin.xdot0[keep].copy(),
    )
    return keep, sub


def control_model(airframe: Airframe, rate_hz: float, rotor_lag: bool = True) -> ControlModel:
    """Hover rate model of ``airframe`` for a controller running at ``rate_hz`` (ZOH at 1/rate_hz)."""
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, int | float) or not np.isfinite(rate_hz) or rate_hz <= 0:
        raise ModelError(f"rate_hz must be a positive finite number, got {rate_hz!r}")
    model = build_model(airframe, rotor_lag=rotor_lag, paper_form=False)
    x0, u0 = model.hover_trim()
    lin = model.linearize(x0, u0)
    if np.max(np.abs(lin.xdot0)) > 1e-9:
        raise ModelError(f"hover trim of {airframe.name!r} is not an equilibrium: |f| = {np.max(np.abs(lin.xdot0))}")
    _, sub = rate_subsystem(lin, rotor_lag)
    dt_s = 1.0 / float(rate_hz)
    A_d, B_d = discretize_zoh(sub.A, sub.B, dt_s)
    n_u = airframe.n_rotors
    return ControlModel(
        states=sub.states,
        inputs=sub.inputs,
        outputs=sub.outputs,
        A_c=sub.A,
        B_c=sub.B,
        A_d=A_d,
        B_d=B_d,
        C=sub.C,
        D=sub.D,
        dt_s=dt_s,
        x_trim=sub.x0,
        u_trim=sub.u0,
        y_trim=sub.y0,
        angle_states=(sub.states.index("phi"), sub.states.index("theta")),
        u_min=np.zeros(n_u),
        u_max=np.full(n_u, airframe.omega_max_radps**2),
        attitude_max_rad=airframe.attitude_max_rad,
        omega_max_radps=airframe.omega_max_radps,
        rotor_lag=bool(rotor_lag),
    )
