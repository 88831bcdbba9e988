"""What one evaluation run is: scenario, axis, controller, seed and the fixed settings of the campaign."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

AXES = ("roll", "pitch", "yaw")
CONTROLLERS = ("mpc", "lqr")
STEP_TIME_S = 0.1  # the paper's step instant
# name -> how long the step is held (s). table1: the paper's Table 1 / Figure 4 step; constraint: held long
# enough that a 0.5 rad/s roll or pitch rate would pass the 35 deg limit (0.5 rad/s x 2 s = 57 deg).
# delay / noise / mismatch: the real loop (evaluation/realloop.py: a delayed jittery link, PX4-like sensor noise,
# a plant that is not the model), each with its cells, the table1 step.
SCENARIOS = {"table1": 0.5, "constraint": 2.0, "delay": 0.5, "noise": 0.5, "mismatch": 0.5}
DEFAULT_SCENARIOS = ("table1", "constraint")  # what `evaluate` runs unless --scenarios names others
PAPER_TABLE1_S = {
    "lqr": {"roll": 0.10, "pitch": 0.22, "yaw": 0.11},
    "mpc": {"roll": 0.09, "pitch": 0.20, "yaw": 0.05},
}
# Allowance on the attitude limit for what process noise alone explains (measured in docs/evaluation.md:
# the noise-only attitude spread over a 2.1 s run at noise 0.2 is at most 0.03 deg), plus the ADMM tolerance.
ANGLE_MARGIN_RAD = math.radians(0.1)
# A rotor command counts as out of range beyond this fraction of omega_max^2 past either end (ADMM
# tolerance is 1e-3 of the range; LQR saturation asks for far more).
COMMAND_MARGIN_FRAC = 0.005


@dataclass(frozen=True)
class CampaignSettings:
    """Everything shared by the runs of one campaign (picklable, sent to workers)."""

    airframe: str = "f450"
    plant_airframe: str = ""  # the vehicle flown, when it is not the controller's file (e.g. an identified one)
    rate_hz: float = 250.0
    physics_rate_hz: float = 1000.0
    noise: float = 0.2
    step_radps: float = 0.5
    controller_config: dict[str, Any] = field(default_factory=dict)
    solver_time_limit: bool = False  # True: apply the deployed wall-clock limit (results then vary with load)
    live: bool = False  # real-time runs over UDP against vtol-sitl (evaluation/live.py) instead of in process


@dataclass(frozen=True)
class RunSpec:
    controller: str
    axis: str
    scenario: str
    run_index: int
    seed: int
    settings: CampaignSettings
    cell: str = ""  # the condition within a real-loop scenario (evaluation/realloop.py), "" for table1/constraint

    @property
    def hold_s(self) -> float:
        return SCENARIOS[self.scenario]


def run_seed(base_seed: int, scenario: str, axis: str, run_index: int, cell_index: int = 0) -> int:
    """Plant seed of a run. The MPC and the LQR get the same seed: they see the same noise sequence."""
    s = list(SCENARIOS).index(scenario)
    a = AXES.index(axis)
    return base_seed * 1_000_003 + (s * len(AXES) + a) * 100_000 + cell_index * 10_000 + run_index
