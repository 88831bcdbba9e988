"""ControlModel: the hover rate subsystem the controllers use."""

from __future__ import annotations

import numpy as np
import pytest

from vtol_companion.airframe import GRAVITY_MPS2, builtin_airframes, load_airframe, parse_airframe
from vtol_companion.errors import ModelError
from vtol_companion.model import build_model, control_model

RATE_STATES = ("theta", "phi", "psi_dot", "theta_dot", "phi_dot")
OMEGAS = ("omega1", "omega2", "omega3", "omega4")


@pytest.fixture(scope="module", params=["f450", "f450-x"])
def airframe(request):
    return load_airframe(request.param)


@pytest.mark.parametrize("lag", [True, False])
def test_shapes_names_limits_and_trim(airframe, lag):
    cm = control_model(airframe, 500.0, rotor_lag=lag)
    states = RATE_STATES + (OMEGAS if lag else ())
    n = len(states)
    assert cm.states == states
    assert cm.inputs == ("omega1_sq", "omega2_sq", "omega3_sq", "omega4_sq")
    assert cm.outputs == ("roll_rate", "pitch_rate", "yaw_rate", "thrust")
    assert cm.A_c.shape == cm.A_d.shape == (n, n)
    assert cm.B_c.shape == cm.B_d.shape == (n, 4)
    assert cm.C.shape == (4, n) and cm.D.shape == (4, 4)
    assert cm.dt_s == pytest.approx(0.002)
    assert cm.states[cm.angle_states[0]] == "phi" and cm.states[cm.angle_states[1]] == "theta"
    assert np.array_equal(cm.u_min, np.zeros(4))
    assert np.allclose(cm.u_max, airframe.omega_max_radps**2)
    assert cm.attitude_max_rad == pytest.approx(np.radians(35.0))
    assert cm.omega_max_radps == 580.0 and cm.rotor_lag is lag
    assert np.allclose(cm.u_trim, airframe.hover_omega_radps**2, rtol=1e-12)
    assert cm.y_trim == pytest.approx([0.0, 0.0, 0.0, 1.0], abs=1e-12)
    expected_x = np.zeros(n)
    if lag:
        expected_x[5:] = airframe.hover_omega_radps
    assert cm.x_trim == pytest.approx(expected_x)
    if lag:
        assert np.all(cm.D == 0.0)
    else:
        kT, w = airframe.k_thrust_N_per_radps2, airframe.weight_N
        assert cm.D[3] == pytest.approx(np.full(4, kT / w))  # thrust fraction per (rad/s)^2


def test_rate_outputs_are_the_euler_rate_states_at_hover(airframe):
    cm = control_model(airframe, 250.0)
    idx = {s: i for i, s in enumerate(cm.states)}
    for row, state in enumerate(("phi_dot", "theta_dot", "psi_dot")):
        expected = np.zeros(cm.n_x)
        expected[idx[state]] = 1.0
        assert cm.C[row] == pytest.approx(expected, abs=1e-12)
    om0 = airframe.hover_omega_radps
    thrust_row = np.zeros(cm.n_x)
    thrust_row[5:] = 2 * airframe.k_thrust_N_per_radps2 * om0 / (airframe.mass_kg * GRAVITY_MPS2)
    assert cm.C[3] == pytest.approx(thrust_row)


def test_is_the_exact_restriction_of_the_full_hover_linearisation(airframe):
    full = build_model(airframe).linearize()
    keep = [full.states.index(s) for s in RATE_STATES + OMEGAS]
    drop = [j for j in range(len(full.states)) if j not in keep]
    # the dropped couplings really are zero (to rounding) in the full model
    assert np.max(np.abs(full.A[np.ix_(keep, drop)])) < 1e-12 * np.max(np.abs(full.A))
    assert np.max(np.abs(full.C[:, drop])) < 1e-12
    cm = control_model(airframe, 500.0)
    assert np.array_equal(cm.A_c, full.A[np.ix_(keep, keep)])
    assert np.array_equal(cm.B_c, full.B[keep])


