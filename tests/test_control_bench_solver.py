"""The solver benchmark runs end to end on a short horizon and reports every side it promises."""

import argparse

import pytest

from vtol_companion.bench import bench_solver, solver_baselines
from vtol_companion.control.config import FORMULATIONS
from vtol_companion.errors import ConfigError


def _args(**kw):
    base = dict(solver_horizons="5", solver_rate=250.0, solver_repeat=1, solver_baselines="off")
    base.update(kw)
    return argparse.Namespace(**base)


@pytest.mark.timeout(180)
def test_bench_reports_mpc_naive_and_formulations():
    res = bench_solver.run(_args())
    h = res["horizons"]["5"]
    for side in ("mpc", "mpc_no_shortcut", "naive_rebuild", "supervisor"):
        assert h[side]["tick"]["n"] > 0 and h[side]["tick"]["p99_us"] >= h[side]["tick"]["p50_us"] > 0
    assert h["mpc"]["not_solved"] == 0
    if "mpc_daqp" in h:  # qp_solver = "daqp" where the optional package is installed (the test extra has it)
        assert h["mpc_daqp"]["not_solved"] == 0 and h["mpc_daqp"]["osqp_fraction"] == h["mpc"]["osqp_fraction"]
    assert 0 < h["mpc"]["osqp_fraction"] < 1  # the sequence has constrained and unconstrained ticks
    assert h["mpc_no_shortcut"]["osqp_fraction"] == 1.0
    assert h["tinympc"]["status"] == "unavailable" and "disabled" in h["tinympc"]["reason"]
    assert h["qp_solvers"]["daqp"]["status"] == "unavailable"
    o = h["qp_solvers"]["osqp"]
    assert o["qp_ticks"] > 0 and o["not_solved"] == 0 and o["tick"]["n"] == o["qp_ticks"]
    assert set(res["formulations_at_H20"]) == set(FORMULATIONS)
    text = bench_solver.format_text(res)
    assert "naive_rebuild" in text and "tinympc" in text
    # the MPC tick the default does not run, beside it (or why not: no compiler here)
    other = h["mpc_other_kernel"]
    assert other.get("status") == "unavailable" or other["osqp_fraction"] == h["mpc"]["osqp_fraction"]
    sv = h["supervisor_other_mpc_kernel"]
    assert sv.get("status") == "unavailable" or sv["mpc_kernel"] != h["supervisor"]["mpc_kernel"]


def test_missing_tinympc_interpreter_is_reported_not_raised(tmp_path):
    out = solver_baselines.time_tinympc(str(tmp_path / "no-python"), None, None, [], 5)
    assert out["status"] == "unavailable" and "not found" in out["reason"]


@pytest.mark.parametrize("kw", [dict(solver_horizons="ten"), dict(solver_horizons="0"), dict(solver_repeat=0)])
def test_bad_options(kw):
    with pytest.raises(ConfigError, match="--solver-"):
        bench_solver.run(_args(**kw))
