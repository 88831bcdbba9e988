"""The nonlinear model: equilibrium, Jacobians vs finite differences, motor maps, physical sanity."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vtol_companion.airframe import GRAVITY_MPS2, load_airframe, parse_airframe
from vtol_companion.errors import ModelError
from vtol_companion.model import build_model, wrench_map
from vtol_companion.model.numeric import discretize_zoh

VARIANTS = [(True, False), (False, False), (True, True), (False, True)]  # (rotor_lag, paper_form)


@pytest.fixture(scope="module")
def f450():
    return load_airframe("f450")


@pytest.fixture(scope="module")
def models(f450):
    return {(lag, pf): build_model(f450, rotor_lag=lag, paper_form=pf) for lag, pf in VARIANTS}


def _airframe_text(name="f450", **replace) -> str:
    from vtol_companion.airframe import builtin_airframes

    text = builtin_airframes()[name].read_text()
    for old, new in replace.items():
        assert old.replace("_", " ") in text or old in text
        text = text.replace(old, new)
    return text


def central_jacobian(fun, z0, rel_step=1e-6):
    z0 = np.asarray(z0, dtype=float)
    cols = []
    for j in range(z0.size):
        h = rel_step * max(1.0, abs(z0[j]))
        zp, zm = z0.copy(), z0.copy()
        zp[j] += h
        zm[j] -= h
        cols.append((fun(zp) - fun(zm)) / (2 * h))
    return np.array(cols).T


def rel_err(M, M_ref) -> float:
    scale = max(np.max(np.abs(M_ref)), 1e-300)
    return float(np.max(np.abs(M - M_ref)) / scale)


def non_hover_point(model, rng):
    """A tilted, moving, rotating point with unequal rotor speeds (not an equilibrium)."""
    x0, u0 = model.hover_trim()
    x = x0.copy()
    s = model.states
    x[s.index("psi")], x[s.index("theta")], x[s.index("phi")] = 0.7, -0.3, 0.4
    x[s.index("x_dot")], x[s.index("y_dot")], x[s.index("z_dot")] = 2.0, -1.0, 0.5
    x[s.index("psi_dot")], x[s.index("theta_dot")], x[s.index("phi_dot")] = 0.5, -0.8, 1.2
    u = u0 * rng.uniform(0.6, 1.4, size=u0.size)
    if model.rotor_lag:
        x[s.index("omega1"):] = np.sqrt(u0) * rng.uniform(0.7, 1.3, size=u0.size)
    return x, u


@pytest.mark.parametrize("lag,pf", VARIANTS)
def test_hover_trim_is_an_equilibrium(models, f450, lag, pf):
    m = models[(lag, pf)]
    x0, u0 = m.hover_trim()
    assert np.max(np.abs(m.f(x0, u0))) < 1e-9
    assert np.allclose(np.sqrt(u0), f450.hover_omega_radps, rtol=1e-12)
    assert m.output(x0, u0) == pytest.approx([0, 0, 0, 1.0], abs=1e-12)


@pytest.mark.parametrize("lag,pf", VARIANTS)
@pytest.mark.parametrize("where", ["hover", "non_hover"])
def test_symbolic_jacobians_match_central_differences(models, lag, pf, where):
    m = models[(lag, pf)]
    if where == "hover":
        x0, u0 = m.hover_trim()
    else:
        x0, u0 = non_hover_point(m, np.random.default_rng(7))
    A, B = m.jacobians(x0, u0)
    C, D = m.output_jacobians(x0, u0)
    assert rel_err(A, central_jacobian(lambda x: m.f(x, u0), x0)) < 1e-6
    assert rel_err(B, central_jacobian(lambda u: m.f(x0, u), u0)) < 1e-6
    assert rel_err(C, central_jacobian(lambda x: m.output(x, u0), x0)) < 1e-6
    if not lag:
        assert rel_err(D, central_jacobian(lambda u: m.output(x0, u), u0)) < 1e-6
    else:
        assert np.all(D == 0.0)  # with lag the thrust output goes through the rotor states only


def test_linearize_defaults_to_hover_and_keeps_names(models):
    m = models[(True, False)]
    lin = m.linearize()
    x0, u0 = m.hover_trim()
    assert np.array_equal(lin.x0, x0) and np.array_equal(lin.u0, u0)
    assert lin.states[:12] == ("x", "y", "z", "psi", "theta", "phi", "x_dot", "y_dot", "z_dot",
                               "psi_dot", "theta_dot", "phi_dot")
    assert lin.states[12:] == ("omega1", "omega2", "omega3", "omega4")
    assert lin.inputs == ("omega1_sq", "omega2_sq", "omega3_sq", "omega4_sq")
    assert lin.outputs == ("roll_rate", "pitch_rate", "yaw_rate", "thrust")
    assert lin.A.shape == (16, 16) and lin.B.shape == (16, 4) and lin.C.shape == (4, 16)
    assert np.max(np.abs(lin.xdot0)) < 1e-9
    no_lag = models[(False, False)].linearize()
    assert no_lag.A.shape == (12, 12) and np.any(no_lag.D[3] != 0.0)


def test_linearising_with_a_stopped_rotor_is_refused(models):
    m = models[(True, False)]
    x0, u0 = m.hover_trim()
    u0[2] = 0.0
    with pytest.raises(ModelError, match="omega3_sq"):
        m.jacobians(x0, u0)


def _torque_and_thrust_from_f(model, u):
    """Body torque and thrust at rest, level, read back from the no-lag model's accelerations."""
    x = np.zeros(model.n_x)
    xdot = model.f(x, u)
    I = model.airframe.inertia
    s = model.states
    # at rest and level: eta_ddot = (psi, theta, phi)_ddot = (r, q, p)_dot
    omega_dot = np.array([xdot[s.index("phi_dot")], xdot[s.index("theta_dot")], xdot[s.index("psi_dot")]])
    thrust = model.airframe.mass_kg * (GRAVITY_MPS2 - xdot[s.index("z_dot")])
    return np.concatenate([I @ omega_dot, [thrust]])


