"""`vtol-log metrics`: for every reference step in a log, the step-response metrics of
:mod:`vtol_companion.metrics` (the same functions the evaluation uses, so the numbers agree), plus
constraint violations and solve-time statistics.

A *step* is a change of a rate reference (``/ctrl/reference`` ``roll|pitch|yaw_rate_radps``) or of an
attitude target (``roll|pitch|yaw_rad``, when set) by at least ``min_step``; it is held until the next
change of that reference, the end of the reference phase (a landing is not part of the last hold) or, for a
rate step, an attitude target on the same axis (the rates then follow the attitude loop, not the rate
reference, which the log keeps at its last value). The response is the matching ``/ctrl/state`` field on
the same ticks (joined on the tick instant).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from vtol_companion.errors import LogError
from vtol_companion.logtools.flight import AXES, RATE_FIELDS, REF_FIELDS, Flight, percentiles, require_controller_topics
from vtol_companion.metrics import find_steps, step_metrics
from vtol_companion.topics import TOPIC_COMMAND, TOPIC_REFERENCE, TOPIC_SOLVE, TOPIC_STATE

_ANGLE_FIELDS = {"roll": "roll_rad", "pitch": "pitch_rad", "yaw": "yaw_rad"}


def _joined(flight: Flight, state_field: str, ref_field: str, unless_set: str | None = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, response, reference) on the ticks that have both, in tick order; reference NaN when null, and
    where the reference field ``unless_set`` is set (an attitude target, for a rate reference)."""
    st, rf = flight.table(TOPIC_STATE), flight.table(TOPIC_REFERENCE)
    if not len(st) or not len(rf):
        return np.zeros(0), np.zeros(0), np.zeros(0)
    ref = rf.number(ref_field)
    if unless_set is not None and rf.has(unless_set):
        ref = np.where(np.isfinite(rf.number(unless_set)), np.nan, ref)
    ref_at = dict(zip(rf.publish_time_ns.tolist(), ref.tolist(), strict=True))
    if rf.has("phase"):  # only the reference phase (not a take-off's climb or the landing: runtime/phases.py)
        phases = rf.text("phase")
        ref_at = {pt: v for (pt, v), ph in zip(ref_at.items(), phases, strict=True) if ph in ("fly", "")}
    valid = st.number("valid") if st.has("valid") else np.ones(len(st))
    y = st.number(state_field)
    t, yy, rr = [], [], []
    for k, pt in enumerate(st.publish_time_ns.tolist()):
        if pt in ref_at and math.isfinite(y[k]) and valid[k] != 0:
            t.append((pt - flight.t0_ns) / 1e9)
            yy.append(y[k])
            rr.append(ref_at[pt])
    return np.asarray(t), np.asarray(yy), np.asarray(rr)


def _step_metrics(t: np.ndarray, y: np.ndarray, k: int, end: int, before: float, after: float,
                  kind: str, axis: str) -> dict[str, Any]:
    """Metrics of the step at sample k held through sample end-1, by vtol_companion.metrics.step_metrics."""
    t_step, t_end = float(t[k]), float(t[end - 1])
    res = step_metrics(t, y, after, t_step, r_initial=before, t_end_s=t_end)
    return {
        "axis": axis,
        "kind": kind,
        "t_step_s": t_step,
        "from": before,
        "to": after,
        "hold_s": t_end - t_step,
        "samples": int(end - k),
        **res.to_dict(),
    }


def step_results(flight: Flight, min_step: float = 0.05) -> list[dict[str, Any]]:
    results: list[dict[str, Any]] = []
    for axis in AXES:
        for kind, state_field, ref_field, unless in (
            ("rate", RATE_FIELDS[axis], REF_FIELDS[axis], _ANGLE_FIELDS[axis]),
            ("attitude", _ANGLE_FIELDS[axis], _ANGLE_FIELDS[axis], None),
        ):
            t, y, r = _joined(flight, state_field, ref_field, unless)
            if t.size < 3:
                continue
            for k, end, before, after in find_steps(t, r, min_step):
                results.append(_step_metrics(t, y, k, end, before, after, kind, axis))
    results.sort(key=lambda s: (s["t_step_s"], s["axis"]))
    return results


