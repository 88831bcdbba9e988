"""Constrained linear MPC for body rates (the paper's eq. 18-27), solved with OSQP 1.x.

Cost over the horizon H_N, in scaled deviation coordinates (see :mod:`vtol_companion.control.linear`)::

    sum_{k=0}^{N-1} ||y_k - r||_W^2 + r_input ||u_k - u_ss||^2  +  ||x_N - x_ss||_P^2
    + slack_l1_weight * (s+ + s-) + slack_l2_weight * (s+^2 + s-^2)      (per constrained angle)

with ``(x_ss, u_ss)`` the steady-state target of eq. 20 and ``P`` the discrete-ARE solution of the LQR with
the same weights, so that with no constraint active the first MPC input *is* the LQR input (a test checks
it). Constraints (eq. 27): ``0 <= u <= omega_max^2`` on every rotor at every step (hard), and
``-a_max <= phi_k - s+ + s- <= a_max`` (same for theta) for k = 1..N with slacks ``s+, s- >= 0`` shared by
the horizon. When the limit can be met the slacks are zero (the L1 weight makes the penalty exact); when
noise has already pushed the vehicle past it, the window shifts by the penalised amount instead of the QP
becoming infeasible. One row per angle and step (instead of two) halves the dense rows of the condensed QP.

Differences from the paper: OSQP instead of MATLAB's quadprog; a terminal weight (the paper drops N);
the attitude constraint is softened; the prediction includes the rotor lag of eq. 14.

Per tick: ``q``, ``l`` and ``u`` are fixed linear maps of the state and reference (precomputed). If the
QP's unconstrained minimiser (also a precomputed linear map) satisfies every constraint it *is* the QP's
solution and OSQP is skipped (``unconstrained_shortcut``; ``iterations == 0``); otherwise OSQP re-solves,
warm-started from its previous solution (measured better than shifting it by one step: at the attitude
limit the solution is nearly stationary, and the shifted duals misplace the large terminal multiplier).
Two layouts: ``condensed`` (inputs and slacks only, dense Hessian) and ``sparse`` (states as variables,
dynamics as equality rows); ``docs/control.md`` records the measurement that chose the default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.linalg as sla
import scipy.sparse as sp

from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.linear import RateModel
from vtol_companion.control.lqr import LqrDesign, design_lqr, stage_weights
from vtol_companion.control.types import SolveResult
from vtol_companion.errors import ControllerError

_STATUS = {
    1: "solved",
    2: "solved_inaccurate",
    3: "infeasible",
    4: "infeasible_inaccurate",
    5: "dual_infeasible",
    6: "dual_infeasible_inaccurate",
    7: "max_iter",
    8: "time_limit",
    9: "non_convex",
    10: "interrupted",
    11: "unsolved",
}
FAULTS = ("exception", "time_limit", "nonfinite", "infeasible")
INF = 1e30  # OSQP clips to its own infinity
_FEAS_TOL = 1e-9  # constraint tolerance of the unconstrained shortcut (scaled units)


class InjectedFaultError(RuntimeError):
    """Raised inside the MPC solve path by fault injection (tests, hardening)."""


@dataclass(frozen=True, eq=False)
class QpData:
    """A parametric QP: min 1/2 z'Pz + q'z s.t. l <= Az <= u, with q, l, u affine in (x0, r)."""

    P: sp.csc_matrix  # upper triangle
    A: sp.csc_matrix
    q_x: np.ndarray  # q = q_x @ x0 + q_r @ r + q_const
    q_r: np.ndarray
    q_const: np.ndarray  # the slacks' L1 weight
    l0: np.ndarray  # l = l0 + lu_x @ x0 + lu_r @ r on the rows in x_rows; u likewise
    u0: np.ndarray
    lu_x: np.ndarray  # (len(x_rows), n)
    lu_r: np.ndarray  # (len(x_rows), p)
    x_rows: np.ndarray  # constraint rows whose bounds depend on x0 (and r)
    u_first: slice  # first input u_0 = z[u_first] + u0_x @ x0 + u0_r @ r
    u0_x: np.ndarray  # (m, n); zero unless the inputs are parametrised around a feedback law
    u0_r: np.ndarray  # (m, p)
    slack: slice  # where the slacks sit in z
    z_x: np.ndarray  # unconstrained minimiser z* = z_x @ x0 + z_r @ r (slacks 0)
    z_r: np.ndarray

    @property
    def n_vars(self) -> int:
        return self.P.shape[0]

    @property
    def n_cons(self) -> int:
        return self.A.shape[0]


def _weights(model: RateModel, config: ControllerConfig, design: LqrDesign):
    """Full-state Q, S and terminal P (zero on the angles), input R."""
    Qr, Sr, R = stage_weights(model, config)
    n, m = model.n, model.m
    ri = list(model.rate_idx)
    Q = np.zeros((n, n))
    Q[np.ix_(ri, ri)] = Qr
    S = np.zeros((n, m))
    S[ri, :] = Sr
    P = np.zeros((n, n))
    P[np.ix_(ri, ri)] = design.P_d
    return Q, S, R, P


def _targets(model: RateModel) -> tuple[np.ndarray, np.ndarray]:
    """(T_x (n, p), T_u (m, p)) with x_ss = T_x r, u_ss = T_u r."""
    nr = len(model.rate_idx)
    T_x = np.zeros((model.n, model.p))
    T_x[list(model.rate_idx), :] = model.target_map[:nr]
    return T_x, model.target_map[nr:]


def _angle_bounds(model: RateModel) -> tuple[np.ndarray, np.ndarray]:
    """Per constrained angle: (upper, lower) limits on the scaled *deviation* (the trim may be non-zero)."""
    idx = list(model.constrained_idx)
    trim, scale = model.x_trim[idx], model.x_scale[idx]
    return (model.attitude_max_rad - trim) / scale, (-model.attitude_max_rad - trim) / scale


def _slack_blocks(nc: int, config: ControllerConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(E (nc, 2nc) so that row shift = E @ [s+; s-] = s+ - s-, P block, q block) for the 2nc slacks."""
    E = np.hstack([-np.eye(nc), np.eye(nc)])
    return E, 2.0 * config.slack_l2_weight * np.eye(2 * nc), np.full(2 * nc, config.slack_l1_weight)


