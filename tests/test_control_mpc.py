"""MPC: equals the LQR when no constraint is active, holds the constraints when they are, never raises."""

import dataclasses

import numpy as np
import pytest

from vtol_companion.airframe import load_airframe
from vtol_companion.control.config import FORMULATIONS, ControllerConfig
from vtol_companion.control.factory import build_rate_model
from vtol_companion.control.faults import FaultInjector, FaultyMpc, InjectedFaultError
from vtol_companion.control.lqr import LqrController
from vtol_companion.control.mpc import MpcController
from vtol_companion.errors import ConfigError
from vtol_companion.evaluation.scenarios import COMMAND_MARGIN_FRAC

RATE_HZ = 250.0
# Tight tolerances and polishing: the comparison is about the QP's construction, not ADMM accuracy.
EXACT = dict(unconstrained_shortcut=False, osqp_polish=True, osqp_eps_abs=1e-9, osqp_eps_rel=1e-9, osqp_max_iter=20000)


@pytest.fixture(scope="module")
def model():
    return build_rate_model(load_airframe("f450"), RATE_HZ, ControllerConfig())


def _small_state(model, rng):
    """A state near hover (rates ~0.01 rad/s, rotors ~1 rad/s off trim): no constraint active."""
    x = np.zeros(model.n)
    for i, name in enumerate(model.state_names):
        if name in ("phi", "theta"):
            x[i] = rng.normal(0, 0.01) / model.x_scale[i]
        elif name.endswith("_dot"):
            x[i] = rng.normal(0, 0.01)
        else:
            x[i] = rng.normal(0, 1.0) / model.x_scale[i]
    return x


@pytest.mark.parametrize("slew", [0.0, 1000.0])
@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_unconstrained_mpc_equals_lqr(model, formulation, slew):
    cfg = dataclasses.replace(ControllerConfig(), formulation=formulation, time_limit_fraction=1.0, q_rotor_slew=slew,
                              **EXACT)
    mpc = MpcController(model, cfg)
    mpc._solver.update_settings(time_limit=10.0)  # accuracy test, not a timing test
    lqr = LqrController(model, cfg)
    rng = np.random.default_rng(4)
    for _ in range(5):
        x = _small_state(model, rng)
        r = model.reference_vector(*rng.normal(0, 0.01, 3), 1.0 + rng.normal(0, 0.002))
        res = mpc.solve(x, r)
        assert res.status == "solved" and res.iterations > 0  # OSQP really ran
        u_lqr = lqr.control(x, r)
        u_mpc = model.u_scaled(res.u_radps2)
        np.testing.assert_allclose(u_mpc, u_lqr, rtol=1e-4, atol=1e-4 * np.max(np.abs(u_lqr)))


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_shortcut_gives_the_qp_solution(model, formulation):
    base = dataclasses.replace(ControllerConfig(), formulation=formulation, **EXACT)
    with_sc = MpcController(model, dataclasses.replace(base, unconstrained_shortcut=True))
    without = MpcController(model, base)
    without._solver.update_settings(time_limit=10.0)
    x = _small_state(model, np.random.default_rng(1))
    r = model.reference_vector(0.01, 0.0, -0.01, 1.0)
    a, b = with_sc.solve(x, r), without.solve(x, r)
    assert a.iterations == 0 and a.ok and b.ok
    np.testing.assert_allclose(a.u_radps2, b.u_radps2, rtol=1e-6, atol=1e-3)


