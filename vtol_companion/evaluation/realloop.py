"""The real loop in process: a delayed, jittery link, PX4-like sensor noise and a plant that is not the model.

Scenarios (``SCENARIOS`` in ``scenarios.py``): ``delay`` (round trip 0, 4, 8, 12 ms split evenly between the
directions, each datagram's one-way delay within +-1 ms of that; and ``lossy``: 10 % loss and 5 +- 5 ms each
way), ``noise`` (PX4 SITL's ATTITUDE gyro and attitude noise in hover, ``PX4_GYRO_STD_RADPS``,
``PX4_ATTITUDE_STD_RAD``, with 0.5 s of hover before the step; ``px4-lpf`` through PX4's gyro low-pass;
``px4-sih`` PX4 SIH's per-axis gyro noise and command timing) and ``mismatch`` (the plant's inertia +-20 %,
thrust coefficient +-15 % or rotor time constant +-30 % against the controller's nominal file).

The link is simulated at the plant's physics step (1 ms): each tick's ATTITUDE sample arrives after its
downlink delay (the controller uses the newest that has arrived, and knows its age, as TIMESYNC gives it
live); each command reaches the motors after its uplink delay (the newest to arrive is applied, as the SITL
does); TIMESYNC exchanges at 5 Hz feed the runtime's :class:`VehicleClock`. All draws come from the run's
seed, so a run is reproducible.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from vtol_companion.runtime.vehicle_clock import VehicleClock

PX4_GYRO_STD_RADPS = 0.07  # PX4 SITL (SIH) ATTITUDE rates in hover: 0.05-0.1 rad/s measured
PX4_ATTITUDE_STD_RAD = 0.003
PX4_GYRO_CUTOFF_HZ = 40.0  # PX4's IMU_GYRO_CUTOFF default (read from PX4 SITL)
PX4_LPF_GYRO_STD_RADPS = 0.2  # white, before that low-pass (at the 1 kHz physics rate)
# PX4 SIH's own gyro as this build makes it, per 250 Hz SIH step (p, q, r): HIGHRES_IMU against SIH's truth in a
# hover under the MPC gave 0.10 / 0.05 / 0.02 rad/s, i.e. SIH's armed sensor noise 0.14 / 0.07 / 0.03
PX4_SIH_GYRO_STD_RADPS = (0.14, 0.07, 0.03)
PX4_SIH_GYRO_RATE_HZ = 250.0
# PX4 SITL's ATTITUDE angles against SIH's truth in a hover: an error of 1.2 / 0.65 deg (roll / pitch) correlated
# 0.8 / 0.9 over 1 s, 0.47 / 0.75 over 2 s: EKF2 integrating SIH's gyro, corrected over seconds. Driven by the
# cell's gyro noise alone, 3 s gives roll's 2 s correlation and about half the error (0.6 / 0.3 deg)
PX4_SIH_ATTITUDE_DRIFT_TAU_S = 3.0
# where a command lands among SIH's 250 Hz steps varies by about a step: modelled as 3 +- 2 ms each way
PX4_SIH_ONE_WAY_S, PX4_SIH_JITTER_S = 3e-3, 2e-3
NOISE_STEP_TIME_S = 0.6  # the noise scenario hovers 0.5 s (after 0.1 s of start) before its step
TIMESYNC_EVERY_S = 0.2


@dataclass(frozen=True)
class Cell:
    """One condition of a real-loop scenario."""

    name: str
    one_way_s: float = 0.0  # mean one-way delay, each direction
    jitter_s: float = 0.0  # uniform +- on each datagram's one-way delay
    loss: float = 0.0  # per datagram, each direction
    gyro_std_radps: float | tuple[float, float, float] = 0.0  # one for all axes, or p, q, r
    # > 0: gyro_std_radps is per sample of a sensor at this rate, scaled to the physics rate so that the
    # noise's spectral density (what a rate loop sees) is the sensor's; 0: per physics step
    gyro_rate_hz: float = 0.0
    attitude_std_rad: float = 0.0
    gyro_lowpass_hz: float = 0.0  # the plant's gyro low-pass (PX4's IMU_GYRO_CUTOFF): coloured noise, ~5 ms lag
    attitude_drift_tau_s: float = 0.0  # > 0: the angles integrate the gyro's noise (EKF2's estimate; sitl_plant)
    inertia_scale: float = 1.0
    k_thrust_scale: float = 1.0
    tau_scale: float = 1.0

    @property
    def round_trip_s(self) -> float:
        return 2.0 * self.one_way_s

    def gyro_std_at(self, physics_rate_hz: float) -> tuple[float, float, float]:
        """The plant's gyro noise std per physics step, p, q, r."""
        g = self.gyro_std_radps
        k = math.sqrt(physics_rate_hz / self.gyro_rate_hz) if self.gyro_rate_hz else 1.0
        return tuple(k * x for x in (g if isinstance(g, tuple) else (g, g, g)))


