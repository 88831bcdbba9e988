"""`vtol-log summary`: topics, rates, gaps, duration, controller modes and their durations, fallback reasons,
loop timing and recorder health of one flight log."""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from vtol_companion.logtools.flight import Flight, load_flight, percentiles
from vtol_companion.recorder import STATUS_TOPIC, LogReader
from vtol_companion.topics import TOPIC_COMMAND, TOPIC_LOOP, TOPIC_MODE, TOPIC_SOLVE


def _tick_period_s(flight: Flight) -> float | None:
    t = flight.t_s(TOPIC_COMMAND)
    if t.size < 2:
        return None
    return float(np.median(np.diff(t)))


def mode_section(flight: Flight) -> dict[str, Any]:
    """Mode switches with reasons (from /ctrl/mode) and time spent per mode (from the per-tick commands)."""
    events = []
    mode_t = flight.t_s(TOPIC_MODE)
    mode_tab = flight.table(TOPIC_MODE)
    for t, row in zip(mode_t.tolist(), mode_tab.rows, strict=True):
        events.append({"t_s": t, "mode": row.get("mode", ""), "previous": row.get("previous", ""),
                       "reason": row.get("reason", "")})
    durations: dict[str, float] = {}
    cmd = flight.table(TOPIC_COMMAND)
    period = _tick_period_s(flight)
    if len(cmd) and cmd.has("mode") and period:
        for mode, n in Counter(cmd.text("mode")).items():
            durations[mode] = n * period
        source = "per-tick commands"
    elif events:
        end_s = (flight.end_ns - flight.t0_ns) * 1e-9
        for i, ev in enumerate(events):
            stop = events[i + 1]["t_s"] if i + 1 < len(events) else end_s
            durations[ev["mode"]] = durations.get(ev["mode"], 0.0) + max(stop - ev["t_s"], 0.0)
        source = "mode switches"
    else:
        source = "none"
    reasons = Counter(r for r in cmd.text("reason") if r and r != "ok") if len(cmd) else Counter()
    switch_reasons = Counter(f"{e['previous']}->{e['mode']}: {e['reason']}" for e in events if e["previous"])
    return {
        "durations_s": dict(sorted(durations.items())),
        "durations_source": source,
        "switches": events,
        "switch_reasons": dict(switch_reasons.most_common()),
        "tick_reasons": dict(reasons.most_common()),
    }


def loop_section(flight: Flight) -> dict[str, Any] | None:
    loop = flight.table(TOPIC_LOOP)
    if not len(loop):
        return None
    misses = loop.number("deadline_miss")
    total = loop.number("deadline_misses_total")
    n_miss = int(np.nansum(misses)) if np.isfinite(misses).any() else None
    if np.isfinite(total).any():
        n_miss = int(np.nanmax(total))
    # over the periods that passed: the ticks logged plus those skipped after a stall (each also a miss), as
    # the run's own summary line counts them
    skipped = loop.number("skipped_ticks_total")
    periods = len(loop) + (int(np.nanmax(skipped)) if np.isfinite(skipped).any() else 0)
    us = 1e-3
    return {
        "ticks": len(loop),
        "period_us": percentiles(loop.number("period_ns") * us),
        "jitter_us": percentiles(np.abs(loop.number("jitter_ns")) * us),
        "compute_us": percentiles(loop.number("compute_ns") * us),
        "rx_to_tx_us": percentiles(loop.number("rx_to_tx_ns") * us),
        "deadline_misses": n_miss,
        "deadline_miss_pct": None if n_miss is None else 100.0 * n_miss / periods,
        "rx_frames_total": int(np.nanmax(loop.number("rx_frames_total")))
        if np.isfinite(loop.number("rx_frames_total")).any() else None,
    }


def solve_section(flight: Flight) -> dict[str, Any] | None:
    solve = flight.table(TOPIC_SOLVE)
    if not len(solve):
        return None
    controllers = solve.text("controller") if solve.has("controller") else ["?"] * len(solve)
    times = solve.number("solve_time_s")
    status = solve.text("status")
    out: dict[str, Any] = {}
    for ctrl in sorted(set(controllers)):
        idx = [i for i, c in enumerate(controllers) if c == ctrl]
        out[ctrl or "?"] = {
            "solves": len(idx),
            "status": dict(Counter(status[i] for i in idx).most_common()),
            "solve_time_us": percentiles(times[idx] * 1e6),
            "iterations": percentiles(solve.number("iterations")[idx]),
        }
    return out


