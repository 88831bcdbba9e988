"""The solver benchmark's baselines outside this package: TinyMPC and DAQP (run in ``.venv-bench`` by
``tools/bench_tinympc.py`` and ``tools/bench_daqp.py``), and OSQP on the same exported QPs.

The QPs are the ticks of the benchmark sequence whose unconstrained shortcut fails, i.e. what the MPC really
hands a solver; each baseline's result is the JSON line its script prints, or "unavailable" with the reason.
"""

from __future__ import annotations

import json
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from vtol_companion.bench.measure import tick_percentiles_us as _pcts

BASELINES_PYTHON = Path(".venv-bench/bin/python")  # `make bench` creates it (TinyMPC and DAQP; never in .venv)
TINYMPC_SCRIPT = Path(__file__).resolve().parents[2] / "tools" / "bench_tinympc.py"
DAQP_SCRIPT = Path(__file__).resolve().parents[2] / "tools" / "bench_daqp.py"


def _baseline_python(python: str) -> dict[str, Any] | None:
    """None if ``python`` can run a baseline, else the "unavailable" result saying why."""
    if python == "off":
        return {"status": "unavailable", "reason": "disabled with --solver-baselines off"}
    if not Path(python).exists():
        return {
            "status": "unavailable",
            "reason": f"{python} not found: `make bench` creates .venv-bench with tinympc and daqp (kept out of "
            ".venv: tinympc pins scipy<1.12)",
        }
    return None


def _run_baseline(python: str, script: Path, npz: Path, name: str) -> dict[str, Any]:
    """Run one baseline script on an exported problem; its result is the JSON of its last stdout line."""
    try:
        proc = subprocess.run([python, str(script), str(npz)], capture_output=True, text=True, timeout=300, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return {"status": "unavailable", "reason": f"{name} subprocess failed: {exc}"}
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"status": "unavailable", "reason": f"{name} run failed: {tail[0]}"}
    try:  # an extension may print its own banner on stdout; the result is the last line
        out = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        return {"status": "unavailable", "reason": f"{name} run printed no result: {proc.stdout[-200:]!r}"}
    return {"status": "ok", **out}


def qp_ticks(model, config, seq) -> dict[str, Any]:
    """The QPs the MPC actually hands OSQP over ``seq``: (q, l, u) of every tick whose unconstrained shortcut
    failed (the other ticks are solved exactly without a solver, by any solver choice alike)."""
    from vtol_companion.control.mpc import MpcController

    mpc = MpcController(model, config)
    mpc.set_time_limit(None)
    qp = mpc.qp
    qs, ls, us = [], [], []
    for x, r in seq:
        if mpc.solve(x, r).iterations == 0:
            continue
        lo, hi = qp.l0.copy(), qp.u0.copy()
        b = qp.lu_x @ x + qp.lu_r @ r
        lo[qp.x_rows] += b
        hi[qp.x_rows] += b
        qs.append(qp.q_x @ x + qp.q_r @ r + qp.q_const)
        ls.append(lo)
        us.append(hi)
    return {"qp": qp, "q": np.array(qs), "l": np.array(ls), "u": np.array(us)}


def time_osqp_qp(config, ticks: dict[str, Any], repeat: int) -> dict[str, Any]:
    """OSQP alone on :func:`qp_ticks`' QPs, in order, as the controller calls it (its extension object directly:
    ``update_data_vec``, ``solve``, the solution), warm-started from the previous tick; ``repeat`` replays, each
    from a zero warm start. Returns the timing, the iterations and the last replay's solutions (for DAQP)."""
    import osqp

    from vtol_companion.control.mpc import osqp_settings

    qp, qs, ls, us = ticks["qp"], ticks["q"], ticks["l"], ticks["u"]
    s = osqp.OSQP()
    s.setup(qp.P, qp.q_const.copy(), qp.A, qp.l0.copy(), qp.u0.copy(), **osqp_settings(config), warm_starting=True)
    ext = s._solver
    ns, iters, bad = [], [], 0
    zs = np.zeros((len(qs), qp.n_vars))
    zero_x, zero_y = np.zeros(qp.n_vars), np.zeros(qp.n_cons)
    for _ in range(repeat):
        ext.warm_start(zero_x, zero_y)
        for k, (q, lo, hi) in enumerate(zip(qs, ls, us, strict=True)):
            t0 = time.perf_counter_ns()
            ext.update_data_vec(q=q, l=lo, u=hi)
            ext.solve()
            z = ext.solution.x
            _ = z[qp.u_first]
            ns.append(time.perf_counter_ns() - t0)
            zs[k] = z
            iters.append(int(ext.info.iter))
            bad += int(ext.info.status_val) != 1
    return {
        "tick": _pcts(ns),
        "qp_ticks": len(qs),
        "not_solved": bad,
        "iterations_p50": float(np.median(iters)) if iters else 0.0,
        "iterations_p99": float(np.percentile(iters, 99)) if iters else 0.0,
        "z": zs,
    }


