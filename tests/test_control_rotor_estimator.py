"""Rotor-speed estimator: the exact lag discretisation, checked against the analytic step and the plant."""

import math

import numpy as np
import pytest

from sitl_plant.dynamics import Plant, PlantConfig
from vtol_companion.airframe import load_airframe
from vtol_companion.control.factory import build_rotor_estimator
from vtol_companion.control.rotor_estimator import RotorEstimator
from vtol_companion.errors import ConfigError


def test_step_response_is_the_analytic_exponential():
    est = RotorEstimator(4, tau_s=0.1, dt_s=0.004, omega_max_radps=500.0, omega0_radps=100.0)
    for _ in range(25):
        est.update(np.full(4, 300.0**2))
    expected = 300.0 + (100.0 - 300.0) * math.exp(-25 * 0.004 / 0.1)
    np.testing.assert_allclose(est.omega_radps, expected, rtol=1e-12)


def test_commands_are_clamped_like_the_motors_do():
    est = RotorEstimator(2, tau_s=0.05, dt_s=0.01, omega_max_radps=100.0)
    for _ in range(200):
        est.update(np.array([-5.0, 1e9]))
    np.testing.assert_allclose(est.omega_radps, [0.0, 100.0], atol=1e-9)


def test_agrees_with_the_plant_rotors():
    af = load_airframe("f450")
    plant = Plant(af, PlantConfig(physics_rate_hz=1000.0))
    plant.reset_hover(20.0)
    est = build_rotor_estimator(af, 250.0)
    rng = np.random.default_rng(0)
    for _ in range(100):
        c = np.clip(plant.hover_command() + rng.normal(0, 0.2, 4), 0, 1)
        plant.step(c, 4_000_000)
        est.update((c * af.omega_max_radps) ** 2)
    # RK4 at 1 kHz on a 0.108 s lag: agreement to well under 0.1 rad/s
    np.testing.assert_allclose(est.omega_radps, plant.state.rotor_omega_radps, atol=0.05)


@pytest.mark.parametrize("bad", [dict(tau_s=0.0), dict(dt_s=-1.0), dict(omega_max_radps=float("nan"))])
def test_bad_parameters(bad):
    kw = dict(n_rotors=4, tau_s=0.1, dt_s=0.004, omega_max_radps=500.0) | bad
    with pytest.raises(ConfigError, match=next(iter(bad))):
        RotorEstimator(**kw)
