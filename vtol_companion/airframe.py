"""Airframe parameter files: TOML in, a validated frozen dataclass out.

The format is shared by the controller and the SITL plant (the equations are not). Every scalar is a
table ``{value, unit, source}`` so that each number carries its unit and where it came from; the loader
checks the unit string against the one the code expects, so a file written in other units fails loudly
instead of flying wrongly.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from vtol_companion.errors import ConfigError
from vtol_companion.motor_output import DEFAULT as DEFAULT_OUTPUT
from vtol_companion.motor_output import OutputMapping, parse_output_table

GRAVITY_MPS2 = 9.80665  # standard gravity; both the model and the plant use this value
MIN_THRUST_TO_WEIGHT = 1.2

# key -> expected unit string. Order is the order of the docs.
_SCALARS: dict[str, str] = {
    "mass": "kg",
    "k_thrust": "N/(rad/s)^2",
    "k_torque": "N*m/(rad/s)^2",
    "k_hub": "N/((rad/s)*(m/s))",
    "rotor_inertia": "kg*m^2",
    "rotor_time_constant": "s",
    "omega_max": "rad/s",
    "attitude_max": "deg",
    "linear_drag": "N/(m/s)",
}
_TOP_KEYS = {"airframe", "inertia", "rotor", *_SCALARS}
# a body-rate damper (PX4 SIH's SIH_KDW), 0 when absent; and the command mapping (vtol_companion/motor_output.py)
_OPTIONAL_SCALARS: dict[str, str] = {"angular_damping": "N*m/(rad/s)"}
# and the controller tuning this vehicle starts from: a [controller] table as in a run config (as PX4's airframe
# files carry their gains), checked field by field where a controller is built (vtol_companion.control.config)
_OPTIONAL_TOP_KEYS = {"output", "controller", *_OPTIONAL_SCALARS}
_AIRFRAME_KEYS = {"name", "description", "layout"}
_ROTOR_KEYS = {"position", "unit", "spin", "source"}
_SPINS = {"cw", "ccw"}


@dataclass(frozen=True)
class Rotor:
    """One rotor: hub position in the body FRD frame and spin direction seen from above."""

    position_m_frd: tuple[float, float, float]
    spin: str  # "cw" or "ccw", as seen from above (looking down the body +z axis)

    @property
    def spin_sign_z_frd(self) -> int:
        """Sign of the rotor's angular velocity along body +z (FRD, z down): CW from above is +1."""
        return 1 if self.spin == "cw" else -1


@dataclass(frozen=True)
class Airframe:
    """A validated multirotor airframe. SI units throughout; names carry the unit."""

    name: str
    description: str
    layout: str
    mass_kg: float
    inertia_kgm2: tuple[tuple[float, float, float], ...]
    k_thrust_N_per_radps2: float
    k_torque_Nm_per_radps2: float
    k_hub_N_per_radps_mps: float
    rotor_inertia_kgm2: float
    rotor_time_constant_s: float
    omega_max_radps: float
    attitude_max_rad: float
    linear_drag_N_per_mps: float
    rotors: tuple[Rotor, ...]
    output: OutputMapping = DEFAULT_OUTPUT  # how a command c becomes the value sent (px4 profile)
    # aerodynamic moment -angular_damping * omega on each body axis (PX4 SIH's SIH_KDW); optional, 0 by default
    angular_damping_Nm_per_radps: float = 0.0
    # the [controller] fields this vehicle flies with unless the run config sets them (field -> TOML value)
    controller_tuning: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)
    sources: dict[str, str] = field(default_factory=dict, compare=False, hash=False)
    path: str = field(default="", compare=False)

    @property
    def n_rotors(self) -> int:
        return len(self.rotors)

    @property
    def inertia(self) -> np.ndarray:
        return np.array(self.inertia_kgm2, dtype=float)

    @property
    def weight_N(self) -> float:
        return self.mass_kg * GRAVITY_MPS2

    @property
    def max_thrust_N(self) -> float:
        return self.n_rotors * self.k_thrust_N_per_radps2 * self.omega_max_radps**2

    @property
    def thrust_to_weight(self) -> float:
        return self.max_thrust_N / self.weight_N

    @property
    def hover_omega_radps(self) -> float:
        """Rotor speed at which equal rotors carry the weight (level hover)."""
        return math.sqrt(self.weight_N / (self.n_rotors * self.k_thrust_N_per_radps2))

    def to_dict(self) -> dict[str, Any]:
        """A JSON-friendly description (for logs and ``model --json``)."""
        return {
            "name": self.name,
            "description": self.description,
            "layout": self.layout,
            "mass_kg": self.mass_kg,
            "inertia_kgm2": [list(r) for r in self.inertia_kgm2],
            "k_thrust_N_per_radps2": self.k_thrust_N_per_radps2,
            "k_torque_Nm_per_radps2": self.k_torque_Nm_per_radps2,
            "k_hub_N_per_radps_mps": self.k_hub_N_per_radps_mps,
            "rotor_inertia_kgm2": self.rotor_inertia_kgm2,
            "rotor_time_constant_s": self.rotor_time_constant_s,
            "omega_max_radps": self.omega_max_radps,
            "attitude_max_rad": self.attitude_max_rad,
            "linear_drag_N_per_mps": self.linear_drag_N_per_mps,
            "angular_damping_Nm_per_radps": self.angular_damping_Nm_per_radps,
            "hover_omega_radps": self.hover_omega_radps,
            "thrust_to_weight": self.thrust_to_weight,
            "rotors": [
                {"index": i + 1, "position_m_frd": list(r.position_m_frd), "spin": r.spin}
                for i, r in enumerate(self.rotors)
            ],
            "output": self.output.to_dict(),
            "controller": dict(self.controller_tuning),
        }


