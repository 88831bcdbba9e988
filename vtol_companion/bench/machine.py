"""The machine section of the loop benchmark: this machine's own stall floor, below which no guest code can go.

A pure spin loop on the monotonic clock (no syscalls besides the clock, garbage collector off) records every
gap between consecutive clock reads longer than ``STALL_THRESHOLD_NS``. Such a gap is time the thread did not
run. Beside it the thread's on-CPU and run-queue-wait time (``/proc/thread-self/schedstat``) and the machine's
steal time (``/proc/stat``) are read before and after: a gap that the guest scheduler caused shows up as
run-queue wait (or steal, if the hypervisor reports it); a gap that shows up in neither is the hypervisor
descheduling the vCPU unseen. See :func:`gap_statistics` for the figures and the miss bound they imply.
"""

from __future__ import annotations

import gc
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

# A gap between two clock reads of the spin loop longer than this is time the thread did not run: one
# iteration of the loop takes ~0.1-0.3 us, so 20 us is far above its own cost and far below a loop period.
STALL_THRESHOLD_NS = 20_000
_SCHEDSTAT_PATHS = ("/proc/thread-self/schedstat", "/proc/self/schedstat")


def spin_gaps(
    duration_ns: int,
    threshold_ns: int = STALL_THRESHOLD_NS,
    clock: Callable[[], int] = time.monotonic_ns,
    wait_probe: Callable[[], int] | None = None,
) -> tuple[list[int], int, list[int] | None]:
    """Spin on ``clock`` for ``duration_ns``; return (every gap > ``threshold_ns`` between reads, wall ns spun,
    the run-queue wait each gap added or None).

    ``wait_probe`` returns the thread's cumulative run-queue wait (ns). It is read after each gap, so the
    increase since the last read is the wait of this gap (and of the sub-threshold ones since): the thread
    can only wait in the run queue while it is not running, i.e. inside a gap. The probe's own time (~1 us)
    is not counted as a gap. The collector is off during the spin so its pauses are not counted either."""
    gaps: list[int] = []
    waits: list[int] | None = None if wait_probe is None else []
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        last_wait = wait_probe() if wait_probe is not None else 0
        t0 = prev = clock()
        end = t0 + duration_ns
        while prev < end:
            now = clock()
            if now - prev > threshold_ns:
                gaps.append(now - prev)
                if wait_probe is not None and waits is not None:
                    w = wait_probe()
                    waits.append(w - last_wait)
                    last_wait = w
                    now = clock()
            prev = now
    finally:
        if gc_was_enabled:
            gc.enable()
    return gaps, prev - t0, waits


def read_schedstat(paths: Sequence[str] = _SCHEDSTAT_PATHS) -> tuple[int, int] | None:
    """(on-CPU ns, run-queue wait ns) of the calling thread from the first readable schedstat file, else None."""
    for path in paths:
        try:
            fields = Path(path).read_text().split()
            return int(fields[0]), int(fields[1])
        except (OSError, ValueError, IndexError):
            continue
    return None


def read_steal_ns(path: str = "/proc/stat") -> int | None:
    """Steal time of all CPUs together in ns (the ``cpu`` line's 8th value, in clock ticks), else None."""
    try:
        for line in Path(path).read_text().splitlines():
            fields = line.split()
            if fields and fields[0] == "cpu":
                return int(fields[8]) * 1_000_000_000 // os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        pass
    return None


