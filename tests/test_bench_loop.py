"""The loop benchmark's machine-stall section (gap statistics, miss bound, /proc readers), medians over repeated
runs, the targets block, and one short end-to-end run of `bench --only loop` with the new options."""

from __future__ import annotations

import importlib.util
import json
import os

import numpy as np
import pytest

from vtol_companion.bench import bench_loop as bl
from vtol_companion.bench import floor as fl
from vtol_companion.bench import loop_targets as lt
from vtol_companion.bench import machine as mach
from vtol_companion.cli import main

P_NS = 2_000_000  # 500 Hz
GAPS_NS = [30_000, 50_000, 1_000_000, 2_500_000, 4_000_000, 9_000_000]


pytestmark = pytest.mark.realtime  # (make test runs these one at a time, after the rest)


def test_gap_statistics_exact():
    s = mach.gap_statistics(GAPS_NS, wall_ns=1_000_000_000, period_ns=P_NS)  # 1 s = 500 slots
    assert s["wall_s"] == 1.0
    assert s["gaps"] == 6 and s["gaps_per_s"] == 6.0
    assert s["lost_ns"] == 16_580_000 and s["lost_fraction"] == pytest.approx(0.01658)
    # numpy's linear percentiles of the sorted six: p50 between 1.0 and 2.5 ms, p90 at 4.5 of 5 intervals, ...
    assert s["gap_p50_us"] == pytest.approx(1750.0)
    assert s["gap_p90_us"] == pytest.approx(6500.0)
    assert s["gap_p99_us"] == pytest.approx(8750.0)
    assert s["gap_p99_9_us"] == pytest.approx(8975.0)
    assert s["gap_max_us"] == 9000.0
    assert s["gaps_over_period"] == 3  # 2.5, 4 and 9 ms
    assert s["gaps_over_2_periods"] == 1  # 9 ms (4 ms is not > 4 ms)
    # whole slots for sure: floor(g/P) - 1 -> 2.5 ms: 0, 4 ms: 1, 9 ms: 3 = 4 of 500
    assert s["stall_miss_bound_min"] == pytest.approx(4 / 500)
    # on average over the phase: g/P - 1 -> 0.25 + 1 + 3.5 = 4.75 of 500
    assert s["stall_miss_bound_mean"] == pytest.approx(4.75 / 500)


def test_gap_statistics_no_gaps():
    s = mach.gap_statistics([], wall_ns=500_000_000, period_ns=P_NS)
    assert s["gaps"] == 0 and s["gaps_per_s"] == 0.0 and s["lost_fraction"] == 0.0
    assert s["gap_p50_us"] is None and s["gap_max_us"] is None
    assert s["gaps_over_period"] == 0 and s["stall_miss_bound_min"] == 0.0 and s["stall_miss_bound_mean"] == 0.0


def test_spin_gaps_on_a_scripted_clock():
    reads = iter([0, 10_000, 20_000, 100_000, 110_000, 250_000])
    gaps, wall, waits = mach.spin_gaps(200_000, threshold_ns=20_000, clock=lambda: next(reads))
    assert gaps == [80_000, 140_000] and wall == 250_000 and waits is None


def test_spin_gaps_attributes_run_queue_wait_to_each_gap():
    # after each gap the probe is read and the clock read again, so the probe's time is not a gap
    reads = iter([0, 10_000, 100_000, 101_000, 110_000, 250_000, 251_000])
    waits_cum = iter([5_000, 5_000, 135_000])
    gaps, wall, waits = mach.spin_gaps(200_000, 20_000, clock=lambda: next(reads), wait_probe=lambda: next(waits_cum))
    assert gaps == [90_000, 140_000] and waits == [0, 130_000] and wall == 251_000


def test_proc_readers(tmp_path):
    sched = tmp_path / "schedstat"
    sched.write_text("123456 789 10\n")
    assert mach.read_schedstat([str(tmp_path / "missing"), str(sched)]) == (123456, 789)
    assert mach.read_schedstat([str(tmp_path / "missing")]) is None
    stat = tmp_path / "stat"
    stat.write_text("cpu  1 2 3 4 5 6 7 8 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n")
    assert mach.read_steal_ns(str(stat)) == 8 * 1_000_000_000 // os.sysconf("SC_CLK_TCK")
    assert mach.read_steal_ns(str(tmp_path / "missing")) is None
    # where the real files exist (Linux with schedstats) they parse
    if any(os.path.exists(p) for p in mach._SCHEDSTAT_PATHS):
        assert mach.read_schedstat() is not None
    if os.path.exists("/proc/stat"):
        assert mach.read_steal_ns() is not None