def constraint_section(flight: Flight) -> dict[str, Any]:
    st = flight.table(TOPIC_STATE)
    lim = flight.attitude_max_rad
    out: dict[str, Any] = {"attitude_max_deg": math.degrees(lim), "airframe_source": flight.airframe_note}
    if len(st):
        valid = st.number("valid") if st.has("valid") else np.ones(len(st))
        for axis in ("roll", "pitch"):
            a = st.number(f"{axis}_rad")
            a = a[np.isfinite(a) & (valid != 0)]
            over = np.abs(a) > lim
            out[f"{axis}_violation_ticks"] = int(over.sum())
            out[f"{axis}_max_abs_deg"] = float(np.degrees(np.max(np.abs(a)))) if a.size else None
            out[f"{axis}_max_excess_deg"] = float(np.degrees(np.max(np.abs(a[over]) - lim))) if over.any() else 0.0
    cmd = flight.table(TOPIC_COMMAND)
    if len(cmd):
        c = cmd.vector("motor_cmd_norm")
        finite = np.isfinite(c)
        out["motor_cmd_out_of_range"] = int(np.sum(finite & ((c < 0.0) | (c > 1.0))))
        out["motor_cmd_nonfinite"] = int(np.sum(~finite))
        out["motor_saturated_ticks"] = int(np.sum(np.any(finite & ((c <= 0.0) | (c >= 1.0)), axis=1)))
        out["guard_clamped_ticks"] = int(np.nansum(cmd.number("clamped"))) if cmd.has("clamped") else None
    return out


def mpc_stats(flight: Flight) -> dict[str, Any] | None:
    """The MPC's own outcome every tick it ran (from /ctrl/command, also while the LQR flew)."""
    cmd = flight.table(TOPIC_COMMAND)
    if not len(cmd) or not cmd.has("mpc_status"):
        return None
    idx = [i for i, r in enumerate(cmd.rows) if "mpc_status" in r]
    status = [cmd.rows[i]["mpc_status"] for i in idx]
    iters = cmd.number("mpc_iterations")[idx]
    times_us = cmd.number("mpc_solve_time_s")[idx] * 1e6
    osqp = iters > 0  # the rest took the exact unconstrained shortcut (no QP solve)
    return {
        "ticks": len(idx),
        "osqp_solves": int(osqp.sum()),
        "shortcut_solves": int((~osqp).sum()),
        "not_solved": int(sum(1 for x in status if x != "solved")),
        "statuses": {x: status.count(x) for x in sorted(set(status))},
        "osqp_solve_time_us": percentiles(times_us[osqp]),
        "osqp_iterations": percentiles(iters[osqp]),
    }


def solve_stats(flight: Flight) -> dict[str, Any]:
    solve = flight.table(TOPIC_SOLVE)
    if not len(solve):
        return {}
    ctrls = solve.text("controller") if solve.has("controller") else ["?"] * len(solve)
    status = solve.text("status")
    times_us = solve.number("solve_time_s") * 1e6
    out: dict[str, Any] = {}
    for ctrl in sorted(set(ctrls)):
        idx = np.array([i for i, c in enumerate(ctrls) if c == ctrl])
        sts = [status[i] for i in idx]
        out[ctrl] = {
            "solves": int(idx.size),
            "not_ok": int(sum(1 for s in sts if s not in ("solved", "ok"))),
            "statuses": {s: sts.count(s) for s in sorted(set(sts))},
            "solve_time_us": percentiles(times_us[idx]),
        }
    return out


def flight_metrics(flight: Flight, min_step: float = 0.05) -> dict[str, Any]:
    require_controller_topics(flight, "metrics")
    if not math.isfinite(min_step) or min_step <= 0:
        raise LogError(f"--min-step {min_step}: must be a positive number")
    return {
        "file": str(flight.log.path),
        "truncated": flight.log.truncated,
        "steps": step_results(flight, min_step),
        "constraints": constraint_section(flight),
        "solve": solve_stats(flight),
        "mpc": mpc_stats(flight),
    }


def _f(v: Any, scale: float = 1.0, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v * scale:.{digits}f}"


def _step_lines(steps: list[dict[str, Any]]) -> list[str]:
    lines = [f"  {'t [s]':>7} {'axis':<6} {'kind':<8} {'from':>6} {'to':>6} {'hold':>6} {'ts2% [s]':>9} "
             f"{'ts5% [s]':>9} {'rise [s]':>9} {'overshoot':>9} {'ss err':>9}"]
    for s in steps:
        lines.append(f"  {s['t_step_s']:7.3f} {s['axis']:<6} {s['kind']:<8} {s['from']:6.2f} {s['to']:6.2f} "
                     f"{s['hold_s']:6.2f} {_f(s.get('settling_time_s')):>9} "
                     f"{_f(s.get('settling_time_5pct_s')):>9} {_f(s.get('rise_time_s')):>9} "
                     f"{_f(s.get('overshoot'), 100, 1) + ' %':>9} {_f(s.get('steady_state_error'), 1, 4):>9}")
    return lines


