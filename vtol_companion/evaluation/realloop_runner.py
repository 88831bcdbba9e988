"""One run of a real-loop scenario (``delay``, ``noise``, ``mismatch``) in process: the supervisor (with its
estimator and delay estimate, exactly as it flies) against the SITL plant through :class:`SimLink`."""

from __future__ import annotations

import json
import math
import time

import numpy as np

from vtol_companion.evaluation.realloop import (
    NOISE_STEP_TIME_S,
    SimLink,
    cell_of,
    plant_airframe,
    rotor_limit_fraction,
)
from vtol_companion.evaluation.results import HOVER_ALTITUDE_M, RunResult, controllers_for
from vtol_companion.evaluation.scenarios import (
    AXES,
    COMMAND_MARGIN_FRAC,
    STEP_TIME_S,
    CampaignSettings,
    RunSpec,
)
from vtol_companion.metrics import step_metrics

# The link and the controller run this long in hover before t = 0 (not measured): live, control starts well
# before any step, and the round-trip estimate needs a few TIMESYNC exchanges (0.6 s at 5 Hz) to start from.
PRE_ROLL_S = 1.0


def step_time_s(scenario: str) -> float:
    return NOISE_STEP_TIME_S if scenario == "noise" else STEP_TIME_S


def run_realloop(spec: RunSpec) -> RunResult:
    from sitl_plant.ckernel import shared_kernel  # the plant's RK4 compiled where it builds: the same floats
    from sitl_plant.dynamics import Plant, PlantConfig
    from vtol_companion.airframe import load_airframe
    from vtol_companion.control.factory import build_rotor_estimator
    from vtol_companion.control.types import Reference, VehicleState

    st: CampaignSettings = spec.settings
    airframe, sup = controllers_for(
        st.airframe, st.rate_hz, json.dumps(st.controller_config, sort_keys=True), spec.controller, st.solver_time_limit
    )
    sup.reset(clear_counters=True)
    cell = cell_of(spec.scenario, spec.cell)
    est = build_rotor_estimator(airframe, st.rate_hz)
    flown = load_airframe(st.plant_airframe) if st.plant_airframe else airframe  # evaluate --plant-airframe
    plant = Plant(
        plant_airframe(flown, cell),
        PlantConfig(
            physics_rate_hz=st.physics_rate_hz,
            process_noise_std=st.noise,
            gyro_noise_std_radps=cell.gyro_std_at(st.physics_rate_hz),
            attitude_noise_std_rad=cell.attitude_std_rad,
            gyro_lowpass_hz=cell.gyro_lowpass_hz,
            attitude_drift_tau_s=cell.attitude_drift_tau_s,
            seed=spec.seed,
        ),
        shared_kernel,
    )
    plant.reset_hover(HOVER_ALTITUDE_M)
    link = SimLink(cell, np.random.default_rng([spec.seed, 7]), plant.hover_command())
    dt_ns = round(1e9 / st.rate_hz)
    dt_s = dt_ns * 1e-9
    phys_ns = plant.physics_step_ns
    subs = max(dt_ns // phys_ns, 1)
    t_step = step_time_s(spec.scenario)
    t_end = t_step + spec.hold_s
    n = round(t_end / dt_s) + 1
    k_step = round(t_step / dt_s)
    ai = AXES.index(spec.axis)
    u_max = airframe.omega_max_radps**2
    margin = COMMAND_MARGIN_FRAC * u_max
    t_s = np.arange(n) * dt_s
    rates, angles, cmds = np.empty((n, 3)), np.empty((n, 2)), np.empty((n, airframe.n_rotors))
    delays = np.full(n, np.nan)
    tick_times = np.empty(n)
    osqp_times: list[float] = []
    out_of_range = False
    hover = plant.hover_command()
    pre_roll = round(PRE_ROLL_S / dt_s)
    for k in range(-pre_roll, n):
        t_ns = (k + pre_roll) * dt_ns
        m = plant.measure()
        link.sample(t_ns, m)
        if k >= 0:
            truth = plant.state
            rates[k] = truth.omega_body_radps
            angles[k] = truth.euler_zyx_rad[:2]
        fresh = link.receive(t_ns)
        ref_rates = [0.0, 0.0, 0.0]
        if k >= k_step:
            ref_rates[ai] = st.step_radps
        ref = Reference(roll_rate_radps=ref_rates[0], pitch_rate_radps=ref_rates[1], yaw_rate_radps=ref_rates[2])
        s = link.newest
        t0 = time.perf_counter()
        if s is None:  # nothing arrived yet: hold hover, as the core's failsafe does
            c_norm, u_sent = hover, None
        else:
            rtt = link.clock.rtt_ns
            state = VehicleState(
                s.roll_rad, s.pitch_rad, s.yaw_rad, s.p_radps, s.q_radps, s.r_radps, est.omega_radps,
                age_s=(t_ns - link.newest_t_ns) / 1e9,
                command_latency_s=None if rtt is None else rtt / 2e9,
                fresh=fresh,
            )
            cmd = sup.update(state, ref)
            c_norm, u_sent = cmd.motor_cmd_norm, cmd.u_radps2
            u_asked = cmd.solve.u_radps2
            if k >= 0 and cmd.mode != "failsafe" and (np.min(u_asked) < -margin or np.max(u_asked) > u_max + margin):
                out_of_range = True
            if k >= 0 and cmd.mode == "mpc" and cmd.solve.iterations > 0:
                osqp_times.append(cmd.solve.solve_time_s)
            if k >= 0:
                delays[k] = sup.delay_ticks * dt_s
        if k >= 0:
            tick_times[k] = time.perf_counter() - t0
            cmds[k] = c_norm
        link.send(t_ns, c_norm)
        if u_sent is not None:
            est.update(u_sent)
        for j in range(subs):
            plant.advance(link.command_at(t_ns + j * phys_ns), phys_ns)
    y = rates[:, ai]
    metrics = step_metrics(t_s, y, st.step_radps, t_step, t_end_s=t_end).to_dict()
    hold = slice(k_step, n)
    pre = slice(round(STEP_TIME_S / dt_s), k_step)
    hover_cmds = cmds[pre]
    held = delays[hold]
    return RunResult.of_run(
        spec,
        metrics,
        attitude_max_rad=airframe.attitude_max_rad,
        t_s=t_s,
        rate=y,
        angles=angles,
        out_of_range=out_of_range,
        counters=sup.counters,
        osqp_times=osqp_times,
        tick_times=tick_times,
        delay_estimate_s=float(np.nanmedian(held)) if np.isfinite(held).any() else math.nan,
        round_trip_s=cell.round_trip_s,
        limit_fraction=rotor_limit_fraction(cmds[hold]),
        hover_cmd_std=float(np.mean(np.std(hover_cmds, axis=0))) if len(hover_cmds) > 1 else math.nan,
        hover_limit_fraction=rotor_limit_fraction(hover_cmds) if len(hover_cmds) else math.nan,
    )