def _open_wait_probe(path: str = "/proc/thread-self/schedstat") -> tuple[int, Callable[[], int]] | None:
    """(fd, probe) reading the calling thread's run-queue wait ns with one pread, or None if unavailable."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None

    def probe() -> int:
        return int(os.pread(fd, 128, 0).split()[1])

    try:
        probe()
    except (OSError, ValueError, IndexError):
        os.close(fd)
        return None
    return fd, probe


def machine_stalls(duration_s: float, threshold_ns: int = STALL_THRESHOLD_NS) -> dict[str, Any]:
    """One spin of ``duration_s`` with the scheduler counters read around it (raw part; see _machine_figures)."""
    opened = _open_wait_probe()
    sched0, steal0 = read_schedstat(), read_steal_ns()
    try:
        gaps, wall_ns, waits = spin_gaps(round(duration_s * 1e9), threshold_ns, wait_probe=opened and opened[1])
    finally:
        if opened is not None:
            os.close(opened[0])
    sched1, steal1 = read_schedstat(), read_steal_ns()
    both = sched0 is not None and sched1 is not None
    return {
        "gaps_ns": gaps,
        "gap_waits_ns": waits,
        "wall_ns": wall_ns,
        "on_cpu_ns": sched1[0] - sched0[0] if both else None,
        "run_queue_wait_ns": sched1[1] - sched0[1] if both else None,
        "steal_ns": steal1 - steal0 if steal0 is not None and steal1 is not None else None,
    }


def gap_statistics(gaps_ns: Sequence[int], wall_ns: int, period_ns: int) -> dict[str, Any]:
    """Figures of the spin's gaps and the deadline misses they force on a loop of period P = ``period_ns``.

    A tick k of a fixed-rate loop has the slot [d_k, d_k + P): it must wake after its deadline d_k and send
    before the next one, else it is a deadline miss (a tick woken one or more periods late is counted as a
    miss or as skipped-and-missed ticks by the loop and the floor alike). A slot that lies wholly inside a gap
    is therefore a miss of *any* loop at that rate, whatever it does per tick. An interval of length g holds
    at least floor(g/P) - 1 whole slots whatever its phase against the deadlines, and on average over a
    uniform phase max(0, g/P - 1). With W = ``wall_ns`` (W/P slots):

        stall_miss_bound_min  = sum_g max(0, floor(g/P) - 1) / (W/P)   (phase-independent: guaranteed)
        stall_miss_bound_mean = sum_g max(0, g/P - 1)        / (W/P)   (expected at a random phase)

    These are lower bounds for a loop that meets the same stalls: gaps shorter than a slot, or ones that hit a
    tick's work rather than its wait, add misses on top. They hold for the window the spin measured; stalls
    come in bursts, and a spinning vCPU may be descheduled differently from one that halts in a sleep, hence
    the spin before and after the floor/loop sandwich and the medians over repeated runs.

    ``gaps_over_period`` counts gaps g > P (one forces a miss when it starts late enough in a slot; from
    g >= 2P on, always); ``gaps_over_2_periods`` those g > 2P.
    """
    g = np.asarray(gaps_ns, dtype=np.int64)
    slots = wall_ns / period_ns if wall_ns > 0 else float("nan")
    lost_ns = int(g.sum())

    def pct_us(q: float) -> float | None:
        return float(np.percentile(g, q)) / 1e3 if g.size else None

    return {
        "wall_s": wall_ns / 1e9,
        "gaps": int(g.size),
        "gaps_per_s": g.size / (wall_ns / 1e9) if wall_ns > 0 else float("nan"),
        "lost_ns": lost_ns,
        "lost_fraction": lost_ns / wall_ns if wall_ns > 0 else float("nan"),
        "gap_p50_us": pct_us(50),
        "gap_p90_us": pct_us(90),
        "gap_p99_us": pct_us(99),
        "gap_p99_9_us": pct_us(99.9),
        "gap_max_us": int(g.max()) / 1e3 if g.size else None,
        "gaps_over_period": int(np.count_nonzero(g > period_ns)),
        "gaps_over_2_periods": int(np.count_nonzero(g > 2 * period_ns)),
        "stall_miss_bound_min": int(np.maximum(g // period_ns - 1, 0).sum()) / slots,
        "stall_miss_bound_mean": float(np.maximum(g / period_ns - 1.0, 0.0).sum()) / slots,
    }


def _sum_or_none(xs: Sequence[int | None]) -> int | None:
    return None if any(x is None for x in xs) else sum(x for x in xs if x is not None)


def machine_figures(parts: list[dict[str, Any]], period_ns: int) -> dict[str, Any]:
    """The spins' gap figures over all parts together, and whether the guest scheduler saw the lost time.

    ``guest_visible_fraction`` = (run-queue wait + steal) / lost time (capped at 1; None if a counter is
    missing). Steal is the machine's (all vCPUs), so this rather overstates what the guest saw. Near 0 means
    the thread was "on CPU" to the guest all along: the hypervisor took the vCPU unseen.

    ``hypervisor`` = the :func:`gap_statistics` of the gaps of which less than half was run-queue wait (the
    wait read after each gap): time taken from the vCPU outside the guest. No guest-side change (priority,
    pinning, a quieter guest) removes these, so its ``stall_miss_bound_min`` is the floor for this machine.
    None without the per-gap wait (no schedstat)."""
    gaps = [x for p in parts for x in p["gaps_ns"]]
    wall_ns = sum(p["wall_ns"] for p in parts)
    fig = gap_statistics(gaps, wall_ns, period_ns)
    on_cpu = _sum_or_none([p["on_cpu_ns"] for p in parts])
    wait = _sum_or_none([p["run_queue_wait_ns"] for p in parts])
    steal = _sum_or_none([p["steal_ns"] for p in parts])
    fig["on_cpu_fraction"] = on_cpu / wall_ns if on_cpu is not None and wall_ns > 0 else None
    fig["run_queue_wait_ms"] = wait / 1e6 if wait is not None else None
    fig["steal_ms"] = steal / 1e6 if steal is not None else None
    if wait is None or steal is None or fig["lost_ns"] == 0:
        fig["guest_visible_fraction"] = None
    else:
        fig["guest_visible_fraction"] = min(1.0, (wait + steal) / fig["lost_ns"])
    if all(p.get("gap_waits_ns") is not None for p in parts):
        pairs = [gw for p in parts for gw in zip(p["gaps_ns"], p["gap_waits_ns"], strict=True)]
        hyp = gap_statistics([g for g, w in pairs if 2 * w < g], wall_ns, period_ns)
        del hyp["wall_s"]
        fig["hypervisor"] = hyp
    else:
        fig["hypervisor"] = None
    return fig


def _f(x: Any, fmt: str, scale: float = 1.0) -> str:
    return "-" if x is None else format(x * scale, fmt)


def machine_text(m: dict[str, Any], r: dict[str, Any]) -> list[str]:
    period_ms = 1e3 / r["rate_hz"]
    vis = m["guest_visible_fraction"]
    if vis is None:
        seen = "unknown (no /proc schedstat or stat)"
    elif vis < 0.5:
        seen = "mostly not: the hypervisor descheduled the vCPU"
    else:
        seen = "mostly yes: run-queue wait or steal"
    pcts = " / ".join(_f(m[k], ".0f") for k in ("gap_p50_us", "gap_p90_us", "gap_p99_us", "gap_p99_9_us", "gap_max_us"))
    rows = [
        ("gaps per s", f"{m['gaps_per_s']:.0f}"),
        ("lost wall time %", f"{100 * m['lost_fraction']:.2f}"),
        ("gap p50 / p90 / p99 / p99.9 / max us", pcts),
        (f"gaps > 1 / > 2 periods ({period_ms:.1f} ms)", f"{m['gaps_over_period']} / {m['gaps_over_2_periods']}"),
        (
            f"stall miss bound at {r['rate_hz']:.0f} Hz % (min / mean)",
            f"{100 * m['stall_miss_bound_min']:.3f} / {100 * m['stall_miss_bound_mean']:.3f}",
        ),
        ("on-CPU % of spin time (guest view)", _f(m["on_cpu_fraction"], ".1f", 100)),
        ("run-queue wait / steal ms", f"{_f(m['run_queue_wait_ms'], '.1f')} / {_f(m['steal_ms'], '.0f')}"),
        ("lost time seen by the guest %", f"{_f(vis, '.1f', 100)} ({seen})"),
    ]
    h = m.get("hypervisor")
    if h:
        hp = " / ".join(_f(h[k], ".0f") for k in ("gap_p50_us", "gap_p99_us", "gap_p99_9_us", "gap_max_us"))
        rows += [
            ("hypervisor gaps (< half run-queue wait): per s", f"{h['gaps_per_s']:.0f}"),
            ("  lost wall time %", f"{100 * h['lost_fraction']:.2f}"),
            ("  gap p50 / p99 / p99.9 / max us", hp),
            (
                "  stall miss bound % (min / mean)",
                f"{100 * h['stall_miss_bound_min']:.3f} / {100 * h['stall_miss_bound_mean']:.3f}",
            ),
        ]
    head = (
        f"machine: pure spin on the monotonic clock, {r['stall_duration_s'] / 2:g} s before and after per run, "
        f"gaps > {r['stall_threshold_us']:.0f} us" + (f" (median of {r['repeat']} runs)" if r["repeat"] > 1 else "")
    )
    return [head] + [f"  {name:<48} {val}" for name, val in rows]
