"""Small measuring helpers the benchmarks share (not a benchmark itself: only ``bench_*`` modules are)."""

from __future__ import annotations

import os

import numpy as np


def stats_us(samples_ns: list[int]) -> dict[str, float]:
    """Median and p99 (us) and the count of a list of durations in ns."""
    a = np.asarray(samples_ns, dtype=float) / 1e3
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "n": int(a.size)}


def process_cpu_ns(pid: int | None) -> int | None:
    """utime + stime of a running process from /proc/PID/stat (ns); None without a pid, /proc or a stat line."""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()  # after "pid (comm)": state is field 3 of stat(5)
        ticks = int(fields[11]) + int(fields[12])  # fields 14 (utime) and 15 (stime) of stat(5)
    except (OSError, ValueError, IndexError):
        return None
    return ticks * 1_000_000_000 // os.sysconf("SC_CLK_TCK")


def tick_percentiles_us(ns: list[int] | np.ndarray) -> dict[str, float | None]:
    """p50, p99 and max (us) and the count of per-tick times in ns (None without samples)."""
    a = np.asarray(ns, dtype=float) / 1e3  # us
    if a.size == 0:
        return {"p50_us": None, "p99_us": None, "max_us": None, "n": 0}
    return {
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
        "n": int(a.size),
    }