def test_zoh_matrices_integrate_the_continuous_model(airframe):
    cm = control_model(airframe, 200.0)
    rng = np.random.default_rng(1)
    dx = rng.normal(size=cm.n_x) * np.r_[0.1, 0.1, 1, 1, 1, 10, 10, 10, 10]
    du = rng.normal(size=cm.n_u) * 1e4
    x = dx.copy()
    h = cm.dt_s / 2000
    for _ in range(2000):  # RK4 on the continuous model, input held
        k1 = cm.A_c @ x + cm.B_c @ du
        k2 = cm.A_c @ (x + h / 2 * k1) + cm.B_c @ du
        k3 = cm.A_c @ (x + h / 2 * k2) + cm.B_c @ du
        k4 = cm.A_c @ (x + h * k3) + cm.B_c @ du
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert cm.A_d @ dx + cm.B_d @ du == pytest.approx(x, rel=1e-9, abs=1e-9)


def test_rate_model_is_controllable_with_the_rotor_poles_at_minus_one_over_tau(airframe):
    cm = control_model(airframe, 500.0)
    n = cm.n_x
    ctrb = np.hstack([np.linalg.matrix_power(cm.A_c, k) @ cm.B_c for k in range(n)])
    assert np.linalg.matrix_rank(ctrb) == n
    eig = np.sort(np.linalg.eigvals(cm.A_c).real)
    assert np.sum(np.isclose(eig, -1 / airframe.rotor_time_constant_s)) == 4


def test_linear_rate_model_predicts_the_nonlinear_model_for_small_steps(airframe):
    """A 2 % differential rotor step from hover: linear (ZOH) and nonlinear rates agree to first order."""
    cm = control_model(airframe, 500.0)
    model = build_model(airframe)
    x0, u0 = model.hover_trim()
    du = u0 * 0.02 * np.array([1.0, -1.0, 0.5, -0.5])
    full_idx = [model.states.index(s) for s in cm.states]
    x = x0.copy()
    dxl = np.zeros(cm.n_x)
    sub = 10
    for _ in range(50):  # 0.1 s
        for _ in range(sub):
            h = cm.dt_s / sub
            k1 = model.f(x, u0 + du)
            k2 = model.f(x + h / 2 * k1, u0 + du)
            k3 = model.f(x + h / 2 * k2, u0 + du)
            k4 = model.f(x + h * k3, u0 + du)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        dxl = cm.A_d @ dxl + cm.B_d @ du
    y_nl = model.output(x, u0 + du) - cm.y_trim
    y_lin = cm.C @ dxl + cm.D @ du
    assert np.max(np.abs(x[full_idx] - x0[full_idx] - dxl)[2:5]) < 0.02 * np.max(np.abs(dxl[2:5]))
    assert y_nl == pytest.approx(y_lin, rel=0.02, abs=1e-3 * np.max(np.abs(y_lin)))


def test_rotors_below_the_body_plane_break_the_decoupling_and_say_so():
    text = builtin_airframes()["f450"].read_text().replace("position = [0.225, 0.0, 0.0]",
                                                          "position = [0.225, 0.0, 0.05]")
    text = text.replace("position = [-0.225, 0.0, 0.0]", "position = [-0.225, 0.0, 0.05]")
    af = parse_airframe(text, origin="low-rotors")
    with pytest.raises(ModelError, match="not decoupled"):
        control_model(af, 500.0)


@pytest.mark.parametrize("rate", [0, -5, float("nan"), "500", True])
def test_bad_rate_is_refused(rate):
    with pytest.raises(ModelError, match="rate_hz"):
        control_model(load_airframe("f450"), rate)


def test_arrays_are_read_only():
    cm = control_model(load_airframe("f450"), 500.0)
    with pytest.raises(ValueError):
        cm.A_d[0, 0] = 1.0
    with pytest.raises(ValueError):
        cm.u_max[:] = 0.0
