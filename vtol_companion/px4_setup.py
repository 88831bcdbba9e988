"""The PX4 parameters the ``px4`` output profile depends on, and the record of what ``px4-setup`` changed.

:func:`wanted_params` lists them for a vehicle: the Actuator-Set output functions on the motor outputs
(PWM_MAIN_FUNCi = 300 + i), Motor 1..n on the spare outputs n+1..2n (PX4's own mixer keeps computing them,
and the hand-back relays them onto the rotors: runtime/handback.py; in SITL PX4 also stops updating its
outputs without any Motor function), the disarm-on-ground timers off (COM_DISARM_PRFLT, COM_DISARM_LAND: PX4
would disarm under the companion's control), never prearmed (COM_PREARM_MODE 0: PX4 drives Actuator-Set outputs
while prearmed and disarmed) and, where wanted, arming without RC (COM_RC_IN_MODE 4). The
**setup record** (TOML, :data:`RECORD_FORMAT`) keeps each changed parameter's value from before the first
change, so a user can restore exactly what the vehicle had: one ``[[param]]`` table per parameter with
``name``, ``type`` (the MAV_PARAM_TYPE name PX4 reported), ``before`` (restore this) and ``after``.
"""

from __future__ import annotations

import math
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

from vtol_companion.errors import ConfigError

RECORD_FORMAT = "vtol-companion/px4-setup/1"
DEFAULT_RECORD = "px4-setup.toml"
ACTUATOR_SET_FUNCTION = 300  # PWM_MAIN_FUNCn = 300 + i: "Peripheral via Actuator Set i" (301..306)
MOTOR1_FUNCTION = 101
# PX4 applies a changed PWM_MAIN_FUNCn in its output module, not at the PARAM_SET: here (PX4 SITL, 8 starts)
# 0.0-1.0 s after the last echo, and only while disarmed. A run armed sooner keeps the old function on that
# output until the next disarm (the take-off gate then refuses to lift). No MAVLink message shows the applied
# function, so --apply waits this long after changing one.
OUTPUT_FUNCTION_SETTLE_S = 2.0
PARAM_TYPE_NAMES = ("UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32", "REAL32")


@dataclass(frozen=True)
class WantedParam:
    name: str
    value: float
    why: str


def wanted_params(n_rotors: int, *, no_rc: bool) -> list[WantedParam]:
    """What the px4 profile needs for ``n_rotors`` motors on outputs 1..n (see the module docstring)."""
    # Motor 1..n on spare outputs n+1..2n, first: PX4 applies output functions only while disarmed and rebuilds
    # its mapping only while some output has a Motor function (PX4 SITL stops its output module otherwise); in
    # flight these are how the hand-back reaches PX4's own mixer (they must drive nothing: leave them unconnected)
    out = [
        WantedParam(
            f"PWM_MAIN_FUNC{n_rotors + i}",
            MOTOR1_FUNCTION + i - 1,
            f"spare output {n_rotors + i}: Motor {i} (PX4's mixer, relayed by the hand-back; must be unconnected)",
        )
        for i in range(1, n_rotors + 1)
    ]
    out += [
        WantedParam(f"PWM_MAIN_FUNC{i}", ACTUATOR_SET_FUNCTION + i, f"output {i}: Actuator Set {i} (DO_SET_ACTUATOR)")
        for i in range(1, n_rotors + 1)
    ]
    out.append(WantedParam("COM_DISARM_PRFLT", -1.0, "no auto-disarm 10 s after arming without PX4's own take-off"))
    out.append(WantedParam("COM_DISARM_LAND", -1.0, "no land-detector disarm while the companion flies"))
    # PX4 drives Actuator-Set outputs while prearmed (FunctionActuatorSet allows prearm control; only Motor
    # functions do not): with a safety button or COM_PREARM_MODE 2 the rotors would take our values disarmed
    out.append(WantedParam("COM_PREARM_MODE", 0, "never prearmed: Actuator-Set outputs (the rotors) move only armed"))
    if no_rc:
        out.append(WantedParam("COM_RC_IN_MODE", 4, "arming without RC"))
    return out


def is_output_function(name: str) -> bool:
    """PWM_MAIN_FUNCn and the like: applied by PX4's output module later (:data:`OUTPUT_FUNCTION_SETTLE_S`)."""
    return "_FUNC" in name and name.split("_FUNC")[-1].isdigit()