def build_condensed(model: RateModel, config: ControllerConfig, design: LqrDesign) -> QpData:
    """Inputs (and slacks) as the only variables: X = Phi x0 + Gam U (eq. 18)."""
    n, m, N = model.n, model.m, config.horizon
    A, B = model.A, model.B
    Q, S, R, Pt = _weights(model, config, design)
    T_x, T_u = _targets(model)
    powers = [np.eye(n)]
    for _ in range(N):
        powers.append(A @ powers[-1])
    Phi = np.vstack(powers)  # ((N+1)n, n)
    Gam = np.zeros(((N + 1) * n, N * m))
    for k in range(1, N + 1):
        for j in range(k):
            Gam[k * n : (k + 1) * n, j * m : (j + 1) * m] = powers[k - 1 - j] @ B
    Qbar = sla.block_diag(*([Q] * N + [Pt]))
    Sbar = np.zeros(((N + 1) * n, N * m))
    for k in range(N):
        Sbar[k * n : (k + 1) * n, k * m : (k + 1) * m] = S
    Rbar = np.kron(np.eye(N), R)
    Ex = np.tile(T_x, (N + 1, 1))
    Eu = np.tile(T_u, (N, 1))
    GQS = Gam.T @ Qbar + Sbar.T  # (Nm, (N+1)n)
    H = GQS @ Gam + Gam.T @ Sbar + Rbar
    H = 0.5 * (H + H.T)
    nc = len(model.constrained_idx)
    nu = N * m
    nz = nu + 2 * nc
    E, P_s, q_s = _slack_blocks(nc, config)
    P = np.zeros((nz, nz))
    P[:nu, :nu] = 2.0 * H
    P[nu:, nu:] = P_s
    q_x = np.zeros((nz, n))
    q_r = np.zeros((nz, model.p))
    q_x[:nu] = 2.0 * GQS @ Phi
    q_r[:nu] = -2.0 * (GQS @ Ex + (Gam.T @ Sbar + Rbar) @ Eu)
    q_const = np.zeros(nz)
    q_const[nu:] = q_s

    # Rows: inputs (hard box), angles with the slack shift, slacks >= 0.
    hi, lo = _angle_bounds(model)
    g_rows, phi_rows, sel = [], [], []
    for k in range(1, N + 1):
        for j, idx in enumerate(model.constrained_idx):
            g_rows.append(Gam[k * n + idx])
            phi_rows.append(Phi[k * n + idx])
            sel.append(j)
    na = len(sel)
    G_ang = np.array(g_rows).reshape(na, nu)
    Phi_ang = np.array(phi_rows).reshape(na, n)
    Acon = sp.vstack(
        [
            sp.hstack([sp.eye(nu), sp.csc_matrix((nu, 2 * nc))]),
            sp.hstack([sp.csc_matrix(G_ang), sp.csc_matrix(E[sel])]),
            sp.hstack([sp.csc_matrix((2 * nc, nu)), sp.eye(2 * nc)]),
        ]
    ).tocsc()
    l0 = np.concatenate([np.tile(model.u_lo_s, N), lo[sel], np.zeros(2 * nc)])
    u0 = np.concatenate([np.tile(model.u_hi_s, N), hi[sel], np.full(2 * nc, INF)])
    x_rows = np.arange(nu, nu + na)
    # Unconstrained minimiser (slacks at 0): U* = -(2H)^-1 q_U.
    Hinv = np.linalg.inv(2.0 * H)
    z_x = np.zeros((nz, n))
    z_r = np.zeros((nz, model.p))
    z_x[:nu] = -Hinv @ q_x[:nu]
    z_r[:nu] = -Hinv @ q_r[:nu]
    return _finish(
        P,
        Acon,
        q_x,
        q_r,
        q_const,
        l0,
        u0,
        -Phi_ang,
        x_rows,
        slice(0, m),
        slice(nu, nz),
        z_x=z_x,
        z_r=z_r,
    )


