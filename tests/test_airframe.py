"""Airframe files: the built-ins load with their documented values; every bad file gives one named error."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from vtol_companion.airframe import builtin_airframes, load_airframe, parse_airframe
from vtol_companion.cli import main
from vtol_companion.errors import ConfigError

INERTIA_LINE = "value = [[0.01745, 0.0, 0.0], [0.0, 0.01745, 0.0], [0.0, 0.0, 0.03175]]"


def f450_text() -> str:
    return builtin_airframes()["f450"].read_text(encoding="utf-8")


def test_builtins_load_with_the_documented_values():
    plus = load_airframe("f450")
    x = load_airframe("f450-x")
    for af in (plus, x):
        assert af.mass_kg == 1.5
        assert af.n_rotors == 4
        assert af.omega_max_radps == 580.0
        assert af.rotor_time_constant_s == 0.108
        assert af.attitude_max_rad == pytest.approx(math.radians(35.0))
        assert af.thrust_to_weight == pytest.approx(2.0, abs=0.02)  # 2.01 with k_T rounded to 2.2e-5
        assert af.hover_omega_radps == pytest.approx(408.85, abs=0.01)
        assert all(af.sources.values())
        assert np.allclose(af.inertia, np.diag([0.01745, 0.01745, 0.03175]))
        # balanced: as many CW as CCW rotors, centre of thrust at the CG
        assert sum(r.spin_sign_z_frd for r in af.rotors) == 0
        assert np.allclose(np.sum([r.position_m_frd for r in af.rotors], axis=0), 0.0, atol=1e-12)
    assert [r.spin for r in plus.rotors] == ["cw", "ccw", "cw", "ccw"]
    assert [r.spin for r in x.rotors] == ["ccw", "ccw", "cw", "cw"]
    assert plus.rotors[1].position_m_frd == (0.0, 0.225, 0.0)  # rotor 2 on the right arm
    assert load_airframe(str(builtin_airframes()["f450"])) == plus  # by path as well as by name


BAD = [
    # (case, old, new, field named in the message, value named in the message)
    ("unknown key", "[mass]", "colour = \"red\"\n[mass]", "colour", "colour"),
    ("missing key", "[linear_drag]\nvalue = 0.0", "[linear_drag]", "linear_drag.value", "linear_drag.value"),
    ("wrong type", "value = 1.5\n", "value = \"heavy\"\n", "mass.value", "'heavy'"),
    ("bool is not a number", "value = 1.5\n", "value = true\n", "mass.value", "True"),
    ("non-positive mass", "value = 1.5\n", "value = -1.5\n", "mass.value", "-1.5"),
    ("zero mass", "value = 1.5\n", "value = 0.0\n", "mass.value", "0.0"),
    ("inertia not PD", INERTIA_LINE, "value = [[0.01745, 0.0, 0.0], [0.0, -0.01745, 0.0], [0.0, 0.0, 0.03175]]",
     "inertia.value", "-0.01745"),
    ("inertia not symmetric", INERTIA_LINE,
     "value = [[0.01745, 0.001, 0.0], [0.0, 0.01745, 0.0], [0.0, 0.0, 0.03175]]", "inertia.value", "0.001"),
    ("thrust-to-weight below 1.2", "value = 2.2e-5", "value = 1.1e-5", "k_thrust.value", "1.1e-05"),
    ("wrong unit", 'unit = "rad/s"\nsource = "paper eq. 27b"', 'unit = "rpm"\nsource = "paper eq. 27b"',
     "omega_max.unit", "'rpm'"),
    ("bad spin", 'spin = "ccw"', 'spin = "left"', "rotor[1].spin", "'left'"),
    ("attitude limit at 90 deg", "value = 35.0", "value = 90.0", "attitude_max.value", "90.0"),
    ("not TOML", "[mass]", "[mass", "TOML", "TOML"),
]


@pytest.mark.parametrize("case,old,new,field,value", BAD, ids=[b[0] for b in BAD])
def test_bad_airframe_gives_one_error_naming_field_and_value(case, old, new, field, value):
    text = f450_text()
    assert old in text, case
    bad = text.replace(old, new, 1)
    with pytest.raises(ConfigError) as exc:
        parse_airframe(bad, origin="bad.toml")
    msg = str(exc.value)
    assert field in msg and value in msg and "bad.toml" in msg
    assert "\n" not in msg


@pytest.mark.parametrize("case,old,new,field,value", BAD[:6] + BAD[6:9], ids=[b[0] for b in BAD[:9]])
def test_cli_exits_2_with_one_line_on_a_bad_airframe(tmp_path, capsys, case, old, new, field, value):
    path = tmp_path / "bad.toml"
    path.write_text(f450_text().replace(old, new, 1), encoding="utf-8")
    assert main(["model", "--airframe", str(path), "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("vtol-companion model: error: airframe") and field in lines[0]


def test_unknown_airframe_name_lists_the_builtins(capsys):
    assert main(["model", "--airframe", "f451"]) == 2
    err = capsys.readouterr().err
    assert "'f451'" in err and "f450, f450-x" in err


def test_console_entry_point_exit_status_for_a_bad_file(tmp_path):
    path = tmp_path / "neg.toml"
    path.write_text(f450_text().replace("value = 1.5\n", "value = -1.5\n", 1), encoding="utf-8")
    proc = subprocess.run(
        [sys.executable, "-c", "import sys; from vtol_companion.cli import main; sys.exit(main())",
         "model", "--airframe", str(path)],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "mass.value" in proc.stderr


@pytest.mark.parametrize("old,new,field", [
    ("source = \"flyeval.com model '450mm-1.5kg-DJI'; diagonal by the paper's two-plane symmetry assumption "
     "(section 2)\"", "source = \"  \"", "inertia.source"),
    ('source = "F450 arm 0.225 m; rotor 2 right"', "source = 7", "rotor[1].source"),
])
def test_every_value_must_carry_a_source(old, new, field):
    text = f450_text()
    assert old in text
    with pytest.raises(ConfigError, match=field.replace("[", r"\[").replace("]", r"\]")):
        parse_airframe(text.replace(old, new, 1))