def same_value(a: float, b: float) -> bool:
    return math.isclose(float(a), float(b), rel_tol=1e-6, abs_tol=1e-7)


@dataclass(frozen=True)
class ParamChange:
    name: str
    type: str  # MAV_PARAM_TYPE name
    before: float
    after: float


@dataclass(frozen=True)
class SetupRecord:
    vehicle_sysid: int
    changes: tuple[ParamChange, ...]
    connect: str = ""
    written_unix_s: float = 0.0

    def restore_list(self) -> list[tuple[str, float, str]]:
        """(name, value to restore, type name) for every change, in the order they were made."""
        return [(c.name, c.before, c.type) for c in self.changes]

    def merged(self, new: list[ParamChange]) -> SetupRecord:
        """This record plus ``new`` changes: a parameter changed before keeps its first ``before``."""
        by_name = {c.name: c for c in self.changes}
        for c in new:
            old = by_name.get(c.name)
            by_name[c.name] = ParamChange(c.name, c.type, old.before if old else c.before, c.after)
        kept = [by_name[c.name] for c in self.changes]
        added = [by_name[c.name] for c in new if c.name not in {k.name for k in self.changes}]
        return SetupRecord(self.vehicle_sysid, tuple(kept + added), self.connect, self.written_unix_s)


def _toml_number(v: float, type_name: str) -> str:
    return repr(float(v)) if type_name == "REAL32" else str(int(v))


def record_text(rec: SetupRecord) -> str:
    lines = [
        "# written by `vtol-companion px4-setup --apply`: each parameter it changed, with the value from before",
        "# the first change (`before`, what a hand-back restores) and the value it set (`after`)",
        f'format = "{RECORD_FORMAT}"',
        f"vehicle_sysid = {rec.vehicle_sysid}",
        f'connect = "{rec.connect}"',
        f"written_unix_s = {rec.written_unix_s!r}",
    ]
    for c in rec.changes:
        lines += [
            "",
            "[[param]]",
            f'name = "{c.name}"',
            f'type = "{c.type}"',
            f"before = {_toml_number(c.before, c.type)}",
            f"after = {_toml_number(c.after, c.type)}",
        ]
    return "\n".join(lines) + "\n"


def write_record(path: str | Path, rec: SetupRecord) -> None:
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    try:
        tmp.write_text(record_text(rec), encoding="utf-8")
        tmp.replace(p)  # never a half-written record
    except OSError as exc:
        raise ConfigError(f"px4-setup record {p}: cannot write ({exc.strerror or exc})") from None


def _field(origin: str, table: dict, key: str, kind: type | tuple[type, ...]) -> object:
    if key not in table:
        raise ConfigError(f"px4-setup record {origin}: field '{key}' is missing")
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, kind):
        raise ConfigError(f"px4-setup record {origin}: field '{key}' has the wrong type, got {v!r}")
    return v


def load_record(path: str | Path) -> SetupRecord:
    """Read and validate a setup record; ConfigError naming the field."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"px4-setup record {p}: file not found") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"px4-setup record {p}: cannot read ({exc})") from None
    origin = str(p)
    if data.get("format") != RECORD_FORMAT:
        got = data.get("format")
        raise ConfigError(f"px4-setup record {origin}: field 'format' must be {RECORD_FORMAT!r}, got {got!r}")
    sysid = _field(origin, data, "vehicle_sysid", int)
    changes = []
    for i, t in enumerate(data.get("param", [])):
        where = f"{origin} param[{i}]"
        name = _field(where, t, "name", str)
        type_name = _field(where, t, "type", str)
        if type_name not in PARAM_TYPE_NAMES:
            names = ", ".join(PARAM_TYPE_NAMES)
            raise ConfigError(f"px4-setup record {where}: field 'type' must be one of {names}, got {type_name!r}")
        before = _field(where, t, "before", (int, float))
        after = _field(where, t, "after", (int, float))
        changes.append(ParamChange(str(name), str(type_name), float(before), float(after)))
    return SetupRecord(
        int(sysid),  # type: ignore[arg-type]
        tuple(changes),
        str(data.get("connect", "")),
        float(data.get("written_unix_s", 0.0)),
    )


def new_record(vehicle_sysid: int, connect: str) -> SetupRecord:
    return SetupRecord(vehicle_sysid, (), connect, time.time())
