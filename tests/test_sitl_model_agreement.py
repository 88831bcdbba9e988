"""The SITL plant and the controller's symbolic model are two independent implementations of the same
physics; flown from the same (non-trivial) state with the same commands they must agree.

This is what makes the SITL a check of the model: a sign or term wrong in either shows up here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_plant.dynamics import Plant, PlantConfig, PlantState
from sitl_plant.rotation import body_rates_from_euler_rates, euler_rates_from_body_rates, euler_zyx_from_quat
from vtol_companion.airframe import load_airframe

PERIOD_NS = 4_000_000  # one command every 4 ms, held (zero-order hold) as the SITL does
DURATION_S = 1.0


def _model_state_from_plant(s: PlantState, states: tuple[str, ...]) -> np.ndarray:
    roll, pitch, yaw = s.euler_zyx_rad
    p, q, r = s.omega_body_radps
    roll_dot, pitch_dot, yaw_dot = euler_rates_from_body_rates(roll, pitch, p, q, r)
    values = {
        "x": s.position_ned_m[0],
        "y": s.position_ned_m[1],
        "z": s.position_ned_m[2],
        "psi": yaw,
        "theta": pitch,
        "phi": roll,
        "x_dot": s.velocity_ned_mps[0],
        "y_dot": s.velocity_ned_mps[1],
        "z_dot": s.velocity_ned_mps[2],
        "psi_dot": yaw_dot,
        "theta_dot": pitch_dot,
        "phi_dot": roll_dot,
    }
    for i, w in enumerate(s.rotor_omega_radps):
        values[f"omega{i + 1}"] = w
    return np.array([values[n] for n in states], dtype=float)


def _rk4(f, x, u, h):
    k1 = f(x, u)
    k2 = f(x + 0.5 * h * k1, u)
    k3 = f(x + 0.5 * h * k2, u)
    k4 = f(x + h * k3, u)
    return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def _commands(af, n_periods):
    """A deterministic, rich command sequence: every rotor moves differently around hover."""
    c_h = af.hover_omega_radps / af.omega_max_radps
    t = np.arange(n_periods) * PERIOD_NS * 1e-9
    cmds = np.stack([c_h + 0.08 * np.sin(2 * np.pi * (1.5 + 0.7 * i) * t + i) for i in range(af.n_rotors)], axis=1)
    return np.clip(cmds, 0.0, 1.0)


@pytest.mark.parametrize("airframe_name", ["f450", "f450-x"])
def test_plant_and_symbolic_model_agree_within_1e6_over_1_s(airframe_name):
    # Imported here, not skipped when missing: without the model this check would pass by not running.
    from vtol_companion.model import numeric

    af = load_airframe(airframe_name)
    model = numeric.build_model(af)
    assert model.states[:12] == (
        "x", "y", "z", "psi", "theta", "phi", "x_dot", "y_dot", "z_dot", "psi_dot", "theta_dot", "phi_dot",
    )  # fmt: skip

    # Not hover: tilted, yawed, translating, rotating, rotors at different speeds.
    roll0, pitch0, yaw0 = 0.12, -0.2, 0.4
    omega0 = body_rates_from_euler_rates(roll0, pitch0, 0.5, -0.3, 0.25)
    s0 = PlantState.from_euler(
        position_ned_m=(1.0, -2.0, -10.0),
        velocity_ned_mps=(0.8, -0.5, 0.3),
        euler_zyx_rad=(roll0, pitch0, yaw0),
        omega_body_radps=omega0,
        rotor_omega_radps=[420.0, 395.0, 410.0, 430.0],
    )
    plant = Plant(af, PlantConfig())  # default 1 kHz physics, zero noise
    plant.set_state(s0)
    x = _model_state_from_plant(plant.state, model.states)
    assert euler_zyx_from_quat(*plant.state.quat_wxyz) == pytest.approx((roll0, pitch0, yaw0), abs=1e-12)

    n_periods = round(DURATION_S * 1e9 / PERIOD_NS)
    fine_steps = 40  # model RK4 at 0.1 ms, ten times finer than the plant's physics step
    h = PERIOD_NS * 1e-9 / fine_steps
    worst = 0.0
    for c in _commands(af, n_periods):
        u = (c * af.omega_max_radps) ** 2
        for _ in range(fine_steps):
            x = _rk4(model.f, x, u, h)
        s = plant.step(c, PERIOD_NS)
        diff = _model_state_from_plant(s, model.states) - x
        # yaw is an angle: compare on the circle
        i_psi = model.states.index("psi")
        diff[i_psi] = math.remainder(diff[i_psi], 2 * math.pi)
        worst = max(worst, float(np.max(np.abs(diff))))
    # the run really went somewhere (so agreement is not trivial)
    assert np.max(np.abs(x[3:6] - [yaw0, pitch0, roll0])) > 0.05
    assert worst < 1e-6, f"plant and model differ by {worst:.3g} (state units)"
