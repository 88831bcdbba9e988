"""The excitation flight: a multisine rate reference per axis, designed from the airframe file.

Each excited axis gets its own set of frequencies (interleaved on one log-spaced grid, so no two axes share a
frequency and their responses are separable in one flight) with Schroeder-like random phases from an
explicit seed. The band spans the rotor lag's corner frequency 1/(2 pi tau) of the airframe file: from a
fifth of it (where the rate model's gains show) to six times it (where the lag and the loop delay show),
capped at a tenth of the control rate. The amplitudes keep, with a crest factor of 2.5 on the RMS,

* the attitude excursion (the integral of the rate) within 40 % of the +-35 deg limit,
* the angular acceleration within 60 % of what the rotor range can give about hover (lag included),
* the rate within ``MAX_RATE_RADPS``.

Roll and pitch fly with a level attitude target (the supervisor's outer loop pulls the slow drift back);
the thrust reference stays at hover, so the altitude hold holds the altitude. The schedule ramps in over
``RAMP_S`` after ``START_S`` of hover and out again before the end of a run of known duration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vtol_companion.airframe import Airframe
from vtol_companion.control.types import Reference
from vtol_companion.errors import ConfigError

AXES = ("roll", "pitch", "yaw")
START_S = 1.0  # hover first: the loop and the altitude hold settle
RAMP_S = 1.0  # cosine ramp of the envelope
COMPONENTS_PER_AXIS = 10
CREST = 2.5  # peak / RMS assumed for the amplitude budgets (random-phase multisines reach 2.5-3)
ATTITUDE_FRACTION = 0.4  # of attitude_max for the angle excursion
ACCEL_FRACTION = 0.6  # of the rotor range's angular acceleration about hover
MAX_RATE_RADPS = 1.5
MAX_YAW_RATE_RADPS = 1.0


def parse_axes(text: str) -> tuple[str, ...]:
    """``"roll,pitch"`` or ``"all"`` -> axes in canonical order; ConfigError naming a bad entry."""
    if text.strip().lower() == "all":
        return AXES
    names = [a.strip().lower() for a in text.split(",") if a.strip()]
    if not names:
        raise ConfigError(f"excite {text!r}: no axis given (use roll, pitch, yaw or all)")
    for a in names:
        if a not in AXES:
            raise ConfigError(f"excite {text!r}: unknown axis {a!r} (known: roll, pitch, yaw, all)")
    return tuple(a for a in AXES if a in names)


@dataclass(frozen=True)
class AxisExcitation:
    axis: str
    freqs_hz: tuple[float, ...]
    amps_radps: tuple[float, ...]
    phases_rad: tuple[float, ...]

    @property
    def rms_radps(self) -> float:
        return math.sqrt(sum(a * a for a in self.amps_radps) / 2.0)


@dataclass(frozen=True)
class ExcitationDesign:
    """What to fly: per-axis multisines, the envelope's timing, and the seed that chose the phases."""

    axes: tuple[AxisExcitation, ...]
    duration_s: float  # 0: no end ramp (runs until stopped)
    seed: int

    def envelope(self, t_s: float) -> float:
        if t_s <= START_S:
            return 0.0
        w = min(1.0, (t_s - START_S) / RAMP_S)
        if self.duration_s > 0:
            w = min(w, max(0.0, (self.duration_s - RAMP_S - t_s) / RAMP_S))
        return 0.5 - 0.5 * math.cos(math.pi * w)

    def rates_radps(self, t_s: float) -> dict[str, float]:
        env = self.envelope(t_s)
        out = dict.fromkeys(AXES, 0.0)
        if env == 0.0:
            return out
        for ax in self.axes:
            out[ax.axis] = env * sum(
                a * math.sin(2.0 * math.pi * f * t_s + ph)
                for f, a, ph in zip(ax.freqs_hz, ax.amps_radps, ax.phases_rad, strict=True)
            )
        return out

    def describe(self) -> str:
        parts = []
        for ax in self.axes:
            parts.append(f"{ax.axis} {ax.freqs_hz[0]:.2f}-{ax.freqs_hz[-1]:.2f} Hz rms {ax.rms_radps:.3f} rad/s")
        return "; ".join(parts)