def format_metrics(r: dict[str, Any]) -> str:
    lines = [f"{r['file']}" + ("  (TRUNCATED: metrics up to the cut)" if r["truncated"] else "")]
    if r["steps"]:
        lines += _step_lines(r["steps"])
        lines.append("  (settling: 2 % / 5 % band of the step, '-' = not settled within the hold; overshoot in % of"
                     " the step; ss err: mean error over the last 20 % of the hold, signed)")
    else:
        lines.append("  no reference steps in the log")
    if r.get("true_rate_steps"):
        lines.append("")
        lines.append("on the TRUE body rates (HIL_STATE_QUATERNION, the simulator's ground truth):")
        lines += _step_lines(r["true_rate_steps"])
    h = r.get("hover") or {}
    if h.get("hover_ticks"):
        std = h.get("hover_true_rate_std_radps")
        line = (f"hover ({h['hover_ticks']} ticks): rotor at a limit in {_f(h.get('hover_at_limit_fraction'), 100, 1)}"
                f" %, motor command std {_f(h.get('hover_cmd_std'))}")
        if std:
            line += f", true rate std roll/pitch/yaw {std['roll']:.3f}/{std['pitch']:.3f}/{std['yaw']:.3f} rad/s"
        lines.append(line)
    se = r.get("sensor_error")
    if se:
        lines.append(
            f"ATTITUDE rates against the truth (best lag {se['lag_ms']:.0f} ms): error std roll/pitch/yaw "
            + "/".join(f"{se[a]['std_radps']:.3f}" for a in ("roll", "pitch", "yaw"))
            + " rad/s, of it below ~8 Hz (60 ms mean) "
            + "/".join(f"{se[a]['lowpass_std_radps']:.3f}" for a in ("roll", "pitch", "yaw"))
            + " rad/s: the true rate wanders by about that much under any rate loop"
        )
    c = r["constraints"]
    lines.append("")
    lines.append(f"constraints (|roll|, |pitch| <= {c['attitude_max_deg']:.0f} deg; {c['airframe_source']}):")
    for axis in ("roll", "pitch"):
        if f"{axis}_violation_ticks" in c:
            lines.append(f"  {axis:<5} max |angle| {_f(c[f'{axis}_max_abs_deg'], 1, 1)} deg, "
                         f"{c[f'{axis}_violation_ticks']} ticks beyond the limit "
                         f"(max excess {_f(c[f'{axis}_max_excess_deg'], 1, 2)} deg)")
    if "motor_cmd_out_of_range" in c:
        lines.append(f"  motor commands: {c['motor_cmd_out_of_range']} out of [0, 1], {c['motor_cmd_nonfinite']} "
                     f"non-finite, {c['motor_saturated_ticks']} ticks with a rotor at a limit, guard clamped "
                     f"{c['guard_clamped_ticks']} ticks")
    mpc = r.get("mpc")
    if mpc:
        t = mpc["osqp_solve_time_us"]
        lines.append("")
        lines.append(f"MPC (its own outcome, every tick it ran): {mpc['ticks']} ticks, {mpc['osqp_solves']} OSQP "
                     f"solves, {mpc['shortcut_solves']} unconstrained shortcuts, {mpc['not_solved']} not solved "
                     f"({', '.join(f'{k} x{v}' for k, v in mpc['statuses'].items())})")
        lines.append(f"  OSQP solve time p50 {_f(t['p50'], 1, 1)} us, p99 {_f(t['p99'], 1, 1)} us, "
                     f"max {_f(t['max'], 1, 1)} us")
    if r["solve"]:
        lines.append("")
        lines.append("/ctrl/solve (the solve of the controller that flew; 'controller' names the configured primary):")
        for ctrl, s in r["solve"].items():
            t = s["solve_time_us"]
            lines.append(f"solve {ctrl}: {s['solves']} solves, {s['not_ok']} not solved "
                         f"({', '.join(f'{k} x{v}' for k, v in s['statuses'].items())}); solve time p50 "
                         f"{_f(t['p50'], 1, 1)} us, p99 {_f(t['p99'], 1, 1)} us, max {_f(t['max'], 1, 1)} us")
    return "\n".join(lines)
