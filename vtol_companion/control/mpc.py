"""Constrained linear MPC for body rates (the paper's eq. 18-27), solved with OSQP 1.x.

Cost over the horizon H_N, in scaled deviation coordinates (see :mod:`vtol_companion.control.linear`)::

    sum_{k=0}^{N-1} ||y_k - r||_W^2 + r_input ||u_k - u_ss||^2  +  ||x_N - x_ss||_P^2
    + slack_l1_weight * (s+ + s-) + slack_l2_weight * (s+^2 + s-^2)      (per constrained angle)

with ``(x_ss, u_ss)`` the steady-state target of eq. 20 and ``P`` the discrete-ARE solution of the LQR with
the same weights, so that with no constraint active the first MPC input *is* the LQR input (a test checks
it). Constraints (eq. 27): ``0 <= u <= omega_max^2`` on every rotor at every step (hard; the ``blocked``
layout at its move starts, step 0 included), and ``-a_max <= phi_k - s+ + s- <= a_max`` (same for theta)
for k = 1..N (``blocked``: at ``angle_constraint_steps`` of them, k = 1 included) with slacks
``s+, s- >= 0`` shared by the horizon. When the limit can be met the slacks are zero (the L1 weight makes
the penalty exact); when noise has already pushed the vehicle past it, the window shifts by the penalised
amount instead of the QP becoming infeasible. One row per angle and step (instead of two) halves the
dense rows of the condensed QP.

Differences from the paper: OSQP instead of MATLAB's quadprog; a terminal weight (the paper drops N);
the attitude constraint is softened; the prediction includes the rotor lag of eq. 14.

Per tick: ``q``, ``l`` and ``u`` are fixed linear maps of the state and reference (precomputed, stacked so
that each path costs one matrix-vector product). If the QP's unconstrained minimiser (also a precomputed
linear map) satisfies every constraint it *is* the QP's solution and OSQP is skipped
(``unconstrained_shortcut``; ``iterations == 0``); otherwise OSQP re-solves, warm-started from its previous
solution (measured better than shifting it by one step: at the attitude limit the solution is nearly
stationary, and the shifted duals misplace the large terminal multiplier). Layouts: ``blocked`` (default:
LQR-pre-stabilised inputs, 4 input moves, the rotor box at each move's first step, the attitude rows at 5
steps; 20 variables and 30 rows at H_N = 20), ``prestabilised`` (the same with every step free and
constrained), ``condensed`` (inputs and slacks only, dense Hessian) and ``sparse`` (states as variables,
dynamics as equality rows); ``docs/control.md`` records the measurements that chose the default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.linalg as sla
import scipy.sparse as sp

from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.linear import RateModel
from vtol_companion.control.lqr import LqrDesign, design_lqr, stage_weights
from vtol_companion.control.types import SolveResult, all_finite, replaced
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
    # the rotor-box rows, per boxed step one row per rotor (an input offset shifts them)
    box_rows: slice = field(default_factory=lambda: slice(0, 0))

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


def _slack_blocks(nc: int, config: ControllerConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(E (nc, 2nc) so that row shift = E @ [s+; s-] = s+ - s-, P block, q block) for the 2nc slacks."""
    E = np.hstack([-np.eye(nc), np.eye(nc)])
    return E, 2.0 * config.slack_l2_weight * np.eye(2 * nc), np.full(2 * nc, config.slack_l1_weight)


def _stacked_weights(Q, S, R, Pt, T_x, T_u, N: int):
    """Horizon-stacked weights and targets: (Qbar = diag(Q.., Pt), Sbar, Rbar, Ex, Eu) with the stacked
    deviations e_X = X - Ex r over x_0..x_N and e_U = U - Eu r over u_0..u_{N-1}."""
    n, m = S.shape
    Qbar = sla.block_diag(*([Q] * N + [Pt]))
    Sbar = np.zeros(((N + 1) * n, N * m))
    for k in range(N):
        Sbar[k * n : (k + 1) * n, k * m : (k + 1) * m] = S
    Rbar = np.kron(np.eye(N), R)
    Ex = np.tile(T_x, (N + 1, 1))
    Eu = np.tile(T_u, (N, 1))
    return Qbar, Sbar, Rbar, Ex, Eu


