"""``evaluate --live``: the real-loop scenarios flown in real time over UDP: a fresh ``vtol-sitl`` (real time,
no lockstep) per run, the project's lossy proxy (``tools/lossy_proxy.py``) in between for the ``delay``
cells, and the runtime's own session (estimator, delay estimate, MPC or LQR exactly as ``vtol-companion run``
flies them) in the worker process.

Each run hovers ``LIVE_LEAD_S`` after control starts (TIMESYNC exchanges, the delay estimate settles), steps
the axis rate by the campaign's step for the scenario's hold, and returns; its metrics use the measured
rates the controller received (the only ones a real link has), its delay estimate the ``/ctrl/state`` records.
The ``mismatch`` scenario has no live form here (the SITL would need a modified airframe file per cell);
``noise`` runs the SITL with its sensor-noise options at the cell's standard deviations.
"""

from __future__ import annotations

import contextlib
import math
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from vtol_companion.errors import ConfigError, LinkError
from vtol_companion.evaluation.realloop import Cell, cell_of, rotor_limit_fraction
from vtol_companion.evaluation.results import RunResult
from vtol_companion.evaluation.scenarios import ANGLE_MARGIN_RAD, AXES, RunSpec

LIVE_LEAD_S = 2.0  # hover after control starts before the step
LIVE_TAIL_S = 0.3  # after the hold
LIVE_SCENARIOS = ("delay", "noise")
LIVE_PHYSICS_RATE_HZ = 1000.0  # the SITL's (its default)
_RATE_FIELDS = ("p_radps", "q_radps", "r_radps")


def _sitl_argv(cell: Cell, seed: int, noise: float, airframe: str) -> list[str]:
    argv = [sys.executable, "-m", "sitl_plant", "--listen", "udpin:127.0.0.1:0", "--initial", "hover"]
    argv += ["--airframe", airframe]  # the vehicle flown: --plant-airframe, else the controller's own file
    argv += ["--altitude", "20", "--seed", str(seed), "--quiet", "--noise", f"{noise:g}"]
    argv += ["--physics-rate", f"{LIVE_PHYSICS_RATE_HZ:g}"]
    if cell.gyro_std_radps:
        argv += ["--gyro-noise", ",".join(f"{x:g}" for x in cell.gyro_std_at(LIVE_PHYSICS_RATE_HZ))]
    if cell.gyro_lowpass_hz:
        argv += ["--gyro-lowpass", f"{cell.gyro_lowpass_hz:g}"]
    if cell.attitude_std_rad:
        argv += ["--attitude-noise", f"{cell.attitude_std_rad:g}"]
    if cell.attitude_drift_tau_s:
        argv += ["--attitude-drift-tau", f"{cell.attitude_drift_tau_s:g}"]
    return argv