def test_plus_layout_has_the_structure_of_eq13(models, f450):
    kT, kQ, l = f450.k_thrust_N_per_radps2, f450.k_torque_Nm_per_radps2, 0.225
    expected = np.array([
        [0, -kT * l, 0, kT * l],      # L = kT l (W4^2 - W2^2)
        [kT * l, 0, -kT * l, 0],      # M = kT l (W1^2 - W3^2)
        [-kQ, kQ, -kQ, kQ],           # N = kQ (-W1^2 + W2^2 - W3^2 + W4^2)
        [kT, kT, kT, kT],
    ])
    assert np.allclose(wrench_map(f450), expected, rtol=1e-12, atol=0)
    u = np.array([1.1e5, 1.3e5, 1.7e5, 0.9e5])
    for pf in (False, True):
        assert np.allclose(_torque_and_thrust_from_f(models[(False, pf)], u), expected @ u, rtol=1e-9)


def test_x_layout_has_the_px4_quad_x_structure():
    af = load_airframe("f450-x")
    m = build_model(af, rotor_lag=False)
    kT, kQ = af.k_thrust_N_per_radps2, af.k_torque_Nm_per_radps2
    a = 0.225 / math.sqrt(2)
    # motors: 1 front-right CCW, 2 back-left CCW, 3 front-left CW, 4 back-right CW
    expected = np.array([
        [-kT * a, kT * a, kT * a, -kT * a],   # left rotors (2, 3) roll the body right (+)
        [kT * a, -kT * a, kT * a, -kT * a],   # pitch up from the front rotors (1, 3)
        [kQ, kQ, -kQ, -kQ],                   # CCW rotors yaw the body right (positive)
        [kT, kT, kT, kT],
    ])
    assert np.allclose(wrench_map(af), expected, rtol=1e-8, atol=0)
    u = np.array([1.1e5, 1.3e5, 1.7e5, 0.9e5])
    assert np.allclose(_torque_and_thrust_from_f(m, u), expected @ u, rtol=1e-8)


def rk4(f, x, dt, steps):
    for _ in range(steps):
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x



def _R_body2ned(psi, theta, phi):
    cps, sps, cth, sth, cph, sph = np.cos(psi), np.sin(psi), np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    Rz = np.array([[cps, -sps, 0], [sps, cps, 0], [0, 0, 1]])
    Ry = np.array([[cth, 0, sth], [0, 1, 0], [-sth, 0, cth]])
    Rx = np.array([[1, 0, 0], [0, cph, -sph], [0, sph, cph]])
    return Rz @ Ry @ Rx


