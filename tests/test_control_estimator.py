"""The Kalman filter with the input disturbance, and the online delay estimate, against the nonlinear SITL plant
in process (real plant, real controllers; no mocks)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import replace

import numpy as np
import pytest

from sitl_plant.disturbance import Disturbance
from sitl_plant.dynamics import Plant, PlantConfig
from sitl_plant.rotation import quat_from_euler_zyx
from vtol_companion.airframe import load_airframe
from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.factory import build_controllers, build_rotor_estimator
from vtol_companion.control.types import Reference, VehicleState

pytestmark = pytest.mark.timeout(120)

RATE_HZ = 250.0
PERIOD_NS = 4_000_000
GYRO_STD = 0.05
TORQUE_NM = (0.02, -0.015, 0.01)


def _fly(primary="mpc", ticks=500, delays=lambda k: (0, 0), disturbances=(), gyro=0.0, attitude=0.0,
         ref=lambda k: Reference(), cfg=None, seed=3, timing=False, tilt_rad=0.0, hook=None):
    """Closed loop: measurements d_meas ticks old, commands d_cmd ticks late (``delays(k)``). Returns a dict of
    per-tick arrays: true rates, true rotor speeds, the estimator's view and the delay in use."""
    af = load_airframe("f450")
    sup = build_controllers(af, RATE_HZ, cfg or ControllerConfig(), primary=primary)
    rot = build_rotor_estimator(af, RATE_HZ)
    plant = Plant(af, PlantConfig(seed=seed, gyro_noise_std_radps=gyro, attitude_noise_std_rad=attitude,
                                  disturbances=tuple(disturbances)))
    plant.reset_hover(50.0)
    if tilt_rad:  # the same hover, rolled and pitched by tilt_rad
        plant.set_state(replace(plant.state, quat_wxyz=np.array(quat_from_euler_zyx(tilt_rad, tilt_rad, 0.0))))
    meas, cmds = deque(maxlen=20), deque(maxlen=20)
    out = {k: [] for k in ("rates", "rotors", "est", "delay", "dist", "true_delay")}
    for k in range(ticks):
        d_meas, d_cmd = delays(k)
        meas.append(plant.measure())
        s = plant.state  # the truth at the newest sample's instant (the filter's instant when d_meas = 0)
        m = meas[-1 - d_meas] if len(meas) > d_meas else meas[0]
        age = d_meas * PERIOD_NS / 1e9 if timing else None  # what TIMESYNC gives live: the sample's age
        state = VehicleState(m.roll_rad, m.pitch_rad, m.yaw_rad, m.p_radps, m.q_radps, m.r_radps, rot.omega_radps,
                             age_s=age)
        cmd = sup.update(state, ref(k))
        rot.update(cmd.u_radps2)
        cmds.append(cmd.motor_cmd_norm)
        plant.step(cmds[-1 - d_cmd] if len(cmds) > d_cmd else plant.hover_command(), PERIOD_NS)
        rec = sup.estimate_record()
        out["rates"].append(s.omega_body_radps)
        out["rotors"].append(s.rotor_omega_radps)
        out["est"].append(rec)
        out["delay"].append(sup.delay_ticks)
        out["true_delay"].append(d_meas + d_cmd)
        if hook is not None:
            hook(k, sup)
    return {k: (np.array(v) if k != "est" else v) for k, v in out.items()}, sup, af


def test_estimator_converges_on_the_nonlinear_plant():
    """Rates within the noise, rotor speeds within 2 %, the torque disturbance within 10 % after 0.5 s."""
    af = load_airframe("f450")
    dist = [Disturbance(f"torque_{ax}", v, 0) for ax, v in zip(("roll", "pitch", "yaw"), TORQUE_NM, strict=True)]
    res, _, _ = _fly(ticks=250, disturbances=dist, gyro=GYRO_STD, attitude=0.002)
    est = res["est"]
    after = range(125, 250)  # 0.5 s on
    true_rates = np.array([res["rates"][k] for k in after])
    est_rates = np.array([est[k]["rates_est_radps"] for k in after])
    rate_err = np.sqrt(np.mean((est_rates - true_rates) ** 2, axis=0))
    assert (rate_err < GYRO_STD).all(), rate_err  # filtered: below the measurement's own noise
    rot_true = np.array([res["rotors"][k] for k in after])
    rot_est = np.array([est[k]["rotor_omega_est_radps"] for k in after])
    assert np.max(np.abs(rot_est - rot_true) / rot_true) < 0.02
    expected = np.array(TORQUE_NM) / np.diag(af.inertia)  # the angular acceleration the torque causes
    d = np.mean([est[k]["disturbance_radps2"] for k in after], axis=0)  # (its noise averaged over 0.5 s)
    np.testing.assert_allclose(d, expected, rtol=0.10)