def _unconstrained_map(H: np.ndarray, q_x: np.ndarray, q_r: np.ndarray, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """(z_x, z_r): the unconstrained minimiser z* = z_x x0 + z_r r of a condensed QP whose first ``nv``
    variables have Hessian 2H (z* = -(2H)^-1 q there; the slacks after them at 0)."""
    Hinv = np.linalg.inv(2.0 * H)
    z_x = np.zeros_like(q_x)
    z_r = np.zeros_like(q_r)
    z_x[:nv] = -Hinv @ q_x[:nv]
    z_r[:nv] = -Hinv @ q_r[:nv]
    return z_x, z_r


def _with_slacks(H: np.ndarray, q_x_v: np.ndarray, q_r_v: np.ndarray, model: RateModel, config: ControllerConfig):
    """(P, q_x, q_r, q_const) of a condensed QP: its variables v (Hessian 2H, linear term q_x_v x0 + q_r_v r)
    followed by the 2 nc attitude slacks (their L2 weight in P, their L1 weight in q_const)."""
    nv, nc = H.shape[0], len(model.constrained_idx)
    nz = nv + 2 * nc
    _, P_s, q_s = _slack_blocks(nc, config)
    P = np.zeros((nz, nz))
    P[:nv, :nv] = 2.0 * H
    P[nv:, nv:] = P_s
    q_x = np.zeros((nz, q_x_v.shape[1]))
    q_r = np.zeros((nz, q_r_v.shape[1]))
    q_x[:nv] = q_x_v
    q_r[:nv] = q_r_v
    q_const = np.zeros(nz)
    q_const[nv:] = q_s
    return P, q_x, q_r, q_const


def _angle_rows(model: RateModel, steps, *stacked: np.ndarray) -> tuple[list[int], list[np.ndarray]]:
    """The rows of each horizon-stacked matrix (block k = step k) that predict a constrained angle at ``steps``,
    and for each row which constrained angle it is (index into the bounds and slacks)."""
    n = model.n
    rows = [k * n + idx for k in steps for idx in model.constrained_idx]
    sel = [j for _ in steps for j in range(len(model.constrained_idx))]
    return sel, [M[rows] for M in stacked]


def _box_angle_slack_rows(U_box, n_boxes: int, G_ang: np.ndarray, sel: list[int], model: RateModel,
                          config: ControllerConfig):
    """(A, l0, u0) of the rows shared by the condensed layouts: the rotor box (``U_box`` maps the variables to
    ``n_boxes`` boxed inputs), the attitude rows with their slack shift (``G_ang``), and the slacks >= 0."""
    nc = len(model.constrained_idx)
    nv = G_ang.shape[1]
    E, _, _ = _slack_blocks(nc, config)
    hi, lo = model.angle_bounds_s()
    Acon = sp.vstack(
        [
            sp.hstack([sp.csc_matrix(U_box), sp.csc_matrix((U_box.shape[0], 2 * nc))]),
            sp.hstack([sp.csc_matrix(G_ang), sp.csc_matrix(E[sel])]),
            sp.hstack([sp.csc_matrix((2 * nc, nv)), sp.eye(2 * nc)]),
        ]
    ).tocsc()
    l0 = np.concatenate([np.tile(model.u_lo_s, n_boxes), lo[sel], np.zeros(2 * nc)])
    u0 = np.concatenate([np.tile(model.u_hi_s, n_boxes), hi[sel], np.full(2 * nc, INF)])
    return Acon, l0, u0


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
    Qbar, Sbar, Rbar, Ex, Eu = _stacked_weights(Q, S, R, Pt, T_x, T_u, N)
    GQS = Gam.T @ Qbar + Sbar.T  # (Nm, (N+1)n)
    H = GQS @ Gam + Gam.T @ Sbar + Rbar
    H = 0.5 * (H + H.T)
    nu = N * m
    q_r_u = -2.0 * (GQS @ Ex + (Gam.T @ Sbar + Rbar) @ Eu)
    P, q_x, q_r, q_const = _with_slacks(H, 2.0 * GQS @ Phi, q_r_u, model, config)
    nz = P.shape[0]
    # Rows: inputs (hard box), angles with the slack shift, slacks >= 0.
    sel, (G_ang, Phi_ang) = _angle_rows(model, range(1, N + 1), Gam, Phi)
    Acon, l0, u0 = _box_angle_slack_rows(sp.eye(nu), N, G_ang, sel, model, config)
    x_rows = np.arange(nu, nu + len(sel))
    z_x, z_r = _unconstrained_map(H, q_x, q_r, nu)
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
        box_rows=slice(0, nu),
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
    hi, lo = model.angle_bounds_s()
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
        box_rows=slice(nx, nx + nu),
    )


