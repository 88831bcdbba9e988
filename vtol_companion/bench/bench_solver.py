"""Solver benchmark: one MPC tick (build the QP vectors, solve, extract u_0) at several horizons, beside a
naive baseline that re-builds and re-factorises the QP every tick and, when available, TinyMPC on the same
problem. All solvers replay the same recorded closed-loop sequence of (state, reference) pairs
(:data:`SCHEDULE`, 2000 ticks: roll to +35 deg and held, reversed to -35 deg, pitch and yaw steps with the
roll still at its limit), so unconstrained, input-saturated and attitude-constrained ticks are all in it.

Figures: wall time per tick (perf_counter_ns around ``MpcController.solve``), p50 / p99 / max over the
sequence and its replays, the same for the per-tick best of the (identical) replays (machine noise mostly
removed) and over only the ticks that needed OSQP (the rest take the exact unconstrained shortcut), for
the default formulation at each horizon, every formulation at the default horizon and the shortcut
switched off; beside them a fixed numpy workload timed in the same loop (what the machine adds) and the
load average. No time limit is applied here (the distribution is what is measured); the count of ticks
that would have exceeded the deployed limit is reported.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import os
import sys
import time
from typing import Any

import numpy as np

from vtol_companion.bench.measure import tick_percentiles_us as _pcts
from vtol_companion.bench.solver_baselines import BASELINES_PYTHON, qp_solvers, time_tinympc

NAME = "solver"
DESCRIPTION = (
    "MPC tick (QP vectors + OSQP solve + extract) at --solver-horizons (default H_N = 10/20/40) beside a naive rebuild,"
    " DAQP and TinyMPC"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--solver-horizons", default="10,20,40", metavar="LIST", help="horizons (default 10,20,40)")
    p.add_argument("--solver-rate", type=float, default=250.0, metavar="HZ", help="loop rate (default 250)")
    p.add_argument("--solver-repeat", type=int, default=3, metavar="N", help="replays of the sequence (default 3)")
    p.add_argument(
        "--solver-baselines",
        default=str(BASELINES_PYTHON),
        metavar="PYTHON",
        help="interpreter with tinympc and daqp (default .venv-bench/bin/python, made by `make bench`; 'off' skips)",
    )


# (tick, roll, pitch, yaw rate reference rad/s): a roll step to the +35 deg limit and a hold there, a
# reversal through level to the -35 deg limit, then pitch and yaw steps together up to the pitch limit (with
# roll still held at its limit) and back, so saturation onsets, limit approaches and holds recur.
SCHEDULE = ((0, 0.0, 0.0, 0.0), (25, 0.5, 0.0, 0.0), (550, -1.0, 0.0, 0.0), (1000, 0.0, 0.8, 0.5),
            (1400, 0.0, -0.8, -0.5), (1800, 0.0, 0.0, 0.0))
SEQUENCE_TICKS = 2000


def record_sequence(model, config, ticks: int = SEQUENCE_TICKS) -> list[tuple[np.ndarray, np.ndarray]]:
    """(x_s, r_dev) per tick of a linear closed loop under the MPC following :data:`SCHEDULE`."""
    from vtol_companion.control.mpc import MpcController

    mpc = MpcController(model, config)
    mpc.set_time_limit(None)
    x = np.zeros(model.n)
    seq = []
    ref = SCHEDULE[0][1:]
    for k in range(ticks):
        ref = next((s[1:] for s in SCHEDULE if s[0] == k), ref)
        r = model.reference_vector(*ref, 1.0)
        seq.append((x.copy(), r))
        res = mpc.solve(x, r)
        u = np.clip(res.u_radps2, 0.0, model.u_scale)
        x = model.A @ x + model.B @ model.u_scaled(u)
    return seq


_FIXED_W = np.random.default_rng(0).normal(size=(60, 60))


def fixed_workload() -> None:
    """A deterministic numpy workload of the order of an OSQP tick (~30-90 us here): timed beside each tick,
    its spread is what the machine (preemption by other processes, frequency changes) adds to any figure."""
    v = np.ones(60)
    for _ in range(20):
        v = _FIXED_W @ v
        v /= np.abs(v).max()


def _mpc_controller(model, config):
    """The MPC as the factory builds it: with the compiled tick where ``config.mpc_kernel`` asks for it."""
    from vtol_companion.control.factory import mpc_library
    from vtol_companion.control.mpc import MpcController

    return MpcController(model, config, library=mpc_library(config)[0])


def other_mpc_kernel(config) -> str:
    """The MPC tick the default does not run, for the row beside it: numpy beside the compiled one, else c."""
    return "numpy" if config.mpc_kernel != "numpy" else "c"


def time_mpc(model, config, seq, repeat: int, deadline_s: float, baseline: bool = False) -> dict[str, Any]:
    """Every tick of ``seq``, ``repeat`` times. The replays are identical computations (OSQP is deterministic
    and each replay starts from :meth:`MpcController.reset`), so the per-tick minimum over replays is the
    tick's cost with most machine noise removed: its percentiles are reported beside the raw ones. With
    ``baseline`` the fixed workload is timed after every tick too (same run, same load)."""
    mpc = _mpc_controller(model, config)
    mpc.set_time_limit(None)
    per_tick = np.zeros((repeat, len(seq)), dtype=np.int64)
    fixed_ns: list[int] = []
    osqp_ticks = np.zeros(len(seq), dtype=bool)
    iters: list[int] = []
    bad = 0
    for rep in range(repeat):
        mpc.reset()
        for k, (x, r) in enumerate(seq):
            t0 = time.perf_counter_ns()
            res = mpc.solve(x, r)
            t1 = time.perf_counter_ns()
            per_tick[rep, k] = t1 - t0
            if baseline:
                fixed_workload()
                fixed_ns.append(time.perf_counter_ns() - t1)
            if rep == 0:
                osqp_ticks[k] = res.iterations > 0
                if res.iterations > 0:
                    iters.append(res.iterations)
            bad += not res.ok
    all_ns = per_tick.ravel()
    best = per_tick.min(axis=0)
    out = {
        "tick": _pcts(all_ns),
        "tick_best_of_replays": _pcts(best),
        "osqp_ticks": _pcts(per_tick[:, osqp_ticks].ravel()),
        "osqp_fraction": float(osqp_ticks.mean()) if len(seq) else 0.0,
        "iterations_p50": float(np.median(iters)) if iters else 0.0,
        "iterations_p99": float(np.percentile(iters, 99)) if iters else 0.0,
        "iterations_max": int(max(iters)) if iters else 0,
        "iterations_per_replay": int(sum(iters)),
        "not_solved": bad,
        "over_time_limit": int((all_ns > deadline_s * 1e9).sum()),
        "over_250us": int((all_ns > 250e3).sum()),
        "n_vars": mpc.qp.n_vars,
        "n_constraints": mpc.qp.n_cons,
    }
    if baseline:
        out["fixed_workload"] = _pcts(fixed_ns)
    return out


def _vehicle_states(model, seq) -> list:
    """The recorded sequence's scaled states as the VehicleStates the runtime hands the supervisor (physical
    angles, rates and rotor speeds; the age of each sample unknown, as on a link without TIMESYNC)."""
    from vtol_companion.control.types import VehicleState

    out = []
    for x, _ in seq:
        phys = model.x_trim + x * model.x_scale
        by = {name: phys[i] for i, (name, _k) in enumerate(model._state_fields) if name != "rotor"}
        rot = np.array([phys[i] for i, (name, _k) in enumerate(model._state_fields) if name == "rotor"])
        vals = [float(by.get(n, 0.0)) for n in ("roll_rad", "pitch_rad", "yaw_rad", "p_radps", "q_radps", "r_radps")]
        out.append(VehicleState(*vals, rot))
    return out


def time_supervisor(airframe, rate_hz: float, config, seq, repeat: int, deadline_s: float) -> dict[str, Any]:
    """What the loop runs per tick: the supervisor with the MPC, the LQR fallback, the state estimator and the
    delay estimation (``config.estimator``, ``delay_ticks``: the defaults), over the recorded sequence's states
    and rate references (:data:`SCHEDULE`); a fresh supervisor per replay (the estimator carries state)."""
    from vtol_companion.control.factory import build_controllers
    from vtol_companion.control.types import Reference

    refs = []
    ref = SCHEDULE[0][1:]
    for k in range(len(seq)):
        ref = next((s_[1:] for s_ in SCHEDULE if s_[0] == k), ref)
        refs.append(Reference(*ref))
    states = None
    ns, modes = [], {}
    for _ in range(repeat):
        sup = build_controllers(airframe, rate_hz, config)
        if sup.mpc is not None:
            sup.mpc.set_time_limit(None)
        if states is None:
            states = _vehicle_states(sup.model, seq)
        for st_, r in zip(states, refs, strict=True):
            t0 = time.perf_counter_ns()
            cmd = sup.update(st_, r)
            ns.append(time.perf_counter_ns() - t0)
            modes[cmd.mode] = modes.get(cmd.mode, 0) + 1
    a = np.asarray(ns)
    return {
        "tick": _pcts(ns),
        # the replays are the same computation (a fresh supervisor each): the per-tick minimum removes most
        # of what the machine adds, as for the MPC alone
        "tick_best_of_replays": _pcts(a.reshape(repeat, -1).min(axis=0)),
        "estimator": bool(config.estimator),
        "estimator_kernel": sup.estimator_kernel,  # which estimate ran: "c" (compiled) or "numpy"
        "delay_ticks": str(config.delay_ticks),
        "mpc_kernel": getattr(sup, "mpc_kernel", "numpy"),  # which MPC tick ran: "c" (compiled) or "numpy"
        "modes": modes,
        "over_time_limit": int((a > deadline_s * 1e9).sum()),
        "over_250us": int((a > 250e3).sum()),
    }


def time_naive(model, config, seq, every: int = 1) -> dict[str, Any]:
    """Per tick: a new OSQP instance set up (and so factorised) from the QP data, cold solve, extract."""
    import osqp

    from vtol_companion.control.lqr import design_lqr
    from vtol_companion.control.mpc import osqp_settings
    from vtol_companion.control.qp import BUILDERS

    qp = BUILDERS[config.formulation](model, config, design_lqr(model, config))
    settings = osqp_settings(config)  # the controller's own (sigma and alpha included)
    ns = []
    for x, r in seq[::every]:
        t0 = time.perf_counter_ns()
        q = qp.q_x @ x + qp.q_r @ r + qp.q_const
        lo, hi = qp.l0.copy(), qp.u0.copy()
        b = qp.lu_x @ x + qp.lu_r @ r
        lo[qp.x_rows] += b
        hi[qp.x_rows] += b
        s = osqp.OSQP()
        s.setup(qp.P.copy(), q, qp.A.copy(), lo, hi, **settings)
        res = s.solve(raise_error=False)
        _ = res.x[qp.u_first] + qp.u0_x @ x + qp.u0_r @ r
        ns.append(time.perf_counter_ns() - t0)
    return {"tick": _pcts(ns), "sampled_every": every}


def _time_or_reason(timed, *args: Any) -> dict[str, Any]:
    """``timed(*args)``, or why it could not run (the compiled MPC tick where no compiler builds it)."""
    from vtol_companion.errors import VtolError

    try:
        return timed(*args)
    except VtolError as exc:
        return {"status": "unavailable", "reason": str(exc)}


def run(args: argparse.Namespace) -> dict[str, Any]:
    from vtol_companion.airframe import load_airframe
    from vtol_companion.control.config import FORMULATIONS, ControllerConfig
    from vtol_companion.control.factory import build_rate_model
    from vtol_companion.errors import ConfigError

    try:
        horizons = [int(h) for h in args.solver_horizons.split(",") if h.strip()]
    except ValueError as exc:
        raise ConfigError(f"--solver-horizons: must be comma-separated integers, got {args.solver_horizons!r}") from exc
    if not horizons or min(horizons) < 1:
        raise ConfigError(f"--solver-horizons: must be positive integers, got {args.solver_horizons!r}")
    if args.solver_repeat < 1:
        raise ConfigError(f"--solver-repeat: must be at least 1, got {args.solver_repeat!r}")
    base = ControllerConfig()
    airframe = load_airframe("f450")
    model = build_rate_model(airframe, args.solver_rate, base)
    seq = record_sequence(model, base)
    deadline = base.time_limit_fraction / args.solver_rate
    result: dict[str, Any] = {
        "rate_hz": args.solver_rate,
        "ticks_per_replay": len(seq),
        "replays": args.solver_repeat,
        "default_formulation": base.formulation,
        "deployed_time_limit_us": deadline * 1e6,
        "cpu_count": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
        "target_p99_us_at_H20": 250.0,  # the MPC tick, and the supervisor's (MPC + estimator)
        "horizons": {},
        "formulations_at_H20": {},
    }
    for h in horizons:
        cfg = dataclasses.replace(base, horizon=h)
        ocfg = dataclasses.replace(cfg, mpc_kernel=other_mpc_kernel(cfg))
        entry = {
            "mpc": time_mpc(model, cfg, seq, args.solver_repeat, deadline, baseline=True),
            "supervisor": time_supervisor(airframe, args.solver_rate, cfg, seq, args.solver_repeat, deadline),
            # the same with the numpy estimate (the compiled one's reference and fallback): its gain in every run
            "supervisor_numpy": time_supervisor(
                airframe, args.solver_rate, dataclasses.replace(cfg, estimator_kernel="numpy"), seq,
                args.solver_repeat, deadline,
            ),
            # the MPC tick the default does not run (numpy beside the compiled one): its gain in every run
            "mpc_other_kernel": _time_or_reason(time_mpc, model, ocfg, seq, args.solver_repeat, deadline),
            "supervisor_other_mpc_kernel": _time_or_reason(
                time_supervisor, airframe, args.solver_rate, ocfg, seq, args.solver_repeat, deadline
            ),
            "mpc_no_shortcut": time_mpc(
                model, dataclasses.replace(cfg, unconstrained_shortcut=False), seq, 1, deadline
            ),
            "naive_rebuild": time_naive(model, cfg, seq, every=1 if h <= 20 else 3),
            "tinympc": time_tinympc(args.solver_baselines, model, cfg, seq, h),
            "qp_solvers": qp_solvers(args.solver_baselines, model, cfg, seq, args.solver_repeat),
        }
        if importlib.util.find_spec("daqp") is not None:  # qp_solver = "daqp" (the optional package) in .venv
            dcfg = dataclasses.replace(cfg, qp_solver="daqp")
            entry["mpc_daqp"] = time_mpc(model, dcfg, seq, args.solver_repeat, deadline)
            entry["supervisor_daqp"] = time_supervisor(
                airframe, args.solver_rate, dcfg, seq, args.solver_repeat, deadline
            )
        result["horizons"][str(h)] = entry
    for form in FORMULATIONS:
        cfg = dataclasses.replace(base, horizon=20, formulation=form)
        result["formulations_at_H20"][form] = time_mpc(model, cfg, seq, args.solver_repeat, deadline)
    result["load_avg_1min_after"] = os.getloadavg()[0]
    return result


def format_text(result: dict[str, Any]) -> str:
    def f(v):
        return "-" if v is None else f"{v:8.1f}"

    lines = [
        f"MPC tick at {result['rate_hz']:g} Hz over {result['ticks_per_replay']} ticks x {result['replays']} "
        f"(roll to +/-35 deg, pitch+yaw to the pitch limit), default formulation {result['default_formulation']}, "
        f"load {result['load_avg_1min']:.1f} -> {result['load_avg_1min_after']:.1f} on {result['cpu_count']} CPUs",
        f"{'H':>3} {'solver':16} {'p50 us':>8} {'p99 us':>8} {'max us':>8}   {'best-of-replays p50':>19} {'p99':>8}"
        f"   {'OSQP-tick p50':>13} {'p99':>8}  notes",
    ]
    for h, e in result["horizons"].items():
        kernel = e["supervisor"].get("mpc_kernel", "numpy")
        for name in ("mpc", "mpc_other_kernel", "mpc_daqp", "mpc_no_shortcut", "naive_rebuild"):
            if name not in e or "tick" not in e[name]:
                continue
            r = e[name]
            label = {"mpc": f"mpc ({kernel})", "mpc_other_kernel": f"mpc ({'c' if kernel == 'numpy' else 'numpy'})"}
            name = label.get(name, name)
            t = r["tick"]
            o = r.get("osqp_ticks", {})
            b = r.get("tick_best_of_replays", {})
            note = ""
            if "osqp_fraction" in r:
                note = (
                    f"QP solver on {r['osqp_fraction']:.0%} of ticks, iters p50 {r['iterations_p50']:.0f} p99 "
                    f"{r['iterations_p99']:.0f} max {r['iterations_max']}, > 250 us {r['over_250us']}, over limit "
                    f"{r['over_time_limit']}, not solved {r['not_solved']}"
                )
            lines.append(
                f"{h:>3} {name:16} {f(t['p50_us'])} {f(t['p99_us'])} {f(t['max_us'])}   {f(b.get('p50_us')):>19} "
                f"{f(b.get('p99_us'))}   {f(o.get('p50_us')):>13} {f(o.get('p99_us'))}  {note}"
            )
        other = "MPC c + est." if kernel == "numpy" else "MPC numpy + est."
        rows = (("supervisor", "MPC + estimator"), ("supervisor_numpy", "MPC + est. numpy"),
                ("supervisor_other_mpc_kernel", other), ("supervisor_daqp", "MPC(daqp) + est."))
        for key, label in rows:
            sv = e.get(key)
            if not sv or "tick" not in sv:
                continue
            if key == "supervisor_numpy" and e["supervisor"].get("estimator_kernel") == "numpy":
                continue  # (the numpy row only beside a compiled default: otherwise it is the row above)
            t = sv["tick"]
            lines.append(
                f"{h:>3} {label:16} {f(t['p50_us'])} {f(t['p99_us'])} {f(t['max_us'])}   "
                f"{f(sv['tick_best_of_replays']['p50_us']):>19} {f(sv['tick_best_of_replays']['p99_us'])}   "
                f"the supervisor's update (MPC {sv.get('mpc_kernel', 'numpy')}, LQR fallback, estimator "
                f"{sv.get('estimator_kernel', 'numpy') if sv['estimator'] else 'off'}, delay "
                f"{sv['delay_ticks']}), modes {sv['modes']}, > 250 us {sv['over_250us']}"
            )
        if "fixed_workload" in e["mpc"]:
            w = e["mpc"]["fixed_workload"]
            lines.append(
                f"{h:>3} {'fixed workload':16} {f(w['p50_us'])} {f(w['p99_us'])} {f(w['max_us'])}   "
                f"machine noise baseline (same loop): p99/p50 = {w['p99_us'] / w['p50_us']:.1f}"
            )
        tm = e["tinympc"]
        if tm.get("status") == "ok":
            t = tm["tick"]
            unsolved = f"not converged in {tm['not_solved']}/{t['n']} ticks; " if "not_solved" in tm else ""
            lines.append(
                f"{h:>3} {'tinympc (tuned)':16} {f(t['p50_us'])} {f(t['p99_us'])} {f(t['max_us'])}   {unsolved}"
                f"{tm.get('note', '')}"
            )
            if tm.get("sweep"):
                sw = ", ".join(
                    f"{x['rho']:g}/{x['tol']:g}: {100 * x['converged_fraction']:.0f} % / {x['p99_us']:.0f} us"
                    for x in tm["sweep"]
                )
                lines.append(f"{'':>3} {'':16} rho/tol sweep (converged / p99): {sw}")
        else:
            lines.append(f"{h:>3} {'tinympc':16} unavailable: {tm.get('reason')}")
        qs = e.get("qp_solvers")
        if qs:
            o = qs["osqp"]
            lines.append(
                f"{h:>3} {'QP only: osqp':16} {f(o['tick']['p50_us'])} {f(o['tick']['p99_us'])} "
                f"{f(o['tick']['max_us'])}   the MPC's own QP on its {o['qp_ticks']} QP ticks x {result['replays']}, "
                f"iters p50 {o['iterations_p50']:.0f} p99 {o['iterations_p99']:.0f}, not solved {o['not_solved']}"
            )
            dq = qs["daqp"]
            if dq.get("status") == "ok":
                t = dq["tick"]
                lines.append(
                    f"{h:>3} {'QP only: daqp':16} {f(t['p50_us'])} {f(t['p99_us'])} {f(t['max_us'])}   same QPs; "
                    f"solved {100 * dq['solved_fraction']:.1f} %, iters p50 {dq['iterations_p50']:.0f} max "
                    f"{dq['iterations_max']}, cost - OSQP's min {dq['cost_minus_osqp_min']:.1e}, u0 vs OSQP max "
                    f"{dq['u0_vs_osqp_max_abs_scaled']:.1e}; OSQP p99 / DAQP p99 = {qs['osqp_p99_over_daqp_p99']:.2f}"
                )
            else:
                lines.append(f"{h:>3} {'QP only: daqp':16} unavailable: {dq.get('reason')}")
    lines.append(f"formulations at H_N = 20 ({result['replays']} replays each):")
    for form, r in result["formulations_at_H20"].items():
        t, o, b = r["tick"], r["osqp_ticks"], r["tick_best_of_replays"]
        lines.append(
            f"    {form:16} {f(t['p50_us'])} {f(t['p99_us'])} {f(t['max_us'])}   {f(b['p50_us']):>19} "
            f"{f(b['p99_us'])}   {f(o['p50_us']):>13} {f(o['p99_us'])}  {r['n_vars']} vars, {r['n_constraints']} "
            f"rows, iters/replay {r['iterations_per_replay']}, p99 {r['iterations_p99']:.0f}, max {r['iterations_max']}"
        )
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover - convenience
    ns = argparse.Namespace(solver_horizons="10,20,40", solver_rate=250.0, solver_repeat=3, solver_baselines="off")
    print(format_text(run(ns)), file=sys.stdout)
