"""TinyMPC side of `vtol-companion bench --only solver` (run by .venv-bench/bin/python, never by .venv).

Reads the problem the solver benchmark exported (scaled A, B, Q, R, horizon, input and attitude boxes,
the recorded state sequence, its steady-state targets and the OSQP MPC's first inputs), solves it with
TinyMPC tick by tick and prints JSON timing and agreement figures on stdout.

TinyMPC needs a diagonal Q; the benchmark's Q is block-diagonal (zero on the angles, dense on the rate
subsystem), so the rate block is diagonalised by an orthogonal change of state coordinates (the angles
stay coordinates, so their box constraint is unchanged): the same QP in other coordinates. TinyMPC's
terminal weight is its own infinite-horizon Riccati solution and its attitude box is hard (no slack).
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import tinympc


def main(path: str) -> int:
    d = np.load(path)
    A, B, Q, R = d["A"], d["B"], d["Q"], d["R"]
    N = int(d["horizon"])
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
    prob = tinympc.TinyMPC()
    prob.setup(
        Az,
        Bz,
        Qz,
        np.diag(np.diag(R)),
        N,
        rho=1.0,
        x_min=z_min,
        x_max=z_max,
        u_min=d["u_min"],
        u_max=d["u_max"],
        max_iter=400,
        abs_pri_tol=1e-3,
        abs_dua_tol=1e-3,
    )
    prob.update_settings(en_state_bound=1, en_input_bound=1)
    ns, u0s, iters, unsolved = [], [], [], 0
    for x, xr, ur in zip(d["xs"], d["x_ref"], d["u_ref"], strict=True):
        t0 = time.perf_counter_ns()
        prob.set_x0(V.T @ x)
        prob.set_x_ref(V.T @ xr)
        prob.set_u_ref(ur)
        sol = prob.solve()
        u0 = np.array(sol["controls"]).ravel()
        ns.append(time.perf_counter_ns() - t0)
        u0s.append(u0)
        s = prob._solver.solution
        iters.append(int(s.iter))
        unsolved += not bool(s.solved)
    a = np.array(ns) / 1e3
    diff = np.abs(np.array(u0s) - d["mpc_u0"])
    print(
        json.dumps(
            {
                "tick": {
                    "p50_us": float(np.percentile(a, 50)),
                    "p99_us": float(np.percentile(a, 99)),
                    "max_us": float(a.max()),
                    "n": int(a.size),
                },
                "iterations_p50": float(np.median(iters)),
                "iterations_max": int(max(iters)),
                "not_solved": unsolved,
                "u0_vs_osqp_median_abs_scaled": float(np.median(diff)),
                "u0_vs_osqp_p99_abs_scaled": float(np.percentile(diff, 99)),
                "note": f"tinympc {getattr(tinympc, '__version__', '?')}, rho 1, tol 1e-3; u0 vs OSQP (scaled) "
                f"median {np.median(diff):.1e}, p99 {np.percentile(diff, 99):.1e}",
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