def build_sparse(model: RateModel, config: ControllerConfig, design: LqrDesign) -> QpData:
    """States x_1..x_N, inputs u_0..u_{N-1} and slacks as variables; dynamics as equality rows."""
    n, m, N = model.n, model.m, config.horizon
    A, B = model.A, model.B
    Q, S, R, Pt = _weights(model, config, design)
    T_x, T_u = _targets(model)
    nc = len(model.constrained_idx)
    nx, nu = N * n, N * m
    nz = nx + nu + 2 * nc
    E, P_s, q_s = _slack_blocks(nc, config)

    def ix(k: int) -> slice:  # x_k, k = 1..N
        return slice((k - 1) * n, k * n)

    def iu(k: int) -> slice:  # u_k, k = 0..N-1
        return slice(nx + k * m, nx + (k + 1) * m)

    P = np.zeros((nz, nz))
    q_x = np.zeros((nz, n))
    q_r = np.zeros((nz, model.p))
    q_const = np.zeros(nz)
    for k in range(N):
        P[iu(k), iu(k)] = 2.0 * R
        q_r[iu(k)] = -2.0 * (S.T @ T_x + R @ T_u)
        if k == 0:
            q_x[iu(0)] = 2.0 * S.T  # cross term with the known x_0
        else:
            P[ix(k), ix(k)] = 2.0 * Q
            P[ix(k), iu(k)] = 2.0 * S
            P[iu(k), ix(k)] = 2.0 * S.T
            q_r[ix(k)] = -2.0 * (Q @ T_x + S @ T_u)
    P[ix(N), ix(N)] = 2.0 * Pt
    q_r[ix(N)] = -2.0 * Pt @ T_x
    P[nx + nu :, nx + nu :] = P_s
    q_const[nx + nu :] = q_s

    # Dynamics: x_1 - B u_0 = A x_0;  x_{k+1} - A x_k - B u_k = 0.
    Aeq = np.zeros((nx, nz))
    for k in range(N):
        Aeq[k * n : (k + 1) * n, ix(k + 1)] = np.eye(n)
        Aeq[k * n : (k + 1) * n, iu(k)] = -B
        if k > 0:
            Aeq[k * n : (k + 1) * n, ix(k)] = -A
    hi, lo = _angle_bounds(model)
    na = N * nc
    Aang = np.zeros((na, nz))
    row = 0
    for k in range(1, N + 1):
        for j, idx in enumerate(model.constrained_idx):
            Aang[row, (k - 1) * n + idx] = 1.0
            Aang[row, nx + nu :] = E[j]
            row += 1
    Ain = sp.hstack([sp.csc_matrix((nu, nx)), sp.eye(nu), sp.csc_matrix((nu, 2 * nc))])
    As = sp.hstack([sp.csc_matrix((2 * nc, nx + nu)), sp.eye(2 * nc)])
    Acon = sp.vstack([sp.csc_matrix(Aeq), Ain, sp.csc_matrix(Aang), As]).tocsc()
    l0 = np.concatenate([np.zeros(nx), np.tile(model.u_lo_s, N), np.tile(lo, N), np.zeros(2 * nc)])
    u0 = np.concatenate([np.zeros(nx), np.tile(model.u_hi_s, N), np.tile(hi, N), np.full(2 * nc, INF)])
    x_rows = np.arange(n)  # only the first dynamics block depends on x_0 (both bounds equal A x_0)
    # Unconstrained minimiser subject to the dynamics (slacks at 0): one KKT solve, as a linear map.
    nv = nx + nu
    Pv = P[:nv, :nv]
    K = np.block([[Pv, Aeq[:, :nv].T], [Aeq[:, :nv], np.zeros((nx, nx))]])
    rhs_x = np.vstack([-q_x[:nv], np.vstack([A, np.zeros((nx - n, n))])])
    rhs_r = np.vstack([-q_r[:nv], np.zeros((nx, model.p))])
    sol_x = np.linalg.solve(K, rhs_x)
    sol_r = np.linalg.solve(K, rhs_r)
    z_x = np.zeros((nz, n))
    z_r = np.zeros((nz, model.p))
    z_x[:nv] = sol_x[:nv]
    z_r[:nv] = sol_r[:nv]
    return _finish(
        P,
        Acon,
        q_x,
        q_r,
        q_const,
        l0,
        u0,
        A.copy(),
        x_rows,
        iu(0),
        slice(nv, nz),
        z_x=z_x,
        z_r=z_r,
    )