def _body_rates(x, s):
    psi_d, th_d, ph_d = x[s.index("psi_dot")], x[s.index("theta_dot")], x[s.index("phi_dot")]
    th, ph = x[s.index("theta")], x[s.index("phi")]
    return np.array([
        ph_d - psi_d * np.sin(th),
        th_d * np.cos(ph) + psi_d * np.sin(ph) * np.cos(th),
        -th_d * np.sin(ph) + psi_d * np.cos(ph) * np.cos(th),
    ])


@pytest.mark.parametrize("inertia", ["f450", "asymmetric_full"])
def test_torque_free_body_conserves_angular_momentum_and_energy(f450, inertia):
    if inertia == "f450":
        af, I = f450, f450.inertia
    else:
        # A tumbling body with products of inertia exercises the full-inertia code path.
        I = np.array([[0.02, 0.001, -0.0005], [0.001, 0.03, 0.0008], [-0.0005, 0.0008, 0.045]])
        text = _airframe_text(**{
            "value = [[0.01745, 0.0, 0.0], [0.0, 0.01745, 0.0], [0.0, 0.0, 0.03175]]":
            f"value = {I.tolist()}",
        })
        af = parse_airframe(text, origin="asym")
    m = build_model(af, rotor_lag=True)
    s = m.states
    x = np.zeros(m.n_x)
    # spin mostly about the major axis (stable), with a wobble, far from the ZYX singularity
    x[s.index("phi_dot")], x[s.index("theta_dot")], x[s.index("psi_dot")] = 0.4, -0.3, 2.0
    u = np.zeros(m.n_u)  # rotors off: no thrust, no hub force, no rotor momentum

    def invariants(x):
        w = _body_rates(x, s)
        R = _R_body2ned(x[s.index("psi")], x[s.index("theta")], x[s.index("phi")])
        return R @ (I @ w), 0.5 * w @ I @ w

    L0, E0 = invariants(x)
    x10 = rk4(lambda z: m.f(z, u), x, 1e-3, 10_000)
    L1, E1 = invariants(x10)
    assert np.linalg.norm(L1 - L0) / np.linalg.norm(L0) < 1e-6
    assert abs(E1 - E0) / E0 < 1e-6
    assert abs(x10[s.index("theta")]) < 1.2  # stayed away from gimbal lock, so the test is meaningful
    # and the body fell freely meanwhile (rotation does not couple into translation with rotors off)
    assert x10[s.index("z_dot")] == pytest.approx(GRAVITY_MPS2 * 10.0, rel=1e-9)


@pytest.mark.parametrize("lag", [True, False])
def test_body_with_rotors_off_falls_at_g(f450, lag):
    m = build_model(f450, rotor_lag=lag)
    s = m.states
    x = np.zeros(m.n_x)
    x[s.index("psi")], x[s.index("theta")], x[s.index("phi")] = 0.3, 0.2, -0.1  # attitude is irrelevant
    u = np.zeros(m.n_u)
    xdot = m.f(x, u)
    assert xdot[s.index("x_dot"):s.index("z_dot") + 1] == pytest.approx([0, 0, GRAVITY_MPS2], abs=1e-12)
    x1 = rk4(lambda z: m.f(z, u), x, 1e-2, 100)
    assert x1[s.index("z")] == pytest.approx(0.5 * GRAVITY_MPS2, rel=1e-9)