def recorder_section(flight: Flight) -> dict[str, Any] | None:
    status = flight.table(STATUS_TOPIC)
    if not len(status):
        return None
    last = status.rows[-1]
    return {k: last.get(k) for k in ("enqueued", "written", "dropped", "high_water", "errors", "error", "final")}


def build_summary(log: LogReader) -> dict[str, Any]:
    base = log.summary()
    flight = load_flight(log)
    return {
        **base,
        "airframe": flight.airframe.name if flight.airframe else None,
        "modes": mode_section(flight),
        "loop": loop_section(flight),
        "solve": solve_section(flight),
        "recorder": recorder_section(flight),
    }


def _fmt(v: Any, digits: int = 1) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _stats_line(name: str, s: dict | None, unit: str) -> str:
    if not s or not s.get("n"):
        return f"  {name:<12} -"
    return (f"  {name:<12} p50 {_fmt(s['p50'])} {unit}  p99 {_fmt(s['p99'])} {unit}  max {_fmt(s['max'])} {unit}"
            f"  (n={s['n']})")


def format_summary(s: dict[str, Any]) -> str:
    lines = [f"file        {s['path']} ({s['size_bytes']} bytes, {s['library'] or 'unknown writer'})"]
    if s["truncated"]:
        lines.append(f"status      TRUNCATED (no footer: the writer did not finish; read by streaming up to the cut"
                     f"{': ' + s['truncation_reason'] if s['truncation_reason'] else ''})")
    else:
        lines.append("status      finished (footer and summary present)")
    lines.append(f"duration    {s['duration_s']:.3f} s, {s['message_count']} messages")
    if s.get("airframe"):
        lines.append(f"airframe    {s['airframe']}")
    lines.append(f"metadata    {', '.join(s['metadata']) or '-'}")
    if s["attachments"]:
        lines.append("attachments " + ", ".join(f"{k} ({v} B)" for k, v in s["attachments"].items()))
    lines.append("")
    lines.append(f"  {'topic':<36} {'count':>7} {'rate Hz':>8} {'max gap s':>10} {'gaps>3x':>7}  encoding")
    for name, t in s["topics"].items():
        lines.append(f"  {name:<36} {t['count']:>7} {t['rate_hz']:>8.1f} {t['max_gap_s']:>10.3f} "
                     f"{t['gaps_over_3x_median']:>7}  {t['encoding']}")
    modes = s["modes"]
    if modes["durations_s"]:
        lines.append("")
        lines.append("modes (" + modes["durations_source"] + "): " +
                     ", ".join(f"{m} {d:.3f} s" for m, d in modes["durations_s"].items()))
    for ev in modes["switches"]:
        arrow = f"{ev['previous']} -> {ev['mode']}" if ev["previous"] else f"start {ev['mode']}"
        lines.append(f"  t={ev['t_s']:8.3f} s  {arrow}  ({ev['reason']})")
    if modes["tick_reasons"]:
        lines.append("fallback reasons per tick: " +
                     ", ".join(f"{r} x{n}" for r, n in modes["tick_reasons"].items()))
    if s["loop"]:
        lp = s["loop"]
        lines.append("")
        miss = lp["deadline_misses"]
        miss_txt = "-" if miss is None else f"{miss} ({lp['deadline_miss_pct']:.2f} %)"
        lines.append(f"loop: {lp['ticks']} ticks, deadline misses {miss_txt}")
        lines.append(_stats_line("period", lp["period_us"], "us"))
        lines.append(_stats_line("jitter", lp["jitter_us"], "us"))
        lines.append(_stats_line("compute", lp["compute_us"], "us"))
        lines.append(_stats_line("rx->tx", lp["rx_to_tx_us"], "us"))
    if s["solve"]:
        lines.append("")
        for ctrl, sv in s["solve"].items():
            status = ", ".join(f"{k} x{v}" for k, v in sv["status"].items())
            lines.append(f"solve {ctrl}: {sv['solves']} solves ({status})")
            lines.append(_stats_line("solve time", sv["solve_time_us"], "us"))
    if s["recorder"]:
        r = s["recorder"]
        lines.append("")
        lines.append(f"recorder: enqueued {r['enqueued']}, written {r['written']}, dropped {r['dropped']}, "
                     f"queue high-water {r['high_water']}" + (f", error: {r['error']}" if r.get("error") else "")
                     + ("" if r.get("final") else " (no final status: the recorder did not close)"))
    return "\n".join(lines)