def time_daqp(python: str, ticks: dict[str, Any], z_osqp: np.ndarray, repeat: int = 1) -> dict[str, Any]:
    """DAQP (``tools/bench_daqp.py`` in the baseline venv) on exactly the QPs OSQP solved in :func:`time_osqp_qp`."""
    unavailable = _baseline_python(python)
    if unavailable is not None:
        return unavailable
    if len(ticks["q"]) == 0:
        return {"status": "unavailable", "reason": "no tick needed a QP solve"}
    qp = ticks["qp"]
    P = qp.P.toarray()
    H = P + P.T - np.diag(np.diag(P))  # OSQP keeps the upper triangle
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "qp.npz"
        np.savez(
            npz,
            H=H,
            A=qp.A.toarray(),
            q=ticks["q"],
            l=ticks["l"],
            u=ticks["u"],
            z_osqp=z_osqp,
            u_first=np.array([qp.u_first.start, qp.u_first.stop]),
            repeat=repeat,
        )
        return _run_baseline(python, DAQP_SCRIPT, npz, "DAQP")


def time_tinympc(python: str, model, config, seq, horizon: int) -> dict[str, Any]:
    """TinyMPC on the same model, weights, input box and attitude box, via a subprocess in its own venv.

    TinyMPC is kept out of .venv on purpose (it pins scipy<1.12); ``tools/bench_tinympc.py`` runs there and
    tunes its step size rho for this problem (the sweep is reported).
    """
    unavailable = _baseline_python(python)
    if unavailable is not None:
        return unavailable
    from vtol_companion.control.lqr import stage_weights

    Qr, S, R = stage_weights(model, config)
    if np.any(S):  # TinyMPC's cost has no state-input cross term (q_rotor_slew > 0 gives one)
        return {"status": "unavailable",
                "reason": f"TinyMPC's cost has no state-input cross term (q_rotor_slew = {config.q_rotor_slew:g})"}
    Q = np.zeros((model.n, model.n))
    ri = list(model.rate_idx)
    Q[np.ix_(ri, ri)] = Qr
    x_min = np.full(model.n, -1e9)
    x_max = np.full(model.n, 1e9)
    for i in model.constrained_idx:
        x_min[i] = (-model.attitude_max_rad - model.x_trim[i]) / model.x_scale[i]
        x_max[i] = (model.attitude_max_rad - model.x_trim[i]) / model.x_scale[i]
    targets = [model.target(r) for _, r in seq]
    from vtol_companion.control.mpc import MpcController

    ref_mpc = MpcController(model, config)
    ref_mpc.set_time_limit(None)
    mpc_u0 = np.array([model.u_scaled(ref_mpc.solve(x, r).u_radps2) for x, r in seq])
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "problem.npz"
        np.savez(
            npz,
            A=model.A,
            B=model.B,
            Q=Q,
            R=R,
            horizon=horizon,
            u_min=model.u_lo_s,
            u_max=model.u_hi_s,
            x_min=x_min,
            x_max=x_max,
            xs=np.array([x for x, _ in seq]),
            x_ref=np.array([t[0] for t in targets]),
            u_ref=np.array([t[1] for t in targets]),
            mpc_u0=mpc_u0,
        )
        return _run_baseline(python, TINYMPC_SCRIPT, npz, "TinyMPC")


def qp_solvers(python: str, model, config, seq, repeat: int) -> dict[str, Any]:
    """OSQP and DAQP on the same QPs (the MPC's own layout, the ticks it solved), and which is faster at p99."""
    ticks = qp_ticks(model, config, seq)
    osqp_side = time_osqp_qp(config, ticks, repeat)
    z = osqp_side.pop("z")
    daqp_side = time_daqp(python, ticks, z, repeat)
    out: dict[str, Any] = {"osqp": osqp_side, "daqp": daqp_side}
    if daqp_side.get("status") == "ok" and osqp_side["tick"]["p99_us"]:
        out["osqp_p99_over_daqp_p99"] = osqp_side["tick"]["p99_us"] / daqp_side["tick"]["p99_us"]
    return out
