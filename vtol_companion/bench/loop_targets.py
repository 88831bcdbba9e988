"""The loop benchmark's verdicts: the ratios of the loop to the floor, the medians over runs, the CPU budget
line, and each target of :data:`TARGETS` with its value, the figure it is judged on and whether it is met.
"""

from __future__ import annotations

from typing import Any

import numpy as np

RATIO_KEYS = ("miss_fraction", "late_wake_fraction", "rx_to_tx_p50_us", "rx_to_tx_p99_us", "cpu_per_tick_us")
BUDGET_CORE_FRACTION = 0.5  # the budget line: the highest rate at which the companion takes at most this of a core

# The loop's targets; the values of this block are reported unchanged under "targets". The relative ones are
# judged against the bare floor of the same run: misses and late wake-ups within 1.5 x, loop-thread CPU per tick
# within 3 x; the absolute ones on the loop's own figures (CPU: controller and writer processes together).
TARGETS: dict[str, float] = {
    "late_wakes_and_misses_within_x_floor": 1.5,
    "cpu_per_tick_within_x_floor": 3.0,
    "quiet_miss_fraction": 0.001,
    "quiet_jitter_p99_us": 300.0,
    "rx_to_tx_p99_us": 300.0,
    "core_fraction_max": 0.4,
}


def budget(cpu_per_tick_us: float | None, rate_hz: float, core_fraction: float = BUDGET_CORE_FRACTION) -> dict:
    """What a CPU cost per tick means on this machine: the share of one core it takes at ``rate_hz`` and the
    highest rate at which it stays within ``core_fraction`` of one core (the per-tick cost is taken as
    independent of the rate, which is conservative: a faster loop finds its caches warmer)."""
    if cpu_per_tick_us is None or not np.isfinite(cpu_per_tick_us) or cpu_per_tick_us <= 0:
        return {"cpu_per_tick_us": cpu_per_tick_us, "core_fraction": None, "max_rate_hz": None}
    return {
        "cpu_per_tick_us": cpu_per_tick_us,
        "core_fraction": cpu_per_tick_us * 1e-6 * rate_hz,
        "max_rate_hz": core_fraction / (cpu_per_tick_us * 1e-6),
    }


def budgets(loop: dict[str, Any], rate_hz: float) -> dict[str, dict]:
    """:func:`budget` of: both processes (controller + writer, everything: ``companion``), the same without the
    loop thread's wait (``companion_work``: what the ticks cost; the wait's spin is a fixed cost per tick set
    by ``loop.spin_margin_s``), the controller process, and the loop thread's ticks alone."""
    proc = loop.get("process_cpu_per_tick_us")
    writer = loop.get("recorder_process_cpu_per_tick_us")
    both = None if proc is None else proc + (writer or 0.0)
    wait = loop.get("wait_cpu_per_tick_us")
    work = None if both is None or wait is None else max(both - wait, 0.0)
    return {
        "companion": budget(both, rate_hz),
        "companion_work": budget(work, rate_hz),
        "controller_process": budget(proc, rate_hz),
        "loop_thread": budget(loop.get("cpu_per_tick_us"), rate_hz),
        "wait_cpu_per_tick_us": wait,
        "core_fraction_limit": BUDGET_CORE_FRACTION,
    }


def ratios(floor: dict[str, Any], loop: dict[str, Any]) -> dict[str, float]:
    ratio = {}
    for k in RATIO_KEYS:
        f, v = floor[k], loop[k]
        ratio[k] = (v / f) if f and np.isfinite(f) and f > 0 else (1.0 if v == f else float("inf"))
    return ratio


def is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _median_value(xs: list[Any]) -> Any:
    """Median of numbers, None and NaN left out (None if nothing is left: NaN if there were NaNs only)."""
    vals = [x for x in xs if x is not None and not (isinstance(x, float) and np.isnan(x))]
    if not vals:
        return None if all(x is None for x in xs) else float("nan")
    m = float(np.median(np.asarray(vals, dtype=float)))
    # Counts stay integers where the median is one (an even number of runs can give a half).
    return int(m) if all(isinstance(x, int) for x in vals) and m.is_integer() else m


