"""TinyMPC side of `vtol-companion bench --only solver` (run by .venv-bench/bin/python, never by .venv).

Reads the problem the solver benchmark exported (scaled A, B, Q, R, horizon, input and attitude boxes,
the recorded state sequence, its steady-state targets and the OSQP MPC's first inputs), solves it with
TinyMPC tick by tick and prints JSON timing and agreement figures on stdout.

TinyMPC needs a diagonal Q; the benchmark's Q is block-diagonal (zero on the angles, dense on the rate
subsystem), so the rate block is diagonalised by an orthogonal change of state coordinates (the angles
stay coordinates, so their box constraint is unchanged): the same QP in other coordinates. TinyMPC's
terminal weight is its own infinite-horizon Riccati solution (the MPC's is the same DARE's), its attitude box is
hard (no slack) and every input of the horizon is free (no move blocking): a related problem, not the same QP
(DAQP gets the same QP). Its ADMM step size rho is tuned for this problem: every value of ``RHOS`` is run over
the sequence, and the one that converges most often (then the lowest p99) is reported, with the sweep.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import tinympc

RHOS = (1.0, 10.0, 100.0)  # ADMM step sizes tried (0.1-100 measured: 1-100 span the differences)
TOLS = (1e-3, 1e-2)  # absolute residual tolerances tried: OSQP's eps_abs, and 10x looser (TinyMPC has no relative one)


def _run(d, Az, Bz, Qz, R, V, z_min, z_max, N: int, rho: float, tol: float, feasible: np.ndarray) -> dict:
    """One pass over the recorded sequence with step size ``rho`` and tolerance ``tol``: per-tick time,
    iterations, convergence (also on the ticks whose x0 lies inside TinyMPC's hard attitude box), u0."""
    prob = tinympc.TinyMPC()
    prob.setup(
        Az,
        Bz,
        Qz,
        np.diag(np.diag(R)),
        N,
        rho=rho,
        x_min=z_min,
        x_max=z_max,
        u_min=d["u_min"],
        u_max=d["u_max"],
        max_iter=400,
        abs_pri_tol=tol,
        abs_dua_tol=tol,
    )
    prob.update_settings(en_state_bound=1, en_input_bound=1)
    solver = prob._solver  # the extension directly, as the MPC calls OSQP's: the wrapper re-expands every reference
    nx, nu = Az.shape[0], Bz.shape[1]
    x0s = [np.ascontiguousarray(V.T @ x) for x in d["xs"]]
    xrefs = [np.asfortranarray(np.tile((V.T @ xr)[:, None], (1, N))) for xr in d["x_ref"]]
    urefs = [np.asfortranarray(np.tile(ur[:, None], (1, N - 1))) for ur in d["u_ref"]]
    ns, u0s, iters, solved = [], [], [], []
    for x0, xr, ur in zip(x0s, xrefs, urefs, strict=True):
        t0 = time.perf_counter_ns()
        solver.set_x0(x0)
        solver.set_x_ref(xr)
        solver.set_u_ref(ur)
        solver.solve()
        sol = solver.solution
        u0 = np.array(sol.u[:, 0])
        ns.append(time.perf_counter_ns() - t0)
        u0s.append(u0)
        iters.append(int(sol.iter))
        solved.append(bool(sol.solved))
    assert u0s[0].shape == (nu,) and x0s[0].shape == (nx,)
    a = np.array(ns) / 1e3
    diff = np.abs(np.array(u0s) - d["mpc_u0"])
    ok = np.array(solved)
    return {
        "rho": rho,
        "tol": tol,
        "tick": {
            "p50_us": float(np.percentile(a, 50)),
            "p99_us": float(np.percentile(a, 99)),
            "max_us": float(a.max()),
            "n": int(a.size),
        },
        "iterations_p50": float(np.median(iters)),
        "iterations_max": int(max(iters)),
        "not_solved": int((~ok).sum()),
        "converged_fraction": float(ok.mean()),
        "feasible_ticks": int(feasible.sum()),
        "converged_fraction_feasible": float(ok[feasible].mean()) if feasible.any() else float("nan"),
        "u0_vs_osqp_median_abs_scaled": float(np.median(diff)),
        "u0_vs_osqp_p99_abs_scaled": float(np.percentile(diff, 99)),
    }


def main(path: str) -> int:
    d = np.load(path)
    A, B, Q, R = d["A"], d["B"], d["Q"], d["R"]
    N = int(d["horizon"]) + 1  # TinyMPC's N counts knot points x_0..x_N-1: H inputs need H + 1
    n = A.shape[0]
    free = [i for i in range(n) if np.allclose(Q[i], 0) and np.allclose(Q[:, i], 0)]
    rest = [i for i in range(n) if i not in free]
    _, V_r = np.linalg.eigh(Q[np.ix_(rest, rest)])
    V = np.zeros((n, n))  # x = V z, orthogonal
    for i in free:
        V[i, i] = 1.0
    V[np.ix_(rest, rest)] = V_r
    Qz = np.diag(np.clip(np.diag(V.T @ Q @ V), 0.0, None))  # diagonal up to rounding
    Az, Bz = V.T @ A @ V, V.T @ B
    x_min, x_max = d["x_min"], d["x_max"]
    # The angles are untouched coordinates (V is the identity there), so their bounds carry over.
    z_min, z_max = np.full(n, -1e9), np.full(n, 1e9)
    z_min[free], z_max[free] = x_min[free], x_max[free]
    # x0 outside the hard box (the MPC's soft limit lets the recorded state pass it): no feasible TinyMPC problem
    ang = free
    xs = d["xs"]
    feasible = ((xs[:, ang] >= x_min[ang]) & (xs[:, ang] <= x_max[ang])).all(axis=1)
    sweep = [_run(d, Az, Bz, Qz, R, V, z_min, z_max, N, rho, tol, feasible) for tol in TOLS for rho in RHOS]
    # tuned = the settings that converge most often, then the lowest p99
    best = min(sweep, key=lambda r: (-r["converged_fraction"], r["tick"]["p99_us"]))
    out = {
        **best,
        "sweep": [
            {
                "rho": r["rho"],
                "tol": r["tol"],
                "converged_fraction": r["converged_fraction"],
                "converged_fraction_feasible": r["converged_fraction_feasible"],
                "p99_us": r["tick"]["p99_us"],
            }
            for r in sweep
        ],
        "note": f"tinympc, rho {best['rho']:g} tol {best['tol']:g} (best of {len(sweep)} tried), max_iter 400, "
        f"converged {100 * best['converged_fraction']:.1f} % ({100 * best['converged_fraction_feasible']:.1f} % of "
        f"the {best['feasible_ticks']} ticks whose x0 is inside its hard box); u0 vs OSQP (scaled) median "
        f"{best['u0_vs_osqp_median_abs_scaled']:.1e}, p99 {best['u0_vs_osqp_p99_abs_scaled']:.1e}",
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