def _linear_closed_loop(model, cfg, steps, step_radps=0.5, axis=0):
    mpc = MpcController(model, cfg)
    mpc._solver.update_settings(time_limit=10.0)  # lockstep: wall-clock limits are the supervisor's business
    x = np.zeros(model.n)
    us, angles, statuses = [], [], []
    ai = [model.state_names.index("phi"), model.state_names.index("theta")]
    for k in range(steps):
        ref = [0.0, 0.0, 0.0]
        ref[axis] = step_radps if k >= 25 else 0.0
        res = mpc.solve(x, model.reference_vector(*ref, 1.0))
        statuses.append(res.status)
        us.append(res.u_radps2)
        x = model.A @ x + model.B @ model.u_scaled(res.u_radps2)
        angles.append(x[ai] * model.x_scale[ai])
    return np.array(us), np.array(angles), statuses


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_attitude_limit_and_rotor_range_hold_on_the_linear_model(model, formulation):
    cfg = dataclasses.replace(ControllerConfig(), formulation=formulation)
    us, angles, statuses = _linear_closed_loop(model, cfg, steps=400)
    assert all(s == "solved" for s in statuses)
    a_max = model.attitude_max_rad
    assert np.max(np.abs(angles)) <= a_max + np.radians(0.5)
    assert np.max(np.abs(angles[:, 0])) > a_max - np.radians(1.0)  # it did reach the limit (the test bites)
    # ADMM's tolerance (eps_abs + eps_rel * |Az|) allows small excursions; the evaluation's margin (0.5 %)
    tol = COMMAND_MARGIN_FRAC * model.u_scale
    assert us.min() >= -tol and us.max() <= model.u_scale + tol


def test_blocked_with_every_step_free_is_the_sparse_oracle_when_constraints_are_active(model):
    """The default layout with a free input and every constraint at every step is the same QP as the direct
    transcription (states as variables), so both give the same first input, also at the attitude limit and
    the rotor box. (This is what the removed "prestabilised" layout was: its three tests run here.)"""
    N = ControllerConfig().horizon
    full = dict(EXACT, time_limit_fraction=1.0)
    blocked = MpcController(model, dataclasses.replace(ControllerConfig(), input_blocks=N, angle_constraint_steps=N,
                                                       **full))  # fmt: skip
    sparse = MpcController(model, dataclasses.replace(ControllerConfig(), formulation="sparse", **full))
    for mpc in (blocked, sparse):
        mpc._solver.update_settings(time_limit=10.0)
    phi = model.state_names.index("phi")
    active = 0
    for roll_deg, p_ref in ((0.0, 0.01), (30.0, 0.5), (34.5, 1.0), (-34.0, -1.0)):
        x = np.zeros(model.n)
        x[phi] = np.radians(roll_deg) / model.x_scale[phi]
        r = model.reference_vector(p_ref, 0.0, 0.0, 1.0)
        a, b = blocked.solve(x, r), sparse.solve(x, r)
        assert a.status == b.status == "solved"
        np.testing.assert_allclose(a.u_radps2, b.u_radps2, rtol=1e-5, atol=1e-5 * model.u_scale)
        active += a.slack_max > 0 or bool(np.any(a.u_radps2 <= 1e-3 * model.u_scale))
        active += bool(np.any(a.u_radps2 >= (1 - 1e-3) * model.u_scale))
    assert active  # some constraint was active: the comparison is not the unconstrained (LQR) one


def test_faults_corrupt_the_result_without_raising(model):
    """Fault injection wraps the controller (FaultyMpc); the controller itself has no fault path."""
    schedule = {0: "time_limit", 1: "infeasible", 2: "nonfinite", 3: "exception"}
    mpc = FaultyMpc(MpcController(model, ControllerConfig()), FaultInjector(schedule=schedule))
    x, r = np.zeros(model.n), model.reference_vector(0.1, 0, 0, 1.0)
    for fault, status in (("time_limit", "time_limit"), ("infeasible", "infeasible"), ("nonfinite", "nonfinite")):
        res = mpc.solve(x, r)
        assert not res.ok and res.status == status and mpc.last_fault == fault
    assert np.isnan(res.u_radps2).all()
    with pytest.raises(InjectedFaultError):
        mpc.solve(x, r)
    assert mpc.solve(x, r).ok and mpc.last_fault is None  # and it recovers at once