def run_live(spec: RunSpec) -> RunResult:
    from vtol_companion.control.config import ControllerConfig
    from vtol_companion.runtime.config import load_config
    from vtol_companion.runtime.demo import lossy_proxy, sitl_subprocess
    from vtol_companion.runtime.session import open_session
    from vtol_companion.topics import TOPIC_STATE

    if spec.scenario not in LIVE_SCENARIOS:
        raise ConfigError(f"--live: scenario {spec.scenario!r} has no live form (live: {', '.join(LIVE_SCENARIOS)})")
    st = spec.settings
    cell = cell_of(spec.scenario, spec.cell)
    rate_name = f"{spec.axis}_rate"
    t_step = LIVE_LEAD_S
    ref = f"{rate_name}={st.step_radps}@{t_step},{rate_name}=0@{t_step + spec.hold_s}"
    base = load_config()
    ctrl_cfg = ControllerConfig.from_dict(st.controller_config or None)
    with tempfile.TemporaryDirectory(prefix="vtol-live-") as tmp, contextlib.ExitStack() as stack:
        flown = st.plant_airframe or st.airframe
        port, _ = stack.enter_context(sitl_subprocess(_sitl_argv(cell, spec.seed, st.noise, flown)))
        if cell.one_way_s or cell.jitter_s or cell.loss:
            port = stack.enter_context(lossy_proxy(port, spec.seed, cell.one_way_s, cell.jitter_s, cell.loss))
        cfg = replace(
            base,
            run=replace(base.run, airframe=st.airframe, controller=spec.controller, reference=ref,
                        duration_s=t_step + spec.hold_s + LIVE_TAIL_S),
            link=replace(base.link, connect=f"udpout:127.0.0.1:{port}"),
            handback=replace(base.handback, enabled=False),  # the SITL is thrown away after each run
            loop=replace(base.loop, rate_hz=st.rate_hz),
            recorder=replace(base.recorder, path=str(Path(tmp) / "live.mcap")),
        ).with_controller(ctrl_cfg)  # the campaign's table is the whole controller (the airframe's tuning is in it)
        session = open_session(cfg, on_event=lambda _m: None, keep_ticks=True)
        try:
            result = session.run()
        finally:
            session.close()
    ticks = [t for t in result.ticks if t.state is not None]
    if len(ticks) < 10:
        raise LinkError(f"live run {spec}: only {len(ticks)} controlled ticks")
    t0 = result.ticks[0].tick_ns
    t_s = np.array([(t.tick_ns - t0) / 1e9 for t in ticks])
    ai = AXES.index(spec.axis)
    rates = np.array([[getattr(t.state, f) for f in _RATE_FIELDS] for t in ticks])
    angles = np.array([[t.state.roll_rad, t.state.pitch_rad] for t in ticks])
    cmds = np.array([t.motor_cmd_norm for t in ticks])
    delays = []
    for t in ticks:
        rec = next((p for topic, p in t.records if topic == TOPIC_STATE), {})
        delays.append(rec.get("delay_s", math.nan))
    delays_a = np.array(delays, dtype=float)
    from vtol_companion.metrics import step_metrics

    half = 0.5 / st.rate_hz
    metrics = step_metrics(t_s, rates[:, ai], st.step_radps, t_step, t_end_s=t_step + spec.hold_s - half).to_dict()
    hold = (t_s >= t_step) & (t_s < t_step + spec.hold_s)
    pre = (t_s >= t_step - 0.5) & (t_s < t_step)
    max_angle = float(np.max(np.abs(angles)))
    held = delays_a[hold]
    hover = cmds[pre]
    # how the loop kept time: a loaded machine (the SITL, the proxy and the controller share its cores) shows
    # here before it shows in the response
    st_loop = result.stats
    loop_summary = st_loop.summary()  # its compute percentiles (wake to send), nan without ticks
    misses = st_loop.miss_fraction(empty=math.nan)
    return RunResult(
        spec=spec,
        metrics=metrics,
        max_angle_rad=max_angle,
        angle_violation=max_angle > math.radians(35.0) + ANGLE_MARGIN_RAD,
        command_out_of_range=False,
        fallbacks=int(sum(v for k, v in result.stats.modes.items() if k == "lqr")) if spec.controller == "mpc" else 0,
        clamped_ticks=0,
        osqp_ticks=0,
        solve_time_p50_s=math.nan,
        solve_time_p99_s=math.nan,
        tick_time_p50_s=loop_summary["compute_p50_us"] / 1e6,
        tick_time_p99_s=loop_summary["compute_p99_us"] / 1e6,
        t_s=(t_s - t_step + 0.1).astype(np.float32),  # aligned with the in-process runs (step at 0.1 s)
        rate=rates[:, ai].astype(np.float32),
        roll_rad=angles[:, 0].astype(np.float32),
        pitch_rad=angles[:, 1].astype(np.float32),
        delay_estimate_s=float(np.nanmedian(held)) if np.isfinite(held).any() else math.nan,
        round_trip_s=cell.round_trip_s,
        limit_fraction=rotor_limit_fraction(cmds[hold]),
        hover_cmd_std=float(np.mean(np.std(hover, axis=0))) if len(hover) > 1 else math.nan,
        hover_limit_fraction=rotor_limit_fraction(hover) if len(hover) else math.nan,
        deadline_miss_fraction=misses,
    )