def _spaced(count: int, k: int) -> list[int]:
    """``k`` distinct indices of ``0..count-1``, denser at the start (quadratic spacing), always 0 and count-1."""
    if k >= count:
        return list(range(count))
    if k <= 1:
        return [0]
    out: list[int] = []
    for j in range(k):
        v = round((count - 1) * (j / (k - 1)) ** 2)
        v = max(v, out[-1] + 1 if out else 0)
        out.append(min(v, count - 1 - (k - 1 - j)))  # leave room for the indices still to come
    return out


def block_starts(horizon: int, blocks: int) -> list[int]:
    """First step of each input move block: lengths grow quadratically (short blocks where the inputs act)."""
    if blocks >= horizon:
        return list(range(horizon))
    starts = [0]
    for j in range(1, blocks):
        v = max(round(horizon * (j / blocks) ** 2), starts[-1] + 1)
        starts.append(min(v, horizon - (blocks - j)))
    return starts


def constraint_steps(horizon: int, count: int, first: int) -> list[int]:
    """Horizon steps ``first .. first + horizon - 1`` carrying a constraint: ``count`` of them, the first and the
    last always, denser near the start (where the prediction is most accurate and the next input acts)."""
    return [first + i for i in _spaced(horizon, count)]


def _prestabilised(
    model: RateModel,
    config: ControllerConfig,
    design: LqrDesign,
    starts: list[int],
    a_steps: list[int],
) -> QpData:
    """Condensed in LQR-pre-stabilised inputs ``u_k = u_ss - K (x_k - x_ss) + v_k``, with ``v`` held constant over
    move blocks (first steps ``starts``), the input box at the first step of each block and the attitude rows
    at steps ``a_steps``.

    Why the box only at block starts: inside a block the feedback term ``-K x_k`` moves while ``v`` cannot, so
    a box at two steps of one block can be unsatisfiable (measured: ``infeasible`` with two blocks at H_N = 20).
    At block starts each boxed input has its own ``v`` that no earlier boxed input depends on (the rows are
    block-triangular), so the hard box is always feasible, and the attitude rows are soft.

    Why it stays exact when no constraint is active: with the DARE terminal weight the LQR policy is the
    optimum of the unconstrained finite-horizon problem, i.e. ``v = 0``; ``v = 0`` lies in every blocked
    subspace, so it is also the optimum of the blocked QP and the first input is the LQR input, whatever the
    blocking. The cost in ``v`` is (to rounding) ``sum_k v_k'(R + B'PB) v_k``, block-diagonal and well
    conditioned; blocking sums those blocks, so it stays block-diagonal. The Hessian is computed by condensing
    (nothing is assumed), then entries at rounding level are dropped.
    """
    n, m, N, p = model.n, model.m, config.horizon, model.p
    A, B = model.A, model.B
    Q, S, R, Pt = _weights(model, config, design)
    T_x, T_u = _targets(model)
    K = np.zeros((m, n))
    K[:, list(model.rate_idx)] = design.K_p  # the LQR's own gain: unconstrained, this QP's optimum is v = 0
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
    # Move blocking: V = Tb W, one free v per block.
    nb = len(starts)
    steps_to_blocks = np.zeros((N, nb))
    for j, s0 in enumerate(starts):
        steps_to_blocks[s0 : starts[j + 1] if j + 1 < nb else N, j] = 1.0
    Tb = np.kron(steps_to_blocks, np.eye(m))
    Gam = Gam @ Tb
    Mu = Mu @ Tb
    nw = nb * m
    Qbar, Sbar, Rbar, Ex, Eu = _stacked_weights(Q, S, R, Pt, T_x, T_u, N)
    # e_X = Gam W + Phi x0 + (Psi - Ex) r ;  e_U = Mu W + Ux x0 + (Ur - Eu) r
    H = Gam.T @ Qbar @ Gam + Gam.T @ Sbar @ Mu + Mu.T @ Sbar.T @ Gam + Mu.T @ Rbar @ Mu
    H = 0.5 * (H + H.T)
    H[np.abs(H) < 1e-10 * np.abs(H).max()] = 0.0
    Lx = Gam.T @ Qbar + Mu.T @ Sbar.T  # multiplies e_X
    Lu = Gam.T @ Sbar + Mu.T @ Rbar  # multiplies e_U
    P, q_x, q_r, q_const = _with_slacks(H, 2.0 * (Lx @ Phi + Lu @ Ux), 2.0 * (Lx @ (Psi - Ex) + Lu @ (Ur - Eu)),
                                        model, config)
    nz = P.shape[0]
    u_rows = [k * m + i for k in starts for i in range(m)]
    sel, (G_ang, Phi_ang, Psi_ang) = _angle_rows(model, a_steps, Gam, Phi, Psi)
    Mu_s = Mu[u_rows]
    Mu_s[np.abs(Mu_s) < 1e-12] = 0.0
    Acon, l0, u0 = _box_angle_slack_rows(Mu_s, nb, G_ang, sel, model, config)
    x_rows = np.arange(len(u_rows) + len(sel))
    lu_x = -np.vstack([Ux[u_rows], Phi_ang])
    lu_r = -np.vstack([Ur[u_rows], Psi_ang])
    z_x, z_r = _unconstrained_map(H, q_x, q_r, nw)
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
        slice(nw, nz),
        lu_r=lu_r,
        u0_x=-K,
        u0_r=ff,
        z_x=z_x,
        z_r=z_r,
        box_rows=slice(0, len(u_rows)),
    )


