"""Evaluation: the constraint scenario shows what the MPC holds and the LQR does not; the time-optimal
bound is a real lower bound; the campaign's JSON has exactly the issue's shape; bad input fails cleanly."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from vtol_companion.airframe import load_airframe
from vtol_companion.cli import main
from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.factory import build_rate_model
from vtol_companion.errors import ConfigError
from vtol_companion.evaluation.campaign import Campaign, aggregate, execute, run_campaign
from vtol_companion.evaluation.runner import run_one
from vtol_companion.evaluation.scenarios import ANGLE_MARGIN_RAD, CampaignSettings, RunSpec, run_seed
from vtol_companion.evaluation.time_optimal import TimeOptimalBound, time_optimal_bounds

SETTINGS = CampaignSettings(noise=0.2)


@pytest.fixture(scope="module")
def model():
    return build_rate_model(load_airframe("f450"), 250.0, ControllerConfig())


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_constraint_scenario_mpc_holds_35_deg_and_the_lqr_does_not(axis):
    limit = load_airframe("f450").attitude_max_rad
    for run in range(2):
        seed = run_seed(0, "constraint", axis, run)
        mpc = run_one(RunSpec("mpc", axis, "constraint", run, seed, SETTINGS))
        lqr = run_one(RunSpec("lqr", axis, "constraint", run, seed, SETTINGS))
        assert mpc.max_angle_rad <= limit + ANGLE_MARGIN_RAD
        assert mpc.max_angle_rad > limit - math.radians(1.0)  # it went to the limit, not somewhere safe
        assert not mpc.command_out_of_range and not mpc.violation and mpc.fallbacks == 0
        assert mpc.osqp_ticks > 0  # the constraint was active: OSQP, not the shortcut, decided
        assert lqr.max_angle_rad > math.radians(50.0)
        assert lqr.angle_violation


def test_table1_run_settles_and_lockstep_runs_are_reproducible():
    spec = RunSpec("mpc", "yaw", "table1", 0, 123, SETTINGS)
    a, b = run_one(spec), run_one(spec)
    assert a.metrics == b.metrics
    np.testing.assert_array_equal(a.rate, b.rate)
    assert 0.0 < a.metrics["settling_time_s"] < 0.2
    assert a.metrics["overshoot"] < 0.05


def test_time_optimal_bound_is_monotone_and_below_the_controllers(model):
    bound = TimeOptimalBound(model, "roll", 0.5, steps=50)
    k = bound.settling_samples()
    assert k is not None and 1 < k < 50
    assert bound.feasible(k) and not bound.feasible(k - 1)
    spec = RunSpec("lqr", "roll", "table1", 0, 1, CampaignSettings(noise=0.0))
    assert run_one(spec).metrics["settling_time_s"] >= k * model.dt_s - 1e-12


def test_time_optimal_bound_grows_with_the_step(model):
    small = time_optimal_bounds(model, 0.1, 0.2, axes=("yaw",))["yaw"]
    large = time_optimal_bounds(model, 2.0, 0.2, axes=("yaw",))["yaw"]
    assert 0 < small <= large  # saturation makes big steps slower


def test_campaign_json_has_exactly_the_issue_keys():
    camp = Campaign(runs=2, axes=("roll",), scenarios=("table1",), settings=CampaignSettings(noise=0.2))
    results = execute(camp.specs(), workers=1, progress=False)
    doc = aggregate(results, camp, {"roll": 0.044})["doc"]
    assert set(doc) == {"results", "time_optimal_s", "paper_table1_s"}
    assert len(doc["results"]) == 2
    for r in doc["results"]:
        assert set(r) == {
            "controller",
            "axis",
            "scenario",
            "settling_time_s",
            "settling_time_5pct_s",
            "overshoot",
            "violations",
            "fallbacks",
        }
        assert set(r["settling_time_s"]) == {"mean", "std"} and set(r["overshoot"]) == {"mean"}
        assert r["scenario"] == "table1" and r["axis"] == "roll" and r["controller"] in ("mpc", "lqr")
    assert doc["paper_table1_s"]["mpc"]["yaw"] == 0.05
    json.dumps(doc, allow_nan=False)  # valid JSON: unsettled means are null, never NaN


@pytest.mark.timeout(180)
@pytest.mark.parametrize("executor", ["local", "dask"])
def test_executors_give_the_same_results(executor):
    camp = Campaign(runs=2, axes=("yaw",), controllers=("lqr",), scenarios=("table1",))
    serial = execute(camp.specs(), workers=1, progress=False)
    parallel = execute(camp.specs(), executor=executor, workers=2, progress=False)
    assert [r.metrics for r in serial] == [r.metrics for r in parallel]


def test_cli_json_end_to_end(capsys, tmp_path):
    args = ["--runs", "1", "--axes", "yaw", "--scenarios", "table1", "--workers", "1", "--json", "--no-progress"]
    rc = main(["evaluate", *args, "--out", str(tmp_path)])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert [r["controller"] for r in doc["results"]] == ["mpc", "lqr"]
    assert doc["time_optimal_s"]["yaw"] > 0
    for name in ("runs.csv", "summary.json", "figure4.png"):
        assert (tmp_path / name).stat().st_size > 0


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--axes", "roll,spin"], "--axes: unknown value 'spin'"),
        (["--controllers", "pid"], "--controllers: unknown value 'pid'"),
        (["--runs", "0"], "--runs"),
        (["--noise", "-1"], "--noise"),
        (["--scheduler", "tcp://127.0.0.1:1"], "--scheduler"),
        (["--executor", "dask", "--scheduler", "bad:addr"], "--scheduler: cannot connect to 'bad:addr'"),
        (["--airframe", "nope"], "airframe 'nope'"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(capsys, argv, needle):
    assert main(["evaluate", "--no-progress", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vtol-companion evaluate: error:") and needle in err[0]


def test_campaign_validates_directly():
    with pytest.raises(ConfigError, match="--scenarios"):
        Campaign(scenarios=("windy",))
    with pytest.raises(ConfigError, match="--executor"):
        execute([], executor="slurm")


def test_run_campaign_reports_the_bound_first():
    seen = {}
    camp = Campaign(runs=1, axes=("yaw",), controllers=("lqr",), scenarios=("table1",))
    _, summary, _ = run_campaign(camp, workers=1, progress=False, on_bounds=seen.update)
    assert seen["yaw"] == summary["doc"]["time_optimal_s"]["yaw"]


def test_cli_names_only_the_files_it_wrote(capsys, tmp_path):
    """A table1-only campaign writes no constraint figure, and says so by not naming one."""
    args = ["--runs", "1", "--axes", "yaw", "--controllers", "lqr", "--scenarios", "table1", "--workers", "1",
            "--no-progress", "--out", str(tmp_path)]  # fmt: skip
    assert main(["evaluate", *args]) == 0
    wrote = [line for line in capsys.readouterr().err.splitlines() if line.startswith("wrote ")]
    named = [p.strip() for p in wrote[0].removeprefix("wrote ").split(",")]
    assert sorted(Path(p).name for p in named) == ["figure4.png", "runs.csv", "summary.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["figure4.png", "runs.csv", "summary.json"]
