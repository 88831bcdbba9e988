"""The optional airframe field ``angular_damping`` (PX4 SIH's SIH_KDW): file, symbolic model, bundled SITL."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sitl_plant.dynamics import Plant, PlantConfig
from vtol_companion.airframe import load_airframe, parse_airframe
from vtol_companion.errors import ConfigError, ModelError
from vtol_companion.model.numeric import VtolModel

pytestmark = pytest.mark.timeout(120)

C_W = 0.025  # N m / (rad/s), SIH_KDW's default


def _text_with(value: str, unit: str = "N*m/(rad/s)") -> str:
    with open(load_airframe("f450-x").path) as f:
        body = f.read()
    return body + f'\n[angular_damping]\nvalue = {value}\nunit = "{unit}"\nsource = "test"\n'


def test_the_field_is_optional_and_zero_when_absent():
    assert load_airframe("f450-x").angular_damping_Nm_per_radps == 0.0
    sih = load_airframe("px4-sih-quadx")
    assert sih.angular_damping_Nm_per_radps == C_W
    assert sih.sources["angular_damping"].startswith("PX4 SIH_KDW")


@pytest.mark.parametrize(
    ("value", "unit", "needle"),
    [
        ("-0.1", "N*m/(rad/s)", "field 'angular_damping.value' must not be negative, got -0.1"),
        ('"x"', "N*m/(rad/s)", "field 'angular_damping.value' must be a number, got 'x'"),
        ("0.1", "N*m*s", "field 'angular_damping.unit' must be 'N*m/(rad/s)', got 'N*m*s'"),
    ],
)
def test_a_bad_value_names_the_field(value, unit, needle):
    with pytest.raises(ConfigError) as err:
        parse_airframe(_text_with(value, unit), "test.toml")
    assert needle in str(err.value)


def test_the_hover_linearisation_carries_minus_c_w_over_i_on_each_rate():
    base = load_airframe("px4-sih-quadx")
    undamped = dataclasses.replace(base, angular_damping_Nm_per_radps=0.0)
    lin_d, lin_0 = VtolModel(base).linearize(), VtolModel(undamped).linearize()
    states = VtolModel(base).states
    inertia = np.diag(base.inertia)
    # level hover: body rates are the Euler rates, (phi_dot, theta_dot, psi_dot) <-> (p, q, r)
    for axis, name in enumerate(("phi_dot", "theta_dot", "psi_dot")):
        i = states.index(name)
        diff = lin_d.A[i, i] - lin_0.A[i, i]
        assert diff == pytest.approx(-C_W / inertia[axis], rel=1e-9)
    other = np.abs(lin_d.A - lin_0.A)
    for name in ("phi_dot", "theta_dot", "psi_dot"):
        i = states.index(name)
        other[i, i] = 0.0
    assert other.max() == 0.0  # the damper touches nothing else


def test_the_paper_form_refuses_a_damped_file():
    with pytest.raises(ModelError, match="angular_damping"):
        VtolModel(load_airframe("px4-sih-quadx"), paper_form=True)


def test_the_bundled_sitl_decays_a_free_body_rate_at_c_w_over_i():
    """Rotors at hover, a 0.5 rad/s roll rate and nothing else: the rate decays as exp(-c_w t / I_xx)."""
    af = load_airframe("px4-sih-quadx")
    plant = Plant(af, PlantConfig(physics_rate_hz=1000.0, seed=0))
    plant.reset_hover(50.0)
    s = plant.state
    w_h = af.hover_omega_radps
    plant.set_state(dataclasses.replace(s, omega_body_radps=np.array([0.5, 0.0, 0.0]),
                                        rotor_omega_radps=np.full(af.n_rotors, w_h)))
    plant.advance(plant.hover_command(), 200_000_000)  # 0.2 s
    p = float(plant.state.omega_body_radps[0])
    expected = 0.5 * math.exp(-C_W / af.inertia[0, 0] * 0.2)
    assert p == pytest.approx(expected, rel=2e-3)
    undamped = Plant(dataclasses.replace(af, angular_damping_Nm_per_radps=0.0), PlantConfig(seed=0))
    undamped.reset_hover(50.0)
    undamped.set_state(dataclasses.replace(undamped.state, omega_body_radps=np.array([0.5, 0.0, 0.0]),
                                           rotor_omega_radps=np.full(af.n_rotors, w_h)))
    undamped.advance(undamped.hover_command(), 200_000_000)
    assert float(undamped.state.omega_body_radps[0]) == pytest.approx(0.5, rel=1e-3)