def build_prestabilised(model: RateModel, config: ControllerConfig, design: LqrDesign) -> QpData:
    """Pre-stabilised condensed QP with a free input at every step and every constraint at every step."""
    N = config.horizon
    return _prestabilised(model, config, design, list(range(N)), list(range(1, N + 1)))


def build_blocked(model: RateModel, config: ControllerConfig, design: LqrDesign) -> QpData:
    """Pre-stabilised QP with ``input_blocks`` input moves (the rotor box at each block's first step) and the
    attitude limit at ``angle_constraint_steps`` steps (both capped at the horizon).

    The input applied (step 0) is always boxed and the attitude after it (step 1) always limited; the
    other rows only shape the prediction. Fewer variables and rows make each ADMM iteration cheaper (the KKT
    factor is nearly dense) and, measured, need fewer iterations too (docs/control.md).
    """
    N = config.horizon
    return _prestabilised(
        model,
        config,
        design,
        block_starts(N, config.input_blocks),
        constraint_steps(N, config.angle_constraint_steps, 1),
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


def osqp_settings(config: ControllerConfig) -> dict:
    """OSQP's settings from the ``[controller]`` table (shared with the benchmark's per-tick re-setup baseline)."""
    return {
        "verbose": False,
        "eps_abs": config.osqp_eps_abs,
        "eps_rel": config.osqp_eps_rel,
        "max_iter": config.osqp_max_iter,
        "polishing": config.osqp_polish,
        "check_termination": config.osqp_check_termination,
        "rho": config.osqp_rho,
        "adaptive_rho": config.osqp_adaptive_rho,
        "sigma": config.osqp_sigma,
        "alpha": config.osqp_alpha,
    }


BUILDERS = {
    "condensed": build_condensed,
    "sparse": build_sparse,
    "prestabilised": build_prestabilised,
    "blocked": build_blocked,
}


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
                **osqp_settings(config),
                warm_starting=True,
                time_limit=1e10,  # OSQP requires a positive limit; the real one is armed after the warm-up
            )
            # Solve once at hover so the first real tick does not pay for first-solve bookkeeping (OSQP
            # counts setup time against the time limit on the first solve), then arm the time limit.
            self._solver.solve(raise_error=False)
            self._solver.update_settings(time_limit=self.time_limit_s)
        except (ValueError, osqp.OSQPException) as exc:
            raise ControllerError(f"MPC: OSQP setup failed for the {self.formulation} QP: {exc!r}") from exc
        # Per-tick overhead (measured: ~45 us of Python/numpy around a ~10 us OSQP solve, docs/control.md).
        # Everything a tick needs is one matrix-vector product with xr = [x_s; r_dev] per path, and OSQP's
        # extension object is called directly (the wrapper's update/solve re-clip the bounds and copy every info
        # field into a namespace per call: ~15 us). Same C calls, so the same iterates.
        qp = self.qp
        nxr = model.n + model.p
        shift = np.zeros((qp.n_cons, nxr))  # the bounds' dependence on xr
        shift[qp.x_rows] = np.hstack([qp.lu_x, qp.lu_r])
        z_map = np.hstack([qp.z_x, qp.z_r])  # unconstrained minimiser z* = z_map @ xr (slacks 0)
        u0_map = np.hstack([qp.u0_x, qp.u0_r])
        margin = qp.A.toarray() @ z_map - shift  # A z* minus the bound shift
        # shortcut feasible iff sc_map @ xr >= sc_bound: l0 <= margin @ xr <= u0, to _FEAS_TOL
        self._sc_map = np.ascontiguousarray(np.vstack([margin, -margin]))
        self._sc_bound = np.concatenate([qp.l0 - _FEAS_TOL, -(qp.u0 + _FEAS_TOL)])
        self._sc_u_map = np.ascontiguousarray(z_map[qp.u_first] + u0_map)  # first input of z*, scaled
        self._z_map = np.ascontiguousarray(z_map)
        # OSQP ticks: [q - q_const; bound shift; first-input offset] = osqp_map @ xr
        self._osqp_map = np.ascontiguousarray(np.vstack([np.hstack([qp.q_x, qp.q_r]), shift[qp.x_rows], u0_map]))
        nv, nb = qp.n_vars, len(qp.x_rows)
        self._q_part, self._b_part, self._u_part = slice(0, nv), slice(nv, nv + nb), slice(nv + nb, None)
        if not np.array_equal(qp.x_rows, np.arange(qp.x_rows[0], qp.x_rows[-1] + 1)):
            raise ControllerError("MPC: the state-dependent constraint rows must be contiguous")  # every layout's are
        self._xs = slice(int(qp.x_rows[0]), int(qp.x_rows[-1]) + 1)
        self._x_lo = qp.l0[qp.x_rows]
        self._x_hi = qp.u0[qp.x_rows]
        # |bound shift| <= row_sum * max|xr| <= row_sum * sqrt(xr.xr): below this xr.xr no bound can reach OSQP's
        # infinity (1e30), so the clip the wrapper would do is provably a no-op and is skipped
        row_sum = float(np.abs(shift).sum(axis=1).max()) + float(np.abs(np.concatenate([self._x_lo, self._x_hi])).max())
        self._clip_free_ss = (1e29 / max(row_sum, 1.0)) ** 2
        self._y0 = np.zeros(qp.n_cons)
        ext = getattr(self._solver, "_solver", None)
        self._ext = ext if all(hasattr(ext, a) for a in ("update_data_vec", "warm_start", "solve", "info")) else None
        self._warm_xr: np.ndarray | None = None  # xr of the last shortcut tick (OSQP's iterate is stale after it)
        self._warm_zero = False  # set by reset(): start the next OSQP solve from hover
        self._box_shifted = False  # the persistent bounds of the box rows carry an input offset
        self._box_shift = np.zeros(qp.box_rows.stop - qp.box_rows.start)

    def set_iteration_limit(self, iterations: int | None) -> None:
        """Override OSQP's iteration limit (None: back to ``config.osqp_max_iter``); replay uses it to rerun a
        live solve that the clock ended after a known number of iterations."""
        limit = self.config.osqp_max_iter if iterations is None else iterations
        self._solver.update_settings(max_iter=int(limit))

    def set_time_limit(self, seconds: float | None) -> None:
        """Override the solver time limit (None: no limit, for bit-reproducible lockstep evaluation)."""
        self.time_limit_s = 1e10 if seconds is None else float(seconds)
        self._solver.update_settings(time_limit=self.time_limit_s)

    def reset(self) -> None:
        """Start the next OSQP solve from hover (e.g. after a long pause)."""
        self._warm_xr, self._warm_zero = None, True

    def solve(
        self, x_s: np.ndarray, r_dev: np.ndarray, fault: str | None = None, input_offset_s: np.ndarray | None = None
    ) -> SolveResult:
        """One MPC evaluation for a scaled state and an output reference deviation.

        ``fault`` (from a FaultInjector) makes this solve fail in a chosen way: ``exception`` raises
        :class:`InjectedFaultError` from inside the solve path; the others corrupt the outcome as OSQP would.
        ``input_offset_s`` (scaled, per rotor) is an estimated input disturbance ``o``: the plant is driven by
        ``v = u + o``, so the QP plans the nominal ``v`` with the rotor box shifted by ``o`` and returns
        ``u = v - o`` (offset-free MPC; ``None`` or zeros: the nominal problem).
        """
        if input_offset_s is not None and input_offset_s.any():
            return self._solve_offset(x_s, r_dev, fault, input_offset_s)
        return self._solve(x_s, r_dev, fault, None)

    def _solve_offset(self, x_s, r_dev, fault, offset) -> SolveResult:
        res = self._solve(x_s, r_dev, fault, offset)
        return replaced(res, u_radps2=res.u_radps2 - offset * self.model.u_scale)

    def _solve(self, x_s, r_dev, fault, offset) -> SolveResult:
        xr = np.concatenate((x_s, r_dev))
        ss = float(xr @ xr)  # one dot product instead of an isfinite scan: a NaN or inf makes it non-finite
        if not math.isfinite(ss) and not np.isfinite(xr).all():  # (finite but huge: decided exactly)
            return SolveResult(u_radps2=np.full(self.model.m, np.nan), ok=False, status="nonfinite_input")
        qp = self.qp
        if fault == "exception":
            raise InjectedFaultError("injected fault: exception in the MPC solve path")
        iterations, run_time, cost = 0, 0.0, float("nan")
        box_shift = None
        if offset is not None:
            box_shift = self._box_shift  # np.tile(offset, blocks) into a preallocated buffer (np.tile: ~6 us)
            box_shift.reshape(-1, self.model.m)[:] = offset
        if offset is None:
            feasible = not (self._sc_map @ xr < self._sc_bound).any()
        else:
            margin = self._sc_map @ xr
            nc = qp.n_cons
            margin[qp.box_rows] -= box_shift
            margin[nc + qp.box_rows.start : nc + qp.box_rows.stop] += box_shift
            feasible = not (margin < self._sc_bound).any()
        if self.shortcut and feasible:
            u_s, status, slack_max = self._sc_u_map @ xr, "solved", 0.0  # z*'s slacks are zero
            self._warm_xr, self._warm_zero = xr, False
        else:
            part = self._osqp_map @ xr
            bx = part[self._b_part]
            lo, hi = self._l, self._u
            np.add(self._x_lo, bx, out=lo[self._xs])
            np.add(self._x_hi, bx, out=hi[self._xs])
            if box_shift is not None or self._box_shifted:
                b = qp.box_rows
                if b.start >= self._xs.start and b.stop <= self._xs.stop:  # just rebuilt from the x_rows' bounds
                    base_lo, base_hi = lo[b], hi[b]
                else:
                    base_lo, base_hi = qp.l0[b], qp.u0[b]
                shift = box_shift if box_shift is not None else 0.0
                lo[b], hi[b] = base_lo + shift, base_hi + shift
                self._box_shifted = box_shift is not None
            if ss > self._clip_free_ss or not math.isfinite(ss):  # OSQP's infinity, as its wrapper clips
                np.clip(lo, -INF, INF, out=lo)
                np.clip(hi, -INF, INF, out=hi)
            q = part[self._q_part] + qp.q_const
            warm = None
            if self._warm_zero:
                warm = np.zeros(qp.n_vars)
            elif self._warm_xr is not None:
                warm = self._z_map @ self._warm_xr  # the last shortcut tick's solution
            self._warm_xr, self._warm_zero = None, False
            if self._ext is not None:
                ext = self._ext
                ext.update_data_vec(q=q, l=lo, u=hi)
                if warm is not None:
                    ext.warm_start(warm, self._y0)
                ext.solve()
                info, z = ext.info, ext.solution.x
            else:  # pragma: no cover - an OSQP build without the extension attribute
                self._solver.update(q=q, l=lo, u=hi)
                if warm is not None:
                    self._solver.warm_start(x=warm, y=self._y0)
                res = self._solver.solve(raise_error=False)
                info, z = res.info, res.x
            status = _STATUS.get(int(info.status_val), f"status_{int(info.status_val)}")
            iterations, run_time = int(info.iter), float(info.run_time)
            cost = float(info.obj_val) if math.isfinite(info.obj_val) else float("nan")
            u_s = z[qp.u_first] + part[self._u_part]
            slack = z[qp.slack]
            slack_max = float(slack.max()) if slack.size else 0.0  # NaN if OSQP returned NaN
        if fault == "time_limit":
            status = "time_limit"
        elif fault == "infeasible":
            status = "infeasible"
        elif fault == "nonfinite":
            u_s, slack_max = np.full(self.model.m, np.nan), float("nan")
        u = self.model.u_physical(u_s)
        finite = all_finite(u)
        if status == "solved" and not finite:
            status = "nonfinite"
        return SolveResult(
            u_radps2=u,
            ok=status == "solved" and finite,
            status=status,
            iterations=iterations,
            solve_time_s=run_time,
            cost=cost,
            slack_max=max(slack_max, 0.0) if math.isfinite(slack_max) else slack_max,
        )
