"""`vtol-companion model`: its JSON contract (docs/model.md), equations in text and LaTeX, options."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vtol_companion.airframe import load_airframe
from vtol_companion.cli import main
from vtol_companion.model import build_model


def run_json(capsys, *args):
    assert main(["model", "--json", *args]) == 0
    return json.loads(capsys.readouterr().out)


def test_json_has_the_design_keys_and_the_hover_linearisation(capsys):
    doc = run_json(capsys)
    for key in ("airframe", "states", "inputs", "outputs", "A", "B", "C", "D", "trim", "limits", "rotors"):
        assert key in doc, key
    assert doc["airframe"] == "f450"
    assert doc["states"] == ["x", "y", "z", "psi", "theta", "phi", "x_dot", "y_dot", "z_dot", "psi_dot",
                             "theta_dot", "phi_dot", "omega1", "omega2", "omega3", "omega4"]
    assert doc["inputs"] == ["omega1_sq", "omega2_sq", "omega3_sq", "omega4_sq"]
    assert doc["outputs"] == ["roll_rate", "pitch_rate", "yaw_rate", "thrust"]
    lin = build_model(load_airframe("f450")).linearize()
    for k in "ABCD":
        assert np.array(doc[k]) == pytest.approx(getattr(lin, k), abs=0)
    assert doc["trim"]["x"] == pytest.approx(lin.x0.tolist()) and doc["trim"]["u"] == pytest.approx(lin.u0.tolist())
    assert doc["limits"] == {"omega_max_radps": 580.0, "attitude_max_rad": pytest.approx(np.radians(35))}
    assert doc["rotors"][0] == {"index": 1, "position_m_frd": [0.225, 0.0, 0.0], "spin": "cw"}
    assert [r["spin"] for r in doc["rotors"]] == ["cw", "ccw", "cw", "ccw"]


def test_json_options_no_lag_paper_form_and_x_airframe(capsys):
    doc = run_json(capsys, "--no-lag", "--paper-form", "--airframe", "f450-x")
    assert doc["airframe"] == "f450-x" and doc["paper_form"] is True and doc["rotor_lag"] is False
    assert len(doc["states"]) == 12 and np.array(doc["A"]).shape == (12, 12)
    assert np.array(doc["D"])[3] == pytest.approx(np.full(4, 2.2e-5 / (1.5 * 9.80665)))
    assert doc["rotors"][0]["spin"] == "ccw"


def test_text_output_shows_equations_rotors_and_matrices(capsys):
    assert main(["model"]) == 0
    out = capsys.readouterr().out
    assert "airframe f450" in out and "full Newton-Euler, with rotor lag" in out
    assert "1: (+0.2250, +0.0000, +0.0000)  cw" in out
    assert "DCM_GB" in out and "Euler accelerations" in out and "rotor lag (eq. 14)" in out
    for name in ("A =", "B =", "C =", "D ="):
        assert name in out
    assert "408.85" in out  # hover rotor speed
    assert "A[theta_dot, omega1] = 0.45*Omega_h*k_T/I_yy" in out  # symbolic hover linearisation


def test_latex_output(capsys):
    assert main(["model", "--latex", "--paper-form"]) == 0
    out = capsys.readouterr().out
    assert out.count("\\begin{equation}") >= 5
    assert "\\begin{bmatrix}" in out and "eq. 15" in out
