"""Loop benchmark: the real control loop against the SITL over loopback, beside this machine's floor.

The floor is a bare fixed-rate loop with the same wait strategy (sleep to ``spin_margin`` before the
deadline, then spin) that per tick only receives one UDP datagram and sends one (to an echo subprocess).
It is measured in the same run, half before and half after the loop, so that the load of a shared machine
affects both alike; every loop figure is reported with its ratio to the floor's.

Definitions (the same for both): jitter = wake-up time minus deadline (p99 of its absolute value);
deadline miss = the tick's datagram/command left after the next deadline, plus ticks skipped after a stall;
rx->tx latency = from the start of the tick's non-blocking read (which got the newest datagram/ATTITUDE)
to the send; CPU per tick = CPU time of the loop thread per tick (and of the whole process, recorder
thread included, for the loop).
"""

from __future__ import annotations

import argparse
import os
import resource
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

NAME = "loop"
DESCRIPTION = "control loop at 500 Hz against the SITL over UDP loopback, beside a bare sleep/send/receive floor"

_ECHO = (
    "import socket,sys\n"
    "s=socket.socket(socket.AF_INET,socket.SOCK_DGRAM);s.bind(('127.0.0.1',0))\n"
    "print(s.getsockname()[1],flush=True)\n"
    "while True:\n"
    "    d,a=s.recvfrom(2048)\n"
    "    if d==b'quit':break\n"
    "    s.sendto(d,a)\n"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--loop-duration", type=float, default=30.0, metavar="S", help="loop run length (default 30)")
    p.add_argument("--loop-rate", type=float, default=500.0, metavar="HZ", help="loop rate (default 500)")
    p.add_argument("--loop-controller", choices=("mpc", "lqr"), default="mpc", help="controller (default mpc)")


def _pct(xs: list[int] | np.ndarray, q: float) -> float:
    a = np.asarray(xs, dtype=float)
    return float(np.percentile(a, q)) if a.size else float("nan")


def floor_loop(rate_hz: float, duration_s: float, spin_margin_ns: int, port: int) -> dict[str, Any]:
    """The bare loop: wait (sleep + spin), read one datagram (non-blocking), send one."""
    period = round(1e9 / rate_hz)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    dest = ("127.0.0.1", port)
    payload = bytes(40)  # the size of a HIL_ACTUATOR_CONTROLS frame is 81 B; an ATTITUDE 40 B
    n = int(duration_s * rate_hz)
    jitter, rxtx, cpu = [], [], []
    misses = skipped = 0
    t_start = time.monotonic_ns() + period
    k = 0
    try:
        while k < n:
            deadline = t_start + k * period
            remaining = deadline - time.monotonic_ns()
            if remaining > spin_margin_ns:
                time.sleep((remaining - spin_margin_ns) / 1e9)
            wake = time.monotonic_ns()
            while wake < deadline:
                wake = time.monotonic_ns()
            c0 = time.thread_time_ns()
            late = (wake - deadline) // period
            if late >= 2:  # the same stall rule as the control loop
                skipped += int(late)
                misses += int(late)
                k += int(late)
                deadline = t_start + k * period
            got = False
            while True:
                try:
                    sock.recv(2048)
                    got = True
                except BlockingIOError:
                    break
            sock.sendto(payload, dest)
            sent = time.monotonic_ns()
            if got:
                rxtx.append(sent - wake)
            if sent > deadline + period:
                misses += 1
            jitter.append(wake - deadline)
            cpu.append(time.thread_time_ns() - c0)
            k += 1
    finally:
        sock.close()
    return {"ticks": len(jitter), "misses": misses, "skipped": skipped, "jitter": jitter, "rxtx": rxtx, "cpu": cpu}


def _floor_figures(parts: list[dict[str, Any]]) -> dict[str, Any]:
    jitter = [abs(j) for p in parts for j in p["jitter"]]
    ticks = sum(p["ticks"] for p in parts) + sum(p["skipped"] for p in parts)
    misses = sum(p["misses"] for p in parts)
    rxtx = [x for p in parts for x in p["rxtx"]]
    cpu = [x for p in parts for x in p["cpu"]]
    return {
        "ticks": ticks,
        "deadline_misses": misses,
        "miss_fraction": misses / ticks if ticks else float("nan"),
        "jitter_p50_us": _pct(jitter, 50) / 1e3,
        "jitter_p99_us": _pct(jitter, 99) / 1e3,
        "rx_to_tx_p50_us": _pct(rxtx, 50) / 1e3,
        "rx_to_tx_p99_us": _pct(rxtx, 99) / 1e3,
        "cpu_per_tick_us": float(np.mean(cpu)) / 1e3 if cpu else float("nan"),
    }


def _echo_server():
    proc = subprocess.Popen([sys.executable, "-c", _ECHO], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    port = int(proc.stdout.readline())
    return proc, port


def _stop(proc: subprocess.Popen, port: int | None = None) -> None:
    if port is not None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"quit", ("127.0.0.1", port))
    try:
        proc.wait(timeout=2)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)


