"""The linear closed-loop analysis (delay margin, noise-to-command gain) against the nonlinear SITL plant in
process: the margin separates the round trips the real loop survives from those it does not, and the gain
predicts the hover command noise a gyro of that noise causes."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from sitl_plant.dynamics import Plant, PlantConfig
from vtol_companion.airframe import load_airframe
from vtol_companion.control.analysis import analyse_loop
from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.estimator import EstimatorModel
from vtol_companion.control.factory import build_controllers, build_rate_model, build_rotor_estimator
from vtol_companion.control.lqr import design_lqr
from vtol_companion.control.types import Reference, VehicleState

pytestmark = pytest.mark.timeout(120)
RATE_HZ = 250.0


@pytest.fixture(scope="module")
def setup():
    af = load_airframe("f450")
    cfg = ControllerConfig(delay_ticks=0)  # a fixed assumption: the margin is about a round trip it does not know
    model = build_rate_model(af, RATE_HZ, cfg)
    return af, cfg, analyse_loop(EstimatorModel(model, cfg), design_lqr(model, cfg), 0.0)


def _hover(af, cfg, true_ticks: int, gyro: float = 0.0, ticks: int = 750, primary: str = "lqr"):
    """Hover with a kick: commands reach the plant ``true_ticks`` late. Returns (rates, commands)."""
    sup = build_controllers(af, RATE_HZ, cfg, primary=primary)
    rot = build_rotor_estimator(af, RATE_HZ)
    plant = Plant(af, PlantConfig(seed=2, gyro_noise_std_radps=gyro))
    plant.reset_hover(50.0)
    cmds: deque = deque(maxlen=40)
    rates, sent = [], []
    for k in range(ticks):
        m = plant.measure()
        ref = Reference(roll_rate_radps=0.2 if 25 <= k < 50 else 0.0)
        cmd = sup.update(VehicleState(m.roll_rad, m.pitch_rad, m.yaw_rad, m.p_radps, m.q_radps, m.r_radps,
                                      rot.omega_radps), ref)
        rot.update(cmd.u_radps2)
        cmds.append(cmd.motor_cmd_norm)
        plant.step(cmds[-1 - true_ticks] if len(cmds) > true_ticks else plant.hover_command(), 4_000_000)
        rates.append(plant.state.omega_body_radps)
        sent.append(cmd.motor_cmd_norm)
    return np.array(rates), np.array(sent)


def test_delay_margin_separates_stable_from_unstable_round_trips(setup):
    af, cfg, a = setup
    assert 1.0 < a.margin_up_ticks < 20.0
    inside = int(np.floor(a.margin_up_ticks - 0.5))
    outside = int(np.ceil(a.margin_up_ticks + 1.0))
    calm, _ = _hover(af, cfg, inside)
    wild, _ = _hover(af, cfg, outside)
    tail = slice(500, None)
    assert np.sqrt(np.mean(calm[tail] ** 2)) < 0.02, inside
    assert np.sqrt(np.mean(wild[tail] ** 2)) > 3 * np.sqrt(np.mean(calm[tail] ** 2)), outside


def test_noise_gain_predicts_the_hover_command_noise(setup):
    af, cfg, a = setup
    gyro = 0.05
    _, sent = _hover(af, cfg, 0, gyro=gyro, ticks=1000)
    measured = float(np.mean(np.std(sent[250:], axis=0)))
    predicted = a.noise_gain * gyro
    assert 0.7 * predicted < measured < 1.3 * predicted, (measured, predicted)