def test_model_agrees_with_an_independent_numpy_implementation_of_the_physics(models, f450):
    """Newton-Euler written plainly in numpy (body rates, forces, torques) vs the sympy model at a random state."""
    m = models[(True, False)]
    s = m.states
    rng = np.random.default_rng(3)
    x, u = non_hover_point(m, rng)
    xdot = m.f(x, u)
    I, mass = f450.inertia, f450.mass_kg
    kT, kQ, kH, Ir, tau = (f450.k_thrust_N_per_radps2, f450.k_torque_Nm_per_radps2, f450.k_hub_N_per_radps_mps,
                           f450.rotor_inertia_kgm2, f450.rotor_time_constant_s)
    psi, th, ph = x[s.index("psi")], x[s.index("theta")], x[s.index("phi")]
    R = _R_body2ned(psi, th, ph)
    w = _body_rates(x, s)
    v_ned = x[s.index("x_dot"):s.index("z_dot") + 1]
    v_b = R.T @ v_ned
    Om = x[s.index("omega1"):]
    Om_dot = (np.sqrt(u) - Om) / tau
    zb = np.array([0.0, 0.0, 1.0])
    F, T, h = np.zeros(3), np.zeros(3), np.zeros(3)
    spin_acc = 0.0
    for i, rot in enumerate(f450.rotors):
        r = np.array(rot.position_m_frd)
        fT = -kT * Om[i] ** 2 * zb
        vh = v_b + np.cross(w, r)
        fH = -kH * Om[i] * (vh - vh[2] * zb)
        F += fT + fH
        T += np.cross(r, fT + fH) - rot.spin_sign_z_frd * kQ * Om[i] ** 2 * zb
        h += Ir * rot.spin_sign_z_frd * Om[i] * zb
        spin_acc += rot.spin_sign_z_frd * Om_dot[i]
    w_dot = np.linalg.solve(I, T - np.cross(w, I @ w + h) - Ir * spin_acc * zb)
    v_dot = R @ F / mass + GRAVITY_MPS2 * zb
    assert xdot[s.index("x_dot"):s.index("z_dot") + 1] == pytest.approx(v_dot, rel=1e-10, abs=1e-12)
    assert xdot[s.index("omega1"):] == pytest.approx(Om_dot, rel=1e-12)
    # Euler accelerations: d/dt [W(eta) eta_dot] along the model's own derivative must equal w_dot.
    eps = 1e-6
    w_next = _body_rates(x + eps * xdot, s)
    w_prev = _body_rates(x - eps * xdot, s)
    assert (w_next - w_prev) / (2 * eps) == pytest.approx(w_dot, rel=1e-6, abs=1e-8)


def test_paper_form_is_eq15_with_omega_squared(models, f450):
    """Eq. 15 written out by hand for the '+' layout (Omega^2, k_Q in the yaw row, rows by content)."""
    m = models[(False, True)]
    s = m.states
    x, u = non_hover_point(m, np.random.default_rng(11))
    d = m.f(x, u)
    g, mass = GRAVITY_MPS2, f450.mass_kg
    I11, I22, I33 = np.diag(f450.inertia)
    kT, kQ, Ir, l = f450.k_thrust_N_per_radps2, f450.k_torque_Nm_per_radps2, f450.rotor_inertia_kgm2, 0.225
    th, ph = x[s.index("theta")], x[s.index("phi")]
    xd, yd, zd = x[6:9]
    psid, thd, phid = x[9:12]
    O2 = u
    Om = np.sqrt(u)
    Om_T = Om[0] - Om[1] + Om[2] - Om[3]
    expected = [
        thd * zd - psid * yd - g * np.sin(th),
        psid * xd - phid * zd + g * np.cos(th) * np.sin(ph),
        phid * yd - thd * xd + g * np.cos(ph) * np.cos(th) - O2.sum() * kT / mass,
        (I22 - I11) * phid * thd / I33 + (-O2[0] + O2[1] - O2[2] + O2[3]) * kQ / I33,
        (I11 - I33) * phid * psid / I22 - Ir * Om_T * phid / I22 + (O2[0] - O2[2]) * kT * l / I22,
        (I33 - I22) * thd * psid / I11 + Ir * Om_T * thd / I11 + (O2[3] - O2[1]) * kT * l / I11,
    ]
    assert d[6:12] == pytest.approx(expected, rel=1e-10, abs=1e-12)
    assert d[:6] == pytest.approx(x[6:12], rel=1e-15)
    assert m.output(x, u)[:3] == pytest.approx([phid, thd, psid])  # eq. 9: p = phi_dot ...


def test_paper_form_refuses_products_of_inertia():
    text = _airframe_text(**{
        "value = [[0.01745, 0.0, 0.0], [0.0, 0.01745, 0.0], [0.0, 0.0, 0.03175]]":
        "value = [[0.01745, 0.001, 0.0], [0.001, 0.01745, 0.0], [0.0, 0.0, 0.03175]]",
    })
    with pytest.raises(ModelError, match="diagonal inertia"):
        build_model(parse_airframe(text), paper_form=True)


def test_model_input_shape_errors_name_the_expected_size(models):
    m = models[(True, False)]
    with pytest.raises(ModelError, match="16 entries"):
        m.f(np.zeros(12), np.zeros(4))
    with pytest.raises(ModelError, match="4 entries"):
        m.f(np.zeros(16), np.zeros(3))


