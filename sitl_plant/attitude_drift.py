"""An autopilot's attitude estimate as the angles' sensor: the integral of the same noisy gyro, pulled back to
the truth slowly. Pure.

An autopilot reports the attitude its estimator (PX4's EKF2) integrates from the gyro, corrected towards the
accelerometer's gravity direction (and a heading reference) over seconds. Its error is then not white: its
rate of change is the gyro's own noise, less a slow correction. A controller that fuses such angles as if
they were an independent sensor takes the gyro's noise twice. This models each Euler angle's error ``e`` as

    e[k+1] = e[k] + dt * n[k] - (dt / tau) * e[k],

with ``n[k]`` the raw gyro-noise sample of the axis in that physics step (the one the reported rates are
built from, before any low-pass), so the angles drift with the rates' noise and forget it with the time
constant ``tau`` (the body rates taken as the Euler rates: small angles). Its std is ``g sqrt(dt tau / 2)``
for a per-step noise std ``g``, its correlation over a lag L ``exp(-L / tau)``. One ``tau`` cannot match
both of PX4 SITL's figures (docs/sitl.md): the model keeps the mechanism, not EKF2's exact error.
"""

from __future__ import annotations


class AttitudeDrift:
    """Roll, pitch and yaw errors of an integrating attitude estimate; ``step`` once per physics step."""

    def __init__(self, tau_s: float, dt_s: float):
        self.decay = 1.0 - dt_s / tau_s  # dt << tau (the plant checks tau against the physics step)
        self.dt_s = dt_s
        self.error_rad = [0.0, 0.0, 0.0]

    def step(self, noise_radps: tuple[float, float, float] | list[float]) -> None:
        e, d, dt = self.error_rad, self.decay, self.dt_s
        e[0] = d * e[0] + dt * noise_radps[0]
        e[1] = d * e[1] + dt * noise_radps[1]
        e[2] = d * e[2] + dt * noise_radps[2]

    def reset(self) -> None:
        self.error_rad = [0.0, 0.0, 0.0]
