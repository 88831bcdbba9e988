"""What one evaluation run gives back, and the controllers each worker builds once (shared by the lockstep
runner and the real-loop runner)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from vtol_companion.evaluation.scenarios import ANGLE_MARGIN_RAD, RunSpec

HOVER_ALTITUDE_M = 100.0  # high enough that no run reaches the ground


@dataclass(frozen=True)
class RunResult:
    spec: RunSpec
    metrics: dict  # StepMetrics.to_dict() of the stepped rate
    max_angle_rad: float  # largest |roll| or |pitch| in the run
    angle_violation: bool
    command_out_of_range: bool  # the controller asked for a rotor command beyond the range (before the guard)
    fallbacks: int  # ticks whose MPC solve was rejected
    clamped_ticks: int
    osqp_ticks: int  # ticks that needed OSQP (the rest took the exact unconstrained shortcut)
    solve_time_p50_s: float  # OSQP-reported, over ticks that ran OSQP (nan if none)
    solve_time_p99_s: float
    tick_time_p50_s: float  # wall time of supervisor.update per tick (this process; live: the loop's wake to send)
    tick_time_p99_s: float
    t_s: np.ndarray  # sample times (float32)
    rate: np.ndarray  # stepped-axis body rate per tick
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    # the real-loop scenarios (evaluation/realloop.py); nan where not measured
    delay_estimate_s: float = math.nan  # the controller's round-trip estimate, median over the hold
    round_trip_s: float = math.nan  # the link's configured mean round trip
    limit_fraction: float = math.nan  # ticks of the hold with a rotor command at 0 or 1
    hover_cmd_std: float = math.nan  # motor-command std (fraction of the range) in the hover before the step
    hover_limit_fraction: float = math.nan
    # live runs: how the loop kept time (deadline misses and skipped ticks over all its ticks); nan in process
    deadline_miss_fraction: float = math.nan

    @property
    def violation(self) -> bool:
        return self.angle_violation or self.command_out_of_range

    @classmethod
    def of_run(
        cls,
        spec: RunSpec,
        metrics: dict,
        *,
        attitude_max_rad: float,
        t_s: np.ndarray,
        rate: np.ndarray,
        angles: np.ndarray,
        out_of_range: bool,
        counters: dict,
        osqp_times: list[float],
        tick_times: list[float],
        **real_loop: float,
    ) -> RunResult:
        """The result of one in-process run (lockstep or real loop) from what its loop collected."""
        max_angle = float(np.max(np.abs(angles)))
        ot = np.array(osqp_times)
        return cls(
            spec=spec,
            metrics=metrics,
            max_angle_rad=max_angle,
            angle_violation=max_angle > attitude_max_rad + ANGLE_MARGIN_RAD,
            command_out_of_range=out_of_range,
            fallbacks=int(sum(v for k, v in counters.items() if k.startswith("mpc:"))),
            clamped_ticks=int(counters.get("clamped", 0)),
            osqp_ticks=len(osqp_times),
            solve_time_p50_s=float(np.median(ot)) if ot.size else math.nan,
            solve_time_p99_s=float(np.percentile(ot, 99)) if ot.size else math.nan,
            tick_time_p50_s=float(np.median(tick_times)),
            tick_time_p99_s=float(np.percentile(tick_times, 99)),
            t_s=t_s.astype(np.float32),
            rate=rate.astype(np.float32),
            roll_rad=angles[:, 0].astype(np.float32),
            pitch_rad=angles[:, 1].astype(np.float32),
            **real_loop,
        )


@lru_cache(maxsize=8)
def controllers_for(airframe_name: str, rate_hz: float, config_json: str, controller: str, time_limit: bool):
    from vtol_companion.airframe import load_airframe
    from vtol_companion.control.config import ControllerConfig
    from vtol_companion.control.factory import build_controllers, build_rate_model

    airframe = load_airframe(airframe_name)
    config = ControllerConfig.from_dict(json.loads(config_json))
    model = build_rate_model(airframe, rate_hz, config)
    sup = build_controllers(airframe, rate_hz, config, primary=controller, model=model)
    if sup.mpc is not None and not time_limit:
        sup.mpc.set_time_limit(None)
    return airframe, sup