def builtin_airframes() -> dict[str, Path]:
    """Names of the airframe files shipped inside the package -> their paths."""
    folder = resources.files("vtol_companion") / "airframes"
    return {Path(str(p)).stem: Path(str(p)) for p in folder.iterdir() if str(p).endswith(".toml")}


DEFAULT_AIRFRAME = "f450"


def load_airframe(name_or_path: str | Path = DEFAULT_AIRFRAME) -> Airframe:
    """Load a built-in airframe by name (``f450``, ``f450-x``) or any TOML file by path."""
    builtins = builtin_airframes()
    key = str(name_or_path)
    if key in builtins:
        path = builtins[key]
    else:
        path = Path(key)
        if not path.is_file():
            raise ConfigError(
                f"airframe {key!r}: no such file and not a built-in airframe (built-ins: {', '.join(sorted(builtins))})"
            )
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"airframe {str(path)!r}: cannot read: {exc.strerror}") from exc
    return parse_airframe(text, origin=str(path))


def parse_airframe(text: str, origin: str = "<string>") -> Airframe:
    """Parse and validate airframe TOML text. Each problem raises one :class:`ConfigError` naming it."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"airframe {origin}: not valid TOML: {exc}") from exc
    return _from_dict(data, origin)


def _err(origin: str, field_name: str, msg: str) -> ConfigError:
    return ConfigError(f"airframe {origin}: field '{field_name}' {msg}")


def _check_keys(origin: str, where: str, table: dict[str, Any], allowed: set[str], required: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        name = f"{where}.{unknown[0]}" if where else unknown[0]
        raise _err(origin, name, "is not a known field")
    missing = sorted(required - set(table))
    if missing:
        name = f"{where}.{missing[0]}" if where else missing[0]
        raise _err(origin, name, "is missing")


def _number(origin: str, name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _err(origin, name, f"must be a number, got {value!r}")
    if not math.isfinite(value):
        raise _err(origin, name, f"must be finite, got {value!r}")
    return float(value)


def _sourced_value(origin: str, data: dict[str, Any], key: str, unit: str, sources: dict[str, str]) -> Any:
    """The ``value`` of a ``{value, unit, source}`` table after checking its keys, its unit and its source
    (which is kept in ``sources``)."""
    table = data[key]
    if not isinstance(table, dict):
        raise _err(origin, key, f"must be a table {{value, unit, source}}, got {table!r}")
    _check_keys(origin, key, table, {"value", "unit", "source"}, {"value", "unit", "source"})
    if table["unit"] != unit:
        raise _err(origin, f"{key}.unit", f"must be {unit!r}, got {table['unit']!r}")
    src = table["source"]
    if not isinstance(src, str) or not src.strip():
        raise _err(origin, f"{key}.source", f"must be a non-empty string, got {src!r}")
    sources[key] = src
    return table["value"]


def _scalar(origin: str, data: dict[str, Any], key: str, sources: dict[str, str]) -> float:
    return _number(origin, f"{key}.value", _sourced_value(origin, data, key, _SCALARS[key], sources))


def _controller_table(origin: str, table: Any) -> dict[str, Any]:
    """The airframe's ``[controller]`` table: field names and plain values here; each field's meaning and range
    are checked by ControllerConfig wherever a controller is built (the SITL, which flies none, never needs
    them)."""
    if not isinstance(table, dict):
        raise _err(origin, "controller", f"must be a table of controller fields, got {table!r}")
    for key, value in table.items():
        if isinstance(value, dict):
            raise _err(origin, f"controller.{key}", f"must be a value, not a table, got {value!r}")
    return dict(table)


def _from_dict(data: dict[str, Any], origin: str) -> Airframe:
    _check_keys(origin, "", data, _TOP_KEYS | _OPTIONAL_TOP_KEYS, _TOP_KEYS)
    head = data["airframe"]
    if not isinstance(head, dict):
        raise _err(origin, "airframe", f"must be a table, got {head!r}")
    _check_keys(origin, "airframe", head, _AIRFRAME_KEYS, _AIRFRAME_KEYS)
    for k in _AIRFRAME_KEYS:
        if not isinstance(head[k], str) or not head[k].strip():
            raise _err(origin, f"airframe.{k}", f"must be a non-empty string, got {head[k]!r}")

    sources: dict[str, str] = {}
    vals = {k: _scalar(origin, data, k, sources) for k in _SCALARS}
    for k, unit in _OPTIONAL_SCALARS.items():
        vals[k] = _number(origin, f"{k}.value", _sourced_value(origin, data, k, unit, sources)) if k in data else 0.0

    rows = _sourced_value(origin, data, "inertia", "kg*m^2", sources)
    if not (isinstance(rows, list) and len(rows) == 3 and all(isinstance(r, list) and len(r) == 3 for r in rows)):
        raise _err(origin, "inertia.value", f"must be a 3x3 list of numbers, got {rows!r}")
    inertia = tuple(
        tuple(_number(origin, f"inertia.value[{i}][{j}]", v) for j, v in enumerate(r)) for i, r in enumerate(rows)
    )
    inertia_np = np.array(inertia)
    if not np.allclose(inertia_np, inertia_np.T, rtol=0, atol=1e-12):
        raise _err(origin, "inertia.value", f"must be symmetric, got {rows!r}")
    eig = np.linalg.eigvalsh(inertia_np)
    if eig.min() <= 0:
        raise _err(origin, "inertia.value", f"must be positive definite (eigenvalues {eig.tolist()}), got {rows!r}")

    rotors_raw = data["rotor"]
    if not isinstance(rotors_raw, list) or not rotors_raw:
        raise _err(origin, "rotor", "must be a non-empty array of [[rotor]] tables")
    rotors = []
    for i, r in enumerate(rotors_raw):
        where = f"rotor[{i}]"
        if not isinstance(r, dict):
            raise _err(origin, where, f"must be a table, got {r!r}")
        _check_keys(origin, where, r, _ROTOR_KEYS, _ROTOR_KEYS)
        if r["unit"] != "m":
            raise _err(origin, f"{where}.unit", f"must be 'm', got {r['unit']!r}")
        pos = r["position"]
        if not (isinstance(pos, list) and len(pos) == 3):
            raise _err(origin, f"{where}.position", f"must be [x, y, z] in metres (body FRD), got {pos!r}")
        pos_t = tuple(_number(origin, f"{where}.position[{j}]", v) for j, v in enumerate(pos))
        if not isinstance(r["source"], str) or not r["source"].strip():
            raise _err(origin, f"{where}.source", f"must be a non-empty string, got {r['source']!r}")
        if not isinstance(r["spin"], str) or r["spin"] not in _SPINS:
            raise _err(origin, f"{where}.spin", f"must be 'cw' or 'ccw', got {r['spin']!r}")
        rotors.append(Rotor(position_m_frd=pos_t, spin=r["spin"]))  # type: ignore[arg-type]

    for key in ("mass", "k_thrust", "rotor_time_constant", "omega_max", "attitude_max"):
        if vals[key] <= 0:
            raise _err(origin, f"{key}.value", f"must be positive, got {vals[key]!r}")
    for key in ("k_torque", "k_hub", "rotor_inertia", "linear_drag", "angular_damping"):
        if vals[key] < 0:
            raise _err(origin, f"{key}.value", f"must not be negative, got {vals[key]!r}")
    if vals["attitude_max"] >= 90:
        raise _err(origin, "attitude_max.value", f"must be below 90 deg, got {vals['attitude_max']!r}")

    af = Airframe(
        name=head["name"],
        description=head["description"],
        layout=head["layout"],
        mass_kg=vals["mass"],
        inertia_kgm2=inertia,  # type: ignore[arg-type]
        k_thrust_N_per_radps2=vals["k_thrust"],
        k_torque_Nm_per_radps2=vals["k_torque"],
        k_hub_N_per_radps_mps=vals["k_hub"],
        rotor_inertia_kgm2=vals["rotor_inertia"],
        rotor_time_constant_s=vals["rotor_time_constant"],
        omega_max_radps=vals["omega_max"],
        attitude_max_rad=math.radians(vals["attitude_max"]),
        linear_drag_N_per_mps=vals["linear_drag"],
        angular_damping_Nm_per_radps=vals["angular_damping"],
        rotors=tuple(rotors),
        output=parse_output_table(origin, data["output"]) if "output" in data else DEFAULT_OUTPUT,
        controller_tuning=_controller_table(origin, data.get("controller", {})),
        sources=sources,
        path=origin,
    )
    if af.thrust_to_weight < MIN_THRUST_TO_WEIGHT:
        raise _err(
            origin,
            "k_thrust.value",
            f"gives thrust-to-weight {af.thrust_to_weight:.3f} at omega_max (k_thrust={vals['k_thrust']!r}, "
            f"omega_max={vals['omega_max']!r}, mass={vals['mass']!r}); at least {MIN_THRUST_TO_WEIGHT} is needed",
        )
    return af
