"""Value types crossing the controller boundary. The runtime, the evaluation and log replay all build
these, so the controllers never see MAVLink, sockets or clocks."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vtol_companion.fastinit import frozen_init

REFERENCE_NAMES = ("roll_rate", "pitch_rate", "yaw_rate", "thrust", "roll", "pitch", "yaw")


def replaced(value: Any, **changes: Any) -> Any:
    """``dataclasses.replace`` for the frozen value types of a tick (no ``__post_init__``, no slots, no
    init=False fields: all of this module's): the same new instance, built by copying the instance dict in one
    step instead of re-running the generated ``__init__`` (~0.6 us instead of ~4 us, twice per tick)."""
    new = object.__new__(type(value))
    object.__setattr__(new, "__dict__", {**value.__dict__, **changes})
    return new


_F64 = np.dtype(np.float64)  # (numpy keeps one instance per builtin dtype: an identity test is exact)


def float_list(values: Any) -> list[float]:
    """``np.asarray(values, dtype=float).ravel().tolist()``: the values as Python floats, in one numpy call (the
    array's own ``tolist``) for the 1-D float64 arrays a tick passes around. The general path costs three calls,
    and after the loop's sleep each costs ~5-15 us of cold caches on a slow machine."""
    if type(values) is np.ndarray and values.ndim == 1 and values.dtype is _F64:
        return values.tolist()
    return np.asarray(values, dtype=float).ravel().tolist()


def float_array(values: Any) -> np.ndarray:
    """``np.asarray(values, dtype=float)`` without its numpy call for what a tick has: a float64 array."""
    if type(values) is np.ndarray and values.dtype is _F64:
        return values
    return np.asarray(values, dtype=float)


def all_finite(values: np.ndarray) -> bool:
    """``np.isfinite(values).all()`` for the small vectors of a tick (~0.4 us instead of ~1.5 us): a sum is
    finite only if every term is; a non-finite sum of finite terms (an overflow) is decided term by term."""
    vals = float_list(values)
    return math.isfinite(sum(vals)) or all(math.isfinite(v) for v in vals)


@frozen_init
@dataclass(frozen=True)
class VehicleState:
    """What the controller knows at one tick (body FRD rates, ZYX Euler angles, estimated rotor speeds)."""

    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    p_radps: float
    q_radps: float
    r_radps: float
    rotor_omega_radps: np.ndarray  # estimated from the commands through the lag model (N,)
    # what the link knows about timing (None: unknown; the delay estimator then identifies all of it)
    age_s: float | None = None  # age of this attitude sample at the tick (vehicle time through TIMESYNC)
    command_latency_s: float | None = None  # expected send-to-actuation time of a command (e.g. TIMESYNC RTT / 2)
    fresh: bool = True  # a new sample this tick (False: the previous one again, e.g. a datagram was lost)

    def is_finite(self) -> bool:
        # A sum is finite only if every term is (NaN and inf propagate); a non-finite sum of finite values (an
        # overflow) is decided term by term. Every tick runs this: ~0.5 us instead of ~1.6 us.
        # The six scalars summed as they are (floats from the decoder): all_finite's array round trip, ~2 us
        # cold, only for the rotor vector and for scalars a sum does not take.
        scalars = (self.roll_rad, self.pitch_rad, self.yaw_rad, self.p_radps, self.q_radps, self.r_radps)
        try:
            total = sum(scalars)
        except TypeError:
            return all_finite(scalars) and all_finite(self.rotor_omega_radps)
        return (math.isfinite(total) or all_finite(scalars)) and all_finite(self.rotor_omega_radps)


@frozen_init
@dataclass(frozen=True)
class Reference:
    """What the controller is asked for. Rates in rad/s (body axes); thrust as a fraction of hover thrust.

    Attitude targets (roll/pitch/yaw in rad) are optional; when set, an outer P loop turns them into rate
    references (the rate loop stays the paper's controller).
    """

    roll_rate_radps: float = 0.0
    pitch_rate_radps: float = 0.0
    yaw_rate_radps: float = 0.0
    thrust_frac: float = 1.0
    roll_rad: float | None = None
    pitch_rad: float | None = None
    yaw_rad: float | None = None


@frozen_init
@dataclass(frozen=True)
class SolveResult:
    """Outcome of one controller evaluation, as a value (the supervisor decides what to do with it)."""

    u_radps2: np.ndarray  # rotor-speed-squared setpoints (N,), (rad/s)^2, before the final guard
    ok: bool
    status: str  # e.g. "solved", "solved_inaccurate", "time_limit", "infeasible", "nonfinite", "exception"
    iterations: int = 0
    solve_time_s: float = 0.0  # as reported by the solver itself (no clock in controller code)
    cost: float = float("nan")
    slack_max: float = 0.0  # largest attitude-constraint slack used (rad), MPC only


@frozen_init
@dataclass(frozen=True)
class Command:
    """What leaves the supervisor: guarded motor commands plus why they are what they are."""

    u_radps2: np.ndarray  # clamped to [0, omega_max^2], always finite (N,)
    motor_cmd_norm: np.ndarray  # c = sqrt(u)/omega_max in [0, 1] (N,)
    mode: str  # "mpc", "lqr" or "failsafe"
    reason: str  # why this mode this tick ("ok", "mpc:time_limit", "mpc:exception", ...)
    solve: SolveResult
    clamped: bool = False  # the guard had to clamp (the controller asked for something out of range)
    extra: dict = field(default_factory=dict)