def build_prestabilised(model: RateModel, config: ControllerConfig, design: LqrDesign) -> QpData:
    """Condensed in the LQR-pre-stabilised inputs: u_k = u_ss - K (x_k - x_ss) + v_k, variables v (and slacks).

    With the DARE terminal weight the cost in v is (to rounding) sum v_k'(R + B'PB)v_k: block-diagonal
    and well conditioned, so ADMM converges in far fewer iterations than on the plain condensed QP (where
    the Hessian's condition number is ~1e3). The input box becomes dense lower-triangular rows. The
    Hessian is still computed by condensing (nothing is assumed), then entries at rounding level dropped.
    """
    n, m, N, p = model.n, model.m, config.horizon, model.p
    A, B = model.A, model.B
    Q, S, R, Pt = _weights(model, config, design)
    T_x, T_u = _targets(model)
    K = np.zeros((m, n))
    Pr = design.P_d
    Ar, Br = model.subsystem()[:2]
    _, Sr_, Rr_ = stage_weights(model, config)
    K[:, list(model.rate_idx)] = np.linalg.solve(Rr_ + Br.T @ Pr @ Br, Br.T @ Pr @ Ar + Sr_.T)
    Acl = A - B @ K
    ff = T_u + K @ T_x  # u_k = ff r - K x_k + v_k
    powers = [np.eye(n)]
    for _ in range(N):
        powers.append(Acl @ powers[-1])
    Phi = np.vstack(powers)
    Gam = np.zeros(((N + 1) * n, N * m))
    Psi = np.zeros(((N + 1) * n, p))
    for k in range(1, N + 1):
        for j in range(k):
            blk = powers[k - 1 - j] @ B
            Gam[k * n : (k + 1) * n, j * m : (j + 1) * m] = blk
            Psi[k * n : (k + 1) * n] += blk @ ff
    nu = N * m
    Kbar = np.kron(np.eye(N), K)
    Ff = np.tile(ff, (N, 1))
    Mu = np.eye(nu) - Kbar @ Gam[: N * n]  # U = Mu V + Ux x0 + Ur r
    Ux = -Kbar @ Phi[: N * n]
    Ur = Ff - Kbar @ Psi[: N * n]
    Qbar = sla.block_diag(*([Q] * N + [Pt]))
    Sbar = np.zeros(((N + 1) * n, nu))
    for k in range(N):
        Sbar[k * n : (k + 1) * n, k * m : (k + 1) * m] = S
    Rbar = np.kron(np.eye(N), R)
    Ex = np.tile(T_x, (N + 1, 1))
    Eu = np.tile(T_u, (N, 1))
    # e_X = Gam V + Phi x0 + (Psi - Ex) r ;  e_U = Mu V + Ux x0 + (Ur - Eu) r
    H = Gam.T @ Qbar @ Gam + Gam.T @ Sbar @ Mu + Mu.T @ Sbar.T @ Gam + Mu.T @ Rbar @ Mu
    H = 0.5 * (H + H.T)
    H[np.abs(H) < 1e-10 * np.abs(H).max()] = 0.0
    Lx = Gam.T @ Qbar + Mu.T @ Sbar.T  # multiplies e_X
    Lu = Gam.T @ Sbar + Mu.T @ Rbar  # multiplies e_U
    nc = len(model.constrained_idx)
    nz = nu + 2 * nc
    E, P_s, q_s = _slack_blocks(nc, config)
    P = np.zeros((nz, nz))
    P[:nu, :nu] = 2.0 * H
    P[nu:, nu:] = P_s
    q_x = np.zeros((nz, n))
    q_r = np.zeros((nz, p))
    q_x[:nu] = 2.0 * (Lx @ Phi + Lu @ Ux)
    q_r[:nu] = 2.0 * (Lx @ (Psi - Ex) + Lu @ (Ur - Eu))
    q_const = np.zeros(nz)
    q_const[nu:] = q_s
    hi, lo = _angle_bounds(model)
    g_rows, phi_rows, psi_rows, sel = [], [], [], []
    for k in range(1, N + 1):
        for j, idx in enumerate(model.constrained_idx):
            g_rows.append(Gam[k * n + idx])
            phi_rows.append(Phi[k * n + idx])
            psi_rows.append(Psi[k * n + idx])
            sel.append(j)
    na = len(sel)
    Mu_s = Mu.copy()
    Mu_s[np.abs(Mu_s) < 1e-12] = 0.0
    Acon = sp.vstack(
        [
            sp.hstack([sp.csc_matrix(Mu_s), sp.csc_matrix((nu, 2 * nc))]),
            sp.hstack([sp.csc_matrix(np.array(g_rows).reshape(na, nu)), sp.csc_matrix(E[sel])]),
            sp.hstack([sp.csc_matrix((2 * nc, nu)), sp.eye(2 * nc)]),
        ]
    ).tocsc()
    l0 = np.concatenate([np.tile(model.u_lo_s, N), lo[sel], np.zeros(2 * nc)])
    u0 = np.concatenate([np.tile(model.u_hi_s, N), hi[sel], np.full(2 * nc, INF)])
    x_rows = np.arange(nu + na)
    lu_x = -np.vstack([Ux, np.array(phi_rows).reshape(na, n)])
    lu_r = -np.vstack([Ur, np.array(psi_rows).reshape(na, p)])
    Hinv = np.linalg.inv(2.0 * H)
    z_x = np.zeros((nz, n))
    z_r = np.zeros((nz, p))
    z_x[:nu] = -Hinv @ q_x[:nu]
    z_r[:nu] = -Hinv @ q_r[:nu]
    return _finish(
        P,
        Acon,
        q_x,
        q_r,
        q_const,
        l0,
        u0,
        lu_x,
        x_rows,
        slice(0, m),
        slice(nu, nz),
        lu_r=lu_r,
        u0_x=-K,
        u0_r=ff,
        z_x=z_x,
        z_r=z_r,
    )


