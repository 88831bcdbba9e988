"""DAQP side of `vtol-companion bench --only solver` (run by .venv-bench/bin/python, never by .venv).

Reads the QPs the solver benchmark exported: the MPC's own QP (the default layout's Hessian H, constraint matrix
A) and, for every tick of the recorded sequence on which the MPC had to call OSQP (its unconstrained shortcut
failed), that tick's q, l and u, with OSQP's solution. Solves them in order with one ``daqp.Model`` (set up
once; per tick only f and the bounds change, and DAQP starts from the previous tick's active set, as OSQP
starts from its previous solution) and prints JSON timing and agreement figures on stdout.

Timed per tick: ``Model.update`` of f and the bounds, ``Model.solve``, and reading the first input's entries
-- the same work as the OSQP side in the main process (``update_data_vec``, ``solve``, the solution).
"""

from __future__ import annotations

import json
import sys
import time

import daqp
import numpy as np

INF = 1e30  # OSQP's infinity; DAQP treats |bound| >= 1e30 as no bound


def main(path: str) -> int:
    d = np.load(path)
    H, A = np.ascontiguousarray(d["H"]), np.ascontiguousarray(d["A"])
    qs, ls, us, z_ref = d["q"], np.clip(d["l"], -INF, INF), np.clip(d["u"], -INF, INF), d["z_osqp"]
    u_first = slice(int(d["u_first"][0]), int(d["u_first"][1]))
    ns, iters, flags = [], [], []
    for _ in range(int(d["repeat"])):  # each replay from a fresh Model, as OSQP's from a zero warm start
        model = daqp.Model()
        flag, _ = model.setup(H, qs[0].copy(), A, us[0].copy(), ls[0].copy())
        if flag < 0:
            print(json.dumps({"error": f"daqp setup failed: exitflag {flag}"}))
            return 1
        zs = []
        for q, lo, hi in zip(qs, ls, us, strict=True):
            t0 = time.perf_counter_ns()
            model.update(f=q, bupper=hi, blower=lo)
            z, _fval, exitflag, info = model.solve()
            _ = z[u_first]
            ns.append(time.perf_counter_ns() - t0)
            iters.append(int(info["iterations"]))
            flags.append(int(exitflag))
            zs.append(np.array(z))
    a = np.array(ns) / 1e3
    z = np.array(zs)
    du = np.abs(z[:, u_first] - z_ref[:, u_first])
    cost = lambda zz, q: 0.5 * zz @ H @ zz + q @ zz  # noqa: E731
    dcost = np.array([cost(zd, q) - cost(zo, q) for zd, zo, q in zip(z, z_ref, qs, strict=True)])
    viol = np.maximum(np.maximum(ls - z @ A.T, z @ A.T - us), 0.0).max(axis=1)
    solved = sum(f == 1 for f in flags)
    print(
        json.dumps(
            {
                "tick": {
                    "p50_us": float(np.percentile(a, 50)),
                    "p99_us": float(np.percentile(a, 99)),
                    "max_us": float(a.max()),
                    "n": int(a.size),
                },
                "solved_fraction": solved / len(flags),
                "not_solved": len(flags) - solved,
                "iterations_p50": float(np.median(iters)),
                "iterations_p99": float(np.percentile(iters, 99)),
                "iterations_max": int(max(iters)),
                "u0_vs_osqp_max_abs_scaled": float(du.max()),
                "cost_minus_osqp_min": float(dcost.min()),
                "cost_minus_osqp_median": float(np.median(dcost)),
                "constraint_violation_max": float(viol.max()),
                "note": f"daqp {getattr(daqp, '__version__', '?')}, one Model, default settings, warm active set",
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