CELLS: dict[str, tuple[Cell, ...]] = {
    "delay": (
        *(Cell(f"rt{ms}ms", one_way_s=ms / 2e3, jitter_s=1e-3) for ms in (0, 4, 8, 12)),
        Cell("lossy", one_way_s=5e-3, jitter_s=5e-3, loss=0.1),
    ),
    "noise": (
        Cell("px4", gyro_std_radps=PX4_GYRO_STD_RADPS, attitude_std_rad=PX4_ATTITUDE_STD_RAD),
        # PX4's own sensor path: white gyro noise through its 40 Hz low-pass, 0.059 rad/s after it with a lag-1
        # (4 ms) correlation of 0.70 and ~5.6 ms of lag (PX4 SITL's ATTITUDE against SIH's truth: 0.04-0.08
        # rad/s, 0.66, 4 ms)
        Cell("px4-lpf", gyro_std_radps=PX4_LPF_GYRO_STD_RADPS, attitude_std_rad=PX4_ATTITUDE_STD_RAD,
             gyro_lowpass_hz=PX4_GYRO_CUTOFF_HZ),
        # PX4 SITL with SIH as built here: its per-axis gyro noise through the 40 Hz low-pass (ATTITUDE against
        # the truth: 0.082 / 0.041 / 0.017 in process, 0.082 / 0.041 / 0.017 on PX4) and its command timing
        Cell("px4-sih", gyro_std_radps=PX4_SIH_GYRO_STD_RADPS, gyro_rate_hz=PX4_SIH_GYRO_RATE_HZ,
             attitude_std_rad=PX4_ATTITUDE_STD_RAD, gyro_lowpass_hz=PX4_GYRO_CUTOFF_HZ,
             attitude_drift_tau_s=PX4_SIH_ATTITUDE_DRIFT_TAU_S, one_way_s=PX4_SIH_ONE_WAY_S, jitter_s=PX4_SIH_JITTER_S),
    ),
    "mismatch": (
        Cell("nominal"),
        Cell("inertia+20%", inertia_scale=1.2),
        Cell("inertia-20%", inertia_scale=0.8),
        Cell("k_T+15%", k_thrust_scale=1.15),
        Cell("k_T-15%", k_thrust_scale=0.85),
        Cell("tau+30%", tau_scale=1.3),
        Cell("tau-30%", tau_scale=0.7),
    ),
}


def cell_of(scenario: str, name: str) -> Cell:
    for c in CELLS[scenario]:
        if c.name == name:
            return c
    raise KeyError(f"{scenario}: no cell {name!r}")


def plant_airframe(airframe, cell: Cell):
    """The plant's airframe for a mismatch cell (the controller keeps the nominal one)."""
    if (cell.inertia_scale, cell.k_thrust_scale, cell.tau_scale) == (1.0, 1.0, 1.0):
        return airframe
    inertia = tuple(tuple(v * cell.inertia_scale for v in row) for row in airframe.inertia_kgm2)
    return dataclasses.replace(
        airframe,
        inertia_kgm2=inertia,
        k_thrust_N_per_radps2=airframe.k_thrust_N_per_radps2 * cell.k_thrust_scale,
        rotor_time_constant_s=airframe.rotor_time_constant_s * cell.tau_scale,
    )


class SimLink:
    """Both directions of the link between the controller's ticks and the plant's physics steps."""

    def __init__(self, cell: Cell, rng: np.random.Generator, hover_cmd: np.ndarray):
        self.cell = cell
        self.rng = rng
        self._down: list[tuple[int, int, object]] = []  # (arrival ns, sample ns, measurement)
        self._up: list[tuple[int, int, np.ndarray]] = []  # (arrival ns, send ns, command)
        self.newest = None  # the newest sample arrived so far (by sample time)
        self.newest_t_ns = -1
        self.applied = hover_cmd.copy()
        self._applied_send_ns = -1
        self.clock = VehicleClock()
        self._next_ts_ns = 0

    def _one_way_ns(self) -> int | None:
        c = self.cell
        if c.loss and self.rng.random() < c.loss:
            return None
        d = c.one_way_s + (self.rng.uniform(-c.jitter_s, c.jitter_s) if c.jitter_s else 0.0)
        return round(max(d, 0.0) * 1e9)

    def sample(self, t_ns: int, measurement) -> None:
        """The vehicle sends an ATTITUDE (and, every 0.2 s, answers a TIMESYNC sent now)."""
        d = self._one_way_ns()
        if d is not None:
            self._down.append((t_ns + d, t_ns, measurement))
        if t_ns >= self._next_ts_ns:
            self._next_ts_ns = t_ns + round(TIMESYNC_EVERY_S * 1e9)
            up, down = self._one_way_ns(), self._one_way_ns()
            if up is not None and down is not None:
                self.clock.observe(t_ns + up, t_ns, t_ns + up + down)  # vehicle clock = plant clock here

    def receive(self, now_ns: int) -> bool:
        """Deliver what has arrived by ``now_ns``; True if a newer sample came."""
        fresh = False
        keep = []
        for item in self._down:
            if item[0] <= now_ns:
                if item[1] > self.newest_t_ns:
                    self.newest_t_ns, self.newest, fresh = item[1], item[2], True
            else:
                keep.append(item)
        self._down = keep
        return fresh

    def send(self, now_ns: int, cmd: np.ndarray) -> None:
        d = self._one_way_ns()
        if d is not None:
            self._up.append((now_ns + d, now_ns, np.array(cmd, dtype=float)))

    def command_at(self, now_ns: int) -> np.ndarray:
        """The command the motors hold at ``now_ns``: the last to arrive (UDP order: by arrival)."""
        keep = []
        arrived = sorted((a, s, c) for a, s, c in self._up if a <= now_ns)
        for a, s, c in self._up:
            if a > now_ns:
                keep.append((a, s, c))
        for _, _, c in arrived:
            self.applied = c
        self._up = keep
        return self.applied


def rotor_limit_fraction(cmds: np.ndarray, tol: float = 1e-6) -> float:
    """Fraction of ticks with any rotor command at 0 or 1."""
    if cmds.size == 0:
        return math.nan
    return float(np.mean(np.any((cmds <= tol) | (cmds >= 1.0 - tol), axis=1)))
