"""System identification: known parameters back from simulated flights, a lockstep SITL flight end to end,
refusals with their reasons, and the identified file through the loader into a controller.

The truth is ``tests/data/f450-perturbed.toml`` (the F450 with inertia x1.3, k_thrust x0.85, rotor time
constant x1.4); the controller and the identification start from the nominal ``f450``.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vtol_companion.airframe import load_airframe
from vtol_companion.identification import IdentificationError, identify
from vtol_companion.identification.excitation import design_excitation, parse_axes
from vtol_companion.identification.simulate import simulate_excitation
from vtol_companion.identification.writer import identified_airframe_toml
from vtol_companion.runtime.reference import ReferenceSchedule

pytestmark = pytest.mark.timeout(180)

TRUTH_PATH = Path(__file__).parent / "data" / "f450-perturbed.toml"
ENTRY = "import sys; from vtol_companion.cli import main; sys.exit(main())"
LOG_ENTRY = "import sys; from vtol_companion.logtools.cli import main; sys.exit(main())"


@pytest.fixture(scope="module")
def truth():
    return load_airframe(TRUTH_PATH)


@pytest.fixture(scope="module")
def nominal():
    return load_airframe("f450")


def truth_values(af) -> dict[str, float]:
    return {"k_thrust": af.k_thrust_N_per_radps2, "I_xx": af.inertia[0, 0], "I_yy": af.inertia[1, 1],
            "I_zz": af.inertia[2, 2], "k_torque": af.k_torque_Nm_per_radps2,
            "k_torque_over_k_thrust": af.k_torque_Nm_per_radps2 / af.k_thrust_N_per_radps2,
            "rotor_inertia": af.rotor_inertia_kgm2, "rotor_time_constant": af.rotor_time_constant_s}


@pytest.fixture(scope="module")
def noisy_flight(truth, nominal):
    """20 s of excitation with the paper's process noise and a 2-tick (8 ms) round trip."""
    return simulate_excitation(truth, nominal, duration_s=20.0, noise=0.2, delay_ticks=2, seed=3)


@pytest.fixture(scope="module")
def noisy_result(noisy_flight):
    return identify(noisy_flight)


def test_excitation_design_stays_within_the_limits(nominal):
    design = design_excitation(nominal, 250.0, duration_s=30.0, seed=1)
    f_lag = 1 / (2 * math.pi * nominal.rotor_time_constant_s)
    freqs = sorted(f for ax in design.axes for f in ax.freqs_hz)
    assert len(set(freqs)) == len(freqs)  # no two axes share a frequency
    assert freqs[0] == pytest.approx(f_lag / 5) and freqs[-1] == pytest.approx(6 * f_lag)
    t = np.arange(0.0, 30.0, 0.004)
    rates = np.array([list(design.rates_radps(float(x)).values()) for x in t])
    assert np.all(rates[t <= 1.0] == 0.0) and np.all(np.abs(rates[t >= 29.0]) < 1e-12)  # ramps in and out
    assert np.abs(rates).max() <= 1.5  # the rate cap (crest factor budget leaves room)
    # the attitude excursion, the integral of the rate about its mean (the level target's outer loop takes
    # the offset): the budget is 40 % of 35 deg at a crest factor of 2.5, which a multisine can exceed a little
    angle = np.cumsum(rates[:, :2], axis=0) * 0.004
    angle -= angle[(t > 2) & (t < 28)].mean(axis=0)
    assert np.abs(angle[(t > 2) & (t < 28)]).max() < 0.5 * nominal.attitude_max_rad
    assert parse_axes("pitch, roll") == ("roll", "pitch") and parse_axes("all") == ("roll", "pitch", "yaw")
    with pytest.raises(Exception, match="unknown axis 'thrust'"):
        parse_axes("roll,thrust")


