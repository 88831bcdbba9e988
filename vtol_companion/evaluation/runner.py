"""One closed-loop run: the supervisor against the in-process SITL plant, in lockstep (one control period
per tick). Workers call :func:`run_batch`; controllers are built once per process and reset between runs."""

from __future__ import annotations

import json
import time
from functools import lru_cache

import numpy as np

from vtol_companion.evaluation.results import HOVER_ALTITUDE_M, RunResult, controllers_for
from vtol_companion.evaluation.scenarios import (
    AXES,
    COMMAND_MARGIN_FRAC,
    STEP_TIME_S,
    CampaignSettings,
    RunSpec,
)
from vtol_companion.metrics import step_metrics

__all__ = ["HOVER_ALTITUDE_M", "RunResult", "controllers_for", "run_batch", "run_one"]


@lru_cache(maxsize=8)
def _plant_airframe(name: str):
    from vtol_companion.airframe import load_airframe

    return load_airframe(name)


def run_one(spec: RunSpec) -> RunResult:
    if spec.settings.live:
        from vtol_companion.evaluation.live import run_live

        return run_live(spec)
    if spec.cell:
        from vtol_companion.evaluation.realloop_runner import run_realloop

        return run_realloop(spec)
    from sitl_plant.ckernel import shared_kernel  # the plant's RK4 compiled where it builds: the same floats
    from sitl_plant.dynamics import Plant, PlantConfig
    from vtol_companion.control.factory import build_rotor_estimator
    from vtol_companion.control.types import Reference, VehicleState

    st: CampaignSettings = spec.settings
    airframe, sup = controllers_for(
        st.airframe, st.rate_hz, json.dumps(st.controller_config, sort_keys=True), spec.controller, st.solver_time_limit
    )
    sup.reset(clear_counters=True)
    est = build_rotor_estimator(airframe, st.rate_hz)
    truth = _plant_airframe(st.plant_airframe) if st.plant_airframe else airframe
    config = PlantConfig(physics_rate_hz=st.physics_rate_hz, process_noise_std=st.noise, seed=spec.seed)
    plant = Plant(truth, config, shared_kernel)
    plant.reset_hover(HOVER_ALTITUDE_M)
    dt_ns = round(1e9 / st.rate_hz)
    dt_s = dt_ns * 1e-9
    t_end = STEP_TIME_S + spec.hold_s
    n = round(t_end / dt_s) + 1  # samples t = 0 .. t_end inclusive
    k_step = round(STEP_TIME_S / dt_s)
    ai = AXES.index(spec.axis)
    u_max = airframe.omega_max_radps**2
    margin = COMMAND_MARGIN_FRAC * u_max
    t_s = np.arange(n) * dt_s
    rates = np.empty((n, 3))
    angles = np.empty((n, 2))
    out_of_range = False
    osqp_times: list[float] = []
    tick_times = np.empty(n)
    for k in range(n):
        m = plant.measure()
        rates[k] = (m.p_radps, m.q_radps, m.r_radps)
        angles[k] = (m.roll_rad, m.pitch_rad)
        state = VehicleState(m.roll_rad, m.pitch_rad, m.yaw_rad, m.p_radps, m.q_radps, m.r_radps, est.omega_radps)
        ref_rates = [0.0, 0.0, 0.0]
        if k >= k_step:
            ref_rates[ai] = st.step_radps
        ref = Reference(roll_rate_radps=ref_rates[0], pitch_rate_radps=ref_rates[1], yaw_rate_radps=ref_rates[2])
        t0 = time.perf_counter()
        cmd = sup.update(state, ref)
        tick_times[k] = time.perf_counter() - t0
        u_asked = cmd.solve.u_radps2
        if cmd.mode != "failsafe" and (np.min(u_asked) < -margin or np.max(u_asked) > u_max + margin):
            out_of_range = True
        if cmd.mode == "mpc" and cmd.solve.iterations > 0:
            osqp_times.append(cmd.solve.solve_time_s)
        est.update(cmd.u_radps2)
        plant.advance(cmd.motor_cmd_norm, dt_ns)  # step() without the unused state snapshot
    y = rates[:, ai]
    metrics = step_metrics(t_s, y, st.step_radps, STEP_TIME_S, t_end_s=t_end).to_dict()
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
    )


def run_batch(specs: list[RunSpec]) -> list[RunResult]:
    """A chunk of runs in one worker (amortises task overhead; controllers are cached per process)."""
    return [run_one(s) for s in specs]