def test_process_cpu_of_a_running_process():
    assert bl.process_cpu_ns(None) is None
    if os.path.exists(f"/proc/{os.getpid()}/stat"):
        assert bl.process_cpu_ns(os.getpid()) > 0


def test_machine_figures_merge_halves_and_visibility():
    a = {"gaps_ns": [4_000_000], "wall_ns": 1_000_000_000, "on_cpu_ns": 990_000_000, "run_queue_wait_ns": 1_000_000}
    b = {"gaps_ns": [9_000_000, 30_000], "wall_ns": 1_000_000_000, "on_cpu_ns": 980_000_000, "run_queue_wait_ns": 0}
    a["steal_ns"], b["steal_ns"] = 0, 1_000_000
    m = mach.machine_figures([a, b], P_NS)
    assert m["gaps"] == 3 and m["lost_ns"] == 13_030_000 and m["wall_s"] == 2.0
    assert m["stall_miss_bound_min"] == pytest.approx((1 + 3) / 1000)
    assert m["on_cpu_fraction"] == pytest.approx(0.985)
    assert m["run_queue_wait_ms"] == 1.0 and m["steal_ms"] == 1.0
    assert m["guest_visible_fraction"] == pytest.approx(2_000_000 / 13_030_000)
    assert m["hypervisor"] is None  # no per-gap waits
    # per-gap waits: the 9 ms gap was run-queue wait (the guest's own scheduler), the others were not
    a["gap_waits_ns"], b["gap_waits_ns"] = [1_000_000], [8_000_000, 0]
    h = mach.machine_figures([a, b], P_NS)["hypervisor"]
    assert h["gaps"] == 2 and h["lost_ns"] == 4_030_000 and h["stall_miss_bound_min"] == pytest.approx(1 / 1000)
    b["run_queue_wait_ns"] = b["on_cpu_ns"] = b["gap_waits_ns"] = None  # no schedstat (not Linux): None
    m = mach.machine_figures([a, b], P_NS)
    assert m["on_cpu_fraction"] is None and m["run_queue_wait_ms"] is None and m["guest_visible_fraction"] is None
    assert m["hypervisor"] is None


def test_median_over_runs():
    runs = [
        {"ticks": 10, "miss_fraction": 0.1, "p": float("nan"), "modes": {"mpc": 5}, "name": "x"},
        {"ticks": 13, "miss_fraction": 0.3, "p": 2.0, "modes": {"mpc": 3, "lqr": 2}, "name": "x"},
        {"ticks": 11, "miss_fraction": 0.2, "p": 4.0, "modes": {"mpc": 4, "lqr": 4}, "name": "x"},
    ]
    m = lt.median_over_runs(runs)
    assert m["ticks"] == 11 and isinstance(m["ticks"], int)
    assert m["miss_fraction"] == pytest.approx(0.2)
    assert m["p"] == 3.0  # NaN left out
    assert m["modes"] == {"mpc": 4, "lqr": 2}  # a missing mode counts 0
    assert m["name"] == "x"
    assert lt.median_over_runs(runs[:2])["ticks"] == 11.5  # an even number of runs can give a half
    assert lt.median_over_runs(runs[:1]) == runs[0]


def _fig(miss: float, jitter: float, rxtx: float, late: float = 0.01, cpu: float = 100.0) -> dict:
    return {
        "miss_fraction": miss,
        "jitter_p99_us": jitter,
        "late_wake_fraction": late,
        "rx_to_tx_p50_us": rxtx / 2,
        "rx_to_tx_p99_us": rxtx,
        "cpu_per_tick_us": cpu,
        "core_fraction": cpu * 500 / 1e6,
    }


def test_late_wake_fraction_counts_late_and_skipped_ticks():
    jitter = [0, 100, 49_000, 50_000, 50_001, 1_500_000]  # two later than 50 us
    assert fl.late_wake_fraction(jitter, 0) == pytest.approx(2 / 6)
    assert fl.late_wake_fraction(jitter, 2) == pytest.approx(4 / 8)  # a skipped tick started late too
    assert np.isnan(fl.late_wake_fraction([], 0))