def control_loop(rate_hz: float, duration_s: float, controller: str, log_dir: Path) -> dict[str, Any]:
    from vtol_companion.runtime.config import load_config
    from vtol_companion.runtime.demo import sitl_argv, sitl_subprocess
    from vtol_companion.runtime.session import open_session

    base = load_config()
    with sitl_subprocess(sitl_argv(seed=0)) as (port, _proc):
        cfg = replace(
            base,
            run=replace(base.run, controller=controller, duration_s=duration_s),
            loop=replace(base.loop, rate_hz=rate_hz),
            link=replace(base.link, connect=f"udpout:127.0.0.1:{port}"),
            recorder=replace(base.recorder, path=str(log_dir / "bench-loop.mcap")),
        )
        session = open_session(cfg)
        try:
            ru0 = resource.getrusage(resource.RUSAGE_SELF)
            result = session.run()
            ru1 = resource.getrusage(resource.RUSAGE_SELF)
            rec_stats = session.recorder.stats() if session.recorder is not None else {}
        finally:
            session.close()
    st = result.stats
    s = st.summary()
    ticks = st.ticks + st.skipped_ticks
    proc_cpu_s = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)
    return {
        "ticks": ticks,
        "motor_commands": st.motor_commands,
        "deadline_misses": st.deadline_misses,
        "miss_fraction": st.deadline_misses / ticks if ticks else float("nan"),
        "jitter_p50_us": s["jitter_abs_p50_us"],
        "jitter_p99_us": s["jitter_abs_p99_us"],
        "rx_to_tx_p50_us": s["rx_to_tx_p50_us"],
        "rx_to_tx_p99_us": s["rx_to_tx_p99_us"],
        "telemetry_age_p99_us": s["telemetry_age_p99_us"],
        "compute_p50_us": s["compute_p50_us"],
        "compute_p99_us": s["compute_p99_us"],
        "cpu_per_tick_us": float(np.mean(st.cpu_ns)) / 1e3 if st.cpu_ns else float("nan"),
        "process_cpu_per_tick_us": proc_cpu_s * 1e6 / max(st.ticks, 1),
        "recorder_queue_high_water": rec_stats.get("high_water", -1),
        "recorder_dropped": rec_stats.get("dropped", -1),
        "modes": s["modes"],
    }


RATIO_KEYS = ("miss_fraction", "jitter_p99_us", "rx_to_tx_p99_us", "cpu_per_tick_us")


