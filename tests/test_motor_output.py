"""The command mapping: each curve delivers the thrust fraction c^2 the controller asked for, the range maps
the signal onto the values sent, the airframe's [output] table is validated field by field."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vtol_companion.airframe import load_airframe, parse_airframe
from vtol_companion.errors import ConfigError
from vtol_companion.motor_output import DEFAULT, PX4_SITL, OutputMapping, px4_pwm_us

C = np.linspace(0.0, 1.0, 101)


def _thrust_on_curve(f: float, x: np.ndarray) -> np.ndarray:
    return (1.0 - f) * x + f * x * x


@pytest.mark.parametrize(
    ("curve", "fac", "f"), [("rotor_speed", 0.0, 1.0), ("thrust", 0.0, 0.0), ("thr_mdl_fac", 0.3, 0.3)]
)
def test_each_curve_delivers_the_commanded_thrust(curve, fac, f):
    m = OutputMapping(range_lo=-1.0, range_hi=1.0, curve=curve, thr_mdl_fac=fac)
    x = m.signal(C)
    assert np.allclose(_thrust_on_curve(f, x), C * C, atol=1e-12)
    assert np.all(np.diff(x) > 0)  # monotonic: more command, more thrust
    assert np.allclose(m.values(C), -1.0 + 2.0 * x)


def test_presets():
    # SITL: v = c^2 in [0, 1] (SIH thrust = T_MAX * v); hover c = 0.7 -> 0.49
    assert np.allclose(PX4_SITL.values(np.array([0.0, 0.7, 1.0])), [0.0, 0.49, 1.0])
    # default: the whole -1..1 range, thrust curve f = 0.65, c = 0 -> minimum output
    assert DEFAULT.range_lo == -1.0 and DEFAULT.range_hi == 1.0 and DEFAULT.factor == 0.65
    assert DEFAULT.values(np.array([0.0]))[0] == -1.0 and DEFAULT.values(np.array([1.0]))[0] == 1.0
    assert np.allclose(px4_pwm_us(np.array([-1.0, 0.0, 0.3, 1.0])), [1000.0, 1500.0, 1650.0, 2000.0])
    # commands outside [0, 1] are clipped, never sent beyond the range
    assert np.allclose(PX4_SITL.values(np.array([-0.5, 1.5])), [0.0, 1.0])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"range_lo": 0.5, "range_hi": 0.5}, "output.range"),
        ({"range_lo": -1.5}, "output.range"),
        ({"curve": "cubic"}, "output.curve"),
        ({"thr_mdl_fac": 1.5}, "output.thr_mdl_fac"),
        ({"range_hi": float("nan")}, "output.range_hi"),
    ],
)
def test_bad_mapping_names_the_field(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        OutputMapping(**kwargs)


def _f450_x_text() -> str:
    return Path(load_airframe("f450-x").path).read_text()


def test_airframe_without_output_table_takes_the_default_and_sih_carries_the_sitl_preset():
    assert load_airframe("f450-x").output == DEFAULT
    sih = load_airframe("px4-sih-quadx")
    assert (sih.output.range_lo, sih.output.range_hi, sih.output.curve) == (0.0, 1.0, "thrust")
    assert sih.to_dict()["output"]["range"] == [0.0, 1.0]


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ('range = [0.0, 1.0]\ncurve = "thrust"\nsource = "x"\nextra = 1', "'output.extra' is not a known field"),
        ('curve = "thrust"\nsource = "x"', "'output.range' is missing"),
        ('range = [0.0]\ncurve = "thrust"\nsource = "x"', "'output.range' must be"),
        ('range = [0.0, 1.0]\ncurve = "thr_mdl_fac"\nsource = "x"', "'output.thr_mdl_fac' is missing"),
        ('range = [0.0, 1.0]\ncurve = "thrust"\nthr_mdl_fac = 0.2\nsource = "x"', "applies only to"),
        ('range = [1.0, 0.0]\ncurve = "thrust"\nsource = "x"', "output.range"),
        ('range = [0.0, 1.0]\ncurve = "thrust"\nsource = ""', "'output.source' must be"),
    ],
)
def test_airframe_output_table_is_validated(table, message):
    text = _f450_x_text().replace("[[rotor]]", f"[output]\n{table}\n\n[[rotor]]", 1)
    with pytest.raises(ConfigError, match=message) as info:
        parse_airframe(text, origin="t.toml")
    assert "airframe t.toml" in str(info.value)


def test_airframe_output_table_parses():
    table = 'range = [-1.0, 1.0]\ncurve = "thr_mdl_fac"\nthr_mdl_fac = 0.4\nsource = "thrust stand"'
    af = parse_airframe(_f450_x_text().replace("[[rotor]]", f"[output]\n{table}\n\n[[rotor]]", 1))
    assert af.output == OutputMapping(-1.0, 1.0, "thr_mdl_fac", 0.4, "thrust stand")
