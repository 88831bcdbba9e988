"""qp_solver = "daqp": the same MPC with its QP solved by DAQP is the QP's exact solution (OSQP's at tight
tolerances), on the benchmark's constrained closed-loop sequence and with an input offset; the setting is
validated and a missing package is a ConfigError naming it."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest

from vtol_companion.airframe import load_airframe
from vtol_companion.bench.bench_solver import record_sequence
from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.factory import build_rate_model
from vtol_companion.control.mpc import MpcController
from vtol_companion.errors import ConfigError

BASE = ControllerConfig()
TIGHT = dataclasses.replace(BASE, osqp_eps_abs=1e-9, osqp_eps_rel=1e-9, osqp_max_iter=50000, osqp_polish=True)


@pytest.fixture(scope="module")
def model_and_sequence():
    model = build_rate_model(load_airframe("f450"), 250.0, BASE)
    return model, record_sequence(model, BASE, ticks=700)  # roll to the +35 deg limit, held, and reversed


def _controller(model, config):
    mpc = MpcController(model, config)
    mpc.set_time_limit(None)
    return mpc


@pytest.mark.timeout(120)
def test_daqp_gives_the_qp_solution_on_a_constrained_sequence(model_and_sequence):
    pytest.importorskip("daqp")
    model, seq = model_and_sequence
    daqp_mpc = _controller(model, dataclasses.replace(BASE, qp_solver="daqp"))
    exact = _controller(model, TIGHT)
    default = _controller(model, BASE)
    qp_ticks = 0
    worst_default = 0.0
    for x, r in seq:
        got, want, osqp = daqp_mpc.solve(x, r), exact.solve(x, r), default.solve(x, r)
        assert got.ok and got.status == "solved"
        np.testing.assert_allclose(got.u_radps2 / model.u_scale, want.u_radps2 / model.u_scale, atol=1e-6)
        qp_ticks += got.iterations > 0
        worst_default = max(worst_default, float(np.max(np.abs(osqp.u_radps2 - want.u_radps2) / model.u_scale)))
    assert qp_ticks > 100  # the sequence really exercises the solver (the shortcut solves the rest)
    assert worst_default > 1e-3  # and the default OSQP tolerances do leave a difference there


@pytest.mark.timeout(60)
def test_daqp_with_an_input_offset_and_after_a_reset(model_and_sequence):
    pytest.importorskip("daqp")
    model, seq = model_and_sequence
    daqp_mpc = _controller(model, dataclasses.replace(BASE, qp_solver="daqp"))
    exact = _controller(model, TIGHT)
    offset = np.full(model.m, 0.05)
    for k, (x, r) in enumerate(seq[:300]):
        if k == 150:
            daqp_mpc.reset()
            exact.reset()
        got, want = daqp_mpc.solve(x, r, input_offset_s=offset), exact.solve(x, r, input_offset_s=offset)
        assert got.ok
        np.testing.assert_allclose(got.u_radps2 / model.u_scale, want.u_radps2 / model.u_scale, atol=1e-6)


def test_qp_solver_setting_is_validated():
    with pytest.raises(ConfigError, match=r"controller\.qp_solver: must be one of osqp, daqp"):
        dataclasses.replace(BASE, qp_solver="cvxpy")


def test_a_missing_daqp_package_is_a_config_error_naming_the_setting(monkeypatch, model_and_sequence):
    model, _ = model_and_sequence
    monkeypatch.setitem(sys.modules, "daqp", None)  # import daqp raises ImportError
    with pytest.raises(ConfigError, match=r"qp_solver = 'daqp'.*not installed"):
        MpcController(model, dataclasses.replace(BASE, qp_solver="daqp"))
