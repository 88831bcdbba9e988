"""The loop benchmark's floor: a bare fixed-rate loop with the control loop's wait strategy that per tick only
reads one UDP datagram and sends one to an echo subprocess (optionally burning a fixed CPU time between), and
the figures both loops are judged by (jitter, misses, late wake-ups, rx->tx, CPU per tick).
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from vtol_companion.bench.machine import read_schedstat

_ECHO = (
    "import socket,sys\n"
    "s=socket.socket(socket.AF_INET,socket.SOCK_DGRAM);s.bind(('127.0.0.1',0))\n"
    "print(s.getsockname()[1],flush=True)\n"
    "while True:\n"
    "    d,a=s.recvfrom(2048)\n"
    "    if d==b'quit':break\n"
    "    s.sendto(d,a)\n"
)

# A wake-up later than this after its deadline is a late start (the spin itself ends within ~1 us of it).
LATE_WAKE_NS = 50_000


def pct(xs: list[int] | np.ndarray, q: float) -> float:
    a = np.asarray(xs, dtype=float)
    return float(np.percentile(a, q)) if a.size else float("nan")


def floor_loop(
    rate_hz: float,
    duration_s: float,
    spin_margin_ns: int,
    port: int,
    timer_slack_ns: int = 0,
    work_ns: int = 0,
    realtime_priority: int = 0,
) -> dict[str, Any]:
    """The bare loop: wait (sleep + spin), read one datagram (non-blocking), [work], send one.

    ``timer_slack_ns`` is applied to the thread while it runs, as the control loop does with its config's
    ``loop.timer_slack_ns`` (0 leaves it alone): the same wait strategy needs the same sleep overshoot.
    ``work_ns`` > 0 burns that much thread CPU time between the read and the send: the "floor + work" baseline,
    a loop that does nothing but take as long per tick as the control loop's median compute. Thread CPU time,
    not wall time, so a stall in the middle lengthens the tick exactly as it lengthens the real loop's."""
    from vtol_companion.runtime import realtime

    sched = realtime.apply(timer_slack_ns, realtime_priority)
    try:
        s0 = read_schedstat()
        out = _floor_loop(rate_hz, duration_s, spin_margin_ns, port, work_ns)
        s1 = read_schedstat()
    finally:
        realtime.restore(sched)
    out["run_queue_wait_ns"] = (s1[1] - s0[1]) if s0 is not None and s1 is not None else None
    out["wall_ns"] = round(duration_s * 1e9)
    return out


def _floor_loop(rate_hz: float, duration_s: float, spin_margin_ns: int, port: int, work_ns: int = 0) -> dict[str, Any]:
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
            if work_ns > 0:
                work_end = time.thread_time_ns() + work_ns
                while time.thread_time_ns() < work_end:
                    pass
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


def _wait_ms_per_s(parts: list[dict[str, Any]]) -> float | None:
    waits = [p.get("run_queue_wait_ns") for p in parts]
    if any(w is None for w in waits):
        return None
    return sum(waits) / 1e6 / (sum(p["wall_ns"] for p in parts) / 1e9)


def late_wake_fraction(jitter_ns: Sequence[int] | np.ndarray, skipped: int) -> float:
    """Fraction of ticks that started late: woken more than :data:`LATE_WAKE_NS` after the deadline, or skipped.

    Floor and loop both spin the last ``spin_margin`` up to the deadline, so nearly all their wake-ups land within
    a clock read of it and a jitter *percentile* is ~0 for the bare floor (a ratio to it means nothing). How
    *often* a tick starts late is what differs: the machine's stalls make the floor late now and then; a loop
    whose tick overruns its period, or which holds the CPU when it should sleep, is late more often."""
    j = np.asarray(jitter_ns, dtype=np.int64)
    ticks = int(j.size) + int(skipped)
    return (int(np.count_nonzero(j > LATE_WAKE_NS)) + int(skipped)) / ticks if ticks else float("nan")


def floor_figures(parts: list[dict[str, Any]]) -> dict[str, Any]:
    jitter = [abs(j) for p in parts for j in p["jitter"]]
    skipped = sum(p["skipped"] for p in parts)
    ticks = sum(p["ticks"] for p in parts) + skipped
    misses = sum(p["misses"] for p in parts)
    rxtx = [x for p in parts for x in p["rxtx"]]
    cpu = [x for p in parts for x in p["cpu"]]
    return {
        "ticks": ticks,
        "deadline_misses": misses,
        "miss_fraction": misses / ticks if ticks else float("nan"),
        "jitter_p50_us": pct(jitter, 50) / 1e3,
        "jitter_p99_us": pct(jitter, 99) / 1e3,
        "late_wake_fraction": late_wake_fraction(jitter, skipped),
        "rx_to_tx_p50_us": pct(rxtx, 50) / 1e3,
        "rx_to_tx_p99_us": pct(rxtx, 99) / 1e3,
        "cpu_per_tick_us": float(np.mean(cpu)) / 1e3 if cpu else float("nan"),
        # time the thread was runnable but waited for a CPU (the guest scheduler's share of its lateness)
        "run_queue_wait_ms_per_s": _wait_ms_per_s(parts),
    }


def echo_server():
    proc = subprocess.Popen([sys.executable, "-c", _ECHO], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    port = int(proc.stdout.readline())
    return proc, port


def stop_echo(proc: subprocess.Popen, port: int | None = None) -> None:
    if port is not None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"quit", ("127.0.0.1", port))
    try:
        proc.wait(timeout=2)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)