def test_noise_free_flight_gives_the_truth_exactly(truth, nominal):
    """Without noise even the split of yaw's ratios (I_zz, k_Q, I_r) comes out of the gyroscopic couplings,
    with nothing trusted from the starting file."""
    data = simulate_excitation(truth, nominal, duration_s=16.0, delay_ticks=1, seed=5)
    res = identify(data, trust="none")
    for name, value in truth_values(truth).items():
        assert res.quantities[name].value == pytest.approx(value, rel=0.01), name
        assert res.quantities[name].identified, name
    assert res.delay_s == pytest.approx(0.004, abs=0.25e-3)  # one tick, to the grid's resolution
    assert all(f.vaf_percent > 99.99 for f in res.fits[:3])


def test_process_noise_flight_within_its_uncertainty(noisy_flight, noisy_result, truth):
    assert np.abs(noisy_flight.angles_rad[:, :2]).max() < 0.5 * truth.attitude_max_rad  # as flown, outer loop on
    res = noisy_result
    for name in ("k_thrust", "I_xx", "I_yy", "rotor_time_constant"):
        q = res.quantities[name]
        assert q.value == pytest.approx(truth_values(truth)[name], rel=0.02), name
        assert abs(q.value - truth_values(truth)[name]) < 5 * q.sigma, name  # the sigma is honest
        assert q.rel_sigma < 0.01
    assert res.delay_s == pytest.approx(0.008, abs=0.5e-3)
    assert res.delay_ticks == 2


def test_refuses_a_hover_without_excitation(truth, nominal):
    data = simulate_excitation(truth, nominal, duration_s=12.0, schedule=ReferenceSchedule(), noise=0.2)
    with pytest.raises(IdentificationError, match="not identifiable: roll rate never excited"):
        identify(data)


def test_refuses_too_little_data(truth, nominal):
    data = simulate_excitation(truth, nominal, duration_s=5.0)
    with pytest.raises(IdentificationError, match=r"too little data: 5\.0 s"):
        identify(data)


def test_refuses_without_vertical_motion(noisy_flight):
    from dataclasses import replace

    with pytest.raises(IdentificationError, match=r"not identifiable: thrust scale .* LOCAL_POSITION_NED"):
        identify(replace(noisy_flight, pos_t_s=np.zeros(0), vz_mps=np.zeros(0)))


def test_identified_file_round_trip_loader_and_controller(noisy_result, nominal, tmp_path):
    from vtol_companion.control.factory import build_controllers

    text, af = identified_airframe_toml(noisy_result, nominal, Path(nominal.path).read_text(), "flight.mcap")
    path = tmp_path / "identified.toml"
    path.write_text(text)
    loaded = load_airframe(path)
    q = noisy_result.quantities
    assert loaded == af
    assert loaded.inertia[0, 0] == q["I_xx"].value and loaded.k_thrust_N_per_radps2 == q["k_thrust"].value
    assert loaded.rotor_time_constant_s == q["rotor_time_constant"].value
    for key in ("inertia", "k_thrust", "k_torque", "rotor_time_constant"):
        assert loaded.sources[key].startswith("identified from flight.mcap (±"), key
    for key in ("mass", "k_hub", "omega_max", "attitude_max"):
        assert loaded.sources[key] == nominal.sources[key], key  # copied from the starting file
    assert loaded.rotors == nominal.rotors and loaded.mass_kg == nominal.mass_kg
    assert f"delay_ticks = {noisy_result.delay_ticks}" in text
    sup = build_controllers(loaded, 250.0)
    assert sup.model.n > 0  # the supervisor's own self-test at hover passed


def test_identified_file_keeps_the_starting_files_angular_damping(noisy_result):
    """angular_damping is copied, from the file text and from values alike (the fit's is only reported)."""
    from dataclasses import replace

    start = replace(load_airframe("f450"), angular_damping_Nm_per_radps=0.02, sources={})
    _, from_values = identified_airframe_toml(noisy_result, start, "", "flight.mcap")
    sih = load_airframe("px4-sih-quadx")
    _, from_text = identified_airframe_toml(noisy_result, sih, Path(sih.path).read_text(), "flight.mcap")
    assert from_values.angular_damping_Nm_per_radps == 0.02
    assert from_text.angular_damping_Nm_per_radps == sih.angular_damping_Nm_per_radps == 0.025
    assert from_text.sources["angular_damping"] == sih.sources["angular_damping"]