def median_over_runs(dicts: list[dict[str, Any]]) -> dict[str, Any]:
    """Per key the median over the runs' dicts (nested dicts key by key, a missing count as 0); one run: itself."""
    if len(dicts) == 1:
        return dict(dicts[0])
    out: dict[str, Any] = {}
    for k in dicts[0]:
        vals = [d.get(k) for d in dicts]
        if all(isinstance(v, dict) for v in vals):
            keys = list(dict.fromkeys(kk for v in vals for kk in v))
            out[k] = median_over_runs([{kk: v.get(kk, 0) for kk in keys} for v in vals])
        elif all(v is None or is_number(v) for v in vals):
            out[k] = _median_value(vals)
        else:
            out[k] = vals[0]
    return out


def target_status(
    floor: dict[str, Any],
    loop: dict[str, Any],
    ratio: dict[str, float],
    machine: dict[str, Any] | None,
    targets: dict[str, float] = TARGETS,
) -> dict[str, dict[str, Any]]:
    """For each target: its value, the figure it is judged on (the medians), met or not, and a verdict line.

    The absolute miss target is also set against the machine's own stall bound (``stall_miss_bound_min`` of
    :func:`gap_statistics`), of the hypervisor's gaps where they are known (``machine["hypervisor"]``), else
    of all gaps: if the bound reaches the target, no loop at this rate can meet it here."""
    x = targets["late_wakes_and_misses_within_x_floor"]
    rel_met = bool(ratio["late_wake_fraction"] <= x and ratio["miss_fraction"] <= x)
    cx = targets["cpu_per_tick_within_x_floor"]
    cpu_met = bool(ratio["cpu_per_tick_us"] <= cx)
    out: dict[str, dict[str, Any]] = {
        "late_wakes_and_misses_within_x_floor": {
            "target": x,
            "value": {"late_wake_fraction": ratio["late_wake_fraction"], "miss_fraction": ratio["miss_fraction"]},
            "met": rel_met,
            "verdict": "met" if rel_met else "not met",
        },
        "cpu_per_tick_within_x_floor": {
            "target": cx,
            "value": ratio["cpu_per_tick_us"],
            "met": cpu_met,
            "verdict": "met" if cpu_met else "not met",
        },
    }
    core = loop.get("core_fraction")
    core_met = core is not None and bool(core <= targets["core_fraction_max"])
    out["core_fraction_max"] = {
        "target": targets["core_fraction_max"],
        "value": core,
        "met": core_met,
        "verdict": "met" if core_met else "not met",
    }
    miss_t = targets["quiet_miss_fraction"]
    # The bound from the gaps outside the guest where they are known (no guest-side change removes those),
    # else from all gaps (then a busy guest's own run-queue waits are in it too).
    hyp = machine.get("hypervisor") if machine else None
    src = machine and (hyp if hyp else machine)
    bound = src.get("stall_miss_bound_min") if src else None
    source = None if not machine else ("hypervisor gaps" if hyp else "all gaps")
    reachable = None if bound is None or not np.isfinite(bound) else bool(bound < miss_t)
    met = bool(loop["miss_fraction"] < miss_t)
    if met:
        verdict = "met"
    elif reachable is False:
        verdict = (
            f"not met; not reachable on this machine (in the spins, {source} alone cost any loop at this rate"
            f" >= {100 * bound:.3f} % misses)"
        )
    else:
        verdict = "not met"
    out["quiet_miss_fraction"] = {
        "target": miss_t,
        "value": loop["miss_fraction"],
        "floor_value": floor["miss_fraction"],
        "met": met,
        "machine_stall_bound": bound,
        "machine_stall_bound_mean": src.get("stall_miss_bound_mean") if src else None,
        "machine_stall_bound_source": source,
        "machine_stall_bound_all_gaps": machine.get("stall_miss_bound_min") if machine else None,
        "reachable_on_this_machine": reachable,
        "verdict": verdict,
    }
    for name, key in (("quiet_jitter_p99_us", "jitter_p99_us"), ("rx_to_tx_p99_us", "rx_to_tx_p99_us")):
        met = bool(loop[key] < targets[name])
        out[name] = {
            "target": targets[name],
            "value": loop[key],
            "floor_value": floor[key],
            "met": met,
            "verdict": "met" if met else "not met",
        }
    return out