def _authority_radps2(airframe: Airframe) -> dict[str, float]:
    """Angular acceleration each axis gets from pushing its rotors to the nearer end of their range."""
    i = airframe.inertia
    w_h2 = airframe.hover_omega_radps**2
    margin = min(airframe.omega_max_radps**2 - w_h2, w_h2)
    kT, kQ = airframe.k_thrust_N_per_radps2, airframe.k_torque_Nm_per_radps2
    arm_x = sum(abs(r.position_m_frd[1]) for r in airframe.rotors)  # roll lever arms
    arm_y = sum(abs(r.position_m_frd[0]) for r in airframe.rotors)
    yaw = kQ * margin * airframe.n_rotors / i[2, 2]
    return {"roll": kT * margin * arm_x / i[0, 0], "pitch": kT * margin * arm_y / i[1, 1], "yaw": yaw}


def design_excitation(airframe: Airframe, rate_hz: float, axes: tuple[str, ...] = AXES, *,
                      duration_s: float = 0.0, seed: int = 0, scale: float = 1.0) -> ExcitationDesign:
    """The multisine excitation for ``airframe`` flown at ``rate_hz`` (see the module docstring)."""
    if not axes:
        raise ConfigError("excite: no axis to excite")
    if not (math.isfinite(scale) and 0 < scale <= 2):
        raise ConfigError(f"excite scale must be in (0, 2], got {scale!r}")
    if duration_s and duration_s < START_S + 2 * RAMP_S + 2.0:
        raise ConfigError(f"excite: a run of {duration_s} s is too short for an excitation "
                          f"(at least {START_S + 2 * RAMP_S + 2.0} s)")
    tau = airframe.rotor_time_constant_s
    f_lag = 1.0 / (2.0 * math.pi * tau)
    f_lo = max(0.2, f_lag / 5.0)
    f_hi = max(2.0 * f_lo, min(6.0 * f_lag, rate_hz / 10.0))
    n = COMPONENTS_PER_AXIS * len(axes)
    grid = np.geomspace(f_lo, f_hi, n)
    rng = np.random.default_rng(seed)
    accel = _authority_radps2(airframe)
    out = []
    for j, axis in enumerate(axes):
        f = grid[j:: len(axes)]
        w = 2.0 * math.pi * f
        # more rate at low frequency, more acceleration at high; yaw (weak authority, no angle limit) leans low
        shape = (f / f_lo) ** (-1.0 if axis == "yaw" else -0.5)
        lag = np.sqrt(1.0 + (w * tau) ** 2)  # the rotors need this much more command above the corner
        rms = lambda v: math.sqrt(float(np.sum(v * v)) / 2.0)  # noqa: E731 - RMS of a sum of sines
        budgets = [
            accel[axis] * ACCEL_FRACTION / (CREST * rms(shape * w * lag)),
            (MAX_YAW_RATE_RADPS if axis == "yaw" else MAX_RATE_RADPS) / (CREST * rms(shape)),
        ]
        if axis != "yaw":
            budgets.append(airframe.attitude_max_rad * ATTITUDE_FRACTION / (CREST * rms(shape / w)))
        amps = shape * min(budgets) * scale
        phases = rng.uniform(0.0, 2.0 * math.pi, len(f))
        out.append(AxisExcitation(axis, tuple(float(x) for x in f), tuple(float(x) for x in amps),
                                  tuple(float(x) for x in phases)))
    return ExcitationDesign(tuple(out), float(duration_s), int(seed))


class ExcitationSchedule:
    """The reference for :class:`~vtol_companion.runtime.core.ControlCore`: ``at(t_s) -> Reference``."""

    def __init__(self, design: ExcitationDesign) -> None:
        self.design = design

    def at(self, t_s: float) -> Reference:
        r = self.design.rates_radps(t_s)
        return Reference(
            roll_rate_radps=r["roll"],
            pitch_rate_radps=r["pitch"],
            yaw_rate_radps=r["yaw"],
            thrust_frac=1.0,
            roll_rad=0.0,  # level: the outer loop pulls back whatever the rate tracking lets drift
            pitch_rad=0.0,
        )