def test_budget_from_cpu_per_tick():
    b = lt.budget(250.0, 500.0)  # 250 us per tick at 500 Hz: 12.5 % of a core; 50 % holds up to 2 kHz
    assert b["core_fraction"] == pytest.approx(0.125) and b["max_rate_hz"] == pytest.approx(2000.0)
    assert lt.budget(None, 500.0)["max_rate_hz"] is None and lt.budget(float("nan"), 500.0)["core_fraction"] is None
    loop = {"cpu_per_tick_us": 100.0, "process_cpu_per_tick_us": 150.0, "recorder_process_cpu_per_tick_us": 50.0}
    bs = lt.budgets(loop, 1000.0)
    assert bs["companion"]["cpu_per_tick_us"] == 200.0 and bs["companion"]["core_fraction"] == pytest.approx(0.2)
    assert bs["loop_thread"]["max_rate_hz"] == pytest.approx(5000.0)
    assert lt.budgets({**loop, "recorder_process_cpu_per_tick_us": None}, 1000.0)["companion"]["cpu_per_tick_us"] == 150
    assert bs["companion_work"]["cpu_per_tick_us"] is None  # no wait figure: no work-only budget
    bs = lt.budgets({**loop, "wait_cpu_per_tick_us": 80.0}, 1000.0)  # 200 us of which 80 us the wait's spin
    assert bs["companion_work"]["cpu_per_tick_us"] == pytest.approx(120.0)
    assert bs["companion_work"]["max_rate_hz"] == pytest.approx(0.5 / 120e-6)


def test_target_status_says_not_reachable_when_the_machine_bound_exceeds_the_target():
    floor, loop = _fig(0.05, 1000.0, 200.0), _fig(0.06, 1200.0, 1500.0)
    ratio = lt.ratios(floor, loop)
    ts = lt.target_status(floor, loop, ratio, {"stall_miss_bound_min": 0.008, "stall_miss_bound_mean": 0.0095})
    miss = ts["quiet_miss_fraction"]
    assert miss["met"] is False and miss["reachable_on_this_machine"] is False
    assert miss["machine_stall_bound"] == 0.008 and "not reachable on this machine" in miss["verdict"]
    assert "0.800 %" in miss["verdict"] and miss["machine_stall_bound_source"] == "all gaps"
    # with the hypervisor's gaps known, the bound is theirs (the guest's own waits could be removed)
    hyp = {"stall_miss_bound_min": 0.004, "stall_miss_bound_mean": 0.005}
    machine = {"stall_miss_bound_min": 0.008, "stall_miss_bound_mean": 0.0095, "hypervisor": hyp}
    miss = lt.target_status(floor, loop, ratio, machine)["quiet_miss_fraction"]
    assert miss["machine_stall_bound"] == 0.004 and miss["machine_stall_bound_all_gaps"] == 0.008
    assert miss["machine_stall_bound_source"] == "hypervisor gaps" and "hypervisor gaps alone cost" in miss["verdict"]
    rel = ts["late_wakes_and_misses_within_x_floor"]
    assert rel["met"] is True and rel["value"]["miss_fraction"] == pytest.approx(1.2)
    assert ts["cpu_per_tick_within_x_floor"]["met"] is True and ts["core_fraction_max"]["met"] is True
    # a loop that starts late twice as often as the floor, or costs 4x its CPU, or half a core
    ts = lt.target_status(floor, _fig(0.06, 1200.0, 1500.0, late=0.02, cpu=400.0), lt.ratios(floor, loop), None)
    assert ts["late_wakes_and_misses_within_x_floor"]["met"] is True  # the ratio given: the loop's of 0.01
    ratio = lt.ratios(floor, _fig(0.06, 1200.0, 1500.0, late=0.02, cpu=400.0))
    assert ratio["late_wake_fraction"] == pytest.approx(2.0) and ratio["cpu_per_tick_us"] == pytest.approx(4.0)
    slow = _fig(0.06, 1200.0, 1500.0, late=0.02, cpu=1000.0)
    ts = lt.target_status(floor, slow, lt.ratios(floor, slow), None)
    assert not ts["late_wakes_and_misses_within_x_floor"]["met"] and not ts["cpu_per_tick_within_x_floor"]["met"]
    assert ts["core_fraction_max"]["value"] == pytest.approx(0.5) and not ts["core_fraction_max"]["met"]
    ratio = lt.ratios(floor, loop)
    assert ts["quiet_jitter_p99_us"]["met"] is False and ts["quiet_jitter_p99_us"]["floor_value"] == 1000.0
    assert ts["rx_to_tx_p99_us"]["met"] is False
    # a quiet machine whose stalls stay below the target: not met, but not excluded either
    ts = lt.target_status(floor, loop, ratio, {"stall_miss_bound_min": 0.0002, "stall_miss_bound_mean": 0.0003})
    assert ts["quiet_miss_fraction"]["reachable_on_this_machine"] is True
    assert ts["quiet_miss_fraction"]["verdict"] == "not met"
    # no machine section (--loop-stall-duration 0)
    ts = lt.target_status(floor, _fig(0.0005, 200.0, 250.0), ratio, None)
    assert ts["quiet_miss_fraction"]["reachable_on_this_machine"] is None
    assert all(ts[k]["met"] for k in ("quiet_miss_fraction", "quiet_jitter_p99_us", "rx_to_tx_p99_us"))


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--loop-repeat", "0"], "--loop-repeat: must be in [1, 100]"),
        (["--loop-stall-duration", "-1"], "--loop-stall-duration: must be in [0, 600] s"),
        (["--loop-stall-duration", "nan"], "--loop-stall-duration"),
        (["--loop-realtime-priority", "100"], "--loop-realtime-priority: must be in [0, 99]"),
    ],
)
def test_bad_new_options(capsys, argv, needle):
    assert main(["bench", "--only", "loop", *argv]) == 2
    assert needle in capsys.readouterr().err


