"""ControllerConfig: defaults round-trip, and every bad field gives one ConfigError naming it."""

import pytest

from vtol_companion.control.config import ControllerConfig
from vtol_companion.errors import ConfigError


def test_defaults_round_trip_through_dict():
    c = ControllerConfig()
    assert ControllerConfig.from_dict(c.to_dict()) == c
    assert ControllerConfig.from_dict(None) == c
    assert ControllerConfig.from_dict({}) == c


def test_toml_integers_are_accepted_for_float_fields():
    c = ControllerConfig.from_dict({"q_roll_rate": 3, "horizon": 12})
    assert c.q_roll_rate == 3.0 and isinstance(c.q_roll_rate, float)
    assert c.horizon == 12


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ({"horizon": 0}, "controller.horizon"),
        ({"horizon": 2.5}, "controller.horizon"),
        ({"horizon": True}, "controller.horizon"),
        ({"q_roll_rate": -1.0}, "controller.q_roll_rate"),
        ({"q_yaw_rate": 0.0}, "controller.q_yaw_rate"),
        ({"r_input": 0.0}, "controller.r_input"),
        ({"r_input": float("nan")}, "controller.r_input"),
        ({"formulation": "dense"}, "controller.formulation"),
        ({"time_limit_fraction": 1.5}, "controller.time_limit_fraction"),
        ({"recovery_solves": 0}, "controller.recovery_solves"),
        ({"delay_ticks": -1}, "controller.delay_ticks"),
        ({"integral_action": "yes"}, "controller.integral_action"),
        ({"osqp_alpha": 2.0}, "controller.osqp_alpha"),
        ({"osqp_eps_abs": 0.0}, "controller.osqp_eps_abs"),
        ({"slack_l1_weight": -3}, "controller.slack_l1_weight"),
        ({"no_such_field": 1}, "controller.no_such_field"),
        ({"q_thrust": "high"}, "controller.q_thrust"),
    ],
)
def test_bad_field_is_named_with_its_value(table, field):
    with pytest.raises(ConfigError) as info:
        ControllerConfig.from_dict(table)
    msg = str(info.value)
    assert msg.startswith(field + ":"), msg
    if field != "controller.no_such_field":
        assert repr(next(iter(table.values()))) in msg or "nan" in msg


def test_not_a_table():
    with pytest.raises(ConfigError, match="controller: must be a table"):
        ControllerConfig.from_dict([1, 2])  # type: ignore[arg-type]


def test_direct_construction_is_validated_too():
    with pytest.raises(ConfigError, match=r"controller\.horizon"):
        ControllerConfig(horizon=-5)
