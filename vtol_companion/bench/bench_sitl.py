"""SITL benchmark: lockstep speed over UDP at 1 kHz physics, beside the bare in-process physics.

Lockstep: ``vtol-sitl --lockstep --initial hover`` as a subprocess on loopback, default telemetry streams
(ATTITUDE and ATTITUDE_QUATERNION at 250 Hz, LOCAL_POSITION_NED and ACTUATOR_OUTPUT_STATUS at 50 Hz), and
a client that answers every ATTITUDE with one HIL_ACTUATOR_CONTROLS. Each answer advances simulated time
by one lockstep period, so speed = simulated time / wall time (and, robust to stalls of a shared machine,
the speed a median round trip implies). A round trip is measured from sending a command to receiving the
ATTITUDE it produced.

Baseline: the same plant in-process (``Plant.advance`` for one lockstep period per call) with the kernel the
SITL integrates with (``--sitl-physics-kernel``, default auto: the compiled RK4 where this machine builds it,
``sitl_plant.ckernel``), and with the generated Python beside it; half of each measured before and half after
the UDP runs so that a shared machine's load affects all alike.

The UDP run is made twice, in the same run: with both sides' lockstep waits as shipped (a short spin before
sleeping, ``vtol-sitl --lockstep-spin``, the probe alike: ``sitl_plant.waiting``) and, as the baseline, with
both sides sleeping in every wait (``--lockstep-spin 0``). On a virtual machine a sleeping CPU halts and wakes
slowly, so the second costs two wake-ups per round trip.

The SITL process's CPU time per simulated second is reported too: on a loaded machine the wall-clock
speed also counts the time the two processes wait for a CPU, the CPU figure does not. It is the CPU of the
physics and the face in the sleeping run; in the spinning run it includes the spin.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

import numpy as np

from vtol_companion.bench.measure import process_cpu_ns, stats_us

NAME = "sitl"
DESCRIPTION = "SITL lockstep over UDP at 1 kHz physics, client answering every ATTITUDE, beside in-process physics"
TARGET_SPEED_X = 30.0  # wall-clock speed over UDP; the speed at the median round trip is the load-robust one
SPIN_S = 0.0003  # vtol-sitl's --lockstep-spin default


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sitl-seconds", type=float, default=20.0, metavar="S", help="simulated seconds per run (20)")
    p.add_argument("--sitl-physics-rate", type=float, default=1000.0, metavar="HZ", help="physics rate (1000)")
    p.add_argument("--sitl-period", type=float, default=0.004, metavar="S", help="lockstep period (0.004)")
    p.add_argument("--sitl-airframe", default="f450", help="airframe (f450)")
    p.add_argument(
        "--sitl-spin", type=float, default=SPIN_S, metavar="S",
        help=f"both sides' lockstep spin before sleeping in the first UDP run ({SPIN_S}; the second run: 0)",
    )  # fmt: skip
    p.add_argument(
        "--sitl-physics-kernel", choices=("auto", "c", "python"), default="auto",
        help="the SITL's RK4 implementation (vtol-sitl --physics-kernel; auto)",
    )  # fmt: skip


def _inprocess(
    airframe, physics_rate_hz: float, period_ns: int, ticks: int, kernel: str
) -> tuple[list[int], float, str]:
    from sitl_plant.ckernel import kernel_factory
    from sitl_plant.dynamics import Plant, PlantConfig

    plant = Plant(airframe, PlantConfig(physics_rate_hz=physics_rate_hz), kernel_factory(kernel))
    plant.reset_hover()
    cmd = plant.hover_command().tolist()
    times = []
    t_start = time.perf_counter_ns()
    for _ in range(ticks):
        t0 = time.perf_counter_ns()
        plant.advance(cmd, period_ns)
        times.append(time.perf_counter_ns() - t0)
    return times, (time.perf_counter_ns() - t_start) / 1e9, plant.kernel_name


def _lockstep_udp(args: argparse.Namespace, airframe, period_ns: int, ticks: int, spin_s: float) -> dict[str, Any]:
    from sitl_plant.probe import ProbeClient
    from vtol_companion.errors import VtolError
    from vtol_companion.runtime.demo import sitl_subprocess

    argv = [
        sys.executable, "-m", "sitl_plant", "--listen", "udpin:127.0.0.1:0", "--lockstep", "--quiet",
        "--lockstep-period", repr(period_ns / 1e9), "--physics-rate", repr(args.sitl_physics_rate),
        "--initial", "hover", "--airframe", args.sitl_airframe, "--command-timeout", "10",
        "--lockstep-spin", repr(spin_s), "--physics-kernel", args.sitl_physics_kernel,
    ]  # fmt: skip
    with sitl_subprocess(argv) as (port, proc):
        client = ProbeClient("127.0.0.1", port, timeout_s=5.0, spin_s=spin_s)
        try:
            client.heartbeat()
            client.arm()
            if client.wait_for("COMMAND_ACK") is None:
                raise VtolError("bench sitl: no COMMAND_ACK for arming")
            c_hover = [airframe.hover_omega_radps / airframe.omega_max_radps] * airframe.n_rotors
            period_ms = period_ns / 1e6

            def round_trip(k: int) -> int:
                t0 = time.perf_counter_ns()
                client.hil_controls(c_hover)
                want_ms = int(k * period_ms)
                while True:
                    att = client.wait_for("ATTITUDE")
                    if att is None:
                        raise VtolError(f"bench sitl: no ATTITUDE for tick {k}")
                    if att.time_boot_ms >= want_ms:
                        return time.perf_counter_ns() - t0

            warm = 50
            for k in range(1, warm + 1):
                round_trip(k)
            cpu0, ccpu0 = process_cpu_ns(proc.pid), time.process_time()
            t_start = time.perf_counter_ns()
            rtts = [round_trip(k) for k in range(warm + 1, warm + 1 + ticks)]
            wall_s = (time.perf_counter_ns() - t_start) / 1e9
            cpu1, ccpu1 = process_cpu_ns(proc.pid), time.process_time()
            sim_s = ticks * period_ns / 1e9
            sitl_cpu = None if cpu0 is None or cpu1 is None else (cpu1 - cpu0) / 1e9
            return {
                "spin_s": spin_s,
                "speed_x": sim_s / wall_s,
                "speed_at_median_x": period_ns / float(np.median(rtts)),
                "wall_s": wall_s,
                "round_trip": stats_us(rtts),
                "sitl_cpu_s": sitl_cpu,
                "sitl_cpu_speed_x": (sim_s / sitl_cpu) if sitl_cpu else None,
                "client_cpu_s": ccpu1 - ccpu0,
            }
        finally:
            client.close()


def run(args: argparse.Namespace) -> dict[str, Any]:
    from vtol_companion.airframe import load_airframe
    from vtol_companion.errors import ConfigError

    if not args.sitl_seconds > 0 or not args.sitl_period > 0 or not args.sitl_physics_rate > 0:
        raise ConfigError("--sitl-seconds, --sitl-period and --sitl-physics-rate must be positive")
    if not 0 <= args.sitl_spin <= 0.01:
        raise ConfigError(f"--sitl-spin must be within 0 .. 0.01 s, got {args.sitl_spin!r}")
    airframe = load_airframe(args.sitl_airframe)
    period_ns = round(args.sitl_period * 1e9)
    ticks = max(10, round(args.sitl_seconds * 1e9 / period_ns))
    half = ticks // 2
    base_a, wall_a, kernel = _inprocess(airframe, args.sitl_physics_rate, period_ns, half, args.sitl_physics_kernel)
    py_a, py_wall_a, _ = _inprocess(airframe, args.sitl_physics_rate, period_ns, half, "python")
    udp = _lockstep_udp(args, airframe, period_ns, ticks, args.sitl_spin)
    udp_sleeping = _lockstep_udp(args, airframe, period_ns, ticks, 0.0)
    py_b, py_wall_b, _ = _inprocess(airframe, args.sitl_physics_rate, period_ns, ticks - half, "python")
    base_b, wall_b, _ = _inprocess(airframe, args.sitl_physics_rate, period_ns, ticks - half, args.sitl_physics_kernel)
    base_sim_s = ticks * period_ns / 1e9

    def inprocess(times: list[int], wall_s: float) -> dict[str, Any]:
        return {
            "speed_x": base_sim_s / wall_s,
            "speed_at_median_x": period_ns / float(np.median(times)),
            "tick": stats_us(times),
        }

    inproc = inprocess(base_a + base_b, wall_a + wall_b)
    inproc_python = inprocess(py_a + py_b, py_wall_a + py_wall_b)
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "physics_rate_hz": args.sitl_physics_rate,
        "lockstep_period_s": period_ns / 1e9,
        "simulated_s": base_sim_s,
        "airframe": airframe.name,
        "physics_kernel": kernel,  # what the in-process plant got from the SITL's choice ('c' or 'python')
        "lockstep_udp": udp,
        "baseline_lockstep_udp_sleeping": udp_sleeping,
        "baseline_inprocess_physics": inproc,
        "baseline_inprocess_physics_python": inproc_python,
        "udp_overhead_per_tick_us": udp["round_trip"]["median_us"] - inproc["tick"]["median_us"],
        "target_speed_x": TARGET_SPEED_X,
        "meets_target": udp["speed_x"] >= TARGET_SPEED_X,
        "meets_target_at_median": udp["speed_at_median_x"] >= TARGET_SPEED_X,
        "load_average_1m": None if load is None else load[0],
    }


def format_text(r: dict[str, Any]) -> str:
    u, b = r["lockstep_udp"], r["baseline_inprocess_physics"]
    z, bp = r.get("baseline_lockstep_udp_sleeping"), r.get("baseline_inprocess_physics_python")
    load = "n/a" if r["load_average_1m"] is None else f"{r['load_average_1m']:.2f}"

    def cpu(run: dict[str, Any]) -> str:
        return "n/a" if run["sitl_cpu_speed_x"] is None else f"{run['sitl_cpu_speed_x']:.1f}x"

    def row(name: str, run: dict[str, Any], tick_key: str) -> str:
        tick = run[tick_key]
        return (
            f"  {name:40} {run['speed_x']:>7.1f}x {run['speed_at_median_x']:>9.1f}x {tick['median_us']:>10.0f}us"
            f" {tick['p99_us']:>8.0f}us"
        )

    rows = (  # (label, run or None when not measured, its per-tick figure)
        (f"lockstep over UDP, spin {u.get('spin_s', 0) * 1e3:g} ms", u, "round_trip"),
        ("baseline: UDP, both sides sleep", z, "round_trip"),
        (f"baseline: in-process physics ({r.get('physics_kernel', '?')})", b, "tick"),
        ("baseline: in-process, generated Python", bp, "tick"),
    )
    lines = [
        f"SITL {r['airframe']}, physics {r['physics_rate_hz']:g} Hz, lockstep period"
        f" {r['lockstep_period_s'] * 1e3:g} ms, {r['simulated_s']:g} s simulated (load average {load})",
        f"  {'':40} {'speed':>8} {'at median':>10} {'tick median':>12} {'tick p99':>10}",
        *(row(label, run, key) for label, run, key in rows if run is not None),
    ]
    lines += [
        f"  SITL CPU per simulated second -> {cpu(u)} real time with the spin (spin included)"
        + ("" if z is None else f", {cpu(z)} sleeping")
        + f"; client CPU {u['client_cpu_s']:.2f} s"
        + ("" if z is None else f" ({z['client_cpu_s']:.2f} s sleeping)"),
        f"  target >= {r['target_speed_x']:g}x real time over UDP: {'met' if r['meets_target'] else 'NOT met'}"
        f" (at the median round trip: {'met' if r.get('meets_target_at_median') else 'NOT met'})",
    ]
    return "\n".join(lines)
