"""Supervisor: same-tick fallback on every fault, recovery after K good solves, the final guard."""

import dataclasses

import numpy as np
import pytest

from vtol_companion.airframe import load_airframe
from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.factory import build_controllers, build_rate_model
from vtol_companion.control.faults import FAULTS, FaultInjector
from vtol_companion.control.lqr import LqrController
from vtol_companion.control.types import Reference, VehicleState
from vtol_companion.errors import ConfigError, ControllerError

RATE_HZ = 250.0


@pytest.fixture(scope="module")
def airframe():
    return load_airframe("f450")


@pytest.fixture(scope="module")
def model(airframe):
    return build_rate_model(airframe, RATE_HZ, ControllerConfig())


def _hover_state(airframe, **kw):
    base = dict(roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0, p_radps=0.0, q_radps=0.0, r_radps=0.0)
    base.update(kw)
    return VehicleState(rotor_omega_radps=np.full(4, airframe.hover_omega_radps), **base)


def _states(airframe, n, seed=0):
    """Near-hover states (small random rates): the MPC's own solves succeed, so only injected faults fail."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield _hover_state(
            airframe,
            roll_rad=rng.normal(0, 0.01),
            pitch_rad=rng.normal(0, 0.01),
            p_radps=rng.normal(0, 0.01),
            q_radps=rng.normal(0, 0.01),
            r_radps=rng.normal(0, 0.01),
        )


def test_every_injected_fault_falls_back_to_the_lqr_in_the_same_tick(airframe, model):
    """Faults on every other tick, all four kinds: each faulty tick's command is exactly the LQR's (on the raw
    state: the estimator off, so the shadow LQR sees what the supervisor's controllers see)."""
    schedule = {k: FAULTS[(k // 2) % len(FAULTS)] for k in range(0, 80, 2)}
    cfg = dataclasses.replace(ControllerConfig(), recovery_solves=1, estimator=False, delay_ticks=0)
    sup = build_controllers(airframe, RATE_HZ, cfg, injector=FaultInjector(seed=1, schedule=schedule), model=model)
    shadow = LqrController(model, cfg)  # an independent LQR fed the same inputs
    ref = Reference(roll_rate_radps=0.02)
    for k, state in enumerate(_states(airframe, 80)):
        cmd = sup.update(state, ref)
        x = model.state_vector(state)
        r = model.reference_vector(0.02, 0.0, 0.0, 1.0)
        u_lqr = np.clip(shadow.update(x, r).u_radps2, 0, model.u_scale)
        if k in schedule:
            assert cmd.mode == "lqr", (k, schedule[k])
            assert cmd.reason == f"mpc:{schedule[k]}"
            np.testing.assert_allclose(cmd.u_radps2, u_lqr, rtol=1e-12)
        else:
            assert cmd.mode == "mpc"  # recovery_solves=1: back on the next good solve
        assert np.all(np.isfinite(cmd.u_radps2))
    for kind in FAULTS:
        assert sup.counters[f"mpc:{kind}"] == 10
    assert sup.counters["switch:mpc->lqr"] == 40


def test_recovery_needs_k_consecutive_good_solves(airframe, model):
    cfg = dataclasses.replace(ControllerConfig(), recovery_solves=5)
    sup = build_controllers(airframe, RATE_HZ, cfg, injector=FaultInjector(schedule={3: "nonfinite"}), model=model)
    modes = [sup.update(s, Reference()).mode for s in _states(airframe, 12)]
    assert modes == ["mpc"] * 3 + ["lqr"] * 5 + ["mpc"] * 4


def test_random_faults_are_deterministic_per_seed(airframe, model):
    def run(seed):
        inj = FaultInjector(seed=seed, probabilities=dict.fromkeys(FAULTS, 0.1))
        sup = build_controllers(airframe, RATE_HZ, ControllerConfig(), injector=inj, model=model)
        return [sup.update(s, Reference()).reason for s in _states(airframe, 60)]

    assert run(5) == run(5)
    assert run(5) != run(6)


def test_nonfinite_state_gives_the_failsafe_hover_command(airframe, model):
    sup = build_controllers(airframe, RATE_HZ, ControllerConfig(), model=model)
    for bad in (dict(p_radps=float("nan")), dict(roll_rad=float("inf"))):
        cmd = sup.update(_hover_state(airframe, **bad), Reference())
        assert cmd.mode == "failsafe" and cmd.reason == "failsafe:nonfinite_state"
        np.testing.assert_allclose(cmd.u_radps2, model.u_trim)
    state = VehicleState(0, 0, 0, 0, 0, 0, rotor_omega_radps=np.array([400.0, np.nan, 400.0, 400.0]))
    assert sup.update(state, Reference()).mode == "failsafe"
    cmd = sup.update(_hover_state(airframe), Reference(thrust_frac=float("nan")))
    assert cmd.reason == "failsafe:nonfinite_reference"
    assert sup.counters["mode:failsafe"] == 4


def test_guard_clamps_to_the_rotor_range(airframe, model):
    """An absurd rate request saturates the LQR: the guard clamps and says so; c stays in [0, 1]."""
    sup = build_controllers(airframe, RATE_HZ, ControllerConfig(), primary="lqr", model=model)
    cmd = sup.update(_hover_state(airframe), Reference(roll_rate_radps=50.0))
    assert cmd.clamped
    assert cmd.u_radps2.min() >= 0.0 and cmd.u_radps2.max() <= airframe.omega_max_radps**2
    assert cmd.motor_cmd_norm.min() >= 0.0 and cmd.motor_cmd_norm.max() <= 1.0
    np.testing.assert_allclose(cmd.motor_cmd_norm**2 * airframe.omega_max_radps**2, cmd.u_radps2)


def test_an_lqr_exception_cannot_let_anything_out(airframe, model):
    sup = build_controllers(airframe, RATE_HZ, ControllerConfig(), primary="lqr", model=model)

    def boom(*_a, **_k):
        raise RuntimeError("bug")

    sup.lqr.update = boom  # type: ignore[method-assign]
    cmd = sup.update(_hover_state(airframe), Reference())
    assert cmd.mode == "failsafe" and np.all(np.isfinite(cmd.u_radps2))


@pytest.mark.parametrize("broken", ["raises", "nan"])
def test_a_broken_lqr_fallback_is_refused_before_flight(airframe, model, broken):
    """The LQR is not evaluated while the MPC flies, so the supervisor checks it once at hover when built."""
    good = build_controllers(airframe, RATE_HZ, ControllerConfig(), primary="mpc", model=model)
    lqr = good.lqr

    def control(*_a, **_k):
        if broken == "raises":
            raise RuntimeError("bug")
        return np.full(model.m, np.nan)

    lqr.control = control  # type: ignore[method-assign]
    with pytest.raises(ControllerError, match="LQR fallback self-test at hover"):
        type(good)(good.mpc, lqr, good.config)


def test_attitude_targets_become_clamped_rate_references(airframe, model):
    cfg = ControllerConfig(attitude_kp_per_s=4.0, yaw_kp_per_s=2.0, max_rate_ref_radps=1.0)
    sup = build_controllers(airframe, RATE_HZ, cfg, primary="lqr", model=model)
    state = _hover_state(airframe, roll_rad=0.1, yaw_rad=3.0)
    p, q, r = sup.rate_references(state, Reference(roll_rad=0.0, pitch_rad=0.1, yaw_rad=-3.0))
    assert p == pytest.approx(-0.4)
    assert q == pytest.approx(0.4)
    assert r == pytest.approx(2.0 * (2 * np.pi - 6.0))  # the short way round through +-pi
    p, _, _ = sup.rate_references(state, Reference(roll_rad=1.0))
    assert p == 1.0


def test_unknown_primary_and_bad_injector_are_config_errors(airframe, model):
    with pytest.raises(ConfigError, match="controller"):
        build_controllers(airframe, RATE_HZ, ControllerConfig(), primary="pid", model=model)
    with pytest.raises(ConfigError, match="unknown fault"):
        FaultInjector(probabilities={"meteor": 0.1})
    with pytest.raises(ConfigError, match="sum above 1"):
        FaultInjector(probabilities={"exception": 0.6, "nonfinite": 0.6})


@pytest.mark.parametrize("field", ["roll_rad", "pitch_rad", "yaw_rad"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_nonfinite_attitude_target_gives_the_failsafe(airframe, model, field, bad):
    """Regression (BUGS.md hardening -> C): a NaN/inf attitude target used to clamp to the max rate reference."""
    sup = build_controllers(airframe, RATE_HZ, ControllerConfig(), model=model)
    cmd = sup.update(_hover_state(airframe), Reference(**{field: bad}))
    assert cmd.mode == "failsafe" and cmd.reason == "failsafe:nonfinite_reference"


def _delayed_loop(delay_ticks, d_meas: int = 2, d_cmd: int = 1, ticks: int = 400, estimator: bool = False):
    """Plant + supervisor with measurements d_meas ticks old and commands applied d_cmd ticks late."""
    from collections import deque

    from sitl_plant.dynamics import Plant, PlantConfig
    from vtol_companion.control.factory import build_rotor_estimator

    af = load_airframe("f450")
    sup = build_controllers(af, RATE_HZ, ControllerConfig(delay_ticks=delay_ticks, estimator=estimator))
    est = build_rotor_estimator(af, RATE_HZ)
    plant = Plant(af, PlantConfig(seed=1))
    plant.reset_hover(50.0)
    meas, cmds, rates = deque(), deque(), []
    for k in range(ticks):
        meas.append(plant.measure())
        m = meas.popleft() if len(meas) > d_meas else meas[0]
        ref = Reference(roll_rate_radps=0.5 if 50 <= k < 175 else 0.0)
        state = VehicleState(m.roll_rad, m.pitch_rad, m.yaw_rad, m.p_radps, m.q_radps, m.r_radps, est.omega_radps)
        cmd = sup.update(state, ref)
        est.update(cmd.u_radps2)
        cmds.append(cmd.motor_cmd_norm)
        plant.step(cmds.popleft() if len(cmds) > d_cmd else plant.hover_command(), 4_000_000)
        s = plant.measure()
        rates.append((s.p_radps, s.q_radps, s.r_radps))
    return np.array(rates)


def test_delay_prediction_removes_the_oscillation_of_a_three_tick_round_trip():
    """The open-loop predictor (estimator off, a fixed ``delay_ticks``)."""
    tail = slice(300, None)
    without = _delayed_loop(delay_ticks=0)
    with_pred = _delayed_loop(delay_ticks=3)
    assert np.sqrt(np.mean(without[tail] ** 2)) > 0.05  # the problem is real at 12 ms round trip
    assert np.sqrt(np.mean(with_pred[tail] ** 2)) < 1e-3
    assert np.max(np.abs(with_pred)) < 0.55  # no overshoot beyond the step either