def run(args: argparse.Namespace) -> dict[str, Any]:
    from vtol_companion.errors import ConfigError

    rate = float(args.loop_rate)
    dur = float(args.loop_duration)
    if not 10 <= rate <= 2000:  # the run config's loop.rate_hz range, checked before the floor loop uses it
        raise ConfigError(f"--loop-rate: must be in [10, 2000] Hz, got {args.loop_rate!r}")
    if not 0 < dur <= 3600:
        raise ConfigError(f"--loop-duration: must be in (0, 3600] s, got {args.loop_duration!r}")
    spin_margin_ns = 300_000
    load_before = os.getloadavg()
    echo, port = _echo_server()
    try:
        floor_a = floor_loop(rate, dur / 2, spin_margin_ns, port)
        with tempfile.TemporaryDirectory() as tmp:
            loop = control_loop(rate, dur, args.loop_controller, Path(tmp))
        floor_b = floor_loop(rate, dur / 2, spin_margin_ns, port)
    finally:
        _stop(echo, port)
    floor = _floor_figures([floor_a, floor_b])
    ratio = {}
    for k in RATIO_KEYS:
        f, v = floor[k], loop[k]
        ratio[k] = (v / f) if f and np.isfinite(f) and f > 0 else (1.0 if v == f else float("inf"))
    return {
        "rate_hz": rate,
        "duration_s": dur,
        "controller": args.loop_controller,
        "loadavg_before": list(load_before),
        "loadavg_after": list(os.getloadavg()),
        "floor": floor,
        "loop": loop,
        "ratio_to_floor": ratio,
        "targets": {
            "jitter_p99_and_misses_within_x_floor": 1.5,
            "quiet_miss_fraction": 0.001,
            "quiet_jitter_p99_us": 300.0,
            "rx_to_tx_p99_us": 1000.0,
        },
    }


def format_text(r: dict[str, Any]) -> str:
    f, lp, ra = r["floor"], r["loop"], r["ratio_to_floor"]
    rows = [
        ("deadline misses", f"{f['deadline_misses']} / {f['ticks']}", f"{lp['deadline_misses']} / {lp['ticks']}", ""),
        ("miss fraction %", f"{100 * f['miss_fraction']:.3f}", f"{100 * lp['miss_fraction']:.3f}", "miss_fraction"),
        ("jitter p50 us", f"{f['jitter_p50_us']:.1f}", f"{lp['jitter_p50_us']:.1f}", ""),
        ("jitter p99 us", f"{f['jitter_p99_us']:.1f}", f"{lp['jitter_p99_us']:.1f}", "jitter_p99_us"),
        ("rx->tx p50 us", f"{f['rx_to_tx_p50_us']:.1f}", f"{lp['rx_to_tx_p50_us']:.1f}", ""),
        ("rx->tx p99 us", f"{f['rx_to_tx_p99_us']:.1f}", f"{lp['rx_to_tx_p99_us']:.1f}", "rx_to_tx_p99_us"),
        (
            "CPU per tick us (loop thread)",
            f"{f['cpu_per_tick_us']:.1f}",
            f"{lp['cpu_per_tick_us']:.1f}",
            "cpu_per_tick_us",
        ),
        ("CPU per tick us (process)", "-", f"{lp['process_cpu_per_tick_us']:.1f}", ""),
        ("recorder queue high-water", "-", f"{lp['recorder_queue_high_water']}", ""),
        ("recorder drops", "-", f"{lp['recorder_dropped']}", ""),
        ("telemetry age p99 us", "-", f"{lp['telemetry_age_p99_us']:.1f}", ""),
    ]
    out = [
        f"loop at {r['rate_hz']:.0f} Hz for {r['duration_s']:.0f} s ({r['controller']}), load average "
        f"{r['loadavg_before'][0]:.2f} -> {r['loadavg_after'][0]:.2f}",
        f"{'figure':<32} {'floor':>14} {'loop':>14} {'loop/floor':>11}",
    ]
    for name, fv, lv, key in rows:
        rat = f"{ra[key]:.2f}" if key else ""
        out.append(f"{name:<32} {fv:>14} {lv:>14} {rat:>11}")
    return "\n".join(out)
