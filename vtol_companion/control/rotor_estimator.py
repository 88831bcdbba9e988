"""Rotor-speed estimate from the commands through the first-order lag of eq. 14 (pure, no clock).

Flight controllers do not report rotor speed, but the lag model does: with the setpoint
``Omega_sp = sqrt(clamp(u, 0, omega_max^2))`` held over one control period ``dt`` (zero-order hold), the
exact discretisation of ``dOmega/dt = (Omega_sp - Omega) / tau`` is
``Omega_{k+1} = a Omega_k + (1 - a) Omega_sp_k`` with ``a = exp(-dt / tau)``. This is the same
discretisation the controllers' sampled model uses for its rotor states.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from vtol_companion.control.types import float_list
from vtol_companion.errors import ConfigError


class RotorEstimator:
    """Estimated rotor speeds (rad/s). ``update`` advances one control period with the command sent."""

    def __init__(self, n_rotors: int, tau_s: float, dt_s: float, omega_max_radps: float, omega0_radps: float = 0.0):
        for name, v in (("tau_s", tau_s), ("dt_s", dt_s), ("omega_max_radps", omega_max_radps)):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"rotor estimator: {name} must be positive and finite, got {v!r}")
        if n_rotors < 1:
            raise ConfigError(f"rotor estimator: n_rotors must be at least 1, got {n_rotors!r}")
        self.a = math.exp(-dt_s / tau_s)
        self.omega_max_radps = omega_max_radps
        self._u_max = omega_max_radps**2
        self._n = n_rotors
        # Python floats, not an array: update() works element by element anyway (see there), and reading the
        # estimate builds its array in one call
        self._omega: list[float] = [float(omega0_radps)] * n_rotors

    @classmethod
    def for_airframe(cls, airframe: Any, rate_hz: float, omega0_radps: float | None = None) -> RotorEstimator:
        """The estimator of ``airframe``'s rotors at ``rate_hz``, starting at ``omega0_radps`` (default hover)."""
        omega0 = airframe.hover_omega_radps if omega0_radps is None else omega0_radps
        return cls(airframe.n_rotors, airframe.rotor_time_constant_s, 1.0 / rate_hz, airframe.omega_max_radps, omega0)

    @property
    def omega_radps(self) -> np.ndarray:
        return np.array(self._omega)

    def reset(self, omega_radps: float | np.ndarray) -> None:
        self._omega = np.broadcast_to(np.asarray(omega_radps, dtype=float), (self._n,)).tolist()

    def update(self, u_radps2: np.ndarray | list[float]) -> None:
        """Advance by one period with the rotor-speed-squared setpoints that were sent (read ``omega_radps``).

        Returns nothing: every caller reads the estimate separately, and a copy per call was wasted work (the
        runtime's core calls it up to 1000 times in one tick when it catches up after a stall). ``u_radps2`` may be a
        list of floats (the core's own copy of the last command), taken as it is."""
        # On Python floats: for a handful of rotors the seven numpy calls this was (clip, isfinite, where, sqrt,
        # three products/sums) cost ~3.5 us per tick, the same arithmetic element by element ~1 us.
        a, b, hi = self.a, 1.0 - self.a, self._u_max
        u = u_radps2 if type(u_radps2) is list else float_list(u_radps2)
        self._omega = [
            # clamped to [0, omega_max^2]; NaN -> 0 (a non-finite command never reaches a motor, nor here)
            a * w + b * math.sqrt(v if 0.0 < v <= hi else hi if v > hi else 0.0)
            for w, v in zip(self._omega, u, strict=True)
        ]