@pytest.mark.parametrize("primary", ["mpc", "lqr"])
def test_a_tilted_yaw_rate_hold_keeps_roll_and_pitch_still(primary):
    """Tilted 14 deg in roll and pitch and turning at 0.5 rad/s, the Euler angles move with r (phi' = cos(phi)
    tan(theta) r, theta' = -sin(phi) r) while the gyros read p = q = 0: the filter must not take that for roll
    and pitch motion (with the hover kinematics alone it did, and the controller flew 0.3 rad/s of it)."""
    res, _, _ = _fly(primary=primary, ticks=250, tilt_rad=0.25,
                     ref=lambda k: Reference(yaw_rate_radps=0.5 if k >= 25 else 0.0))
    rates = res["rates"]
    assert abs(np.mean(rates[150:, 2]) - 0.5) < 0.05  # the yaw hold itself
    assert np.max(np.abs(rates[:, :2])) < 0.02, np.max(np.abs(rates[:, :2]), axis=0)


def test_the_kinematics_input_is_bounded_near_90_degrees_of_pitch():
    """A flip or a bad sample at theta ~ 90 deg must not feed tan(theta) ~ 1000 into the filter."""
    from vtol_companion.control.estimator import KINEMATICS_MAX_PITCH_RAD, EstimatorModel
    from vtol_companion.control.factory import build_rate_model

    af = load_airframe("f450")
    em = EstimatorModel(build_rate_model(af, RATE_HZ, ControllerConfig()), ControllerConfig())

    def y(theta):
        return em.measurement(VehicleState(0.3, theta, 0.0, 0.0, 1.0, 1.0, ()))

    assert em.kinematics(y(math.radians(89.9))) == em.kinematics(y(KINEMATICS_MAX_PITCH_RAD))
    assert all(math.isfinite(v) for v in em.kinematics(y(math.radians(89.9))))
    assert em.kinematics(y(0.2)) != em.kinematics(y(0.3))  # below the bound it is the kinematics themselves


def test_the_yaw_disturbance_can_walk_faster_than_roll_and_pitch():
    from vtol_companion.control.estimator import EstimatorModel
    from vtol_companion.control.factory import build_rate_model

    cfg = ControllerConfig(disturbance_process_std_radps2=0.01, yaw_disturbance_scale=3.0)
    em = EstimatorModel(build_rate_model(load_airframe("f450"), RATE_HZ, cfg), cfg)
    n = em.n
    np.testing.assert_allclose(np.diag(em.Qn)[n:], [0.01**2, 0.01**2, 0.03**2])
    # and the filter's steady-state gain on the yaw disturbance grows with it (it learns a yaw offset faster)
    em1 = EstimatorModel(em.model, ControllerConfig(disturbance_process_std_radps2=0.01, yaw_disturbance_scale=1.0))
    yaw_row = em.nz - 1
    assert np.linalg.norm(em.L[yaw_row]) > 2.0 * np.linalg.norm(em1.L[yaw_row])
    np.testing.assert_allclose(em.L[n], em1.L[n], rtol=1e-6, atol=1e-12)  # roll's untouched


@pytest.mark.parametrize("primary", ["mpc", "lqr"])
def test_offset_free_tracking_under_a_constant_torque(primary):
    """A constant torque offset and a 0.5 rad/s roll-rate step: steady-state error within 1 % of the step (the
    estimator off, the same loop keeps an offset: the test can fail)."""
    dist = [Disturbance(f"torque_{ax}", v, 0) for ax, v in zip(("roll", "pitch", "yaw"), TORQUE_NM, strict=True)]

    def ref(k):
        return Reference(roll_rate_radps=0.5 if k >= 100 else 0.0)

    res, _, _ = _fly(primary, ticks=300, disturbances=dist, ref=ref)
    tail = res["rates"][250:]
    err = np.abs(np.mean(tail, axis=0) - np.array([0.5, 0.0, 0.0]))
    assert (err < 0.005).all(), err
    raw, _, _ = _fly(primary, ticks=300, disturbances=dist, ref=ref,
                     cfg=ControllerConfig(estimator=False, delay_ticks=0))
    raw_err = np.abs(np.mean(raw["rates"][250:], axis=0) - np.array([0.5, 0.0, 0.0]))
    assert raw_err.max() > 0.005, raw_err  # without it the offset is real


