"""The Monte-Carlo campaign: build the run list, execute it (local processes or Dask), aggregate, report.

Outputs (``--out DIR``): ``runs.csv`` (one row per run), ``summary.json`` (the ``--json`` document plus
the campaign's settings, ratios to the time-optimal bound and timing), ``figure4.png`` (mean rate
response with a band over runs, table1 scenario, like the paper's Figure 4) and ``constraint.png``
(roll/pitch angle in the constraint scenario against the 35 deg limit).
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vtol_companion.errors import ConfigError
from vtol_companion.evaluation.realloop import CELLS
from vtol_companion.evaluation.realloop_runner import step_time_s
from vtol_companion.evaluation.runner import RunResult, run_batch
from vtol_companion.evaluation.scenarios import (
    AXES,
    CONTROLLERS,
    DEFAULT_SCENARIOS,
    PAPER_TABLE1_S,
    SCENARIOS,
    STEP_TIME_S,
    CampaignSettings,
    RunSpec,
    run_seed,
)
from vtol_companion.metrics import step_metrics

EXECUTORS = ("local", "dask")


@dataclass(frozen=True)
class Campaign:
    runs: int = 100
    axes: tuple[str, ...] = AXES
    controllers: tuple[str, ...] = CONTROLLERS
    scenarios: tuple[str, ...] = DEFAULT_SCENARIOS
    seed: int = 0
    settings: CampaignSettings = field(default_factory=CampaignSettings)

    def __post_init__(self) -> None:
        if isinstance(self.runs, bool) or not isinstance(self.runs, int) or self.runs < 1:
            raise ConfigError(f"--runs: must be a positive integer, got {self.runs!r}")
        for name, values, known in (
            ("--axes", self.axes, AXES),
            ("--controllers", self.controllers, CONTROLLERS),
            ("--scenarios", self.scenarios, tuple(SCENARIOS)),
        ):
            if not values:
                raise ConfigError(f"{name}: must name at least one of {', '.join(known)}")
            for v in values:
                if v not in known:
                    raise ConfigError(f"{name}: unknown value {v!r} (known: {', '.join(known)})")
        if self.settings.live:
            from vtol_companion.evaluation.live import LIVE_SCENARIOS

            bad = [s for s in self.scenarios if s not in LIVE_SCENARIOS]
            if bad:
                live = ", ".join(LIVE_SCENARIOS)
                raise ConfigError(f"--live: scenarios {', '.join(bad)} have no live form (live: {live})")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"--seed: must be an integer >= 0, got {self.seed!r}")
        st = self.settings
        if not (math.isfinite(st.noise) and st.noise >= 0):
            raise ConfigError(f"--noise: must be a finite number >= 0, got {st.noise!r}")
        if not (math.isfinite(st.step_radps) and st.step_radps != 0 and abs(st.step_radps) <= 5):
            raise ConfigError(f"--step: must be a non-zero rate of at most 5 rad/s, got {st.step_radps!r}")
        if not (math.isfinite(st.rate_hz) and 10 <= st.rate_hz <= 2000):
            raise ConfigError(f"--rate: must be in [10, 2000] Hz, got {st.rate_hz!r}")
        if not (math.isfinite(st.physics_rate_hz) and st.physics_rate_hz >= st.rate_hz):
            raise ConfigError(f"--physics-rate: must be at least the loop rate, got {st.physics_rate_hz!r}")

    def specs(self) -> list[RunSpec]:
        out = []
        for scenario in self.scenarios:
            cells = [c.name for c in CELLS[scenario]] if scenario in CELLS else [""]
            for ci, cell in enumerate(cells):
                for axis in self.axes:
                    for i in range(self.runs):
                        seed = run_seed(self.seed, scenario, axis, i, ci)
                        for controller in self.controllers:
                            out.append(RunSpec(controller, axis, scenario, i, seed, self.settings, cell=cell))
        return out


def _chunks(items: Sequence, size: int) -> list[list]:
    return [list(items[i : i + size]) for i in range(0, len(items), size)]


def execute(
    specs: Sequence[RunSpec],
    executor: str = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    chunk_size: int = 10,
) -> list[RunResult]:
    """Run every spec; results come back in spec order. A tqdm bar on stderr while it runs."""
    from tqdm import tqdm

    if executor not in EXECUTORS:
        raise ConfigError(f"--executor: must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise ConfigError(f"--workers: must be a positive integer, got {workers!r}")
    if scheduler and executor != "dask":
        raise ConfigError("--scheduler: only meaningful with --executor dask")
    n_workers = workers or os.cpu_count() or 1
    # Longest runs first (the constraint scenario holds 4x longer), so the pool does not end on a long tail.
    order = sorted(range(len(specs)), key=lambda i: -SCENARIOS[specs[i].scenario])
    chunks = _chunks(order, chunk_size)
    results: list[RunResult | None] = [None] * len(specs)
    bar = tqdm(total=len(specs), desc="evaluate", unit="run", file=sys.stderr, disable=not progress)
    try:
        if executor == "local" and n_workers == 1:
            for idx in chunks:
                for i, r in zip(idx, run_batch([specs[i] for i in idx]), strict=True):
                    results[i] = r
                bar.update(len(idx))
        elif executor == "local":
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(max_workers=n_workers) as pool:
                futs = {pool.submit(run_batch, [specs[i] for i in idx]): idx for idx in chunks}
                for fut in as_completed(futs):
                    idx = futs[fut]
                    for i, r in zip(idx, fut.result(), strict=True):
                        results[i] = r
                    bar.update(len(idx))
        else:
            _execute_dask(specs, chunks, results, bar, n_workers, scheduler)
    finally:
        bar.close()
    return [r for r in results if r is not None]


def _execute_dask(specs, chunks, results, bar, n_workers, scheduler) -> None:
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:  # pragma: no cover - dask is a declared extra
        raise ConfigError(f"--executor dask: dask.distributed is not installed ({exc})") from exc
    cluster = None
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, ValueError, TypeError) as exc:  # unreachable, or not an address (ValueError)
                raise ConfigError(f"--scheduler: cannot connect to {scheduler!r}: {exc}") from exc
        else:
            cluster = LocalCluster(
                n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
            )
            client = Client(cluster)
        try:
            futs = client.map(run_batch, [[specs[i] for i in idx] for idx in chunks], pure=False)
            where = {f.key: idx for f, idx in zip(futs, chunks, strict=True)}
            for fut in as_completed(futs):
                idx = where[fut.key]
                for i, r in zip(idx, fut.result(), strict=True):
                    results[i] = r
                bar.update(len(idx))
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()


# --- aggregation -------------------------------------------------------------------------------------------


def _stats(values: Iterable[float | None]) -> tuple[float | None, float | None, int]:
    v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return None, None, 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size)


def aggregate(results: Sequence[RunResult], campaign: Campaign, bounds: dict[str, float]) -> dict:
    """The ``--json`` document (the keys docs/evaluation.md documents) and the richer summary for summary.json."""
    groups: dict[tuple[str, str, str, str], list[RunResult]] = {}
    for r in results:
        groups.setdefault((r.spec.controller, r.spec.axis, r.spec.scenario, r.spec.cell), []).append(r)
    doc_results, detail = [], []
    for scenario, cell in _scenario_cells(campaign.scenarios):
        for axis in campaign.axes:
            for controller in campaign.controllers:
                rs = groups.get((controller, axis, scenario, cell), [])
                m2, s2, n2 = _stats(r.metrics["settling_time_s"] for r in rs)
                m5, s5, _ = _stats(r.metrics["settling_time_5pct_s"] for r in rs)
                ov, _, _ = _stats(r.metrics["overshoot"] for r in rs)
                entry = {
                    "controller": controller,
                    "axis": axis,
                    "scenario": scenario,
                    "settling_time_s": {"mean": m2, "std": s2},
                    "settling_time_5pct_s": {"mean": m5, "std": s5},
                    "overshoot": {"mean": ov},
                    "violations": sum(1 for r in rs if r.violation),
                    "fallbacks": sum(r.fallbacks for r in rs),
                }
                if cell:
                    t_step = STEP_TIME_S if campaign.settings.live else step_time_s(scenario)
                    entry.update(_realloop_fields(cell, rs, t_step, campaign.settings.step_radps))
                doc_results.append(entry)
                rise, _, _ = _stats(r.metrics["rise_time_s"] for r in rs)
                sse, _, _ = _stats(_abs_sse(rs))
                bound = bounds.get(axis) if scenario == "table1" else None
                solve99 = [r.solve_time_p99_s for r in rs if math.isfinite(r.solve_time_p99_s)]
                detail.append(
                    {
                        **entry,
                        "runs": len(rs),
                        "settled_runs": n2,
                        "rise_time_s": {"mean": rise},
                        "abs_steady_state_error": {"mean": sse},
                        "max_angle_deg": max((math.degrees(r.max_angle_rad) for r in rs), default=None),
                        "angle_violation_runs": sum(1 for r in rs if r.angle_violation),
                        "command_out_of_range_runs": sum(1 for r in rs if r.command_out_of_range),
                        "osqp_ticks": sum(r.osqp_ticks for r in rs),
                        "osqp_solve_time_p99_s_max": max(solve99) if solve99 else None,
                        "tick_time_p99_s_median": float(np.median([r.tick_time_p99_s for r in rs])) if rs else None,
                        "ratio_to_time_optimal": (m2 / bound) if (m2 is not None and bound) else None,
                    }
                )
    doc = {
        "results": doc_results,
        "time_optimal_s": {ax: (None if not math.isfinite(v) else v) for ax, v in bounds.items()},
        "paper_table1_s": PAPER_TABLE1_S,
    }
    return {"doc": doc, "detail": detail}


def _scenario_cells(scenarios: Iterable[str]) -> list[tuple[str, str]]:
    """(scenario, cell) pairs in table order ("" for the cell-less table1 and constraint)."""
    return [(sc, cell) for sc in scenarios for cell in ([c.name for c in CELLS[sc]] if sc in CELLS else [""])]


def _abs_sse(rs: Sequence[RunResult]) -> list[float]:
    """|steady-state error| of the runs that have one (a live run's window can come out empty: None)."""
    return [abs(r.metrics["steady_state_error"]) for r in rs if r.metrics["steady_state_error"] is not None]


def _finite(values: Iterable[float]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(v)]


def mean_response(rs: Sequence[RunResult], t_step_s: float, step: float) -> dict:
    """The step metrics of the runs' mean response, and the spread of the runs about it late in the hold.

    With sensor noise a single run's settling time is when the noise the loop lets through last took the rate
    out of the band, not how fast the step was tracked (a 5 % band of a 0.5 rad/s step is +-0.025 rad/s, about
    1.4 sigma of the rate noise PX4-like gyro noise leaves): the mean of the runs (each its own seed) keeps the
    tracking and averages the noise out, and ``rate_noise_about_mean_radps`` says how much noise there was (the
    std about the runs' own mean, scaled by sqrt(N / (N - 1)) so that it estimates one run's noise). Runs with a
    non-finite rate are left out; ``runs_used`` says how many were averaged."""
    out: dict = {"settling_time_5pct_s": None, "settling_time_s": None, "overshoot": None,
                 "rate_noise_about_mean_radps": None, "runs_used": 0}
    if not rs:
        return out
    t = np.asarray(rs[0].t_s, dtype=float)  # live runs have their own sample times: onto the first run's
    ys = np.array([np.interp(t, np.asarray(r.t_s, dtype=float), np.asarray(r.rate, dtype=float)) for r in rs])
    ys = ys[np.all(np.isfinite(ys), axis=1)]
    n = len(ys)
    out["runs_used"] = n
    hold_s = rs[0].spec.hold_s
    end = min(t_step_s + hold_s, float(t[-1]))
    if n < 2 or end <= t_step_s:
        return out
    mean = ys.mean(axis=0)
    m = step_metrics(t, mean, step, t_step_s, t_end_s=end)
    late = (t >= t_step_s + hold_s / 2) & (t <= end)
    spread = float(np.std(ys[:, late] - mean[late]) * math.sqrt(n / (n - 1))) if late.any() else None
    for key, v in (("settling_time_5pct_s", m.settling_time_5pct_s), ("settling_time_s", m.settling_time_s),
                   ("overshoot", m.overshoot), ("rate_noise_about_mean_radps", spread)):
        out[key] = None if v is None or not math.isfinite(v) else float(v)
    return out


def _realloop_fields(cell: str, rs: Sequence[RunResult], t_step_s: float, step: float) -> dict:
    """The real-loop scenarios' additions to a result entry: the cell, the per-run delay estimate, the
    rotor-limit and hover-noise figures and the mean response."""
    est = [None if not math.isfinite(r.delay_estimate_s) else r.delay_estimate_s for r in rs]
    lim, hstd = _finite(r.limit_fraction for r in rs), _finite(r.hover_cmd_std for r in rs)
    hlim = _finite(r.hover_limit_fraction for r in rs)
    miss = _finite(r.deadline_miss_fraction for r in rs)
    finite_est = [v for v in est if v is not None]
    return {
        "cell": cell,
        "round_trip_s": rs[0].round_trip_s if rs else None,
        "delay_estimate_s": {"mean": float(np.mean(finite_est)) if finite_est else None, "runs": est},
        "rotor_limit_fraction": {"mean": float(np.mean(lim)) if lim else None, "max": max(lim, default=None)},
        "hover_cmd_std": {"mean": float(np.mean(hstd)) if hstd else None},
        "hover_limit_fraction": {"mean": float(np.mean(hlim)) if hlim else None},
        "abs_steady_state_error": {"mean": _stats(_abs_sse(rs))[0]},
        "mean_response": mean_response(rs, t_step_s, step),
        # live: the loop's deadline misses (with skipped ticks) over its ticks, mean and worst run
        "deadline_miss_fraction": {"mean": float(np.mean(miss)) if miss else None, "max": max(miss, default=None)},
    }


def format_table(summary: dict, campaign: Campaign, elapsed_s: float) -> str:
    st = campaign.settings
    lines = [
        f"vtol-companion evaluate: {campaign.runs} runs per cell, noise {st.noise}, step {st.step_radps} rad/s "
        f"at t = {STEP_TIME_S} s, {st.rate_hz:g} Hz loop, physics {st.physics_rate_hz:g} Hz, seed {campaign.seed}, "
        f"{elapsed_s:.1f} s",
    ]

    def f(v, fmt="{:.3f}"):
        return "-" if v is None else fmt.format(v)

    bounds = summary["doc"]["time_optimal_s"]
    for scenario in campaign.scenarios:
        if scenario in CELLS:
            lines.extend(_realloop_table(summary, scenario))
            continue
        hold = SCENARIOS[scenario]
        lines.append("")
        lines.append(f"scenario {scenario} (step held {hold} s)")
        hdr = (
            f"{'ctrl':4} {'axis':5} {'t_set 2% mean':>13} {'std':>6} {'5% mean':>8} {'overshoot':>9} "
            f"{'viol':>4} {'fallb':>5} {'max ang':>7} {'paper':>5} {'bound':>5} {'ratio':>5}"
        )
        lines.append(hdr)
        for d in summary["detail"]:
            if d["scenario"] != scenario:
                continue
            paper = PAPER_TABLE1_S[d["controller"]][d["axis"]] if scenario == "table1" else None
            bound = bounds.get(d["axis"]) if scenario == "table1" else None
            settled = d["settling_time_s"]["mean"]
            unsettled = d["runs"] - d["settled_runs"]
            mean_txt = f(settled) + (f" ({unsettled} uns.)" if unsettled else "")
            lines.append(
                f"{d['controller']:4} {d['axis']:5} {mean_txt:>13} {f(d['settling_time_s']['std']):>6} "
                f"{f(d['settling_time_5pct_s']['mean']):>8} {f(d['overshoot']['mean'], '{:.1%}'):>9} "
                f"{d['violations']:>4} {d['fallbacks']:>5} {f(d['max_angle_deg'], '{:.1f}'):>7} "
                f"{f(paper, '{:.2f}'):>5} {f(bound):>5} {f(d['ratio_to_time_optimal'], '{:.2f}'):>5}"
            )
    lines.append("")
    lines.append(
        "t_set: 2 % settling time (s), mean over settled runs; uns. = runs not settled within the hold; viol = runs "
        "with |roll|/|pitch| > 35 deg (+0.1 deg) or a rotor command out of range; fallb = MPC solves rejected; "
        "paper = Table 1; bound = time-optimal settling on the linear model; ratio = mean / bound."
        + (" Real-loop cells: resp 5% / resp ov = 5 % settling and overshoot of the runs' mean response (the"
           " tracking, with the noise averaged out; the noise steps at 0.6 s in process); spread = one run's rate"
           " std about it in the hold's second half (rad/s); miss % = live: the loop's deadline misses and skipped"
           " ticks (a loaded machine shows here first; - in process)."
           if any(sc in CELLS for sc in campaign.scenarios) else "")
    )
    return "\n".join(lines)


def _realloop_table(summary: dict, scenario: str) -> list[str]:
    def f(v, fmt="{:.3f}"):
        return "-" if v is None else fmt.format(v)

    lines = ["", f"scenario {scenario} (step held {SCENARIOS[scenario]} s; evaluation/realloop.py)"]
    lines.append(
        f"{'ctrl':4} {'axis':5} {'cell':12} {'t_set 2%':>13} {'5% mean':>8} {'overshoot':>9} {'|sse|':>6} "
        f"{'lim %':>5} {'hov std':>7} {'hov lim':>7} {'rt ms':>5} {'est ms':>6} {'viol':>4} {'max ang':>7} "
        f"{'resp 5%':>7} {'resp ov':>7} {'spread':>6} {'miss %':>6}"
    )
    for d in summary["detail"]:
        if d["scenario"] != scenario:
            continue
        unsettled = d["runs"] - d["settled_runs"]
        mean_txt = f(d["settling_time_s"]["mean"]) + (f" ({unsettled} uns.)" if unsettled else "")
        est = d["delay_estimate_s"]["mean"]
        rt = d["round_trip_s"]
        lim = d["rotor_limit_fraction"]["mean"]
        t5, ov = f(d["settling_time_5pct_s"]["mean"]), f(d["overshoot"]["mean"], "{:.1%}")
        sse, hstd = f(d["abs_steady_state_error"]["mean"], "{:.4f}"), f(d["hover_cmd_std"]["mean"])
        hlim = f(d["hover_limit_fraction"]["mean"], "{:.1%}")
        mr = d["mean_response"]
        lim_txt = f(None if lim is None else 100 * lim, "{:.1f}")
        miss = d["deadline_miss_fraction"]["mean"]
        miss_txt = f(None if miss is None else 100 * miss, "{:.1f}")
        rt_txt, est_txt = f(None if rt is None else rt * 1e3, "{:.1f}"), f(None if est is None else est * 1e3, "{:.2f}")
        lines.append(
            f"{d['controller']:4} {d['axis']:5} {d['cell']:12} {mean_txt:>13} {t5:>8} {ov:>9} {sse:>6} {lim_txt:>5} "
            f"{hstd:>7} {hlim:>7} {rt_txt:>5} {est_txt:>6} {d['violations']:>4} {f(d['max_angle_deg'], '{:.1f}'):>7} "
            f"{f(mr['settling_time_5pct_s']):>7} {f(mr['overshoot'], '{:.1%}'):>7} "
            f"{f(mr['rate_noise_about_mean_radps'], '{:.4f}'):>6} {miss_txt:>6}"
        )
    return lines


# --- files ---------------------------------------------------------------------------------------------------


CSV_FIELDS = (
    "controller",
    "axis",
    "scenario",
    "run",
    "seed",
    "settling_time_s",
    "settling_time_5pct_s",
    "rise_time_s",
    "overshoot",
    "steady_state_error",
    "max_angle_deg",
    "angle_violation",
    "command_out_of_range",
    "fallbacks",
    "clamped_ticks",
    "osqp_ticks",
    "osqp_solve_time_p50_s",
    "osqp_solve_time_p99_s",
    "tick_time_p50_s",
    "tick_time_p99_s",
    "cell",  # the real-loop cell ("" for table1 and constraint)
    "deadline_miss_fraction",  # live runs: the loop's misses and skipped ticks over its ticks ("" in process)
)


def write_csv(path: Path, results: Sequence[RunResult]) -> None:
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_FIELDS)
        for r in results:
            m = r.metrics
            w.writerow(
                [
                    r.spec.controller,
                    r.spec.axis,
                    r.spec.scenario,
                    r.spec.run_index,
                    r.spec.seed,
                    *("" if m[k] is None else m[k] for k in CSV_FIELDS[5:10]),
                    math.degrees(r.max_angle_rad),
                    int(r.angle_violation),
                    int(r.command_out_of_range),
                    r.fallbacks,
                    r.clamped_ticks,
                    r.osqp_ticks,
                    "" if math.isnan(r.solve_time_p50_s) else r.solve_time_p50_s,
                    "" if math.isnan(r.solve_time_p99_s) else r.solve_time_p99_s,
                    r.tick_time_p50_s,
                    r.tick_time_p99_s,
                    r.spec.cell,
                    "" if math.isnan(r.deadline_miss_fraction) else r.deadline_miss_fraction,
                ]
            )