def _finish(P, Acon, q_x, q_r, q_const, l0, u0, lu_x, x_rows, u_first, slack, **kw) -> QpData:
    n, p = q_x.shape[1], q_r.shape[1]
    m = u_first.stop - u_first.start
    kw.setdefault("lu_r", np.zeros((len(x_rows), p)))
    kw.setdefault("u0_x", np.zeros((m, n)))
    kw.setdefault("u0_r", np.zeros((m, p)))
    return QpData(
        P=sp.triu(sp.csc_matrix(P), format="csc"),
        A=sp.csc_matrix(Acon),
        q_x=np.ascontiguousarray(q_x),
        q_r=np.ascontiguousarray(q_r),
        q_const=q_const,
        l0=l0,
        u0=u0,
        lu_x=np.ascontiguousarray(lu_x),
        x_rows=x_rows,
        u_first=u_first,
        slack=slack,
        **kw,
    )


BUILDERS = {"condensed": build_condensed, "sparse": build_sparse, "prestabilised": build_prestabilised}


class MpcController:
    """The OSQP-backed MPC. ``solve`` returns a :class:`SolveResult` and never raises on a solver failure."""

    def __init__(
        self,
        model: RateModel,
        config: ControllerConfig,
        design: LqrDesign | None = None,
        formulation: str | None = None,
    ):
        self.model = model
        self.config = config
        self.design = design if design is not None else design_lqr(model, config)
        self.formulation = formulation or config.formulation
        self.qp = BUILDERS[self.formulation](model, config, self.design)
        self.time_limit_s = config.time_limit_fraction * model.dt_s
        self.shortcut = config.unconstrained_shortcut
        self._l = self.qp.l0.copy()
        self._u = self.qp.u0.copy()
        self._solver = osqp.OSQP()
        try:
            self._solver.setup(
                self.qp.P,
                self.qp.q_const.copy(),
                self.qp.A,
                self._l,
                self._u,
                verbose=False,
                eps_abs=config.osqp_eps_abs,
                eps_rel=config.osqp_eps_rel,
                max_iter=config.osqp_max_iter,
                polishing=config.osqp_polish,
                check_termination=config.osqp_check_termination,
                rho=config.osqp_rho,
                adaptive_rho=config.osqp_adaptive_rho,
                sigma=config.osqp_sigma,
                alpha=config.osqp_alpha,
                warm_starting=True,
                time_limit=1e10,  # OSQP requires a positive limit; the real one is armed after the warm-up
            )
            # Solve once at hover so the first real tick does not pay for first-solve bookkeeping (OSQP
            # counts setup time against the time limit on the first solve), then arm the time limit.
            self._solver.solve(raise_error=False)
            self._solver.update_settings(time_limit=self.time_limit_s)
        except (ValueError, osqp.OSQPException) as exc:
            raise ControllerError(f"MPC: OSQP setup failed for the {self.formulation} QP: {exc!r}") from exc
        self._warm_from_shortcut: np.ndarray | None = None
        self.osqp_solves = 0
        self.shortcut_solves = 0

    def set_time_limit(self, seconds: float | None) -> None:
        """Override the solver time limit (None: no limit, for bit-reproducible lockstep evaluation)."""
        self.time_limit_s = 1e10 if seconds is None else float(seconds)
        self._solver.update_settings(time_limit=self.time_limit_s)

    def reset(self) -> None:
        """Start the next OSQP solve from hover (e.g. after a long pause)."""
        self._warm_from_shortcut = np.zeros(self.qp.n_vars)

    def unconstrained(self, x_s: np.ndarray, r_dev: np.ndarray) -> np.ndarray:
        """The QP's unconstrained minimiser z* (slacks zero) for this state and reference."""
        return self.qp.z_x @ x_s + self.qp.z_r @ r_dev

    def solve(self, x_s: np.ndarray, r_dev: np.ndarray, fault: str | None = None) -> SolveResult:
        """One MPC evaluation for a scaled state and an output reference deviation.

        ``fault`` (from a FaultInjector) makes this solve fail in a chosen way: ``exception`` raises
        :class:`InjectedFaultError` from inside the solve path; the others corrupt the outcome as OSQP would.
        """
        if not (np.isfinite(x_s).all() and np.isfinite(r_dev).all()):
            return SolveResult(u_radps2=np.full(self.model.m, np.nan), ok=False, status="nonfinite_input")
        qp = self.qp
        bx = qp.lu_x @ x_s + qp.lu_r @ r_dev
        self._l[qp.x_rows] = qp.l0[qp.x_rows] + bx
        self._u[qp.x_rows] = qp.u0[qp.x_rows] + bx
        if fault == "exception":
            raise InjectedFaultError("injected fault: exception in the MPC solve path")
        iterations, run_time, cost = 0, 0.0, float("nan")
        z = None
        if self.shortcut:
            z_star = self.unconstrained(x_s, r_dev)
            az = qp.A @ z_star
            if (az >= self._l - _FEAS_TOL).all() and (az <= self._u + _FEAS_TOL).all():
                z, status = z_star, "solved"
                self.shortcut_solves += 1
                self._warm_from_shortcut = z_star
        if z is None:
            q = qp.q_x @ x_s + qp.q_r @ r_dev + qp.q_const
            self._solver.update(q=q, l=self._l, u=self._u)
            if self._warm_from_shortcut is not None:
                # after shortcut ticks OSQP's own iterate is stale; start from the unconstrained minimiser
                self._solver.warm_start(x=self._warm_from_shortcut, y=np.zeros(qp.n_cons))
                self._warm_from_shortcut = None
            res = self._solver.solve(raise_error=False)
            self.osqp_solves += 1
            info = res.info
            status = _STATUS.get(int(info.status_val), f"status_{int(info.status_val)}")
            z = res.x
            iterations, run_time = int(info.iter), float(info.run_time)
            cost = float(info.obj_val) if math.isfinite(info.obj_val) else float("nan")
        if fault == "time_limit":
            status = "time_limit"
        elif fault == "infeasible":
            status = "infeasible"
        elif fault == "nonfinite":
            z = np.full_like(z, np.nan)
        u = self.model.u_physical(z[qp.u_first] + qp.u0_x @ x_s + qp.u0_r @ r_dev)
        finite = bool(np.isfinite(u).all())
        if status == "solved" and not finite:
            status = "nonfinite"
        slack = z[qp.slack]
        slack_max = float(slack.max()) if slack.size and np.isfinite(slack).all() else float("nan")
        return SolveResult(
            u_radps2=u,
            ok=status == "solved" and finite,
            status=status,
            iterations=iterations,
            solve_time_s=run_time,
            cost=cost,
            slack_max=max(slack_max, 0.0) if math.isfinite(slack_max) else slack_max,
        )
