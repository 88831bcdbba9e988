"""Loop benchmark: the real control loop against the SITL over loopback, beside this machine's floor.

The floor is a bare fixed-rate loop with the loop's wait strategy (the run config's ``loop.spin_margin_s``
and ``loop.timer_slack_ns``) that per tick only receives one UDP datagram and sends one (to an echo
subprocess), measured in the same run, half before and half after the loop, so a shared machine's load hits
both alike; every loop figure is reported with its ratio to the floor's. The machine section
(:mod:`vtol_companion.bench.machine`) shows this machine's own stall floor. Jitter = wake-up minus deadline
(p99 of its absolute value); deadline miss = the tick's send after the next deadline, plus skipped ticks;
rx->tx = from the start of the tick's read to the send; CPU per tick of the loop thread, the controller
process and the recorder's writer process. ``--loop-repeat N`` repeats the whole sandwich and reports every
figure per run and as the median over the runs. docs/runtime.md describes the sections.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from vtol_companion.bench.floor import (
    LATE_WAKE_NS,
    echo_server,
    floor_figures,
    floor_loop,
    late_wake_fraction,
    stop_echo,
)
from vtol_companion.bench.loop_targets import TARGETS, budgets, is_number, median_over_runs, ratios, target_status
from vtol_companion.bench.machine import (
    STALL_THRESHOLD_NS,
    _f,
    machine_figures,
    machine_stalls,
    machine_text,
    read_schedstat,
)
from vtol_companion.bench.measure import process_cpu_ns

NAME = "loop"
DESCRIPTION = (
    "control loop at --loop-rate (default 500 Hz) against the SITL over UDP loopback, beside a bare "
    "sleep/send/receive floor"
)

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--loop-duration", type=float, default=30.0, metavar="S", help="loop run length (default 30)")
    p.add_argument("--loop-rate", type=float, default=500.0, metavar="HZ", help="loop rate (default 500)")
    p.add_argument("--loop-controller", choices=("mpc", "lqr"), default="mpc", help="controller (default mpc)")
    p.add_argument(
        "--loop-qp-solver",
        choices=("osqp", "daqp"),
        default=None,
        help="the MPC's QP solver for the loop run (default: the run config's [controller] qp_solver)",
    )
    p.add_argument(
        "--loop-estimator-kernel",
        choices=("auto", "c", "numpy"),
        default=None,
        help="what computes the estimate for the loop run (default: the run config's [controller] estimator_kernel)",
    )
    p.add_argument(
        "--loop-mpc-kernel",
        choices=("auto", "c", "numpy"),
        default=None,
        help="what computes the MPC's tick for the loop run (default: the run config's [controller] mpc_kernel)",
    )
    p.add_argument(
        "--loop-stall-duration",
        type=float,
        default=5.0,
        metavar="S",
        help="machine stall spin per run, half before and half after (default 5; 0 skips it)",
    )
    p.add_argument(
        "--loop-repeat",
        type=int,
        default=1,
        metavar="N",
        help="repeat the whole floor/loop/floor run N times and report the medians (default 1)",
    )
    p.add_argument(
        "--loop-spin-margin",
        type=float,
        default=None,
        metavar="S",
        help="the wait's spin before each deadline for the loop and the floor alike (default: the run config's"
        " loop.spin_margin_s)",
    )
    p.add_argument(
        "--loop-realtime-priority",
        type=int,
        default=0,
        metavar="N",
        help="SCHED_FIFO priority 1-99 for the loop thread and the floor alike (default 0: normal; docs/deploy.md)",
    )


def control_loop(
    rate_hz: float,
    duration_s: float,
    controller: str,
    log_dir: Path,
    realtime_priority: int = 0,
    spin_margin_s: float | None = None,
    qp_solver: str | None = None,
    estimator_kernel: str | None = None,
    mpc_kernel: str | None = None,
) -> dict[str, Any]:
    from vtol_companion.runtime.config import load_config
    from vtol_companion.runtime.demo import sitl_argv, sitl_subprocess
    from vtol_companion.runtime.session import open_session

    base = load_config()
    margin = base.loop.spin_margin_s if spin_margin_s is None else spin_margin_s
    with sitl_subprocess(sitl_argv(seed=0)) as (port, _proc):
        cfg = replace(
            base,
            run=replace(base.run, controller=controller, duration_s=duration_s),
            loop=replace(base.loop, rate_hz=rate_hz, realtime_priority=realtime_priority, spin_margin_s=margin),
            link=replace(base.link, connect=f"udpout:127.0.0.1:{port}"),
            recorder=replace(base.recorder, path=str(log_dir / "bench-loop.mcap")),
            handback=replace(base.handback, enabled=False),  # a throw-away SITL: no hand-back to time
        )
        # one field of this config's own each (an airframe's tuning still applies to the rest)
        given = {"qp_solver": qp_solver, "estimator_kernel": estimator_kernel, "mpc_kernel": mpc_kernel}
        for key, value in given.items():
            if value is not None:
                cfg = replace(
                    cfg,
                    controller=replace(cfg.controller, **{key: value}),
                    controller_given=tuple(sorted({*cfg.controller_given, key})),
                )
        # CPU is counted from the start of control (not connect and arm) to the end of the run (a disarm's few
        # ticks): per tick, the controller process (every thread) and the recorder's writer process
        marks: dict[str, Any] = {}

        def on_event(msg: str) -> None:
            if msg == "control started":
                marks["ru0"] = resource.getrusage(resource.RUSAGE_SELF)
                marks["w0"] = process_cpu_ns(writer_pid)
                marks["s0"], marks["t0"] = read_schedstat(), time.monotonic_ns()
                marks["thread0"] = time.thread_time_ns()  # the loop thread (on_event runs on it)

        session = open_session(cfg, on_event=on_event)
        recorder = session.recorder
        writer_pid = getattr(recorder, "writer_pid", None)  # the writer process (None: thread writer)
        try:
            result = session.run()  # runs the loop in this thread
            thread1 = time.thread_time_ns()
            s1, t1 = read_schedstat(), time.monotonic_ns()
            ru1 = resource.getrusage(resource.RUSAGE_SELF)
            w1 = process_cpu_ns(writer_pid)
        finally:
            session.close()
        ru0, w0, s0, t0 = marks["ru0"], marks["w0"], marks["s0"], marks["t0"]
        # after close: the final figures (a writer process reports its last counts when it finishes)
        rec_stats = recorder.stats() if recorder is not None else {}
    st = result.stats
    s = st.summary()
    ticks = st.ticks + st.skipped_ticks
    proc_cpu_s = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)
    writer_cpu_ns = (w1 - w0) if w0 is not None and w1 is not None else None
    wait_ms_per_s = (s1[1] - s0[1]) / 1e6 / ((t1 - t0) / 1e9) if s0 is not None and s1 is not None else None
    companion_us = (proc_cpu_s * 1e9 + (writer_cpu_ns or 0)) / 1e3 / max(st.ticks, 1)
    # The loop thread's CPU outside its ticks: the wait, mostly the spin of its last spin_margin before each
    # deadline (a fixed cost per tick, whatever the tick does; the floor spins the same way).
    tick_cpu_ns = float(np.sum(st.cpu_ns.values())) * st.ticks / max(len(st.cpu_ns), 1)
    wait_us = max(0.0, (thread1 - marks["thread0"]) - tick_cpu_ns) / 1e3 / max(st.ticks, 1)
    return {
        # the MPC's QP solver the session flew (its config, resolved on the airframe); None: the LQR, no QP
        "qp_solver": session.cfg.controller.qp_solver if controller == "mpc" else None,
        # which estimate ran: "c" (compiled), "numpy" ("off": no estimator)
        "estimator_kernel": getattr(session.core.controller, "estimator_kernel", "numpy"),
        # which computes the MPC's tick: "c" (compiled), "numpy" ("off": the LQR)
        "mpc_kernel": getattr(session.core.controller, "mpc_kernel", "numpy"),
        "ticks": ticks,
        "motor_commands": st.motor_commands,
        "deadline_misses": st.deadline_misses,
        "miss_fraction": st.miss_fraction(empty=float("nan")),
        "jitter_p50_us": s["jitter_abs_p50_us"],
        "jitter_p99_us": s["jitter_abs_p99_us"],
        "late_wake_fraction": late_wake_fraction(st.jitter_ns.values(), st.skipped_ticks),
        "rx_to_tx_p50_us": s["rx_to_tx_p50_us"],
        "rx_to_tx_p99_us": s["rx_to_tx_p99_us"],
        "telemetry_age_p99_us": s["telemetry_age_p99_us"],
        "compute_p50_us": s["compute_p50_us"],
        "compute_p99_us": s["compute_p99_us"],
        "cpu_per_tick_us": float(np.mean(st.cpu_ns)) / 1e3 if st.cpu_ns else float("nan"),
        "process_cpu_per_tick_us": proc_cpu_s * 1e6 / max(st.ticks, 1),
        # everything the companion spends per tick (controller process + writer process), and its share of a core
        "companion_cpu_per_tick_us": companion_us,
        "core_fraction": companion_us * 1e-6 * rate_hz,
        "wait_cpu_per_tick_us": wait_us,
        # the recorder's writer process, which RUSAGE_SELF does not see (None with writer = "thread": its thread
        # is in process_cpu_per_tick_us)
        "recorder_process_cpu_per_tick_us": None if writer_cpu_ns is None else writer_cpu_ns / 1e3 / max(st.ticks, 1),
        "run_queue_wait_ms_per_s": wait_ms_per_s,
        "realtime_priority": realtime_priority,
        "recorder_queue_high_water": rec_stats.get("high_water", -1),
        "recorder_dropped": rec_stats.get("dropped", -1),
        "modes": s["modes"],
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    from vtol_companion.errors import ConfigError

    rate = float(args.loop_rate)
    dur = float(args.loop_duration)
    stall = float(args.loop_stall_duration)
    repeat = args.loop_repeat
    if not 10 <= rate <= 2000:  # the run config's loop.rate_hz range, checked before the floor loop uses it
        raise ConfigError(f"--loop-rate: must be in [10, 2000] Hz, got {args.loop_rate!r}")
    if not 0 < dur <= 3600:
        raise ConfigError(f"--loop-duration: must be in (0, 3600] s, got {args.loop_duration!r}")
    if not 0 <= stall <= 600:
        raise ConfigError(f"--loop-stall-duration: must be in [0, 600] s, got {args.loop_stall_duration!r}")
    if not 1 <= repeat <= 100:
        raise ConfigError(f"--loop-repeat: must be in [1, 100], got {args.loop_repeat!r}")
    prio = args.loop_realtime_priority
    if not 0 <= prio <= 99:
        raise ConfigError(f"--loop-realtime-priority: must be in [0, 99], got {prio!r}")
    from vtol_companion.runtime.config import load_config

    # the floor waits as the loop does: the same spin margin and timer slack as the run config's loop
    loop_cfg = load_config().loop
    margin_s = loop_cfg.spin_margin_s if args.loop_spin_margin is None else float(args.loop_spin_margin)
    if not 0 <= margin_s < 1.0 / rate:
        raise ConfigError(f"--loop-spin-margin: must be in [0, 1/rate) s, got {margin_s!r}")
    spin_margin_ns = round(margin_s * 1e9)
    slack_ns = loop_cfg.timer_slack_ns
    period_ns = round(1e9 / rate)
    load_before = os.getloadavg()
    runs: list[dict[str, Any]] = []
    echo, port = echo_server()
    try:
        for _ in range(repeat):
            run_load0 = os.getloadavg()
            machine_a = machine_stalls(stall / 2) if stall > 0 else None
            floor_a = floor_loop(rate, dur / 2, spin_margin_ns, port, slack_ns, realtime_priority=prio)
            with tempfile.TemporaryDirectory() as tmp:
                loop = control_loop(
                    rate, dur, args.loop_controller, Path(tmp), realtime_priority=prio, spin_margin_s=margin_s,
                    qp_solver=args.loop_qp_solver, estimator_kernel=args.loop_estimator_kernel,
                    mpc_kernel=args.loop_mpc_kernel,
                )
            floor_b = floor_loop(rate, dur / 2, spin_margin_ns, port, slack_ns, realtime_priority=prio)
            # the loop's own median compute as busy work: how much of the loop's excess over the bare floor is
            # just the length of its tick on this machine (stalls catch a longer tick more often)
            work_ns = round(loop["compute_p50_us"] * 1e3) if is_number(loop["compute_p50_us"]) else 0
            floor_w = floor_loop(rate, dur / 2, spin_margin_ns, port, slack_ns, work_ns=work_ns, realtime_priority=prio)
            machine_b = machine_stalls(stall / 2) if stall > 0 else None
            floor = floor_figures([floor_a, floor_b])
            floor_work = {**floor_figures([floor_w]), "work_us": work_ns / 1e3}
            halves = [m for m in (machine_a, machine_b) if m is not None]
            runs.append(
                {
                    "loadavg_before": list(run_load0),
                    "loadavg_after": list(os.getloadavg()),
                    "machine": machine_figures(halves, period_ns) if halves else None,
                    "machine_before": machine_figures([machine_a], period_ns) if machine_a else None,
                    "machine_after": machine_figures([machine_b], period_ns) if machine_b else None,
                    "floor": floor,
                    "loop": loop,
                    "ratio_to_floor": ratios(floor, loop),
                    "floor_work": floor_work,
                    "ratio_to_floor_work": ratios(floor_work, loop),
                }
            )
    finally:
        stop_echo(echo, port)
    floor = median_over_runs([r["floor"] for r in runs])
    loop = median_over_runs([r["loop"] for r in runs])
    ratio = median_over_runs([r["ratio_to_floor"] for r in runs])
    machine = median_over_runs([r["machine"] for r in runs]) if stall > 0 else None
    floor_work = median_over_runs([r["floor_work"] for r in runs])
    ratio_work = median_over_runs([r["ratio_to_floor_work"] for r in runs])
    return {
        "rate_hz": rate,
        "duration_s": dur,
        "controller": args.loop_controller,
        "qp_solver": loop["qp_solver"],
        "estimator_kernel": loop["estimator_kernel"],
        "mpc_kernel": loop["mpc_kernel"],
        "loadavg_before": list(load_before),
        "loadavg_after": list(os.getloadavg()),
        "floor": floor,
        "loop": loop,
        "ratio_to_floor": ratio,
        "floor_work": floor_work,
        "ratio_to_floor_work": ratio_work,
        "targets": dict(TARGETS),
        "floor_spin_margin_us": spin_margin_ns / 1e3,
        "floor_timer_slack_ns": slack_ns,
        "realtime_priority": prio,
        "repeat": repeat,
        "stall_duration_s": stall,
        "stall_threshold_us": STALL_THRESHOLD_NS / 1e3,
        "machine": machine,
        "target_status": target_status(floor, loop, ratio, machine),
        "budget": budgets(loop, rate),
        "runs": runs,
    }


def format_text(r: dict[str, Any]) -> str:
    f, lp, ra = r["floor"], r["loop"], r["ratio_to_floor"]
    rows = [
        ("deadline misses", f"{f['deadline_misses']} / {f['ticks']}", f"{lp['deadline_misses']} / {lp['ticks']}", ""),
        ("miss fraction %", f"{100 * f['miss_fraction']:.3f}", f"{100 * lp['miss_fraction']:.3f}", "miss_fraction"),
        ("jitter p50 us", f"{f['jitter_p50_us']:.1f}", f"{lp['jitter_p50_us']:.1f}", ""),
        ("jitter p99 us", f"{f['jitter_p99_us']:.1f}", f"{lp['jitter_p99_us']:.1f}", ""),
        (
            f"late wake-ups % (> {LATE_WAKE_NS // 1000} us)",
            f"{100 * f['late_wake_fraction']:.2f}",
            f"{100 * lp['late_wake_fraction']:.2f}",
            "late_wake_fraction",
        ),
        ("rx->tx p50 us", f"{f['rx_to_tx_p50_us']:.1f}", f"{lp['rx_to_tx_p50_us']:.1f}", "rx_to_tx_p50_us"),
        ("rx->tx p99 us", f"{f['rx_to_tx_p99_us']:.1f}", f"{lp['rx_to_tx_p99_us']:.1f}", "rx_to_tx_p99_us"),
        (
            "CPU per tick us (loop thread)",
            f"{f['cpu_per_tick_us']:.1f}",
            f"{lp['cpu_per_tick_us']:.1f}",
            "cpu_per_tick_us",
        ),
        ("CPU per tick us (process)", "-", f"{lp['process_cpu_per_tick_us']:.1f}", ""),
        ("CPU per tick us (writer process)", "-", _f(lp.get("recorder_process_cpu_per_tick_us"), ".1f"), ""),
        ("compute p50 / p99 us", "-", f"{lp['compute_p50_us']:.0f} / {lp['compute_p99_us']:.0f}", ""),
        ("recorder queue high-water", "-", f"{lp['recorder_queue_high_water']}", ""),
        ("recorder drops", "-", f"{lp['recorder_dropped']}", ""),
        ("telemetry age p99 us", "-", f"{lp['telemetry_age_p99_us']:.1f}", ""),
        (
            "run-queue wait ms per s",
            _f(f.get("run_queue_wait_ms_per_s"), ".2f"),
            _f(lp.get("run_queue_wait_ms_per_s"), ".2f"),
            "",
        ),
    ]
    n = r.get("repeat", 1)
    out = [
        f"loop at {r['rate_hz']:.0f} Hz for {r['duration_s']:g} s ({r['controller']}"
        + (f", {r['qp_solver']}" if r.get("qp_solver") else "")  # None: the LQR
        + (f", {r['mpc_kernel']} MPC tick" if r.get("mpc_kernel") not in (None, "off") else "")
        + (f", {r['estimator_kernel']} estimator" if r.get("estimator_kernel") else "")
        + (f", SCHED_FIFO {r['realtime_priority']} for loop and floor" if r.get("realtime_priority") else "")
        + ")"
        + (f", {n} runs" if n > 1 else "")
        + f", spin margin {r.get('floor_spin_margin_us', float('nan')):.0f} us"
        + f", load average {r['loadavg_before'][0]:.2f} -> {r['loadavg_after'][0]:.2f}",
        f"{'figure' + (f' (median of {n} runs)' if n > 1 else ''):<32} {'floor':>14} {'loop':>14} {'loop/floor':>11}",
    ]
    for name, fv, lv, key in rows:
        rat = f"{ra[key]:.2f}" if key else ""
        out.append(f"{name:<32} {fv:>14} {lv:>14} {rat:>11}")
    if n > 1:
        out.append(
            "per run: load | miss % floor, loop | jitter p99 us floor, loop | rx->tx p99 us loop | lost % | "
            "stall miss bound % all gaps, hypervisor gaps"
        )
        for i, run_ in enumerate(r["runs"], 1):
            rf, rl, m = run_["floor"], run_["loop"], run_["machine"]
            out.append(
                f"  {i:>2}: {run_['loadavg_before'][0]:.2f} | {100 * rf['miss_fraction']:.2f}, "
                f"{100 * rl['miss_fraction']:.2f} | {rf['jitter_p99_us']:.0f}, {rl['jitter_p99_us']:.0f} | "
                f"{rl['rx_to_tx_p99_us']:.0f} | {_f(m and m['lost_fraction'], '.2f', 100)} | "
                f"{_f(m and m['stall_miss_bound_min'], '.3f', 100)}, "
                f"{_f(m and m['hypervisor'] and m['hypervisor']['stall_miss_bound_min'], '.3f', 100)}"
            )
    fw, rw = r.get("floor_work"), r.get("ratio_to_floor_work")
    if fw:
        out.append(
            f"floor + work (the loop's median compute, {fw['work_us']:.0f} us, burnt per tick): misses "
            f"{100 * fw['miss_fraction']:.3f} %, jitter p99 {fw['jitter_p99_us']:.0f} us, rx->tx p99 "
            f"{fw['rx_to_tx_p99_us']:.0f} us; loop / it: misses {rw['miss_fraction']:.2f} x, late wake-ups "
            f"{rw['late_wake_fraction']:.2f} x"
        )
    b = r.get("budget")
    if b and b["companion"]["max_rate_hz"]:
        c, w, t = b["companion"], b.get("companion_work") or {}, b["loop_thread"]
        out.append(
            f"budget: {c['cpu_per_tick_us']:.0f} us CPU per tick (controller + writer processes) = "
            f"{100 * c['core_fraction']:.1f} % of one core at {r['rate_hz']:.0f} Hz; at <= "
            f"{100 * b['core_fraction_limit']:.0f} % of one core this machine holds up to {c['max_rate_hz']:.0f} Hz"
        )
        if w.get("max_rate_hz"):
            out.append(
                f"  of it the wait's spin {b['wait_cpu_per_tick_us']:.0f} us per tick (loop.spin_margin_s); the ticks"
                f" alone {w['cpu_per_tick_us']:.0f} us: up to {w['max_rate_hz']:.0f} Hz at <= "
                f"{100 * b['core_fraction_limit']:.0f} % (the loop thread's ticks alone, {t['cpu_per_tick_us']:.0f} us:"
                f" {t['max_rate_hz']:.0f} Hz)"
            )
    if r.get("machine"):
        out += machine_text(r["machine"], r)
    ts = r.get("target_status")
    if ts:
        rel, miss = ts["late_wakes_and_misses_within_x_floor"], ts["quiet_miss_fraction"]
        jit, rxtx = ts["quiet_jitter_p99_us"], ts["rx_to_tx_p99_us"]
        cpu, core = ts["cpu_per_tick_within_x_floor"], ts["core_fraction_max"]
        out += [
            "targets" + (f" (on the medians of {n} runs)" if n > 1 else "") + ":",
            f"  late wake-ups and misses <= {rel['target']:g} x floor: {rel['value']['late_wake_fraction']:.2f} x, "
            f"{rel['value']['miss_fraction']:.2f} x -> {rel['verdict']}",
            f"  loop-thread CPU per tick <= {cpu['target']:g} x floor: {cpu['value']:.2f} x -> {cpu['verdict']}",
            f"  CPU (controller + writer) <= {100 * core['target']:g} % of one core: "
            f"{_f(core['value'], '.1f', 100)} % -> {core['verdict']}",
            f"  miss fraction < {100 * miss['target']:g} % (quiet): loop {100 * miss['value']:.3f} %, floor "
            f"{100 * miss['floor_value']:.3f} % -> {miss['verdict']}",
            f"  jitter p99 < {jit['target']:g} us (quiet): loop {jit['value']:.0f}, floor {jit['floor_value']:.0f}"
            f" -> {jit['verdict']}",
            f"  rx->tx p99 < {rxtx['target']:g} us: loop {rxtx['value']:.0f}, floor {rxtx['floor_value']:.0f}"
            f" -> {rxtx['verdict']}",
        ]
    return "\n".join(out)
