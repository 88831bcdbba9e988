"""LQR rate controller (the paper's eq. 28-31) with the steady-state target of eq. 20.

Two designs are computed from the same weights:

- the continuous-time ARE of eq. 30-31 on the continuous model (the paper's design; reported only), and
- the discrete-time ARE on the model sampled at the loop rate, which is what runs in the sampled loop
  and whose solution ``P`` is the MPC's terminal weight (so the unconstrained MPC equals this LQR).

Tracking law: ``u = u_ss - K (x - x_ss)`` with ``(x_ss, u_ss)`` from eq. 20 on the rate subsystem. With
``integral_action`` the rate errors are integrated (``z += dt (y - r)``) and the design is done on the
augmented system; integration pauses while the command saturates (anti-windup).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.linear import RateModel
from vtol_companion.control.types import SolveResult, all_finite
from vtol_companion.errors import ControllerError


@dataclass(frozen=True, eq=False)
class LqrDesign:
    """Gains and Riccati solutions, all in scaled units on the rate subsystem."""

    Q: np.ndarray  # state weight C^T W C
    S: np.ndarray  # state-input cross weight C^T W D (non-zero without rotor lag) and the rotor-slew term
    R: np.ndarray  # input weight R + D^T W D
    K_d: np.ndarray  # discrete gain (m, n_r) (+ integral columns when enabled)
    P_d: np.ndarray  # discrete ARE solution without integral action (MPC terminal weight)
    K_p: np.ndarray  # the discrete gain that goes with P_d (= K_d without integral action): the MPC's pre-stabiliser
    K_c: np.ndarray  # continuous gain of eq. 31 (reported)
    P_c: np.ndarray
    eig_d: np.ndarray  # closed-loop eigenvalues of the sampled loop
    eig_c: np.ndarray  # closed-loop eigenvalues of the continuous design
    n_integral: int


def output_weight(config: ControllerConfig) -> np.ndarray:
    """W = diag(q_roll_rate, q_pitch_rate, q_yaw_rate, q_thrust): the paper's Q = C^T C with W = I."""
    return np.diag([config.q_roll_rate, config.q_pitch_rate, config.q_yaw_rate, config.q_thrust])


def stage_weights(model: RateModel, config: ControllerConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Q, S, R) on the rate subsystem for the stage cost ||y - r||_W^2 + r_input ||u - u_ss||^2
    (+ q_rotor ||omega - omega_ss||^2 in scaled rotor speeds, + q_accel ||angular acceleration||^2,
    + q_rotor_slew ||G u - omega||^2 with the rotor lag)."""
    _, _, Cr, D, _, _ = model.subsystem()
    W = output_weight(config)
    Q = Cr.T @ W @ Cr
    pos = {s: i for i, s in enumerate(model.rate_idx)}
    for i in model.rotor_idx:
        Q[pos[i], pos[i]] += config.q_rotor
    if config.q_accel > 0:
        # angular accelerations from the state (continuous model): penalising them damps the step response
        # without slowing it as much as a larger input weight would
        rate_rows = [pos[model.state_names.index(n)] for n in ("phi_dot", "theta_dot", "psi_dot")]
        Acc = model.subsystem()[4][rate_rows, :]
        Q = Q + config.q_accel * Acc.T @ Acc
    S = Cr.T @ W @ D
    R = config.r_input * np.eye(model.m) + D.T @ W @ D
    if config.q_rotor_slew > 0 and model.rotor_idx:
        Q, S, R = _with_rotor_slew(model, config.q_rotor_slew, pos, Q, S, R)
    return Q, S, R


def _with_rotor_slew(model: RateModel, weight: float, pos: dict[int, int], Q, S, R):
    """Add ``weight * ||D A_w (G u - omega)||^2``: the angular acceleration that the rotors' distance from the
    speeds their commands settle at (``G u - omega``, scaled units: the commanded rotor acceleration times tau)
    produces (``A_w``, the rate rows' rotor-speed columns), per axis over the largest axis's authority
    (``D``), so that a unit roll or pitch mode of the rotors weighs ``weight``.

    For a model that knows exactly when each command acts, full-for-one-period-then-reversed commands are
    optimal. Over a real link a command acts a fraction of a period early or late, or is overwritten before
    the vehicle applies it; one such pulse is then a large torque error that a filter which trusts its model
    over noisy rates sees late. Penalising the torque slew spreads the same torque over several periods, so a
    shifted command changes little. Weighting the torque, not the rotor speeds, leaves free what a shifted
    command cannot turn into an attitude error: the collective (no torque: a take-off or an altitude correction
    is not slowed) and most of the yaw mode (rotor drag gives a tenth of the roll authority per rotor speed, so
    a yaw step needs large speed changes and a shifted one costs little torque)."""
    _, _, _, _, Acr, Bcr = model.subsystem()
    rows = [pos[i] for i in model.rotor_idx]
    n = len(rows)
    G = -np.linalg.solve(Acr[np.ix_(rows, rows)], Bcr[rows, :])  # steady-state rotor speed per input (scaled)
    Crot = np.zeros((n, Q.shape[0]))
    Crot[np.arange(n), rows] = 1.0
    rate_rows = [pos[model.state_names.index(s)] for s in ("phi_dot", "theta_dot", "psi_dot")]  # roll, pitch, yaw
    A_w = Acr[np.ix_(rate_rows, rows)]  # angular acceleration per scaled rotor-speed deviation
    authority = float(np.max(np.linalg.norm(A_w, axis=1)))
    if authority <= 0.0:
        raise ControllerError("q_rotor_slew: the rotors give no angular acceleration on this airframe")
    Dw = A_w / authority
    P = weight * (Dw.T @ Dw)
    return Q + Crot.T @ P @ Crot, S - Crot.T @ P @ G, R + G.T @ P @ G


def dlqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S: np.ndarray | None = None):
    """Discrete LQR: (K, P) with u = -K x minimising sum x'Qx + 2x'Su + u'Ru."""
    S = np.zeros((A.shape[0], B.shape[1])) if S is None else S
    try:
        P = sla.solve_discrete_are(A, B, Q, R, s=S)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ControllerError(f"discrete Riccati equation has no stabilising solution: {exc}") from exc
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + S.T)
    return K, P


def clqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S: np.ndarray | None = None):
    """Continuous LQR of eq. 30-31: (K, P) with K = R^-1 (B'P + S')."""
    S = np.zeros((A.shape[0], B.shape[1])) if S is None else S
    try:
        P = sla.solve_continuous_are(A, B, Q, R, s=S)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ControllerError(f"continuous Riccati equation has no stabilising solution: {exc}") from exc
    K = np.linalg.solve(R, B.T @ P + S.T)
    return K, P


def design_lqr(model: RateModel, config: ControllerConfig) -> LqrDesign:
    """Both AREs on the rate subsystem; raises ControllerError if the sampled loop is not stable."""
    Ar, Br, Cr, D, Acr, Bcr = model.subsystem()
    Q, S, R = stage_weights(model, config)
    K_c, P_c = clqr(Acr, Bcr, Q, R, S)
    K0, P_d = dlqr(Ar, Br, Q, R, S)
    n_int = 0
    K_d = K0
    A_cl = Ar - Br @ K0
    if config.integral_action:
        # z_{k+1} = z_k + dt (C_rate x_k + D_rate u_k - r): integrate the three rate errors.
        n_int = 3
        dt = model.dt_s
        Ci, Di = Cr[:n_int, :], D[:n_int, :]
        nr = Ar.shape[0]
        Aa = np.block([[Ar, np.zeros((nr, n_int))], [dt * Ci, np.eye(n_int)]])
        Ba = np.vstack([Br, dt * Di])
        Qa = sla.block_diag(Q, config.q_integral * np.eye(n_int))
        Sa = np.vstack([S, np.zeros((n_int, model.m))])
        K_d, _ = dlqr(Aa, Ba, Qa, R, Sa)
        A_cl = Aa - Ba @ K_d
    eig_d = np.linalg.eigvals(A_cl)
    if np.max(np.abs(eig_d)) >= 1.0:
        raise ControllerError(f"LQR closed loop is not stable: largest |eigenvalue| {np.max(np.abs(eig_d)):.6f}")
    eig_c = np.linalg.eigvals(Acr - Bcr @ K_c)
    return LqrDesign(
        Q=Q, S=S, R=R, K_d=K_d, P_d=P_d, K_p=K0, K_c=K_c, P_c=P_c, eig_d=eig_d, eig_c=eig_c, n_integral=n_int
    )


class LqrController:
    """Sampled-loop LQR tracking controller. Holds only the integrator state (when enabled)."""

    def __init__(self, model: RateModel, config: ControllerConfig, design: LqrDesign | None = None):
        self.model = model
        self.config = config
        self.design = design if design is not None else design_lqr(model, config)
        self._ri = np.array(model.rate_idx)
        nr = len(model.rate_idx)
        self._nr = nr
        self._Kx = self.design.K_d[:, :nr]
        self._Kz = self.design.K_d[:, nr:]
        self._z = np.zeros(self.design.n_integral)

    def reset(self) -> None:
        self._z[:] = 0.0

    def control(self, x_s: np.ndarray, r_dev: np.ndarray) -> np.ndarray:
        """Scaled input deviation for a scaled state and an output reference deviation (no state change)."""
        # eq. 20's target on the rate states and the inputs, straight from its map (RateModel.target would
        # scatter it into a full-state vector only for this to gather it back)
        ss = self.model.target_map @ r_dev
        e = x_s[self._ri] - ss[: self._nr]
        u = ss[self._nr :] - self._Kx @ e
        if self.design.n_integral:
            u = u - self._Kz @ self._z
        return u

    def update(self, x_s: np.ndarray, r_dev: np.ndarray) -> SolveResult:
        """One tick: the command, then the integrator advances (paused while the command saturates)."""
        u_s = self.control(x_s, r_dev)
        if self.design.n_integral:
            saturated = bool(np.any(u_s < self.model.u_lo_s) or np.any(u_s > self.model.u_hi_s))
            if not saturated:
                y = self.model.C @ x_s + self.model.D @ u_s
                self._z += self.model.dt_s * (y[: self.design.n_integral] - r_dev[: self.design.n_integral])
        u = self.model.u_physical(u_s)
        finite = all_finite(u)
        return SolveResult(u_radps2=u, ok=finite, status="solved" if finite else "nonfinite")
