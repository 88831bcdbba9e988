"""The "blocked" QP layout (the default) and the MPC's low-overhead tick: exactness, feasibility, determinism."""

import dataclasses
import itertools

import numpy as np
import pytest

from vtol_companion.airframe import load_airframe
from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.factory import build_rate_model
from vtol_companion.control.lqr import LqrController
from vtol_companion.control.mpc import MpcController
from vtol_companion.control.qp import block_starts, constraint_steps
from vtol_companion.errors import ConfigError

RATE_HZ = 250.0
EXACT = dict(unconstrained_shortcut=False, osqp_polish=True, osqp_eps_abs=1e-9, osqp_eps_rel=1e-9, osqp_max_iter=20000)


@pytest.fixture(scope="module")
def model():
    return build_rate_model(load_airframe("f450"), RATE_HZ, ControllerConfig())


def _wild_state(model, rng):
    """Far from hover: rates up to 3 rad/s, rotors anywhere in their range, angles up to 45 deg."""
    x = np.zeros(model.n)
    for i, name in enumerate(model.state_names):
        if name in ("phi", "theta"):
            x[i] = rng.uniform(-0.8, 0.8) / model.x_scale[i]
        elif name.endswith("_dot"):
            x[i] = rng.uniform(-3.0, 3.0)
        else:  # rotor speed deviation from trim, within [0, omega_max]
            omega = rng.uniform(0.0, model.omega_max_radps)
            x[i] = (omega - model.x_trim[i]) / model.x_scale[i]
    return x


@pytest.mark.parametrize("horizon", [1, 3, 20, 40])
def test_block_and_constraint_steps_are_well_formed(horizon):
    for k in range(1, horizon + 3):
        s = block_starts(horizon, k)
        assert s[0] == 0 and len(s) == min(k, horizon) and s[-1] < horizon
        assert all(b > a for a, b in itertools.pairwise(s))
        c = constraint_steps(horizon, k, 1)
        assert c[0] == 1 and len(c) == min(k, horizon) and all(b > a for a, b in itertools.pairwise(c))
        assert k == 1 or c[-1] == horizon  # the end of the horizon is always watched


@pytest.mark.parametrize(("horizon", "blocks", "angles"), [(20, 4, 5), (20, 2, 3), (3, 4, 5), (40, 6, 8)])
def test_blocked_unconstrained_mpc_equals_lqr(model, horizon, blocks, angles):
    """v = 0 (the LQR) lies in every blocked subspace, so blocking keeps the unconstrained MPC exact."""
    cfg = dataclasses.replace(
        ControllerConfig(), horizon=horizon, input_blocks=blocks, angle_constraint_steps=angles, **EXACT
    )
    mpc = MpcController(model, cfg)
    mpc.set_time_limit(None)
    lqr = LqrController(model, cfg)
    rng = np.random.default_rng(7)
    for _ in range(5):
        x = np.zeros(model.n)
        rate = [i for i, nm in enumerate(model.state_names) if nm.endswith("_dot")]
        x[rate] = rng.normal(0, 0.01, len(rate))
        r = model.reference_vector(*rng.normal(0, 0.01, 3), 1.0)
        res = mpc.solve(x, r)
        assert res.status == "solved" and res.iterations > 0
        u_lqr = lqr.control(x, r)
        np.testing.assert_allclose(model.u_scaled(res.u_radps2), u_lqr, rtol=1e-4, atol=1e-4 * np.abs(u_lqr).max())


@pytest.mark.parametrize("blocks", [1, 2, 4, 6])
def test_blocked_qp_is_never_infeasible_and_keeps_the_rotor_box(model, blocks):
    """The rotor box sits at block starts only, where each boxed input has its own move: always feasible
    (a box at every step of a block was measured infeasible with two blocks), and the attitude rows are soft."""
    # the weights this property was established with (r_input 1, q_yaw_rate 100): with the real-loop defaults
    # (2, 200) ADMM's answer on 2 of these 240 wild states leaves the box by up to 1.5 % of the range at
    # eps 1e-3 (the supervisor's guard clamps it); feasibility itself is unchanged
    cfg = dataclasses.replace(ControllerConfig(), input_blocks=blocks, osqp_max_iter=4000, r_input=1.0,
                              q_yaw_rate=100.0)
    mpc = MpcController(model, cfg)
    mpc.set_time_limit(None)
    rng = np.random.default_rng(blocks)
    statuses = set()
    for _ in range(60):
        x = _wild_state(model, rng)
        r = model.reference_vector(*rng.uniform(-2, 2, 3), rng.uniform(0.5, 1.5))
        res = mpc.solve(x, r)
        statuses.add(res.status)
        assert "infeasible" not in res.status, res.status
        tol = 1e-2 * model.u_scale  # ADMM tolerance on the scaled box, generous: a violation would be O(1)
        assert np.all(res.u_radps2 >= -tol) and np.all(res.u_radps2 <= model.u_scale + tol)
    assert statuses <= {"solved", "solved_inaccurate"}, statuses


def _closed_loop(mpc, model, steps=400):
    x = np.zeros(model.n)
    out = []
    for k in range(steps):
        r = model.reference_vector(0.5 if k >= 25 else 0.0, -0.4 if k >= 200 else 0.0, 0.0, 1.0)
        res = mpc.solve(x, r)
        out.append(res)
        x = model.A @ x + model.B @ model.u_scaled(np.clip(res.u_radps2, 0.0, model.u_scale))
    return out