@pytest.mark.parametrize("timing", [True, False])
def test_delay_estimate_follows_a_scripted_delay_sequence(timing):
    """Round trip 1 -> 3 -> 5 -> 2 ticks (measurement and command parts changing) under a rate-step sequence
    and gyro noise. With the sample's age given (as TIMESYNC gives it live) and the command latency identified
    from the response: within one tick of the truth from 1 s after each change. With no timing at all (the
    whole round trip identified): within one tick in the last 0.4 s of each 2 s segment."""
    schedule = [(0, (0, 1)), (500, (2, 1)), (1000, (3, 2)), (1500, (1, 1))]

    def delays(k):
        return [d for start, d in schedule if k >= start][-1]

    def ref(k):
        phase = (k // 60) % 4
        return Reference(roll_rate_radps=(0.3, 0.0, -0.3, 0.0)[phase], pitch_rate_radps=(0.0, 0.2, 0.0, -0.2)[phase])

    res, _, _ = _fly(ticks=2000, delays=delays, ref=ref, gyro=0.02, timing=timing)
    settle = 250 if timing else 400
    for start, (dm, dc) in schedule:
        window = res["delay"][start + settle : start + 500]  # from 1 (1.6) s after the change to the next one
        assert np.all(np.abs(window - (dm + dc)) <= 1.0), (start, dm + dc, window.min(), window.max())


def test_a_non_finite_sample_restarts_the_delay_bank_instead_of_pinning_its_latency():
    """A NaN that reaches the bank directly (the supervisor fails safe on one before its estimate) would stay in
    every later score and pin the latency to one candidate for good; the bank starts its candidates again from
    the next finite sample and keeps its latency, so the estimate is back on the truth (3 ticks) after it."""
    seen = {}

    def hook(k, sup):
        if k == 700:
            seen["before"], seen["in_use"] = sup.delay.latency_ticks, sup.delay.in_use
            p = sup.estimator.em.p
            # past the warm-up, so the bank decides on the non-finite scores; the age jumps by 4 periods meanwhile
            for _ in range(40):
                sup.delay.update(np.full(p, np.nan), sup.estimator.history, 5.0, None, True)
            seen["after"] = sup.delay.latency_ticks
            seen["samples"] = sup.delay.fresh_samples
            # the round trip in use kept its bounded rate through the restart's new warm-up (no jump)
            seen["moved"] = sup.delay.in_use - seen["in_use"]
            seen["bound"] = 40 * sup.delay._slew + 1e-9

    def ref(k):
        return Reference(roll_rate_radps=(0.3, 0.0, -0.3, 0.0)[(k // 60) % 4])

    res, sup, _ = _fly(ticks=1400, delays=lambda k: (1, 2), ref=ref, gyro=0.02, timing=True, hook=hook)
    assert abs(seen["before"] - 2.0) <= 1.0, seen  # the command part, identified before the NaNs
    assert seen["after"] == seen["before"] and seen["samples"] < 40, seen  # kept; the candidates restarted
    assert 0.0 < seen["moved"] <= seen["bound"], seen
    assert np.all(np.isfinite(sup.delay.score)) and sup.delay.fresh_samples > 600
    window = res["delay"][-300:]
    assert np.all(np.abs(window - 3.0) <= 1.0), (window.min(), window.max())


def test_the_delay_bank_is_the_kalman_filter_of_each_candidate_written_out():
    """The bank's stacked products (control/delay.py) against the equations of every candidate's filter, one by
    one: Z+ = Phi z + B_new u_new + B_old u_old, e = y - C Z+, z = Z+ + L e, score = lam score + (1 - lam)
    e' S^-1 e; predict-only ticks carry the score. The products sum in another order, so the two agree to
    rounding (measured ~3e-15 relative over this sequence), not bit for bit; the chosen latency is the same."""
    from vtol_companion.control.delay import DelayEstimator

    af = load_airframe("f450")
    sup = build_controllers(af, RATE_HZ, ControllerConfig(), primary="mpc")
    em = sup.estimator.em
    bank = DelayEstimator(em, 12, 0.5)
    k, m = bank.k, em.m
    hist = np.zeros((15, m))  # the main filter's history: row j - 1 = command sent j ticks ago
    z_ref = np.zeros((k, em.nz))
    s_ref = np.ones(k)
    rng = np.random.default_rng(7)
    started = False
    for t in range(600):
        hist[1:] = hist[:-1]
        hist[0] = 0.3 * np.sin(t / 40 + np.arange(m)) + 0.05 * rng.standard_normal(m)
        y = 0.2 * rng.standard_normal(em.p)
        fresh = t % 7 != 3
        age = 1.5 + 1.2 * math.sin(t / 90)
        bank.update(y, hist, age, 2.0, fresh)
        if not started:
            if fresh:
                z_ref[:] = 0.0
                z_ref[:, em._meas_idx] = y
                started = True
            continue
        whole, j = em.quantise(bank.age_ticks)
        Bo, Bn = em.split(j)
        for i in range(k):
            r = min(whole + i, hist.shape[0] - 2)  # the oldest pair the history holds beyond its end
            zp = em.Phi @ z_ref[i] + Bn @ hist[r] + Bo @ hist[r + 1]
            if fresh:
                e = y - em.C @ zp
                zp = zp + em.L @ e
                s_ref[i] = bank.lam * s_ref[i] + (1.0 - bank.lam) * float(e @ em.S_inv @ e)
            z_ref[i] = zp
        assert np.allclose(bank.Z, z_ref, rtol=1e-12, atol=1e-12), t
        assert np.allclose(bank.score, s_ref, rtol=1e-12, atol=0.0), t
    assert bank.fresh_samples > 500 and np.ptp(s_ref) > 0.0  # the sequence exercised the scores


def test_the_filter_step_is_the_kalman_filter_written_out():
    """RateEstimator.step (one stacked product per tick, control/estimator.py) against the filter's equations
    one by one: the prediction with the two commands of the period and the kinematics input, the innovation,
    its energy and the adaptive gain's blend, the correction, then the prediction over the round trip in the
    controllers' view. Delays over several whole periods and sixteenths, predict-only ticks, and jumps in the
    measurement that move the filter to its fast gain. Summed in another order: equal to rounding (~1e-15)."""
    from vtol_companion.control.estimator import ADAPT_FLOOR, ADAPT_SPAN, ADAPT_START, RateEstimator

    af = load_airframe("f450")
    sup = build_controllers(af, RATE_HZ, ControllerConfig(), primary="mpc")
    em = sup.estimator.em
    est = RateEstimator(em, 12)
    n, m = em.n, em.m
    z = np.zeros(em.nz)
    hist = np.zeros((15, m))
    energy = baseline = float(em.p)
    samples = 0
    fast_seen = 0
    rng = np.random.default_rng(11)
    for t in range(800):
        y = 0.05 * rng.standard_normal(em.p) + (0.8 if (t // 100) % 2 else 0.0)  # a jump every 100 ticks
        fresh = t % 9 != 4
        delay = 6.0 + 5.9 * math.sin(t / 37)
        x_s, off = est.step(y, delay, fresh)
        if t == 0:
            z[:] = 0.0
            z[em._meas_idx] = y
        else:
            whole, j = em.quantise(min(delay, 12))
            Bo, Bn = em.split(j)
            pred = em.Phi @ z + Bn @ hist[whole] + Bo @ hist[whole + 1]
            d_phi, d_theta = em.kinematics(y)
            pred[em.angle_idx[0]] += d_phi
            pred[em.angle_idx[1]] += d_theta
            if fresh:
                e = y - em.C @ pred
                en = float(e @ em.S_inv @ e)
                samples += 1
                energy += max(1.0 / samples, 1.0 - em.adapt_lam) * (en - energy)
                baseline += max(1.0 / samples, 1.0 - em.base_lam) * (en - baseline)
                f = min(max((energy / max(baseline, ADAPT_FLOOR * em.p) - ADAPT_START) / ADAPT_SPAN, 0.0), 1.0)
                fast_seen += f > 0.0
                pred = pred + ((1.0 - f) * em.L + f * em.L_fast) @ e
                assert est.fast == pytest.approx(f, rel=1e-9, abs=1e-12), t
            z = pred
        whole, j = em.quantise(min(delay, 12))
        F, G = em.prediction(whole, j)
        zp = F @ z + G @ hist[: whole + 1].reshape(-1)
        assert np.allclose(est.z, z, rtol=0.0, atol=1e-12 * max(1.0, np.max(np.abs(z)))), t
        assert np.allclose(x_s, zp[:n] + em.T @ zp[n:], rtol=0.0, atol=1e-12 * max(1.0, np.max(np.abs(zp)))), t
        assert np.allclose(off, em.M @ zp[n:], rtol=0.0, atol=1e-12 * max(1.0, np.max(np.abs(zp)))), t
        u = 0.3 * rng.standard_normal(m)
        est.record(u)
        hist[1:] = hist[:-1]
        hist[0] = u
    assert fast_seen > 20  # the jumps drove the fast gain
