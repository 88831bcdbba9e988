"""What the vehicle tells the controller, as the project's own types, and the rules a value must pass.

The MAVLink codec (``vtol_companion.mavlink.codec``) turns frames into these values; everything inward of
the MAVLink boundary (the pure control core, log replay, the tests) sees only these types. Pure: no
pymavlink, no sockets. The telemetry builders take a message's fields in pymavlink's ``fieldnames`` order
so the codec's pymavlink path and its struct fast path share them (and so their rejections agree).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from vtol_companion.fastinit import frozen_init

# MAVLink identifiers the inward side needs (the common dialect's values; tests/test_adapter_fastpath.py
# checks them against pymavlink's).
COMPANION_COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
AUTOPILOT_COMPID = 1  # MAV_COMP_ID_AUTOPILOT1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_LANDED_STATE_ON_GROUND = 1  # EXTENDED_SYS_STATE.landed_state


@frozen_init
@dataclass(frozen=True)
class Attitude:
    """ATTITUDE (#30): ZYX Euler angles (rad) and body rates p, q, r (rad/s)."""

    t_boot_ns: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    p_radps: float
    q_radps: float
    r_radps: float


@frozen_init
@dataclass(frozen=True)
class LocalPosition:
    """LOCAL_POSITION_NED (#32): position (m) and velocity (m/s) in the local NED frame."""

    t_boot_ns: int
    x_m: float
    y_m: float
    z_m: float
    vx_mps: float
    vy_mps: float
    vz_mps: float


@dataclass(frozen=True)
class ActuatorOutputStatus:
    """ACTUATOR_OUTPUT_STATUS (#375): what the outputs were last set to (``active`` of them)."""

    t_boot_ns: int
    active: int
    actuator: tuple[float, ...]


@dataclass(frozen=True)
class Heartbeat:
    type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass(frozen=True)
class CommandAck:
    command: int
    result: int


@dataclass(frozen=True)
class Timesync:
    tc1: int
    ts1: int


@dataclass(frozen=True)
class StatusText:
    severity: int
    text: str


@dataclass(frozen=True)
class MessageInterval:
    message_id: int
    interval_us: int


@dataclass(frozen=True)
class ParamValue:
    """PARAM_VALUE: one parameter as the vehicle reports it. ``value`` is an int for the integer types (decoded
    from the bytes of the float field, as PX4 sends them) and a float for REAL32."""

    name: str
    value: int | float
    param_type: int  # MAV_PARAM_TYPE_*
    index: int
    count: int


Telemetry = (
    Attitude | LocalPosition | ActuatorOutputStatus | Heartbeat | CommandAck | Timesync | StatusText | ParamValue
)


@dataclass(frozen=True)
class DecodedFrame:
    """One complete MAVLink frame: the exact bytes, who sent it, and what it says.

    ``telemetry`` is the project-typed value for the messages the runtime uses, or None (other messages,
    and messages rejected because a field was not finite or not physically plausible: ``rejected`` says why).
    """

    raw: bytes
    msg_name: str
    msg_id: int
    sysid: int
    compid: int
    seq: int
    fields: dict
    telemetry: Any = None
    rejected: str = ""


def _all_finite(values: Iterable[float]) -> bool:
    return all(math.isfinite(v) for v in values)


# Physical plausibility of what the controller flies on. A finite but impossible value (roll 1e9 rad, a rate
# beyond any MEMS gyro's range, z 3e38 m) is a corrupt or spoofed frame, never a state to act on.
MAX_ANGLE_RAD = math.pi + 1e-3  # roll, yaw in [-pi, pi] (yaw also accepted in [0, 2 pi], see below)
MAX_PITCH_RAD = math.pi / 2 + 1e-3
MAX_RATE_RADPS = 35.0  # 2000 deg/s, the largest common gyro range
MAX_POSITION_M = 1.0e6
MAX_SPEED_MPS = 300.0


def attitude_plausible(roll: float, pitch: float, yaw: float, p: float, q: float, r: float) -> bool:
    return (
        abs(roll) <= MAX_ANGLE_RAD
        and abs(pitch) <= MAX_PITCH_RAD
        and -MAX_ANGLE_RAD <= yaw <= 2 * MAX_ANGLE_RAD
        and abs(p) <= MAX_RATE_RADPS
        and abs(q) <= MAX_RATE_RADPS
        and abs(r) <= MAX_RATE_RADPS
    )


# The builders below return (telemetry value or None, rejection reason "nonfinite"/"implausible" or "").
def attitude_telemetry(
    time_boot_ms: int, roll: float, pitch: float, yaw: float, p: float, q: float, r: float
) -> tuple[Any, str]:
    # One float32 field each: their sum cannot overflow a double, so it is finite exactly when every field is
    # (one addition chain instead of six isfinite calls: this runs for every ATTITUDE at the loop rate).
    if not math.isfinite(roll + pitch + yaw + p + q + r):
        return None, "nonfinite"
    if not attitude_plausible(roll, pitch, yaw, p, q, r):
        return None, "implausible"
    return Attitude(int(time_boot_ms) * 1_000_000, roll, pitch, yaw, p, q, r), ""


def local_position_telemetry(
    time_boot_ms: int, x: float, y: float, z: float, vx: float, vy: float, vz: float
) -> tuple[Any, str]:
    if not math.isfinite(x + y + z + vx + vy + vz):  # float32 fields: see attitude_telemetry
        return None, "nonfinite"
    if max(abs(x), abs(y), abs(z)) > MAX_POSITION_M or max(abs(vx), abs(vy), abs(vz)) > MAX_SPEED_MPS:
        return None, "implausible"
    return LocalPosition(int(time_boot_ms) * 1_000_000, x, y, z, vx, vy, vz), ""


def actuator_output_status_telemetry(time_usec: int, active: int, actuator: Sequence[float]) -> tuple[Any, str]:
    active = int(active)
    vals = tuple(float(v) for v in actuator[: max(0, min(active, 32))])
    if not _all_finite(vals):
        return None, "nonfinite"
    return ActuatorOutputStatus(int(time_usec) * 1000, active, vals), ""


def no_telemetry(*_fields: Any) -> tuple[Any, str]:
    return None, ""


def heartbeat_telemetry(
    mav_type: int, autopilot: int, base_mode: int, custom_mode: int, system_status: int, mavlink_version: int = 0
) -> tuple[Any, str]:
    return Heartbeat(mav_type, autopilot, base_mode, custom_mode, system_status), ""