def test_identified_file_keeps_the_starting_files_controller_tuning(noisy_result):
    """The [controller] tuning is the vehicle's, not identified: copied from the file text and from values."""
    from dataclasses import replace

    sih = load_airframe("px4-sih-quadx")
    assert sih.controller_tuning["q_rotor_slew"] == 1000.0
    _, from_text = identified_airframe_toml(noisy_result, sih, Path(sih.path).read_text(), "flight.mcap")
    start = replace(load_airframe("f450"), controller_tuning={"horizon": 12, "q_rotor_slew": 10.0}, sources={})
    _, from_values = identified_airframe_toml(noisy_result, start, "", "flight.mcap")
    assert from_text.controller_tuning == sih.controller_tuning
    assert from_values.controller_tuning == {"horizon": 12, "q_rotor_slew": 10.0}


def test_lockstep_sitl_excitation_flight_identified_by_vtol_log(sitl_process, tmp_path, truth):
    """vtol-companion run --excite against the SITL flying the perturbed airframe (lockstep), then
    vtol-log identify on the log: the file it writes carries the truth."""
    log = tmp_path / "excite.mcap"
    cfg = tmp_path / "lockstep.toml"
    cfg.write_text("[loop]\nmax_late_ticks = 1000000\n")  # lockstep: the loop must not skip ticks
    with sitl_process(initial="hover", altitude=20, lockstep=True, airframe=str(TRUTH_PATH)) as (port, _sitl):
        proc = subprocess.run(
            [sys.executable, "-c", ENTRY, "run", "--connect", f"udpout:127.0.0.1:{port}", "--excite",
             "--duration", "9", "--record", str(log), "--config", str(cfg), "--quiet", "--no-handback"],
            capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    from proc_helpers import run_exit_code_for

    assert proc.returncode == run_exit_code_for(log), proc.stderr[-3000:]
    out = tmp_path / "identified.toml"
    ident = subprocess.run([sys.executable, "-c", LOG_ENTRY, "identify", str(log), "--out", str(out)],
                           capture_output=True, text=True, timeout=120)
    assert ident.returncode == 0, ident.stderr[-3000:]
    assert f"wrote {out}" in ident.stdout
    af = load_airframe(out)
    tv = truth_values(truth)
    assert af.k_thrust_N_per_radps2 == pytest.approx(tv["k_thrust"], rel=0.02)
    assert af.inertia[0, 0] == pytest.approx(tv["I_xx"], rel=0.05)
    assert af.inertia[1, 1] == pytest.approx(tv["I_yy"], rel=0.05)
    assert af.rotor_time_constant_s == pytest.approx(tv["rotor_time_constant"], rel=0.05)
    # refusal through the CLI: one line, exit 2
    hover_log = tmp_path / "missing.mcap"
    bad = subprocess.run([sys.executable, "-c", LOG_ENTRY, "identify", str(hover_log)],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.startswith("vtol-log identify: error:")


def test_rotor_lag_on_speed_or_on_thrust(nominal):
    """A step of the command from 0.5 to 0.8: a motor's speed lags (thrust = lagged speed squared), PX4 SIH's
    thrust fraction lags itself; the regressors follow the one asked for."""
    from vtol_companion.identification.data import FlightData
    from vtol_companion.identification.regressors import CommandSignals

    t = np.arange(0.0, 1.0, 0.004)
    c = np.where(t >= 0.2, 0.8, 0.5)[:, None].repeat(4, axis=1)
    data = FlightData("step", nominal, 250.0, t, c, t, np.zeros((len(t), 3)), np.zeros((len(t), 3)))
    tau = 0.05
    for lag_on, expect in (("speed", lambda e: (0.8 - 0.3 * e) ** 2), ("thrust", lambda e: 0.64 - 0.39 * e)):
        sig = CommandSignals(data, 0.0, lag_on)
        f_sum = sig.lagged(tau)["F"]  # the four rotors' thrust fractions, summed
        k = np.searchsorted(sig.t, 0.3)
        e = np.exp(-(sig.t[k] - 0.2) / tau)
        assert f_sum[k] / 4 == pytest.approx(expect(e), rel=2e-3), lag_on
