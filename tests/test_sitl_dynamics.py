"""The SITL plant's physics, checked against hand-derived predictions (no controller code involved)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_plant.disturbance import Disturbance, parse_disturbances
from sitl_plant.dynamics import Plant, PlantConfig, PlantState
from sitl_plant.rotation import euler_zyx_from_quat, quat_from_euler_zyx
from vtol_companion.airframe import GRAVITY_MPS2, load_airframe
from vtol_companion.errors import ConfigError

MS = 1_000_000


@pytest.fixture(scope="module")
def f450():
    return load_airframe("f450")


def _hover_with_rotors(af, w, physics_rate_hz=1000.0, **cfg):
    """A plant hovering at 10 m whose rotors already spin at w (so there is no rotor acceleration)."""
    plant = Plant(af, PlantConfig(physics_rate_hz=physics_rate_hz, **cfg))
    plant.set_state(PlantState.from_euler(position_ned_m=(0, 0, -10), rotor_omega_radps=w))
    return plant


def test_hover_command_holds_attitude_and_position_for_10_s(f450):
    plant = Plant(f450, PlantConfig())
    plant.reset_hover(altitude_m=10.0)
    cmd = plant.hover_command()
    for _ in range(2500):
        s = plant.step(cmd, 4 * MS)
    assert s.t_ns == 10_000_000_000
    assert max(abs(a) for a in s.euler_zyx_rad) < 1e-9
    assert np.max(np.abs(s.omega_body_radps)) < 1e-9
    assert np.max(np.abs(s.position_ned_m - [0, 0, -10])) < 1e-6
    assert np.allclose(s.rotor_omega_radps, f450.hover_omega_radps, rtol=1e-12)


@pytest.mark.parametrize("airframe_name", ["f450", "f450-x"])
def test_hover_command_is_an_equilibrium_for_both_layouts(airframe_name):
    af = load_airframe(airframe_name)
    plant = Plant(af)
    plant.reset_hover(5.0)
    s = plant.step(plant.hover_command(), 1000 * MS)
    assert np.max(np.abs(s.omega_body_radps)) < 1e-9
    assert abs(s.velocity_ned_mps[2]) < 1e-9


def _initial_angular_accel(plant, cmd, window_ns=100_000):
    """Body angular acceleration averaged over a short window, starting from rest."""
    s = plant.step(cmd, window_ns)
    return s.omega_body_radps / (window_ns * 1e-9)


def test_differential_thrust_gives_predicted_roll_and_pitch_acceleration(f450):
    # + layout: rotor 1 front, 2 right, 3 back, 4 left; L = kT l (W4^2 - W2^2), M = kT l (W1^2 - W3^2)
    wh, dw = f450.hover_omega_radps, 20.0
    l_m, kT = 0.225, f450.k_thrust_N_per_radps2
    ixx, iyy = f450.inertia[0, 0], f450.inertia[1, 1]
    w_roll = [wh, wh - dw, wh, wh + dw]  # left rotor faster: roll right (positive)
    plant = _hover_with_rotors(f450, w_roll, physics_rate_hz=100_000.0)
    acc = _initial_angular_accel(plant, np.array(w_roll) / f450.omega_max_radps)
    expected = kT * l_m * ((wh + dw) ** 2 - (wh - dw) ** 2) / ixx
    assert acc[0] > 0
    assert acc[0] == pytest.approx(expected, rel=0.01)
    assert abs(acc[1]) < 1e-3 * abs(acc[0])

    w_pitch = [wh + dw, wh, wh - dw, wh]  # front rotor faster: pitch up (positive)
    plant = _hover_with_rotors(f450, w_pitch, physics_rate_hz=100_000.0)
    acc = _initial_angular_accel(plant, np.array(w_pitch) / f450.omega_max_radps)
    expected = kT * l_m * ((wh + dw) ** 2 - (wh - dw) ** 2) / iyy
    assert acc[1] > 0
    assert acc[1] == pytest.approx(expected, rel=0.01)
    assert abs(acc[0]) < 1e-3 * abs(acc[1])


def test_reaction_torque_gives_predicted_yaw_acceleration(f450):
    # N = kQ (-W1^2 + W2^2 - W3^2 + W4^2): the ccw rotors (2, 4) faster yaws the body right (positive)
    wh, dw = f450.hover_omega_radps, 20.0
    kQ, izz = f450.k_torque_Nm_per_radps2, f450.inertia[2, 2]
    w = [wh - dw, wh + dw, wh - dw, wh + dw]
    plant = _hover_with_rotors(f450, w, physics_rate_hz=100_000.0)
    acc = _initial_angular_accel(plant, np.array(w) / f450.omega_max_radps)
    expected = kQ * 2 * ((wh + dw) ** 2 - (wh - dw) ** 2) / izz
    assert acc[2] > 0
    assert acc[2] == pytest.approx(expected, rel=0.01)


def test_accelerating_rotors_give_the_reaction_yaw_acceleration(f450):
    # Speeding up the cw rotors (1, 3) from equal speeds: at that instant the reaction torques still
    # cancel, and the only yaw torque is -I_r * sum(s_i dOmega_i/dt): the body yaws left (negative).
    wh, step = f450.hover_omega_radps, 50.0
    Ir, izz, tau = f450.rotor_inertia_kgm2, f450.inertia[2, 2], f450.rotor_time_constant_s
    plant = _hover_with_rotors(f450, [wh] * 4, physics_rate_hz=1_000_000.0)
    cmd = np.array([wh + step, wh, wh + step, wh]) / f450.omega_max_radps
    acc = _initial_angular_accel(plant, cmd, window_ns=20_000)
    expected = -Ir * (2 * step / tau) / izz
    assert acc[2] < 0
    assert acc[2] == pytest.approx(expected, rel=0.01)


def test_rotor_reaches_63_percent_of_a_speed_step_after_tau(f450):
    plant = Plant(f450)
    plant.reset_hover()
    w0 = f450.hover_omega_radps
    w_sp = 0.9 * f450.omega_max_radps
    cmd = np.full(4, 0.9)
    tau_ns = round(f450.rotor_time_constant_s * 1e9)
    s = plant.step(cmd, tau_ns)
    frac = (s.rotor_omega_radps - w0) / (w_sp - w0)
    assert np.allclose(frac, 1 - math.exp(-1), atol=1e-6)


def test_rotor_speed_is_limited_to_omega_max_and_zero(f450):
    plant = Plant(f450)
    plant.reset_hover()
    s = plant.step([2.0, 2.0, -1.0, -1.0], 2000 * MS)
    assert np.all(s.rotor_omega_radps[:2] <= f450.omega_max_radps)
    assert s.rotor_omega_radps[0] == pytest.approx(f450.omega_max_radps, rel=1e-6)
    assert np.all(s.rotor_omega_radps[2:] >= 0)


def test_on_the_ground_with_idle_motors_it_rests(f450):
    plant = Plant(f450)
    plant.reset_ground()
    s = plant.step([0, 0, 0, 0], 2000 * MS)
    assert s.position_ned_m.tolist() == [0.0, 0.0, 0.0]
    assert s.velocity_ned_mps.tolist() == [0.0, 0.0, 0.0]
    assert plant.on_ground


def test_a_dropped_vehicle_falls_at_g_and_stops_on_the_ground(f450):
    plant = Plant(f450)
    plant.set_state(PlantState.from_euler(position_ned_m=(0, 0, -2.0), rotor_omega_radps=[0] * 4))
    s = plant.step([0] * 4, 100 * MS)
    assert s.velocity_ned_mps[2] == pytest.approx(GRAVITY_MPS2 * 0.1, rel=1e-9)
    for _ in range(200):
        s = plant.step([0] * 4, 10 * MS)
        assert s.position_ned_m[2] <= 0.0
    assert s.position_ned_m[2] == 0.0
    assert s.velocity_ned_mps.tolist() == [0.0, 0.0, 0.0]


def test_full_throttle_lifts_off_the_ground(f450):
    plant = Plant(f450)
    plant.reset_ground()
    s = plant.step([1, 1, 1, 1], 1000 * MS)
    assert s.altitude_m > 0.5
    assert not plant.on_ground


def test_process_noise_is_reproducible_with_a_seed(f450):
    def run(seed):
        plant = Plant(f450, PlantConfig(process_noise_std=0.2, gyro_noise_std_radps=0.01, seed=seed))
        plant.reset_hover()
        for _ in range(100):
            plant.step(plant.hover_command(), 4 * MS)
        return plant.state, plant.measure()

    (a, ma), (b, mb), (c, _) = run(7), run(7), run(8)
    assert np.array_equal(a.omega_body_radps, b.omega_body_radps)
    assert np.array_equal(a.velocity_ned_mps, b.velocity_ned_mps)
    assert ma == mb
    assert not np.array_equal(a.omega_body_radps, c.omega_body_radps)


def test_process_noise_has_the_configured_std_per_step(f450):
    # One physics step from rest: the rate change is the held angular-acceleration noise times dt.
    plant = Plant(f450, PlantConfig(process_noise_std=0.2, seed=3))
    samples = []
    for _ in range(2000):
        plant.reset_hover()
        s = plant.step(plant.hover_command(), 1 * MS)
        samples.append(s.omega_body_radps / 1e-3)
    std = np.std(np.array(samples), axis=0)
    assert np.allclose(std, 0.2, rtol=0.08)


def test_sensor_noise_enters_the_measurement_not_the_state(f450):
    plant = Plant(f450, PlantConfig(gyro_noise_std_radps=0.05, attitude_noise_std_rad=0.01, seed=1))
    plant.reset_hover()
    ms = []
    for _ in range(2000):
        ms.append(plant.measure())
        assert plant.measure() == ms[-1]  # one sample per physics step, however often it is read
        plant.hold(1_000_000)
    assert np.std([m.p_radps for m in ms]) == pytest.approx(0.05, rel=0.08)
    assert np.std([m.roll_rad for m in ms]) == pytest.approx(0.01, rel=0.08)
    assert np.all(plant.state.omega_body_radps == 0)


def test_gyro_lowpass_colours_the_noise_lags_the_rate_and_keeps_a_steady_rate(f450):
    # PX4's gyro path (IMU_GYRO_CUTOFF 40 Hz): at 1 kHz a 2nd-order Butterworth passes ~0.30 of white noise's
    # std, with a 4 ms (one 250 Hz sample) correlation of ~0.7; a constant rate comes through unchanged
    plant = Plant(f450, PlantConfig(gyro_noise_std_radps=0.2, gyro_lowpass_hz=40.0, seed=3))
    plant.reset_hover()
    p = []
    for _ in range(20_000):
        plant.hold(4 * MS)
        p.append(plant.measure().p_radps)
    p = np.array(p)
    assert np.std(p) == pytest.approx(0.2 * 0.296, rel=0.08)
    assert np.corrcoef(p[:-1], p[1:])[0, 1] == pytest.approx(0.70, abs=0.05)
    quiet = Plant(f450, PlantConfig(gyro_lowpass_hz=40.0))
    quiet.reset_hover()
    st = quiet.state
    quiet.set_state(PlantState(st.t_ns, st.position_ned_m, st.velocity_ned_mps, st.quat_wxyz,
                               np.array([0.3, 0.0, 0.0]), st.rotor_omega_radps))  # fmt: skip
    assert quiet.measure().p_radps == pytest.approx(0.3)  # the filter starts at the state's rate
    with pytest.raises(ConfigError, match="gyro_lowpass_hz"):
        PlantConfig(gyro_lowpass_hz=600.0)  # above half the 1 kHz physics rate


def test_per_axis_gyro_noise_and_the_px4_sih_cell_give_sihs_attitude_noise(f450):
    # the evaluation's px4-sih cell: SIH's 0.14 / 0.07 / 0.03 rad/s per 250 Hz sample, at 1 kHz physics, through
    # the 40 Hz low-pass; PX4 SITL's ATTITUDE against SIH's truth was 0.082 / 0.041 / 0.017 rad/s
    from vtol_companion.evaluation.realloop import cell_of

    cell = cell_of("noise", "px4-sih")
    g = cell.gyro_std_at(1000.0)
    assert g == pytest.approx((0.28, 0.14, 0.06))
    plant = Plant(f450, PlantConfig(gyro_noise_std_radps=g, gyro_lowpass_hz=cell.gyro_lowpass_hz, seed=5))
    plant.reset_hover()
    rows = []
    for _ in range(20_000):
        plant.hold(4 * MS)
        m = plant.measure()
        rows.append((m.p_radps, m.q_radps, m.r_radps))
    assert np.std(np.array(rows), axis=0) == pytest.approx([0.082, 0.041, 0.017], rel=0.1)
    with pytest.raises(ConfigError, match=r"one number or three \(p, q, r\)"):
        PlantConfig(gyro_noise_std_radps=(0.1, 0.2))
    with pytest.raises(ConfigError, match="gyro_noise_std_radps must be finite numbers >= 0"):
        PlantConfig(gyro_noise_std_radps=(0.1, -0.2, 0.1))


def test_attitude_drift_integrates_the_gyros_noise_and_forgets_it_over_tau(f450):
    # PX4's ATTITUDE angles are EKF2's integral of its gyro: each step the angles' error moves by dt times that
    # step's gyro noise (the sample the rates report) and decays with tau, so its std is g sqrt(dt tau / 2) and
    # its correlation over tau exp(-1)
    g, tau, dt = 0.2, 0.5, 1e-3
    plant = Plant(f450, PlantConfig(gyro_noise_std_radps=g, attitude_drift_tau_s=tau, seed=4))
    plant.reset_hover()
    rows = []
    for _ in range(80_000):
        plant.hold(MS)  # the vehicle clamped level and still: the readings are the sensors' errors
        m = plant.measure()
        rows.append((m.roll_rad, m.pitch_rad, m.p_radps, m.q_radps))
    a = np.array(rows)
    assert np.diff(a[:, 0]) == pytest.approx(dt * a[1:, 2] - dt / tau * a[:-1, 0], abs=1e-12)
    assert np.diff(a[:, 1]) == pytest.approx(dt * a[1:, 3] - dt / tau * a[:-1, 1], abs=1e-12)
    assert np.std(a[:, :2], axis=0) == pytest.approx([g * math.sqrt(dt * tau / 2)] * 2, rel=0.2)
    lag = round(tau / dt)
    assert np.corrcoef(a[:-lag, 0], a[lag:, 0])[0, 1] == pytest.approx(math.exp(-1.0), abs=0.12)
    plain = Plant(f450, PlantConfig(gyro_noise_std_radps=g, seed=4))  # off: exact angles, the same rate noise
    plain.reset_hover()
    plain.hold(MS)
    assert plain.measure().roll_rad == 0.0 and plain.measure().p_radps == rows[0][2]
    with pytest.raises(ConfigError, match=r"attitude_drift_tau_s must be 0 \(off\) or at least 10 physics steps"):
        PlantConfig(attitude_drift_tau_s=0.005)


@pytest.mark.parametrize("lowpass_hz", [0.0, 40.0])
def test_attitude_drift_only_moves_the_reported_angles_in_flight(f450, lowpass_hz):
    # flying (take-off from the ground, a climb, idle back to a touchdown) with and without the drift, same
    # seed: the same physics and rates, and the angles differ by exactly the drift's error
    cfg = {"gyro_noise_std_radps": (0.28, 0.14, 0.06), "gyro_lowpass_hz": lowpass_hz, "seed": 7}
    a = Plant(f450, PlantConfig(**cfg, attitude_drift_tau_s=0.3))
    b = Plant(f450, PlantConfig(**cfg))
    full, idle = np.full(4, 0.9), np.full(4, 0.05)
    for k in range(600):
        cmd = full if k < 150 else idle  # lifts off, climbs, falls back and lands
        a.advance(cmd, 4 * MS)
        b.advance(cmd, 4 * MS)
        ma, mb = a.measure(), b.measure()
        assert np.array_equal(a.state.position_ned_m, b.state.position_ned_m)
        assert (ma.p_radps, ma.q_radps, ma.r_radps) == (mb.p_radps, mb.q_radps, mb.r_radps)
        e = a._drift.error_rad
        assert (ma.roll_rad - mb.roll_rad, ma.pitch_rad - mb.pitch_rad) == pytest.approx(e[:2], abs=1e-15)
    assert a.on_ground and b.on_ground and max(abs(x) for x in a._drift.error_rad) > 1e-4


def test_the_px4_sih_cells_attitude_drift_is_the_documented_size():
    # docs/sitl.md: with SIH's gyro noise and tau = 3 s the cell's angles are off by g sqrt(dt tau / 2),
    # 0.62 / 0.31 deg on roll / pitch (PX4 SITL's own: 1.2 / 0.65 deg)
    from vtol_companion.evaluation.realloop import cell_of

    cell = cell_of("noise", "px4-sih")
    g, dt = cell.gyro_std_at(1000.0), 1e-3
    std_deg = [math.degrees(x * math.sqrt(dt * cell.attitude_drift_tau_s / 2)) for x in g[:2]]
    assert std_deg == pytest.approx([0.62, 0.31], abs=0.01)


def test_torque_step_disturbance_gives_its_angular_acceleration(f450):
    plant = Plant(f450, PlantConfig(physics_rate_hz=100_000, disturbances="torque_roll=0.05@0.01"))
    plant.reset_hover()
    s = plant.step(plant.hover_command(), 10 * MS)
    assert s.omega_body_radps[0] == 0.0
    s = plant.step(plant.hover_command(), 100_000)
    assert s.omega_body_radps[0] / 1e-4 == pytest.approx(0.05 / f450.inertia[0, 0], rel=1e-3)


def test_torque_pulse_delivers_its_impulse(f450):
    plant = Plant(f450, PlantConfig(disturbances="torque_yaw=0.2@0.1~0.02"))
    plant.reset_hover()
    s = plant.step(plant.hover_command(), 120 * MS)
    # 0.2 N*m for 20 ms. Yawing moves each hub sideways at r*l, so the hub force damps the yaw rate with
    # D = 4 kH W l^2 / Izz (about 0.2 1/s here): r(T) = (a / D) (1 - exp(-D T)) with a = 0.2 / Izz.
    izz, l_m = f450.inertia[2, 2], 0.225
    D = 4 * f450.k_hub_N_per_radps_mps * f450.hover_omega_radps * l_m**2 / izz
    expected = (0.2 / izz) / D * (1 - math.exp(-D * 0.02))
    assert s.omega_body_radps[2] == pytest.approx(expected, rel=1e-4)
    s = plant.step(plant.hover_command(), 100 * MS)
    assert s.omega_body_radps[2] == pytest.approx(expected * math.exp(-D * 0.1), rel=1e-4)


def test_gust_pushes_downwind_through_the_hub_force(f450):
    plant = Plant(f450, PlantConfig(disturbances="gust_north=3@0"))
    plant.reset_hover()
    s = plant.step(plant.hover_command(), 10 * MS)
    expected_accel = 4 * f450.k_hub_N_per_radps_mps * f450.hover_omega_radps * 3.0 / f450.mass_kg
    assert s.velocity_ned_mps[0] / 0.01 == pytest.approx(expected_accel, rel=0.02)


def test_disturbance_spec_round_trip_and_errors():
    ds = parse_disturbances("torque_roll=0.05@1.0, torque_yaw=0.2@1.0~0.02,gust_north=3@2.0~1.0")
    assert ds == (
        Disturbance("torque_roll", 0.05, 1_000_000_000),
        Disturbance("torque_yaw", 0.2, 1_000_000_000, 20_000_000),
        Disturbance("gust_north", 3.0, 2_000_000_000, 1_000_000_000),
    )
    assert parse_disturbances(",".join(d.to_spec() for d in ds)) == ds
    assert parse_disturbances("") == ()
    for bad, word in [
        ("torque_rol=1@1", "torque_rol"),
        ("torque_roll=x@1", "'x'"),
        ("torque_roll=1", "@T"),
        ("torque_roll=1@-1", "start"),
        ("torque_roll=1@1~0", "duration"),
        ("torque_roll", "NAME=VALUE"),
        ("torque_roll=nan@1", "finite"),
    ]:
        with pytest.raises(ConfigError, match=word):
            parse_disturbances(bad)


def test_bad_inputs_raise_clear_errors(f450):
    plant = Plant(f450)
    with pytest.raises(ConfigError, match="4 entries"):
        plant.step([0.5] * 3, MS)
    with pytest.raises(ConfigError, match="finite"):
        plant.step([0.5, 0.5, float("nan"), 0.5], MS)
    with pytest.raises(ConfigError, match="duration_ns"):
        plant.step([0.5] * 4, -1)
    with pytest.raises(ConfigError, match="physics_rate_hz"):
        PlantConfig(physics_rate_hz=0)
    with pytest.raises(ConfigError, match="process_noise_std"):
        PlantConfig(process_noise_std=-1)
    with pytest.raises(ConfigError, match="rotor_omega_radps"):
        plant.set_state(PlantState.from_euler(rotor_omega_radps=[0, 0, 0]))


def test_odd_durations_advance_time_exactly(f450):
    plant = Plant(f450)
    plant.reset_hover()
    s = plant.step(plant.hover_command(), 2_500_001)
    assert s.t_ns == 2_500_001


def test_quaternion_euler_round_trip():
    for roll, pitch, yaw in [(0.1, -0.2, 0.3), (-1.0, 0.5, -2.9), (0.0, 0.0, math.pi - 1e-3)]:
        got = euler_zyx_from_quat(*quat_from_euler_zyx(roll, pitch, yaw))
        assert got == pytest.approx((roll, pitch, yaw), abs=1e-12)


@pytest.mark.parametrize("airframe_name", ["f450", "f450-x", "px4-sih-quadx"])  # the last with angular damping
@pytest.mark.parametrize("drag", [0.0, 0.3])
def test_generated_rk4_step_equals_the_reference_derivative_under_rk4(airframe_name, drag):
    # Guards the code generator: the hot path must be the readable equations, term for term.
    from sitl_plant.codegen import make_rk4_step
    from sitl_plant.equations import make_derivative, project, reference_rk4_step

    af = load_airframe(airframe_name)
    f = make_derivative(af, drag)
    step = make_rk4_step(af, drag)
    step_no_ext = make_rk4_step(af, drag, with_ext=False)
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        x = [*rng.normal(size=3), *rng.normal(size=3) * 3, *q, *rng.normal(size=3) * 2, *rng.uniform(-5, 590, 4)]
        w_sp = rng.uniform(0, 580, 4).tolist()
        ext = tuple(rng.normal(size=15).tolist())
        got = step(x, w_sp, ext, 1e-3)
        want = project(reference_rk4_step(f, x, w_sp, ext, 1e-3), af.omega_max_radps)
        assert np.allclose(got, want, rtol=1e-12, atol=1e-12)
        # the ext-free step (the plant's common case) is the full step with ext = 0, bit for bit
        zero = (0.0,) * 15
        assert step_no_ext(x, w_sp, None, 1e-3) == step(x, w_sp, zero, 1e-3)


@pytest.mark.parametrize("airframe_name", ["f450", "px4-sih-quadx"])
def test_the_multi_step_rk4_is_the_single_step_repeated_and_stops_at_the_ground(airframe_name):
    from sitl_plant.codegen import make_rk4_step, make_rk4_steps

    af = load_airframe(airframe_name)
    step, steps = make_rk4_step(af, 0.3, with_ext=False), make_rk4_steps(af, 0.3)
    rng = np.random.default_rng(2)
    for n in (1, 4, 7):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        x = [0.0, 0.0, -5.0, *rng.normal(size=3), *q, *rng.normal(size=3), *rng.uniform(0, 580, 4)]
        w_sp = rng.uniform(0, 580, 4).tolist()
        want = x
        for _ in range(n):
            want = step(want, w_sp, None, 1e-3)
        assert steps(x, w_sp, 1e-3, n) == (want, n)
    # falling at 10 m/s from 2.5 cm: the third step reaches z >= 0 and the call ends there
    x = [0.0, 0.0, -0.025, 0.0, 0.0, 10.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    got, done = steps(x, [0.0] * 4, 1e-3, 10)
    want = step(step(step(x, [0.0] * 4, None, 1e-3), [0.0] * 4, None, 1e-3), [0.0] * 4, None, 1e-3)
    assert done == 3 and got == want and got[2] >= 0.0


@pytest.mark.parametrize("initial", ["hover", "ground"])
def test_a_plant_advances_alike_in_whole_calls_and_one_physics_step_at_a_time(initial):
    """Plant.advance runs the whole steps of a plain plant (no ext, no gyro filter) in one generated call; the
    same commands one _physics_step at a time give the same state bit for bit, through landings and take-offs."""
    af = load_airframe("f450")
    cfg = PlantConfig(gyro_noise_std_radps=0.05, seed=4)
    fast, slow = Plant(af, cfg), Plant(af, cfg)
    slow._plain_steps = False
    for p in (fast, slow):
        p.reset_hover(0.5) if initial == "hover" else p.reset_ground()
    for k in range(400):
        c = 0.4 if k < 150 else 0.85 if k < 250 else 0.6  # fall, touch down, take off, fall again
        cmd = [c + 0.01 * math.sin(0.1 * k + i) for i in range(4)]
        duration = 4_000_000 if k % 7 else 2_500_000  # a remainder step now and then
        fast.advance(cmd, duration)
        slow.advance(cmd, duration)
        assert fast.state_vector() == slow.state_vector() and fast.t_ns == slow.t_ns
        assert fast.on_ground == slow.on_ground and fast.measure() == slow.measure()
    assert fast._plain_steps



def test_altitude_drift_moves_the_reported_altitude_only(f450):
    # an autopilot's baro-driven altitude estimate drifts (PX4 SITL's EKF2: ~1.1 m high after a 10 s flight);
    # the physics, the true state, the velocity and the other readings stay those of the plant without it
    plants = [Plant(f450, PlantConfig(altitude_drift_mps=d, process_noise_std=0.2, seed=3)) for d in (0.0, 0.1)]
    for plant in plants:
        plant.reset_hover(altitude_m=5.0)
    for k in range(1, 5001):
        cmd = plants[0].hover_command() * (1.02 if k < 2000 else 1.0)
        for plant in plants:
            plant.advance(cmd, MS)
        if k % 1000 == 0:
            exact, drifted = (p.measure() for p in plants)
            t_s = plants[0].t_ns / 1e9
            assert plants[0].state.position_ned_m == pytest.approx(plants[1].state.position_ned_m, abs=0.0)
            assert drifted.position_ned_m[2] == pytest.approx(exact.position_ned_m[2] - 0.1 * t_s, abs=1e-9)
            assert drifted.position_ned_m[:2] == exact.position_ned_m[:2]
            assert drifted.velocity_ned_mps == exact.velocity_ned_mps and drifted.p_radps == exact.p_radps
    with pytest.raises(ConfigError, match=r"altitude_drift_mps must be a number within \+-1 m/s"):
        PlantConfig(altitude_drift_mps=2.0)
