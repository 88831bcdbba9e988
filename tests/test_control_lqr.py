"""LQR: both Riccati designs, closed-loop stability, the eq. 20 target and tracking on the linear model."""

import dataclasses

import numpy as np
import pytest

from vtol_companion.airframe import load_airframe
from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.factory import build_rate_model
from vtol_companion.control.lqr import LqrController, design_lqr
from vtol_companion.errors import ConfigError

RATE_HZ = 250.0


@pytest.fixture(scope="module", params=["f450", "f450-x"])
def model(request):
    return build_rate_model(load_airframe(request.param), RATE_HZ, ControllerConfig())


@pytest.mark.parametrize("integral", [False, True])
def test_sampled_closed_loop_is_stable(model, integral):
    d = design_lqr(model, dataclasses.replace(ControllerConfig(), integral_action=integral))
    assert np.max(np.abs(d.eig_d)) < 1.0
    assert d.n_integral == (3 if integral else 0)
    # the continuous design of eq. 30-31 is stable too (all closed-loop poles in the left half plane)
    assert np.max(d.eig_c.real) < 0.0


def test_paper_starting_weights_are_stable(model):
    paper = ControllerConfig(q_roll_rate=1, q_pitch_rate=1, q_yaw_rate=1, q_thrust=1, q_accel=0, r_input=1)
    assert np.max(np.abs(design_lqr(model, paper).eig_d)) < 1.0


def test_target_satisfies_eq20(model):
    r = model.reference_vector(0.3, -0.2, 0.5, 1.1)
    x_ss, u_ss = model.target(r)
    ri = list(model.rate_idx)
    Ar, Br, Cr, D, _, _ = model.subsystem()
    np.testing.assert_allclose(Ar @ x_ss[ri] + Br @ u_ss, x_ss[ri], atol=1e-10)
    np.testing.assert_allclose(Cr @ x_ss[ri] + D @ u_ss, r, atol=1e-10)


def test_tracks_a_rate_step_on_the_linear_model(model):
    cfg = ControllerConfig()
    lqr = LqrController(model, cfg)
    r = model.reference_vector(0.2, 0.1, -0.1, 1.0)
    x = np.zeros(model.n)
    for _ in range(2000):  # the slowest closed-loop pole is ~0.99 per tick
        u_s = model.u_scaled(lqr.update(x, r).u_radps2)
        x = model.A @ x + model.B @ u_s
    y = model.output(x, u_s)
    np.testing.assert_allclose(y, [0.2, 0.1, -0.1, 1.0], atol=1e-6)


def test_integral_action_removes_an_input_offset(model):
    """A constant yaw-acceleration disturbance (2 rad/s^2, unmodelled) leaves an offset without integral action."""
    results = {}
    for integral in (False, True):
        cfg = dataclasses.replace(ControllerConfig(), integral_action=integral, q_integral=100.0)
        lqr = LqrController(model, cfg)
        r = model.reference_vector(0.0, 0.0, 0.3, 1.0)
        x = np.zeros(model.n)
        for _ in range(3000):
            u_s = model.u_scaled(lqr.update(x, r).u_radps2)
            x = model.A @ x + model.B @ u_s
            x[model.state_names.index("psi_dot")] += 2.0 * model.dt_s
        results[integral] = abs(model.output(x, u_s)[2] - 0.3)
    assert results[False] > 1e-3
    assert results[True] < 1e-2 * results[False]


def test_negative_weight_is_a_config_error():
    with pytest.raises(ConfigError, match=r"controller\.q_accel"):
        ControllerConfig(q_accel=-1.0)