def test_zoh_matches_integrating_the_continuous_system():
    rng = np.random.default_rng(5)
    A = rng.normal(size=(5, 5))
    B = rng.normal(size=(5, 2))
    Ad, Bd = discretize_zoh(A, B, 0.01)
    x0, u = rng.normal(size=5), rng.normal(size=2)
    x1 = rk4(lambda z: A @ z + B @ u, x0, 1e-5, 1000)
    assert Ad @ x0 + Bd @ u == pytest.approx(x1, rel=1e-9, abs=1e-12)
    with pytest.raises(ModelError, match="dt_s"):
        discretize_zoh(A, B, 0.0)


def test_symbolic_hover_linearisation_is_the_numeric_one_with_parameters_left_symbolic(models, f450):
    import sympy as sp

    from vtol_companion.model.symbolic import OMEGA_HOVER, hover_linearization

    m = models[(True, False)]
    sym = m.symbolic()
    A_s, B_s, C_s, D_s = hover_linearization(sym)
    P = {s.name: s for s in sym.params}
    i, j = m.states.index("theta_dot"), m.states.index("omega1")
    # eq. 16's pitch row, symbolically: d(theta_ddot)/d(Omega_1) = 2 Omega_h k_T r_x1 / I_yy
    assert sp.simplify(A_s[i, j] - 2 * OMEGA_HOVER * P["k_T"] * P["r_x1"] / P["I_yy"]) == 0
    values = dict(zip(sym.params, m.params, strict=True))
    values[OMEGA_HOVER] = f450.hover_omega_radps
    lin = m.linearize()
    for M_s, M in ((A_s, lin.A), (B_s, lin.B), (C_s, lin.C), (D_s, lin.D)):
        M_num = np.array(M_s.xreplace(values).evalf(), dtype=float)
        assert M_num == pytest.approx(M, rel=1e-12, abs=1e-12 * max(1.0, np.max(np.abs(M))))


def _hexarotor():
    """A flat hexarotor (alternating spins, 0.25 m arms) built from the F450 file: the model is generic in N."""
    from vtol_companion.airframe import builtin_airframes

    head, _, _ = builtin_airframes()["f450"].read_text().partition("[[rotor]]")
    rotors = ""
    for i in range(6):
        a = math.radians(60 * i)
        rotors += (f"[[rotor]]\nposition = [{0.25 * math.cos(a)!r}, {0.25 * math.sin(a)!r}, 0.0]\nunit = \"m\"\n"
                   f"spin = \"{'cw' if i % 2 == 0 else 'ccw'}\"\nsource = \"test hexarotor\"\n\n")
    return parse_airframe(head + rotors, origin="hexarotor")


def test_six_rotors_trim_jacobians_and_rate_model():
    from vtol_companion.model import control_model

    af = _hexarotor()
    m = build_model(af)
    assert m.states[-6:] == tuple(f"omega{i}" for i in range(1, 7)) and m.n_u == 6
    x0, u0 = m.hover_trim()
    assert np.max(np.abs(m.f(x0, u0))) < 1e-9
    assert np.allclose(np.sqrt(u0), af.hover_omega_radps)
    A, B = m.jacobians(x0, u0)
    assert rel_err(A, central_jacobian(lambda x: m.f(x, u0), x0)) < 1e-6
    assert rel_err(B, central_jacobian(lambda u: m.f(x0, u), u0)) < 1e-6
    cm = control_model(af, 400.0)
    assert cm.A_d.shape == (11, 11) and cm.B_d.shape == (11, 6)


def test_symbolic_linearisation_at_a_user_trim_matches_the_numeric_one(models):
    from vtol_companion.model.symbolic import symbolic_linearization

    m = models[(False, False)]
    sym = m.symbolic()
    x, u = non_hover_point(m, np.random.default_rng(2))
    trim = dict(zip(m.states, x.tolist(), strict=True)) | dict(zip(m.inputs, u.tolist(), strict=True))
    values = dict(zip(sym.params, m.params, strict=True))
    A_s, B_s, _, _ = symbolic_linearization(sym, trim, values)
    A, B = m.jacobians(x, u)
    assert np.array(A_s.evalf(), dtype=float) == pytest.approx(A, rel=1e-9, abs=1e-12)
    assert np.array(B_s.evalf(), dtype=float) == pytest.approx(B, rel=1e-9, abs=1e-15)
    with pytest.raises(ModelError, match="'speed'"):
        symbolic_linearization(sym, {"speed": 1.0})