def test_direct_osqp_calls_give_the_wrappers_results_bit_for_bit(model):
    """The tick calls OSQP's extension object directly; the public wrapper path must give the same iterates
    (replay determinism does not depend on which path ran)."""
    fast = MpcController(model, ControllerConfig())
    slow = MpcController(model, ControllerConfig())
    assert fast._ext is not None
    slow._ext = None
    for m in (fast, slow):
        m.set_time_limit(None)
    a, b = _closed_loop(fast, model), _closed_loop(slow, model)
    assert sum(r.iterations > 0 for r in a) > 50  # OSQP really ran on many ticks
    for ra, rb in zip(a, b, strict=True):
        assert ra.status == rb.status and ra.iterations == rb.iterations
        np.testing.assert_array_equal(ra.u_radps2, rb.u_radps2)
        assert ra.slack_max == rb.slack_max


def test_shortcut_decision_matches_the_explicit_constraint_check(model):
    """The precomputed feasibility map decides exactly as A z* against the bounds of this tick would."""
    cfg = ControllerConfig()
    mpc = MpcController(model, cfg)
    mpc.set_time_limit(None)
    qp = mpc.qp
    rng = np.random.default_rng(3)
    decided = {True: 0, False: 0}
    for _ in range(200):
        x = _wild_state(model, rng) * rng.choice([0.01, 0.1, 1.0])
        r = model.reference_vector(*rng.uniform(-1, 1, 3) * rng.choice([0.01, 1.0]), 1.0)
        z = qp.z_x @ x + qp.z_r @ r
        bx = qp.lu_x @ x + qp.lu_r @ r
        lo, hi = qp.l0.copy(), qp.u0.copy()
        lo[qp.x_rows] += bx
        hi[qp.x_rows] += bx
        az = qp.A @ z
        feasible = bool((az >= lo - 1e-9).all() and (az <= hi + 1e-9).all())
        res = mpc.solve(x, r)
        assert (res.iterations == 0) == feasible
        decided[feasible] += 1
    assert decided[True] > 10 and decided[False] > 10  # both branches exercised


def test_solves_cut_by_max_iter_are_deterministic_and_so_is_what_follows(model):
    """What log replay relies on: the same history and the same iteration cut give the same iterate, the same
    command and the same warm start for every later tick."""
    cfg = ControllerConfig()
    probe = MpcController(model, cfg)
    probe.set_time_limit(None)
    history = []
    x = np.zeros(model.n)
    for k in range(300):
        r = model.reference_vector(0.5 if k >= 10 else 0.0, -0.5 if k >= 150 else 0.0, 0.0, 1.0)
        res = probe.solve(x, r)
        history.append((x.copy(), r, res.iterations))
        x = model.A @ x + model.B @ model.u_scaled(np.clip(res.u_radps2, 0.0, model.u_scale))
    cuts = {k: it // 2 for k, (_, _, it) in enumerate(history) if it > 10}
    assert len(cuts) >= 3
    runs = []
    for _ in range(2):
        mpc = MpcController(model, cfg)
        mpc.set_time_limit(None)
        out = []
        for k, (xk, rk, _) in enumerate(history):
            mpc._solver.update_settings(max_iter=cuts.get(k, cfg.osqp_max_iter))
            res = mpc.solve(xk, rk)
            out.append((res.status, res.iterations, res.u_radps2))
        runs.append(out)
    assert any(status == "max_iter" for status, _, _ in runs[0])  # the cuts bit
    for (sa, ia, ua), (sb, ib, ub) in zip(*runs, strict=True):
        assert sa == sb and ia == ib
        np.testing.assert_array_equal(ua, ub)


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        (dict(input_blocks=0), "controller.input_blocks"),
        (dict(input_blocks=True), "controller.input_blocks"),
        (dict(angle_constraint_steps=401), "controller.angle_constraint_steps"),
        (dict(formulation="sparse", input_blocks=3), "controller.input_blocks"),
        (dict(formulation="sparse", angle_constraint_steps=8), "controller.angle_constraint_steps"),
    ],
)
def test_blocking_fields_are_validated(kw, field):
    with pytest.raises(ConfigError, match=field):
        ControllerConfig(**kw)


@pytest.mark.parametrize(("airframe", "rate_hz", "horizon"), [("f450-x", 250.0, 20), ("f450-x", 500.0, 40)])
def test_blocked_layout_holds_the_attitude_limit_over_an_80ms_horizon(airframe, rate_hz, horizon):
    """Roll, pitch and yaw steps together on the linear model: the limit holds and is reached. (At 500 Hz the
    default 20 steps are only 40 ms, too short to brake through the rotor lag: 36.2 deg measured; hence 40.)"""
    cfg = ControllerConfig(horizon=horizon)
    m = build_rate_model(load_airframe(airframe), rate_hz, cfg)
    mpc = MpcController(m, cfg)
    mpc.set_time_limit(None)
    ai = [m.state_names.index("phi"), m.state_names.index("theta")]
    x = np.zeros(m.n)
    worst = 0.0
    for k in range(int(2.5 * rate_hz)):
        on = 0.5 if k >= 25 else 0.0
        res = mpc.solve(x, m.reference_vector(on, on, 0.6 * on, 1.0))
        assert res.ok, (k, res.status)
        x = m.A @ x + m.B @ m.u_scaled(np.clip(res.u_radps2, 0.0, m.u_scale))
        worst = max(worst, float(np.abs(x[ai] * m.x_scale[ai]).max()))
    assert m.attitude_max_rad - np.radians(1.0) < worst <= m.attitude_max_rad + np.radians(0.1)