@pytest.mark.e2e
def test_bench_loop_short_repeated_run(capsys):
    # the solver that is not the default when its optional package is there (make test installs it)
    solver = "daqp" if importlib.util.find_spec("daqp") else "osqp"
    argv = ["--loop-duration", "0.4", "--loop-repeat", "2", "--loop-stall-duration", "0.2", "--loop-qp-solver", solver,
            "--loop-mpc-kernel", "numpy"]
    assert main(["bench", "--only", "loop", "--json", *argv]) == 0
    r = json.loads(capsys.readouterr().out)["benchmarks"]["loop"]
    # the loop flew the solver asked for (the session's resolved config), and says so
    assert r["qp_solver"] == solver and all(run_["loop"]["qp_solver"] == solver for run_ in r["runs"])
    # the keys readers had before this section
    for key in ("rate_hz", "duration_s", "controller", "loadavg_before", "loadavg_after", "floor", "loop"):
        assert key in r
    assert set(r["ratio_to_floor"]) == set(lt.RATIO_KEYS) and r["targets"] == lt.TARGETS
    assert {"ticks", "deadline_misses", "miss_fraction", "jitter_p99_us", "cpu_per_tick_us"} <= set(r["floor"])
    assert {"motor_commands", "rx_to_tx_p99_us", "recorder_dropped", "modes"} <= set(r["loop"])
    # the new ones
    assert r["repeat"] == 2 and len(r["runs"]) == 2 and r["stall_duration_s"] == 0.2
    for run_ in r["runs"]:
        # each half spins 0.1 s; a stall at its very end (the machine's, up to its longest gap) lengthens it
        for key, want in (("machine", 0.2), ("machine_before", 0.1)):
            m = run_[key]
            assert want <= m["wall_s"] <= want + 2 * (m["gap_max_us"] or 0.0) / 1e6 + 0.01, (key, m["wall_s"])
        if os.path.exists("/proc/thread-self/schedstat"):
            assert run_["machine"]["on_cpu_fraction"] is not None and run_["machine"]["hypervisor"] is not None
    per_run = [run_["loop"]["miss_fraction"] for run_ in r["runs"]]
    assert r["loop"]["miss_fraction"] == pytest.approx(sum(per_run) / 2)  # the median of two
    assert 0 <= r["machine"]["lost_fraction"] < 1
    assert set(r["target_status"]) == set(lt.TARGETS)
    # the floor + work baseline burns the loop's median compute per tick (so its rx->tx is at least that)
    for run_ in r["runs"]:
        fw = run_["floor_work"]
        assert fw["work_us"] == pytest.approx(run_["loop"]["compute_p50_us"], abs=0.001)
        assert fw["rx_to_tx_p50_us"] >= fw["work_us"] > 0
    assert set(r["ratio_to_floor_work"]) == set(lt.RATIO_KEYS)
    text = bl.format_text(r)
    assert f"(mpc, {solver}, numpy MPC tick, " in text and " estimator)" in text  # the solver, the tick, the estimate
    assert r["mpc_kernel"] == "numpy" and all(run_["loop"]["mpc_kernel"] == "numpy" for run_ in r["runs"])
    assert "per run:" in text and "machine: pure spin" in text and "targets (on the medians of 2 runs):" in text
    assert "floor + work (the loop's median compute" in text
    assert "late wake-ups" in text and "budget:" in text and "this machine holds up to" in text
    b = r["budget"]["companion"]
    assert b["cpu_per_tick_us"] >= r["loop"]["cpu_per_tick_us"] > 0 and b["max_rate_hz"] > 0
    work = r["budget"]["companion_work"]["cpu_per_tick_us"]
    assert r["loop"]["wait_cpu_per_tick_us"] >= 0 and work <= b["cpu_per_tick_us"]


def test_floor_work_lengthens_each_tick_by_the_work():
    """The "floor + work" baseline: every tick's rx->tx includes the burnt CPU time (here 300 us)."""
    echo, port = fl.echo_server()
    try:
        out = fl.floor_loop(500.0, 0.2, 300_000, port, work_ns=300_000)
    finally:
        fl.stop_echo(echo, port)
    assert out["ticks"] > 0 and min(out["rxtx"]) >= 300_000
