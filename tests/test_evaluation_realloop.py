"""The real-loop evaluation scenarios in process: reproducible by seed, the link simulation delays what it
says, the JSON carries the cells and the per-run delay estimate."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vtol_companion.evaluation.campaign import Campaign, aggregate, execute
from vtol_companion.evaluation.realloop import CELLS, Cell, SimLink
from vtol_companion.evaluation.runner import run_one
from vtol_companion.evaluation.scenarios import CampaignSettings, RunSpec

pytestmark = pytest.mark.timeout(180)


def test_realloop_runs_are_reproducible_by_seed():
    spec = RunSpec("mpc", "roll", "delay", 0, 77, CampaignSettings(), cell="lossy")
    a, b = run_one(spec), run_one(spec)
    assert a.metrics == b.metrics and a.delay_estimate_s == b.delay_estimate_s
    np.testing.assert_array_equal(a.rate, b.rate)
    other = run_one(RunSpec("mpc", "roll", "delay", 0, 78, CampaignSettings(), cell="lossy"))
    assert not np.array_equal(a.rate, other.rate)  # the seed drives the link's draws and the plant's noise


def test_sim_link_delays_samples_and_commands_by_the_cell():
    link = SimLink(Cell("x", one_way_s=3e-3), np.random.default_rng(0), np.zeros(4))
    link.sample(0, "s0")
    assert not link.receive(2_000_000) and link.newest is None
    assert link.receive(3_000_000) and link.newest == "s0"
    link.send(0, np.ones(4))
    assert np.all(link.command_at(2_999_999) == 0.0) and np.all(link.command_at(3_000_000) == 1.0)
    assert link.clock.rtt_ns is None  # one TIMESYNC exchange so far: not yet reported


@pytest.mark.parametrize("cell", ["rt0ms", "rt8ms"])
def test_delay_estimate_is_within_one_tick_of_the_round_trip(cell):
    """The estimate (TIMESYNC age + identified latency) against the cell's configured round trip; at 0 ms the
    sample phase of the simulated link adds up to one period of age, which the estimate also sees."""
    res = run_one(RunSpec("mpc", "roll", "delay", 0, 5, CampaignSettings(), cell=cell))
    rt = next(c for c in CELLS["delay"] if c.name == cell).round_trip_s
    assert abs(res.delay_estimate_s - rt) <= 4e-3, (res.delay_estimate_s, rt)
    assert res.metrics["settling_time_5pct_s"] is not None


def test_campaign_json_adds_cells_and_delay_estimates():
    camp = Campaign(runs=2, axes=("roll",), controllers=("mpc",), scenarios=("table1", "delay"))
    results = execute(camp.specs(), workers=1, progress=False)
    doc = aggregate(results, camp, {"roll": 0.044})["doc"]
    table1 = [r for r in doc["results"] if r["scenario"] == "table1"]
    delay = [r for r in doc["results"] if r["scenario"] == "delay"]
    assert len(table1) == 1 and "cell" not in table1[0]  # today's entries keep exactly their keys
    assert [r["cell"] for r in delay] == [c.name for c in CELLS["delay"]]
    for r in delay:
        assert len(r["delay_estimate_s"]["runs"]) == 2
        assert r["round_trip_s"] is not None and r["rotor_limit_fraction"]["mean"] is not None
    json.dumps(doc, allow_nan=False)


@pytest.mark.parametrize("cell", [c.name for c in CELLS["noise"]])
def test_live_noise_cells_give_the_sitl_their_noise_and_low_pass(cell):
    """--live flies the noise cells on vtol-sitl: its arguments carry the airframe flown, the cell's per-axis
    noise at the SITL's physics rate, the cell's gyro low-pass and attitude drift (what the in-process plant gets)."""
    from sitl_plant.cli import _gyro_noise, build_parser
    from vtol_companion.evaluation.live import LIVE_PHYSICS_RATE_HZ, _sitl_argv
    from vtol_companion.evaluation.realloop import cell_of

    c = cell_of("noise", cell)
    args = build_parser().parse_args(_sitl_argv(c, 3, 0.2, "px4-sih-quadx")[3:])
    assert args.airframe == "px4-sih-quadx"  # the vehicle the controller's file describes, not the SITL's default
    assert _gyro_noise(args.gyro_noise) == pytest.approx(c.gyro_std_at(LIVE_PHYSICS_RATE_HZ), rel=1e-5)
    assert args.gyro_lowpass == c.gyro_lowpass_hz and args.physics_rate == LIVE_PHYSICS_RATE_HZ
    assert args.attitude_drift_tau == c.attitude_drift_tau_s  # the angles integrate the gyro (px4-sih: 3 s)


def test_mean_response_tracks_the_step_that_noisy_runs_hide():
    """The px4 noise cell: single runs leave the 5 % band late in the hold (the noise the loop lets through,
    about 0.017 rad/s here, is 1.4 sigma of the band), while the mean of the runs settles as fast as the
    noise-free step; the spread about the mean is the rate noise. ``aggregate`` takes the noise scenario's own
    step time (0.6 s in process). Then the metric on a synthetic set: a first-order step plus independent
    noise per run, whose late part moves (so a spread about the reference would not equal one about the mean)."""
    from vtol_companion.evaluation.campaign import mean_response
    from vtol_companion.evaluation.realloop import NOISE_STEP_TIME_S
    from vtol_companion.evaluation.results import RunResult
    from vtol_companion.evaluation.scenarios import STEP_TIME_S

    specs = [RunSpec("mpc", "roll", "noise", i, 100 + i, CampaignSettings(), cell="px4") for i in range(6)]
    rs = [run_one(s) for s in specs]
    single = [r.metrics["settling_time_5pct_s"] or 0.5 for r in rs]
    mr = mean_response(rs, NOISE_STEP_TIME_S, 0.5)
    assert mr["settling_time_5pct_s"] < 0.1 < np.mean(single), (mr, single)
    assert 0.005 < mr["rate_noise_about_mean_radps"] < 0.05 and mr["runs_used"] == 6
    camp = Campaign(runs=6, axes=("roll",), controllers=("mpc",), scenarios=("noise",))
    entry = next(d for d in aggregate(rs, camp, {})["doc"]["results"] if d["cell"] == "px4")
    assert entry["mean_response"] == mr  # the step at 0.6 s, not the table1 step's 0.1 s

    t = np.arange(0, 0.6, 0.004)
    clean = np.where(t >= STEP_TIME_S, 0.5 * (1 - np.exp(-(t - STEP_TIME_S) / 0.01)), 0.0)
    clean = clean + np.where(t >= 0.35, 0.01 * np.sin(40.0 * t), 0.0)  # within the band, not flat
    rng = np.random.default_rng(0)
    base = rs[0]
    fake = [RunResult(**{**base.__dict__, "spec": RunSpec("mpc", "roll", "delay", i, i, CampaignSettings(),
                                                          cell="x"),
                         "t_s": t.astype(np.float32),
                         "rate": (clean + 0.03 * rng.standard_normal(t.size)).astype(np.float32)})
            for i in range(400)]
    m = mean_response(fake, STEP_TIME_S, 0.5)
    assert m["settling_time_5pct_s"] == pytest.approx(0.03, abs=0.006)  # 3 tau of the clean step
    assert m["rate_noise_about_mean_radps"] == pytest.approx(0.03, rel=0.05)
    bad = [*fake[:3], RunResult(**{**fake[3].__dict__, "rate": np.full(t.size, np.nan, dtype=np.float32)})]
    assert mean_response(bad, STEP_TIME_S, 0.5)["runs_used"] == 3  # a non-finite run is left out, not all
    assert mean_response(fake[:1], STEP_TIME_S, 0.5)["settling_time_5pct_s"] is None  # one run: no mean


@pytest.mark.e2e
@pytest.mark.realtime
def test_one_live_run_through_the_proxy_reports_its_response_delay_and_how_the_loop_kept_time(tmp_path):
    """`evaluate --live`'s run, end to end: a fresh real-time vtol-sitl, tools/lossy_proxy.py with the rt4ms
    cell's 2 +- 1 ms each way, the runtime session; the result carries the step response on the measured rates,
    the delay estimate, and the loop's own timing (deadline misses, wake-to-send compute) that tells a loaded
    machine from a bad controller. The fields and their ranges only: one real-time run's response depends on the
    machine's load (the figures belong to `evaluate --live`)."""
    from vtol_companion.evaluation.campaign import write_csv
    from vtol_companion.evaluation.live import run_live

    spec = RunSpec("mpc", "roll", "delay", 0, 11, CampaignSettings(live=True), cell="rt4ms")
    res = run_live(spec)
    assert np.isfinite(res.metrics["overshoot"]) and res.metrics["rise_time_s"] is not None  # the rate responded
    assert 0.0 < res.delay_estimate_s <= 0.048, res.delay_estimate_s  # 4 ms proxy + the loop's own; <= the cap
    assert 0.0 <= res.deadline_miss_fraction <= 1.0
    assert 0.0 < res.tick_time_p50_s <= res.tick_time_p99_s  # the loop's compute, wake to send (no timing bound)
    camp = Campaign(runs=1, axes=("roll",), controllers=("mpc",), scenarios=("delay",), settings=spec.settings)
    entry = next(d for d in aggregate([res], camp, {})["detail"] if d.get("cell") == "rt4ms")
    assert entry["deadline_miss_fraction"]["mean"] == pytest.approx(res.deadline_miss_fraction)
    path = tmp_path / "runs.csv"
    write_csv(path, [res])
    header, row = path.read_text().splitlines()[:2]
    assert header.split(",")[-2:] == ["cell", "deadline_miss_fraction"]
    assert row.split(",")[-2] == "rt4ms" and float(row.split(",")[-1]) == pytest.approx(res.deadline_miss_fraction)