@pytest.mark.parametrize("adaptive_rho", [False, True])
def test_a_reset_controller_solves_as_a_fresh_one(model, adaptive_rho):
    """After reset() the OSQP ticks are a fresh controller's, iteration for iteration: the compiled tick's start-up
    check runs ~200 solves and then resets, and a flight must not depend on whether it ran (it did: a fresh
    controller warm-started from its warm-up solve and reset() from hover; an adapted rho was kept)."""
    cfg = ControllerConfig(unconstrained_shortcut=False, osqp_adaptive_rho=adaptive_rho, mpc_kernel="numpy")
    rng = np.random.default_rng(3)
    probe = [(2.0 * rng.standard_normal(model.n), 2.0 * rng.standard_normal(model.p)) for _ in range(5)]

    def ticks(mpc):
        results = [mpc.solve(x.copy(), d.copy()) for x, d in probe]
        return [(r.status, r.iterations, r.u_radps2.tolist()) for r in results]

    def controller():
        mpc = MpcController(model, cfg)
        mpc.set_time_limit(None)  # (a time-limited solve depends on the machine's load)
        return mpc

    fresh = ticks(controller())
    used = controller()
    for _ in range(200):
        used.solve(3.0 * rng.standard_normal(model.n), 3.0 * rng.standard_normal(model.p))
    used.reset()
    assert ticks(used) == fresh
    assert any(it > 0 for _, it, _ in fresh)  # (OSQP ticks, not shortcuts)


def test_nonfinite_input_is_a_status_not_an_exception(model):
    mpc = MpcController(model, ControllerConfig())
    x = np.zeros(model.n)
    x[0] = np.nan
    res = mpc.solve(x, model.reference_vector(0, 0, 0, 1.0))
    assert not res.ok and res.status == "nonfinite_input"


def test_the_rotor_slew_weight_spreads_a_step_over_several_periods(model):
    """A 0.5 rad/s roll step from hover (the LQR, i.e. the unconstrained MPC): without the slew weight the first
    command is a large pulse that collapses or reverses the next period; with it the first command is less than
    half as large and decays gradually without reversing."""
    def first_commands(slew):
        cfg = dataclasses.replace(ControllerConfig(), q_rotor_slew=slew)
        lqr = LqrController(model, cfg)
        A, B = model.A, model.B
        x = np.zeros(model.n)
        r = model.reference_vector(0.5, 0.0, 0.0, 1.0)
        out = []
        for _ in range(6):
            u = lqr.control(x, r)
            out.append(u)
            x = A @ x + B @ u
        return np.array(out)

    sharp, smooth = first_commands(0.0), first_commands(1000.0)
    assert np.max(np.abs(smooth[0])) < 0.5 * np.max(np.abs(sharp[0]))
    rotor = int(np.argmax(np.abs(sharp[0])))
    assert np.sign(sharp[1, rotor]) != np.sign(sharp[0, rotor]) or abs(sharp[1, rotor]) < 0.5 * abs(sharp[0, rotor])
    # the same rotor: no reversal, and a gradual decay (each period at least 80 % of the one before)
    assert np.all(np.sign(smooth[:, rotor]) == np.sign(smooth[0, rotor]))
    assert np.all(np.abs(smooth[1:, rotor]) >= 0.8 * np.abs(smooth[:-1, rotor]))
    # the collective is not slew-weighted: a thrust step (a take-off, an altitude correction) is answered alike
    def thrust_step(slew):
        lqr = LqrController(model, dataclasses.replace(ControllerConfig(), q_rotor_slew=slew))
        x, r, out = np.zeros(model.n), model.reference_vector(0.0, 0.0, 0.0, 1.2), []
        for _ in range(6):
            u = lqr.control(x, r)
            out.append(u)
            x = model.A @ x + model.B @ u
        return np.array(out)

    np.testing.assert_allclose(thrust_step(1000.0), thrust_step(0.0), atol=1e-7)
    with pytest.raises(ConfigError, match="q_rotor_slew"):
        ControllerConfig(q_rotor_slew=-1.0)
    with pytest.raises(ConfigError, match=r"q_rotor_slew.*needs rotor_lag"):
        ControllerConfig(q_rotor_slew=10.0, rotor_lag=False)
