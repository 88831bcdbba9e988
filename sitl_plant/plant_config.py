"""The plant's options (:class:`PlantConfig`): physics rate, process and sensor noise, the sensors' filtering,
disturbances and drag, validated once. ``sitl_plant.dynamics`` re-exports it."""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl_plant.disturbance import Disturbance, parse_disturbances
from vtol_companion.errors import ConfigError


@dataclass(frozen=True)
class PlantConfig:
    """Plant options. Noise standard deviations are per physics step (process) or per sample (sensor).

    - ``process_noise_std``: i.i.d. N(0, std^2) added to the three body angular accelerations (rad/s^2) and
      the three NED linear accelerations (m/s^2), drawn once per physics step and held over it.
    - ``gyro_noise_std_radps``: added to each reported body rate (p, q, r); a new sample per physics step.
      One number for all three axes, or three (p, q, r): PX4 SIH's gyro is noisier on roll than on pitch and
      yaw (its armed noise is 0.14 / 0.07 / 0.03 rad/s per sample).
    - ``gyro_lowpass_hz``: the reported rates pass a 2nd-order Butterworth low-pass at this cutoff, run at the
      physics rate on true rate + noise, as PX4 filters its gyro (IMU_GYRO_CUTOFF, 40 Hz by default): the
      noise becomes coloured and the rates lag by a few ms. 0: off.
    - ``attitude_noise_std_rad``: added to each reported Euler angle (roll, pitch, yaw); likewise.
    - ``attitude_drift_tau_s``: > 0: the reported angles are also an autopilot's integrating estimate, whose
      error is the integral of each step's raw gyro-noise sample forgotten with this time constant
      (``sitl_plant.attitude_drift``; PX4's EKF2). With no gyro noise there is nothing to integrate and the
      angles stay exact. 0: off.
    - ``altitude_drift_mps``: the reported altitude (LOCAL_POSITION_NED's z, HIGHRES_IMU's pressure altitude)
      reads high by this much more per simulated second, an autopilot's baro-driven estimate drifting (PX4
      SITL's EKF2 read ~1.1 m high after a 10 s flight and 0.8-1.3 m with the vehicle on the ground); the
      reported velocity stays exact, as EKF2's did. 0: off.
    - ``disturbances``: a tuple of :class:`Disturbance` or a spec string (see ``sitl_plant.disturbance``).
    - ``linear_drag``: airframe drag in N/(m/s); None takes the airframe file's value.
    - ``seed``: seeds every random draw (process noise and, through a spawned stream, sensor noise).
    """

    physics_rate_hz: float = 1000.0
    process_noise_std: float = 0.0
    gyro_noise_std_radps: float | tuple[float, float, float] = 0.0
    attitude_noise_std_rad: float = 0.0
    gyro_lowpass_hz: float = 0.0
    attitude_drift_tau_s: float = 0.0
    altitude_drift_mps: float = 0.0
    seed: int = 0
    disturbances: tuple[Disturbance, ...] = ()
    linear_drag: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.disturbances, str):
            object.__setattr__(self, "disturbances", parse_disturbances(self.disturbances))
        else:
            object.__setattr__(self, "disturbances", tuple(self.disturbances))
        for d in self.disturbances:
            if not isinstance(d, Disturbance):
                raise ConfigError(f"PlantConfig.disturbances: expected Disturbance entries, got {d!r}")
        rate = self.physics_rate_hz
        if isinstance(rate, bool) or not isinstance(rate, int | float) or not math.isfinite(rate) or rate <= 0:
            raise ConfigError(f"PlantConfig.physics_rate_hz must be a positive number, got {rate!r}")
        if rate > 1e6:
            raise ConfigError(f"PlantConfig.physics_rate_hz must be at most 1e6 Hz, got {rate!r}")
        g = self.gyro_noise_std_radps
        if isinstance(g, list | tuple):
            if len(g) != 3:
                raise ConfigError(f"PlantConfig.gyro_noise_std_radps must be one number or three (p, q, r), got {g!r}")
            object.__setattr__(self, "gyro_noise_std_radps", tuple(g))
        for name in ("process_noise_std", "gyro_noise_std_radps", "attitude_noise_std_rad"):
            v = getattr(self, name)
            for x in v if isinstance(v, tuple) else (v,):
                if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) or x < 0:
                    raise ConfigError(f"PlantConfig.{name} must be finite numbers >= 0, got {v!r}")
        lp = self.gyro_lowpass_hz
        if isinstance(lp, bool) or not isinstance(lp, int | float) or not math.isfinite(lp) or not 0 <= lp < rate / 2:
            raise ConfigError(f"PlantConfig.gyro_lowpass_hz must be >= 0 and below half the physics rate, got {lp!r}")
        tau = self.attitude_drift_tau_s
        if isinstance(tau, bool) or not isinstance(tau, int | float) or not math.isfinite(tau) or not (
            tau == 0 or tau >= 10.0 / rate
        ):
            raise ConfigError(
                f"PlantConfig.attitude_drift_tau_s must be 0 (off) or at least 10 physics steps, got {tau!r}"
            )
        ad = self.altitude_drift_mps
        if isinstance(ad, bool) or not isinstance(ad, int | float) or not math.isfinite(ad) or abs(ad) > 1.0:
            raise ConfigError(f"PlantConfig.altitude_drift_mps must be a number within +-1 m/s, got {ad!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"PlantConfig.seed must be an integer >= 0, got {self.seed!r}")
        ld = self.linear_drag
        if ld is not None and (
            isinstance(ld, bool) or not isinstance(ld, int | float) or not math.isfinite(ld) or ld < 0
        ):
            raise ConfigError(f"PlantConfig.linear_drag must be None or a finite number >= 0, got {ld!r}")

    @property
    def physics_step_ns(self) -> int:
        return max(1, round(1e9 / self.physics_rate_hz))

    @property
    def gyro_noise_pqr_radps(self) -> tuple[float, float, float]:
        """The gyro noise std of each axis (p, q, r)."""
        g = self.gyro_noise_std_radps
        return (float(g[0]), float(g[1]), float(g[2])) if isinstance(g, tuple) else (float(g),) * 3
