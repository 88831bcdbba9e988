"""The MPC's QP layouts: from the rate model, the weights and the horizon to OSQP's matrices and maps.

Every layout returns a :class:`QpData`: ``P`` and ``A`` fixed, and ``q``, ``l``, ``u`` as linear maps of the
state and reference, plus the unconstrained minimiser as such a map (the MPC's shortcut). ``blocked`` is the
default (:func:`build_blocked`), ``sparse`` the direct transcription the tests compare it with
(:func:`build_sparse`); docs/control.md describes both.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.linear import RateModel
from vtol_companion.control.lqr import LqrDesign, stage_weights

INF = 1e30  # OSQP clips to its own infinity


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


# The default layout, and the direct transcription the tests hold it against (the same QP in other variables).
BUILDERS = {
    "blocked": build_blocked,
    "sparse": build_sparse,
}
