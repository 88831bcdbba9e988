"""The command mapping: how a normalised rotor command ``c`` becomes the value an output driver is sent.

The controllers command ``c = Omega_sp / Omega_max`` in [0, 1], so the thrust they ask for is the fraction
``t = c^2`` of a rotor's maximum. What an output value does depends on the vehicle: the ESC and motor (real
ones sit between "rotor speed linear in the signal" and "thrust linear in the signal") and the autopilot's
output path (PX4 maps Actuator-Set values -1..1 onto PWM_MAIN_MIN..MAX; PX4 SITL hands them to SIH as thrust
fractions in [-1, 1]). The mapping has two parts:

* the **motor curve**, the thrust fraction ``t`` as a function of the normalised signal ``x`` in [0, 1]:
  ``rotor_speed`` (t = x^2), ``thrust`` (t = x), or PX4's blend ``thr_mdl_fac`` with factor f,
  t = (1 - f) x + f x^2 (the model of PX4's THR_MDL_FAC and ArduPilot's MOT_THST_EXPO);
* the **value range** ``[lo, hi]``: the value sent for x = 0 and x = 1 (value = lo + (hi - lo) x).

The default suits a real PWM/DShot ESC on PX4 (range [-1, 1], so c = 0 is the minimum PWM / lowest DShot
throttle; curve ``thr_mdl_fac`` with ArduPilot's thrust-stand-derived default 0.65). The PX4 SITL preset
(:data:`PX4_SITL`) is range [0, 1] with curve ``thrust``: SIH's thrust is ``SIH_T_MAX * value``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vtol_companion.errors import ConfigError

CURVES = ("rotor_speed", "thrust", "thr_mdl_fac")
DEFAULT_THR_MDL_FAC = 0.65
PX4_PWM_CENTER_US = 1500.0  # PX4: actuator value 0 with PWM_MAIN_MIN/MAX at their defaults 1000/2000
PX4_PWM_HALF_RANGE_US = 500.0


@dataclass(frozen=True)
class OutputMapping:
    """A validated command mapping (see the module docstring)."""

    range_lo: float = -1.0
    range_hi: float = 1.0
    curve: str = "thr_mdl_fac"
    thr_mdl_fac: float = DEFAULT_THR_MDL_FAC
    source: str = (
        "default for a real ESC behind PX4 Actuator-Set outputs: value -1..1 = PWM_MAIN_MIN..MAX; "
        "thrust curve factor 0.65 as ArduPilot's MOT_THST_EXPO default (from thrust-stand data)"
    )

    def __post_init__(self) -> None:
        for name in ("range_lo", "range_hi", "thr_mdl_fac"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"output.{name}: must be a finite number, got {v!r}")
        if not (-1.0 <= self.range_lo < self.range_hi <= 1.0):
            raise ConfigError(
                f"output.range: must be [lo, hi] with -1 <= lo < hi <= 1 (DO_SET_ACTUATOR values), "
                f"got [{self.range_lo!r}, {self.range_hi!r}]"
            )
        if self.curve not in CURVES:
            raise ConfigError(f"output.curve: must be one of {', '.join(CURVES)}, got {self.curve!r}")
        if not 0.0 <= self.thr_mdl_fac <= 1.0:
            raise ConfigError(f"output.thr_mdl_fac: must be in [0, 1], got {self.thr_mdl_fac!r}")

    @property
    def factor(self) -> float:
        """The curve as one THR_MDL_FAC factor f: thrust t = (1 - f) x + f x^2."""
        return {"rotor_speed": 1.0, "thrust": 0.0}.get(self.curve, self.thr_mdl_fac)

    def signal(self, motor_cmd_norm: np.ndarray) -> np.ndarray:
        """The normalised signal x in [0, 1] that gives the thrust fraction c^2 on this curve."""
        c = np.clip(np.asarray(motor_cmd_norm, dtype=float), 0.0, 1.0)
        t = c * c
        f = self.factor
        if f == 0.0:
            return t
        if f == 1.0:
            return c
        # the positive root of f x^2 + (1 - f) x - t = 0 (clipped: rounding may put x = 1 a hair above 1)
        return np.minimum((np.sqrt((1.0 - f) ** 2 + 4.0 * f * t) - (1.0 - f)) / (2.0 * f), 1.0)

    def values(self, motor_cmd_norm: np.ndarray) -> np.ndarray:
        """The values to send (DO_SET_ACTUATOR's -1..1 scale) for normalised commands c."""
        return self.range_lo + (self.range_hi - self.range_lo) * self.signal(motor_cmd_norm)

    def command(self, value: float) -> float:
        """The inverse of :meth:`values` for one value: the normalised command c (in [0, 1]) a rotor with this
        mapping runs at when it receives ``value`` (what a simulated vehicle does with a received value)."""
        x = min(max((float(value) - self.range_lo) / (self.range_hi - self.range_lo), 0.0), 1.0)
        f = self.factor
        return math.sqrt((1.0 - f) * x + f * x * x)

    def describe(self) -> str:
        curve = f"thr_mdl_fac {self.thr_mdl_fac:g}" if self.curve == "thr_mdl_fac" else self.curve
        return f"range [{self.range_lo:g}, {self.range_hi:g}], curve {curve}"

    def to_dict(self) -> dict:
        return {
            "range": [self.range_lo, self.range_hi],
            "curve": self.curve,
            "thr_mdl_fac": self.thr_mdl_fac,
            "source": self.source,
        }


DEFAULT = OutputMapping()
PX4_SITL = OutputMapping(
    range_lo=0.0,
    range_hi=1.0,
    curve="thrust",
    thr_mdl_fac=0.0,
    source="PX4 SITL with SIH: Actuator-Set outputs reach SIH as thrust fractions in [-1, 1] (PWMSim), "
    "thrust = SIH_T_MAX * value (simulator_sih/sih.cpp); value 0 = no thrust",
)


def px4_pwm_us(values: np.ndarray) -> np.ndarray:
    """The PWM (us) PX4 reports in ACTUATOR_OUTPUT_STATUS for Actuator-Set values with default min/max."""
    return PX4_PWM_CENTER_US + PX4_PWM_HALF_RANGE_US * np.asarray(values, dtype=float)


def parse_output_table(origin: str, table: object) -> OutputMapping:
    """The airframe file's optional ``[output]`` table -> OutputMapping (ConfigError naming the field)."""
    if not isinstance(table, dict):
        raise ConfigError(f"airframe {origin}: field 'output' must be a table, got {table!r}")
    allowed = {"range", "curve", "thr_mdl_fac", "source"}
    for key in sorted(set(table) - allowed):
        raise ConfigError(f"airframe {origin}: field 'output.{key}' is not a known field")
    for key in ("range", "curve", "source"):
        if key not in table:
            raise ConfigError(f"airframe {origin}: field 'output.{key}' is missing")
    rng = table["range"]
    if not (isinstance(rng, list) and len(rng) == 2):
        raise ConfigError(f"airframe {origin}: field 'output.range' must be [lo, hi], got {rng!r}")
    curve = table["curve"]
    if curve == "thr_mdl_fac" and "thr_mdl_fac" not in table:
        raise ConfigError(f"airframe {origin}: field 'output.thr_mdl_fac' is missing (curve = 'thr_mdl_fac')")
    if curve != "thr_mdl_fac" and "thr_mdl_fac" in table:
        raise ConfigError(f"airframe {origin}: field 'output.thr_mdl_fac' applies only to curve = 'thr_mdl_fac'")
    src = table["source"]
    if not isinstance(src, str) or not src.strip():
        raise ConfigError(f"airframe {origin}: field 'output.source' must be a non-empty string, got {src!r}")
    try:
        return OutputMapping(
            range_lo=rng[0],
            range_hi=rng[1],
            curve=curve,
            thr_mdl_fac=table.get("thr_mdl_fac", 0.0),
            source=src,
        )
    except ConfigError as exc:
        raise ConfigError(f"airframe {origin}: field {exc}") from None
