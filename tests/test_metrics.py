"""Step metrics on synthetic responses whose answers are known in closed form."""

import math

import numpy as np
import pytest

from vtol_companion.errors import ConfigError
from vtol_companion.metrics import (
    count_exceedances,
    overshoot,
    rise_time,
    settling_time,
    steady_state_error,
    step_metrics,
)

DT = 1e-4
T = np.arange(0.0, 1.0 + DT / 2, DT)
T_STEP = 0.1


def first_order(tau, gain=0.5):
    y = np.where(T >= T_STEP, gain * (1 - np.exp(-(T - T_STEP) / tau)), 0.0)
    return y


def test_first_order_settling_and_rise_match_the_formulas():
    tau = 0.05
    y = first_order(tau)
    # 2 % band: exp(-t/tau) = 0.02 -> t = tau ln 50; 5 %: tau ln 20; rise: tau ln 9
    assert settling_time(T, y, 0.5, T_STEP) == pytest.approx(tau * math.log(50), abs=2 * DT)
    assert settling_time(T, y, 0.5, T_STEP, band=0.05) == pytest.approx(tau * math.log(20), abs=2 * DT)
    assert rise_time(T, y, 0.5, T_STEP) == pytest.approx(tau * math.log(9), abs=DT)
    assert overshoot(T, y, 0.5, T_STEP) == 0.0
    assert steady_state_error(T, y, 0.5, T_STEP) == pytest.approx(0.0, abs=1e-6)


def test_second_order_overshoot_matches_the_damping_formula():
    zeta, wn = 0.3, 40.0
    wd = wn * math.sqrt(1 - zeta**2)
    s = np.clip(T - T_STEP, 0, None)
    y = 0.5 * (1 - np.exp(-zeta * wn * s) * (np.cos(wd * s) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * s)))
    expected = math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    assert overshoot(T, y, 0.5, T_STEP) == pytest.approx(expected, rel=1e-3)
    # the settling time is at least the envelope estimate minus one oscillation
    ts = settling_time(T, y, 0.5, T_STEP)
    assert math.log(50) / (zeta * wn) - 2 * math.pi / wd < ts < math.log(50 / math.sqrt(1 - zeta**2)) / (zeta * wn)


def test_response_that_leaves_the_band_late_is_not_settled_early():
    y = first_order(0.02)
    y[(T > 0.6) & (T < 0.61)] = 0.0  # a late dip back out of the band
    assert settling_time(T, y, 0.5, T_STEP) == pytest.approx(0.61 - T_STEP, abs=2 * DT)


def test_never_settled_is_nan_and_a_steady_offset_is_measured():
    y = first_order(0.02, gain=0.45)  # settles 10 % low
    assert math.isnan(settling_time(T, y, 0.5, T_STEP))
    assert settling_time(T, y, 0.5, T_STEP, band=0.5) > 0
    assert steady_state_error(T, y, 0.5, T_STEP) == pytest.approx(-0.05, abs=1e-6)


def test_the_hold_window_limits_the_metrics():
    y = first_order(0.02)
    y[T > 0.7 + DT / 2] = 0.0  # the step is released at 0.7 s
    assert math.isnan(settling_time(T, y, 0.5, T_STEP))
    assert settling_time(T, y, 0.5, T_STEP, t_end_s=0.7) == pytest.approx(0.02 * math.log(50), abs=2 * DT)


def test_negative_steps_and_initial_values():
    y = 1.0 - first_order(0.05, gain=0.5)  # from 1.0 down to 0.5
    assert settling_time(T, y, 0.5, T_STEP, r_initial=1.0) == pytest.approx(0.05 * math.log(50), abs=2 * DT)
    y2 = y.copy()
    y2[T > 0.3] -= 0.1  # undershoot below 0.5 by 0.1 = 20 % of |delta|
    assert overshoot(T, y2, 0.5, T_STEP, r_initial=1.0) == pytest.approx(0.2, abs=1e-3)


def test_step_metrics_bundle_and_json_nan():
    m = step_metrics(T, first_order(0.05, gain=0.46), 0.5, T_STEP)  # 8 % low: never settles
    d = m.to_dict()
    assert d["settling_time_s"] is None and d["rise_time_s"] is not None


def test_count_exceedances():
    assert count_exceedances([0.1, -0.7, 0.61, np.nan], 0.6) == 3


@pytest.mark.parametrize(
    "call",
    [
        lambda: settling_time(T, first_order(0.1), 0.0, T_STEP),
        lambda: settling_time(T, first_order(0.1), 0.5, T_STEP, band=1.5),
        lambda: settling_time(T[:-1], first_order(0.1), 0.5, T_STEP),
        lambda: settling_time(T[::-1], first_order(0.1), 0.5, T_STEP),
        lambda: steady_state_error(T, first_order(0.1), 0.5, T_STEP, tail_fraction=0.0),
    ],
)
def test_bad_inputs_are_config_errors(call):
    with pytest.raises(ConfigError, match="metrics"):
        call()