def _band(ax, t, series, color, label, ls="-"):
    arr = np.vstack(series)
    mean = arr.mean(axis=0)
    lo, hi = np.percentile(arr, 5, axis=0), np.percentile(arr, 95, axis=0)
    ax.fill_between(t, lo, hi, color=color, alpha=0.25, linewidth=0)
    ax.plot(t, mean, color=color, label=label, linewidth=1.4, ls=ls)


COLORS = {"mpc": "tab:blue", "lqr": "tab:red"}
STYLES = {"mpc": "-", "lqr": "--"}  # dashed LQR: identical curves stay visible


def _select(results: Sequence[RunResult], scenario: str, axis: str, controller: str) -> list[RunResult]:
    return [r for r in results if (r.spec.scenario, r.spec.axis, r.spec.controller) == (scenario, axis, controller)]


def write_figures(out: Path, results: Sequence[RunResult], campaign: Campaign) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    step = campaign.settings.step_radps
    if "table1" in campaign.scenarios:
        fig, axs = plt.subplots(1, len(campaign.axes), figsize=(4.2 * len(campaign.axes), 3.4), squeeze=False)
        for ax, axis in zip(axs[0], campaign.axes, strict=True):
            for c in campaign.controllers:
                rs = _select(results, "table1", axis, c)
                if rs:
                    _band(ax, rs[0].t_s, [r.rate for r in rs], COLORS[c], f"{c.upper()} (mean, 5-95 %)", STYLES[c])
            t = results[0].t_s if results else np.array([0.0])
            ax.step([0, STEP_TIME_S, t[-1]], [0, step, step], where="post", color="k", ls="--", lw=1, label="Ref")
            ax.set_title(f"{axis} rate")
            ax.set_xlabel("time (s)")
            ax.set_ylabel("rad/s")
            ax.grid(alpha=0.3)
        axs[0][0].legend(fontsize=8, loc="lower right")
        fig.suptitle(
            f"Response to a {step} rad/s step ({campaign.runs} runs, noise {campaign.settings.noise})", fontsize=10
        )
        fig.tight_layout()
        p = out / "figure4.png"
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)
    tilt_axes = [a for a in campaign.axes if a in ("roll", "pitch")]
    if "constraint" in campaign.scenarios and tilt_axes:
        fig, axs = plt.subplots(1, len(tilt_axes), figsize=(4.8 * len(tilt_axes), 3.4), squeeze=False)
        for ax, axis in zip(axs[0], tilt_axes, strict=True):
            for c in campaign.controllers:
                rs = _select(results, "constraint", axis, c)
                if rs:
                    ang = [np.degrees(r.roll_rad if axis == "roll" else r.pitch_rad) for r in rs]
                    _band(ax, rs[0].t_s, ang, COLORS[c], c.upper(), STYLES[c])
            ax.axhline(35.0, color="k", ls="--", lw=1, label="35 deg limit")
            ax.set_title(f"{axis} angle, {axis}-rate step held {SCENARIOS['constraint']} s")
            ax.set_xlabel("time (s)")
            ax.set_ylabel("deg")
            ax.grid(alpha=0.3)
        axs[0][0].legend(fontsize=8, loc="upper left")
        fig.tight_layout()
        p = out / "constraint.png"
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)
    return written


def run_campaign(
    campaign: Campaign,
    executor: str = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    on_bounds: Callable[[dict], None] | None = None,
) -> tuple[list[RunResult], dict, float]:
    """Execute and aggregate. Returns (results, summary, elapsed seconds)."""
    from vtol_companion.airframe import load_airframe
    from vtol_companion.control.config import ControllerConfig
    from vtol_companion.control.factory import build_rate_model
    from vtol_companion.evaluation.time_optimal import time_optimal_bounds

    t0 = time.perf_counter()
    config = ControllerConfig.from_dict(campaign.settings.controller_config)
    model = build_rate_model(load_airframe(campaign.settings.airframe), campaign.settings.rate_hz, config)
    bounds = time_optimal_bounds(model, campaign.settings.step_radps, SCENARIOS["table1"], campaign.axes)
    if on_bounds is not None:
        on_bounds(bounds)
    results = execute(campaign.specs(), executor=executor, workers=workers, scheduler=scheduler, progress=progress)
    summary = aggregate(results, campaign, bounds)
    return results, summary, time.perf_counter() - t0
