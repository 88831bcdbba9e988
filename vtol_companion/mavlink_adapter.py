"""The one MAVLink boundary of vtol_companion: links, a pure frame decoder/encoder, and the stateful adapter.

Everything MAVLink-specific stops here. Inward, the runtime sees the project's own telemetry types
(:class:`Attitude`, :class:`LocalPosition`, ...) and outward it hands normalised motor commands c in [0, 1];
this module turns them into the three output profiles of DESIGN.md §4.

Three layers, so that log replay can use the middle one without sockets:

* links (:func:`open_link`): UDP in/out, TCP and serial byte pipes, all non-blocking. They are written on
  plain sockets / termios rather than ``mavutil.mavlink_connection`` because the loop needs a non-blocking
  read that returns *everything* pending, a file descriptor to wait on, and kernel receive timestamps;
  pymavlink is used for what it is good at, packing and parsing frames.
* :class:`FrameDecoder` / :func:`decode_frame` / :class:`FrameEncoder`: pure bytes <-> values.
* :class:`MavlinkAdapter`: identity, heartbeat, stream-rate requests and their supervision, command/ACK
  tracking with timeouts, TIMESYNC, the output-follow check of the ``px4`` profile.
"""

from __future__ import annotations

import errno
import math
import operator
import os
import re
import socket
import struct
import termios
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

# pymavlink picks MAVLink 1 or 2 from this variable at import time; it must be set before the import.
os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2

from vtol_companion.errors import ConfigError, LinkError

COMPANION_COMPID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
AUTOPILOT_COMPID = mavlink2.MAV_COMP_ID_AUTOPILOT1  # 1
PROFILES = ("hil", "px4", "px4-legacy")

MSG_ID = {
    "ATTITUDE": mavlink2.MAVLINK_MSG_ID_ATTITUDE,
    "ATTITUDE_QUATERNION": mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "LOCAL_POSITION_NED": mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "ACTUATOR_OUTPUT_STATUS": mavlink2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS,
    "HIL_ACTUATOR_CONTROLS": mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS,
    "SET_ACTUATOR_CONTROL_TARGET": mavlink2.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET,
    "COMMAND_LONG": mavlink2.MAVLINK_MSG_ID_COMMAND_LONG,
}
MAV_CMD_COMPONENT_ARM_DISARM = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM
MAV_CMD_SET_MESSAGE_INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
MAV_CMD_DO_SET_ACTUATOR = mavlink2.MAV_CMD_DO_SET_ACTUATOR
MAV_RESULT_ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
MAV_RESULT_IN_PROGRESS = mavlink2.MAV_RESULT_IN_PROGRESS


def message_id(name: str) -> int:
    """MAVLink message id of a common-dialect message name (ConfigError naming it if there is none)."""
    mid = MSG_ID.get(name, getattr(mavlink2, f"MAVLINK_MSG_ID_{name}", None))
    if not isinstance(mid, int):
        raise ConfigError(f"MAVLink message {name!r}: not in the common dialect")
    return mid


def mav_result_name(result: int) -> str:
    entry = mavlink2.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT({result})"


def mav_cmd_name(command: int) -> str:
    entry = mavlink2.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD({command})"


# --------------------------------------------------------------------------------------------------
# Telemetry types (what the rest of the project sees)
# --------------------------------------------------------------------------------------------------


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
        return bool(self.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass(frozen=True)
class CommandAck:
    command: int
    result: int

    @property
    def result_name(self) -> str:
        return mav_result_name(self.result)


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


Telemetry = Attitude | LocalPosition | ActuatorOutputStatus | Heartbeat | CommandAck | Timesync | StatusText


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


def _finite_json(value: Any) -> Any:
    """JSON-safe copy of a pymavlink field: NaN/inf -> None, bytes -> list of ints."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, bytes | bytearray):
        return list(value)
    if isinstance(value, list | tuple):
        return [_finite_json(v) for v in value]
    return value


def _all_finite(values: Iterable[float]) -> bool:
    return all(math.isfinite(v) for v in values)


# Physical plausibility of what the controller flies on. A finite but impossible value (roll 1e9 rad, a rate
# beyond any MEMS gyro's range, z 3e38 m) is a corrupt or spoofed frame, never a state to act on.
MAX_ANGLE_RAD = math.pi + 1e-3  # roll, yaw in [-pi, pi] (yaw also accepted in [0, 2 pi], see below)
MAX_PITCH_RAD = math.pi / 2 + 1e-3
MAX_RATE_RADPS = 35.0  # 2000 deg/s, the largest common gyro range
MAX_POSITION_M = 1.0e6
MAX_SPEED_MPS = 300.0


def _attitude_plausible(roll: float, pitch: float, yaw: float, p: float, q: float, r: float) -> bool:
    return (
        abs(roll) <= MAX_ANGLE_RAD
        and abs(pitch) <= MAX_PITCH_RAD
        and -MAX_ANGLE_RAD <= yaw <= 2 * MAX_ANGLE_RAD
        and abs(p) <= MAX_RATE_RADPS
        and abs(q) <= MAX_RATE_RADPS
        and abs(r) <= MAX_RATE_RADPS
    )


# The telemetry builders take the message's fields in pymavlink's ``fieldnames`` order, as decoded values
# (NaN/inf kept), so the pymavlink path (_to_telemetry) and the struct fast path (FrameDecoder) share them.
def _attitude_telemetry(
    time_boot_ms: int, roll: float, pitch: float, yaw: float, p: float, q: float, r: float
) -> tuple[Any, str]:
    # One float32 field each: their sum cannot overflow a double, so it is finite exactly when every field is
    # (one addition chain instead of six isfinite calls: this runs for every ATTITUDE at the loop rate).
    if not math.isfinite(roll + pitch + yaw + p + q + r):
        return None, "nonfinite"
    if not _attitude_plausible(roll, pitch, yaw, p, q, r):
        return None, "implausible"
    return Attitude(int(time_boot_ms) * 1_000_000, roll, pitch, yaw, p, q, r), ""


def _local_position_telemetry(
    time_boot_ms: int, x: float, y: float, z: float, vx: float, vy: float, vz: float
) -> tuple[Any, str]:
    if not math.isfinite(x + y + z + vx + vy + vz):  # float32 fields: see _attitude_telemetry
        return None, "nonfinite"
    if max(abs(x), abs(y), abs(z)) > MAX_POSITION_M or max(abs(vx), abs(vy), abs(vz)) > MAX_SPEED_MPS:
        return None, "implausible"
    return LocalPosition(int(time_boot_ms) * 1_000_000, x, y, z, vx, vy, vz), ""


def _actuator_output_status_telemetry(time_usec: int, active: int, actuator: Sequence[float]) -> tuple[Any, str]:
    active = int(active)
    vals = tuple(float(v) for v in actuator[: max(0, min(active, 32))])
    if not _all_finite(vals):
        return None, "nonfinite"
    return ActuatorOutputStatus(int(time_usec) * 1000, active, vals), ""


def _no_telemetry(*_fields: Any) -> tuple[Any, str]:
    return None, ""


def _heartbeat_telemetry(
    mav_type: int, autopilot: int, base_mode: int, custom_mode: int, system_status: int, mavlink_version: int = 0
) -> tuple[Any, str]:
    return Heartbeat(mav_type, autopilot, base_mode, custom_mode, system_status), ""


def _to_telemetry(msg: Any) -> tuple[Any, str]:
    """pymavlink message -> (telemetry value or None, rejection reason "nonfinite"/"implausible" or "")."""
    name = msg.get_type()
    if name == "ATTITUDE":
        return _attitude_telemetry(
            msg.time_boot_ms, msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed
        )
    if name == "LOCAL_POSITION_NED":
        return _local_position_telemetry(msg.time_boot_ms, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
    if name == "ACTUATOR_OUTPUT_STATUS":
        return _actuator_output_status_telemetry(msg.time_usec, msg.active, msg.actuator)
    if name == "HEARTBEAT":
        return _heartbeat_telemetry(msg.type, msg.autopilot, msg.base_mode, msg.custom_mode, msg.system_status)
    if name == "COMMAND_ACK":
        return CommandAck(int(msg.command), int(msg.result)), ""
    if name == "TIMESYNC":
        return Timesync(int(msg.tc1), int(msg.ts1)), ""
    if name == "STATUSTEXT":
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
        return StatusText(int(msg.severity), text.rstrip("\x00")), ""
    if name == "MESSAGE_INTERVAL":
        return MessageInterval(int(msg.message_id), int(msg.interval_us)), ""
    return None, ""


def _fields(msg: Any) -> dict:
    """JSON-safe field dict (this runs for every frame at the loop rate: plain types take the fast path)."""
    out = {}
    for k, v in msg.to_dict().items():
        t = type(v)
        if t is float:
            out[k] = v if v - v == 0.0 else None  # v - v is nan exactly for nan and +-inf
        elif t is int or t is str:
            out[k] = v
        else:
            out[k] = _finite_json(v)
    del out["mavpackettype"]
    return out


def _frame_from_msg(msg: Any) -> DecodedFrame:
    fields = _fields(msg)
    telemetry, rejected = _to_telemetry(msg)
    return DecodedFrame(
        raw=bytes(msg.get_msgbuf()),
        msg_name=msg.get_type(),
        msg_id=msg.get_msgId(),
        sysid=msg.get_srcSystem(),
        compid=msg.get_srcComponent(),
        seq=msg.get_seq(),
        fields=fields,
        telemetry=telemetry,
        rejected=rejected,
    )


def _frame_ends(data: bytes) -> list[int] | None:
    """The end offsets of the frames when ``data`` is a sequence of complete MAVLink 1/2 frames by their length
    fields (CRC unchecked), else None. The decoder's fast path walks these same frames."""
    ends: list[int] = []
    i, n = 0, len(data)
    if n == 0:
        return None
    while i < n:
        magic = data[i]
        if magic == 0xFD:
            if n - i < 12:
                return None
            i += 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
        elif magic == 0xFE:
            if n - i < 8:
                return None
            i += 8 + data[i + 1]
        else:
            return None
        ends.append(i)
    return ends if i == n else None


def _crc16_mcrf4xx(data: bytes) -> int:
    """MAVLink's CRC-16/MCRF4XX of ``data`` (pymavlink's x25crc: fastcrc's C implementation when installed)."""
    return mavlink2.x25crc(data).crc


_crc16: Any = _crc16_mcrf4xx
if getattr(mavlink2, "mcrf4xx", None) is not None:  # the function x25crc wraps: one Python call less per frame
    _crc16 = mavlink2.mcrf4xx


@dataclass(frozen=True)
class _HotRx:
    """What the decoder's fast path needs of one hot message type, taken from pymavlink's generated class."""

    msg_id: int
    msg_name: str
    crc_extra: bytes  # one byte, appended to the CRC'd bytes
    unpacker: struct.Struct  # wire order, full (untruncated) payload
    wire_len: int
    fieldnames: tuple[str, ...]  # to_dict() order
    # per fieldnames entry (start, count) in the unpacked wire tuple, count > 1 an array (a list, as pymavlink
    # gives it); None when the wire tuple already is the fieldnames order without arrays
    layout: tuple[tuple[int, int], ...] | None
    wire_floats: Any  # unpacked wire tuple -> tuple of its float elements; None without any
    telemetry: Any  # builder(*values in fieldnames order) -> (telemetry, rejected)


def _tuple_getter(indices: list[int]) -> Any:
    """values -> tuple of values[k] for k in indices (itemgetter returns a bare value for one index)."""
    if len(indices) == 1:
        k = indices[0]
        return lambda values: (values[k],)
    return operator.itemgetter(*indices)


def _hot_rx(cls: Any, telemetry: Any) -> _HotRx:
    zeros = cls.unpacker.unpack(bytes(cls.unpacker.size))
    if any(not isinstance(v, int | float) for v in zeros):
        raise AssertionError(f"{cls.msgname}: fast path supports numeric fields only (no char arrays)")
    # pymavlink's MAVLink.decode regrouping: field i of fieldnames is wire field orders[i], whose elements
    # start at the sum of the wire lengths before it; arrays of length 1 come out as a bare value there too.
    layout = tuple((sum(cls.lengths[: cls.orders[i]]), cls.lengths[cls.orders[i]]) for i in range(len(cls.fieldnames)))
    floats = [k for k, v in enumerate(zeros) if isinstance(v, float)]
    return _HotRx(
        msg_id=cls.id,
        msg_name=cls.msgname,
        crc_extra=bytes([cls.crc_extra]),
        unpacker=cls.unpacker,
        wire_len=cls.unpacker.size,
        fieldnames=tuple(cls.fieldnames),
        layout=None if layout == tuple((k, 1) for k in range(len(zeros))) else layout,
        wire_floats=_tuple_getter(floats) if floats else None,
        telemetry=telemetry,
    )


# The frames that arrive every tick (ATTITUDE at the loop rate, ATTITUDE_QUATERNION at the SITL's and many
# autopilots' default 250 Hz) or often; everything else takes pymavlink.
_HOT_RX: dict[int, _HotRx] = {
    h.msg_id: h
    for h in (
        _hot_rx(mavlink2.MAVLink_attitude_message, _attitude_telemetry),
        _hot_rx(mavlink2.MAVLink_attitude_quaternion_message, _no_telemetry),
        _hot_rx(mavlink2.MAVLink_local_position_ned_message, _local_position_telemetry),
        _hot_rx(mavlink2.MAVLink_actuator_output_status_message, _actuator_output_status_telemetry),
        _hot_rx(mavlink2.MAVLink_heartbeat_message, _heartbeat_telemetry),
    )
}
_BAD_CRC = object()  # marker in the fast path's per-datagram output list


class FrameDecoder:
    """Stream decoder: bytes in (datagrams or serial chunks), complete frames out. Pure, no I/O.

    Bad CRCs and garbage are skipped and counted, never raised; frames with non-finite telemetry fields
    are returned (so they are recorded) with ``telemetry=None`` and ``rejected="nonfinite"``; so are finite
    but impossible ATTITUDE / LOCAL_POSITION_NED values (``rejected="implausible"``).
    """

    def __init__(self, datagrams: bool = False, signing_key: Any = None, fast_path: bool = True) -> None:
        self._mav = mavlink2.MAVLink(None, 0, 0)
        self._mav.robust_parsing = True
        # With a signing key (docs/signing.md) only correctly signed, fresh frames are decoded; the rest
        # become BAD_DATA "Invalid signature" inside pymavlink and are counted as signature_rejected.
        self.verifier = None
        if signing_key is not None:
            from vtol_companion.security import CONTROLLER_UNSIGNED_ALLOWED_MSG_IDS, install_signing

            self.verifier = install_signing(
                self._mav, signing_key, allowed_unsigned_msg_ids=CONTROLLER_UNSIGNED_ALLOWED_MSG_IDS
            )
        # A UDP datagram carries whole frames: a partial frame at its end is garbage, and keeping it would
        # swallow the start of the next (genuine) datagram. Streams (serial, TCP) must keep it.
        self.datagrams = datagrams
        self.counters: dict[str, int] = {
            "frames": 0,
            "bad_data": 0,
            "nonfinite": 0,
            "implausible": 0,
            "signature_rejected": 0,
        }
        # Unsigned UDP links decode the hot frames (_HOT_RX: ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
        # ACTUATOR_OUTPUT_STATUS, HEARTBEAT) with struct instead of pymavlink's per-frame Python parser: same
        # DecodedFrames and counters (tests/test_adapter_fastpath.py compares the two), less than half the time
        # hot (`vtol-companion bench --only codec`). ``fast_path=False`` forces pymavlink throughout.
        self.fast_path = fast_path and datagrams and self.verifier is None

    def signing_stats(self) -> dict[str, int]:
        """Signature counters (empty without a key): signed_ok, bad_signature, replayed, stale, rejected."""
        if self.verifier is None:
            return {}
        from vtol_companion.security import signing_stats

        return signing_stats(self._mav, self.verifier)

    def _reset(self) -> None:
        if self._mav.buf_len() > 0:
            self.counters["bad_data"] += 1
        self._clear_parser()

    def _clear_parser(self) -> None:
        mav = self._mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def feed(self, data: bytes) -> list[DecodedFrame]:
        if self.datagrams:
            self._reset()
            ends = _frame_ends(data)
            if ends is None:
                # An autopilot's datagram is whole frames back to back; anything else is dropped whole and
                # counted once. (pymavlink walks garbage byte by byte in Python, ~1 ms per 1.5 kB: a forged-
                # source flood of it starved the loop -- tests/test_fuzz_live.py with 100,000 datagrams.)
                self.counters["bad_data"] += 1
                return []
            if self.fast_path:
                return self._feed_tiled_fast(data, ends)
        return self._feed_pymavlink(data)

    def _feed_tiled_fast(self, data: bytes, ends: list[int]) -> list[DecodedFrame]:
        """A tiled datagram, frame by frame in order: hot unsigned MAVLink 2 frames by struct, the rest (runs of
        consecutive other frames) through pymavlink. Output and counters equal :meth:`_feed_pymavlink`'s."""
        items: list[Any] = []  # DecodedFrame, pymavlink message or _BAD_CRC, in datagram order
        mav = self._mav
        hot = _HOT_RX
        i = 0
        slow_from = -1  # start of the current run of frames for pymavlink
        try:
            for end in ends:
                # unsigned MAVLink 2 (incompat_flags 0) of a hot type: struct; anything else: pymavlink
                spec = (
                    hot.get(data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16)
                    if data[i] == 0xFD and data[i + 2] == 0
                    else None
                )
                if spec is None:
                    if slow_from < 0:
                        slow_from = i
                else:
                    if slow_from >= 0:
                        items.extend(mav.parse_buffer(data[slow_from:i]) or ())
                        slow_from = -1
                    items.append(self._decode_hot(data, i, end, spec))
                i = end
            if slow_from >= 0:
                items.extend(mav.parse_buffer(data[slow_from:]) or ())
        except Exception:
            # pymavlink raised on some frame: redo the whole datagram its way from a fresh parser, so the
            # outcome (everything of the datagram dropped, bad_data counted once) is exactly the slow path's.
            self._clear_parser()
            return self._feed_pymavlink(data)
        out: list[DecodedFrame] = []
        counters = self.counters
        for item in items:
            if item is _BAD_CRC:
                counters["bad_data"] += 1
                continue
            if not isinstance(item, DecodedFrame):
                if item.get_type() == "BAD_DATA":
                    counters["bad_data"] += 1
                    continue
                item = _frame_from_msg(item)
            counters["frames"] += 1
            if item.rejected:
                counters[item.rejected] += 1
            out.append(item)
        return out

    def _decode_hot(self, data: bytes, i: int, end: int, spec: _HotRx) -> Any:
        """One unsigned MAVLink 2 frame data[i:end] of a hot type -> DecodedFrame, or _BAD_CRC."""
        mav = self._mav
        mav.total_bytes_received += end - i  # pymavlink's own statistics, as its parser would keep them
        mav.total_packets_received += 1
        if _crc16(data[i + 1 : end - 2] + spec.crc_extra) != data[end - 2] | data[end - 1] << 8:
            mav.total_receive_errors += 1
            return _BAD_CRC
        payload = data[i + 10 : end - 2]
        short = spec.wire_len - len(payload)
        if short > 0:  # MAVLink 2 drops trailing zero bytes of the payload: put them back
            payload += bytes(short)
        elif short < 0:  # longer than this dialect knows (newer extensions): pymavlink ignores the rest
            payload = payload[: spec.wire_len]
        wire = spec.unpacker.unpack(payload)
        vals: Any = wire
        if spec.layout is not None:
            vals = [wire[a] if k == 1 else list(wire[a : a + k]) for a, k in spec.layout]
        fields = dict(zip(spec.fieldnames, vals, strict=True))
        # One sum screens every float: finite means all are (then ``fields`` is already JSON-safe); NaN, inf or
        # an overflowing sum of doubles take the exact per-value conversion _fields applies (NaN/inf -> None).
        if spec.wire_floats is not None and not math.isfinite(sum(spec.wire_floats(wire))):
            fields = {k: _finite_json(v) for k, v in fields.items()}
        telemetry, rejected = spec.telemetry(*vals)
        # positional: raw, msg_name, msg_id, sysid, compid, seq, fields, telemetry, rejected
        return DecodedFrame(
            bytes(data[i:end]), spec.msg_name, spec.msg_id, data[i + 5], data[i + 6], data[i + 4], fields, telemetry,
            rejected,
        )  # fmt: skip

    def _feed_pymavlink(self, data: bytes) -> list[DecodedFrame]:
        out: list[DecodedFrame] = []
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed input even in robust mode
            self.counters["bad_data"] += 1
            return out
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                if self.verifier is not None and "signature" in str(getattr(msg, "reason", "")):
                    self.counters["signature_rejected"] += 1
                else:
                    self.counters["bad_data"] += 1
                continue
            frame = _frame_from_msg(msg)
            self.counters["frames"] += 1
            if frame.rejected:
                self.counters[frame.rejected] += 1
            out.append(frame)
        return out


def decode_frame(raw: bytes) -> DecodedFrame | None:
    """Decode one recorded frame on its own (log replay): the same conversion the live decoder applies."""
    frames = FrameDecoder().feed(raw)
    return frames[0] if frames else None


# --------------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------------


def legacy_mixer_matrix(rotor_positions_m_frd: Sequence[Sequence[float]], spin_signs: Sequence[int]) -> np.ndarray:
    """The px4-legacy normalised wrench matrix M_n (4 x N): rows roll, pitch, yaw, thrust (COMMON.md)."""
    pos = np.asarray(rotor_positions_m_frd, dtype=float)
    s = np.asarray(spin_signs, dtype=float)
    n = len(s)
    sx = float(np.sum(np.abs(pos[:, 0]))) / 2.0
    sy = float(np.sum(np.abs(pos[:, 1]))) / 2.0
    if sx <= 0 or sy <= 0:
        raise LinkError("px4-legacy profile needs rotors off both body axes (roll and pitch arms)")
    return np.vstack([-pos[:, 1] / sy, pos[:, 0] / sx, -s / (n / 2.0), np.full(n, 1.0 / n)])


_U16 = struct.Struct("<H")
# Wire-order payload layouts (pymavlink's unpacker of each class: fields sorted by type size).
_COMMAND_LONG = mavlink2.MAVLink_command_long_message.unpacker  # param1..7, command, target sys/comp, confirmation
_HIL_ACTUATOR_CONTROLS = mavlink2.MAVLink_hil_actuator_controls_message.unpacker  # time_usec, flags, controls, mode
_SET_ACTUATOR_CONTROL_TARGET = mavlink2.MAVLink_set_actuator_control_target_message.unpacker  # t, controls, grp, tgt


class FrameEncoder:
    """Packs the companion's outgoing frames with its identity (sysid of the vehicle, compid 191).

    The per-tick frames (HIL_ACTUATOR_CONTROLS, COMMAND_LONG, SET_ACTUATOR_CONTROL_TARGET) are packed with
    struct directly, byte-identical to pymavlink's MAVLink 2 packing and on the same sequence counter, unless
    the link is signed or ``fast_path=False`` (tests/test_adapter_fastpath.py compares the two).
    """

    def __init__(
        self, sysid: int, compid: int = COMPANION_COMPID, signing_key: Any = None, fast_path: bool = True
    ) -> None:
        if not 1 <= sysid <= 255:
            raise LinkError(f"sysid: {sysid} out of range 1..255")
        self._mav = mavlink2.MAVLink(None, sysid, compid)
        self.sysid = sysid
        self.compid = compid
        if signing_key is not None:  # every frame packed from here on is signed
            from vtol_companion.security import CONTROLLER_UNSIGNED_ALLOWED_MSG_IDS, install_signing

            install_signing(self._mav, signing_key, allowed_unsigned_msg_ids=CONTROLLER_UNSIGNED_ALLOWED_MSG_IDS)
        self.fast_path = fast_path and signing_key is None
        # Header bytes 5..9 (sysid, compid, msg id) and the CRC-extra byte of each fast-packed message.
        self._fast_tail = {
            cls.id: (struct.pack("<BBHB", sysid, compid, cls.id & 0xFFFF, cls.id >> 16), bytes([cls.crc_extra]))
            for cls in (
                mavlink2.MAVLink_hil_actuator_controls_message,
                mavlink2.MAVLink_command_long_message,
                mavlink2.MAVLink_set_actuator_control_target_message,
            )
        }

    def _pack(self, msg: Any) -> bytes:
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        return bytes(buf)

    def _pack_fast(self, msg_id: int, payload: bytes) -> bytes:
        """An unsigned MAVLink 2 frame exactly as pymavlink's MAVLink_message._pack builds it, then seq + 1."""
        mav = self._mav
        tail, crc_extra = self._fast_tail[msg_id]
        # MAVLink 2 drops trailing zero bytes of the payload, but pymavlink keeps at least one byte.
        body = payload.rstrip(b"\x00") or payload[:1]
        frame = bytes((0xFD, len(body), 0, 0, mav.seq)) + tail + body
        mav.seq = (mav.seq + 1) % 256
        return frame + _U16.pack(_crc16(frame[1:] + crc_extra))

    def heartbeat(self) -> bytes:
        return self._pack(
            self._mav.heartbeat_encode(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE
            )
        )

    def command_long(
        self, target: tuple[int, int], command: int, params: Sequence[float], confirmation: int = 0
    ) -> bytes:
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        if self.fast_path:
            payload = _COMMAND_LONG.pack(*p[:7], command, target[0], target[1], confirmation)
            return self._pack_fast(mavlink2.MAVLINK_MSG_ID_COMMAND_LONG, payload)
        return self._pack(self._mav.command_long_encode(target[0], target[1], command, confirmation, *p[:7]))

    def timesync(self, tc1: int, ts1: int) -> bytes:
        return self._pack(self._mav.timesync_encode(tc1, ts1))

    def hil_actuator_controls(self, motor_cmd_norm: np.ndarray, time_usec: int, armed: bool) -> bytes:
        controls = [0.0] * 16
        controls[: len(motor_cmd_norm)] = [float(v) for v in motor_cmd_norm]
        mode = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        if self.fast_path:
            payload = _HIL_ACTUATOR_CONTROLS.pack(time_usec, 0, *controls[:16], mode)
            return self._pack_fast(mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS, payload)
        return self._pack(self._mav.hil_actuator_controls_encode(time_usec, controls, mode, 0))

    def do_set_actuator(self, target: tuple[int, int], motor_cmd_norm: np.ndarray) -> bytes:
        # PX4 maps actuator values -1..1 linearly onto the output range; NaN leaves an output untouched.
        vals = [2.0 * float(c) - 1.0 for c in motor_cmd_norm] + [math.nan] * (6 - len(motor_cmd_norm))
        return self.command_long(target, MAV_CMD_DO_SET_ACTUATOR, [*vals[:6], 0.0])

    def set_actuator_control_target(self, target: tuple[int, int], wrench_norm: np.ndarray, time_usec: int) -> bytes:
        controls = [0.0] * 8
        controls[:4] = [float(v) for v in wrench_norm]
        if self.fast_path:
            payload = _SET_ACTUATOR_CONTROL_TARGET.pack(time_usec, *controls[:8], 0, target[0], target[1])
            return self._pack_fast(mavlink2.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET, payload)
        return self._pack(self._mav.set_actuator_control_target_encode(time_usec, 0, target[0], target[1], controls))


# --------------------------------------------------------------------------------------------------
# Links
# --------------------------------------------------------------------------------------------------


class Link(Protocol):
    """A non-blocking byte pipe to the vehicle."""

    url: str

    def fileno(self) -> int: ...

    def read_available(self) -> list[tuple[bytes, int | None, Any]]:
        """Every pending chunk: (bytes, kernel receive time in Unix ns or None, source address or None)."""
        ...

    def write(self, data: bytes) -> bool: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class ConnectionSpec:
    kind: str  # "udpin" | "udpout" | "tcp" | "serial"
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0


_BAUDS = {
    9600: termios.B9600,
    19200: termios.B19200,
    38400: termios.B38400,
    57600: termios.B57600,
    115200: termios.B115200,
    230400: termios.B230400,
    460800: getattr(termios, "B460800", 0),
    500000: getattr(termios, "B500000", 0),
    921600: getattr(termios, "B921600", 0),
    1000000: getattr(termios, "B1000000", 0),
    1500000: getattr(termios, "B1500000", 0),
    2000000: getattr(termios, "B2000000", 0),
    3000000: getattr(termios, "B3000000", 0),
}
DEFAULT_SERIAL_BAUD = 921600  # PX4 TELEM2 for a companion (SER_TEL2_BAUD), see docs/deploy.md
_HOSTPORT = re.compile(r"^(?P<host>[A-Za-z0-9_.\-]+|\[[0-9a-fA-F:]+\]):(?P<port>\d{1,5})$")


def parse_connection(url: str) -> ConnectionSpec:
    """pymavlink-style connection string -> ConnectionSpec, or LinkError naming what is wrong.

    ``udpin:HOST:PORT`` (listen; ``udp:`` is the same, as in pymavlink), ``udpout:HOST:PORT``,
    ``tcp:HOST:PORT``, and serial devices ``/dev/ttyAMA0,921600`` / ``/dev/ttyACM0`` (default 921600 baud)
    / ``serial:/dev/ttyAMA0:921600``.
    """
    if not isinstance(url, str) or not url.strip():
        raise LinkError("--connect: empty connection string")
    url = url.strip()
    for prefix, kind in (("udpin:", "udpin"), ("udp:", "udpin"), ("udpout:", "udpout"), ("tcp:", "tcp")):
        if url.startswith(prefix):
            m = _HOSTPORT.match(url[len(prefix) :])
            if not m:
                raise LinkError(f"--connect {url!r}: expected {prefix}HOST:PORT")
            port = int(m.group("port"))
            if port > 65535 or (port == 0 and kind != "udpin"):
                raise LinkError(f"--connect {url!r}: port {port} out of range")
            return ConnectionSpec(kind, host=m.group("host").strip("[]"), port=port)
    device, baud_s = url, ""
    if url.startswith("serial:"):
        device, _, baud_s = url[len("serial:") :].rpartition(":") if url.count(":") > 1 else (url[7:], "", "")
    elif "," in url:
        device, _, baud_s = url.partition(",")
    if device.startswith("/dev/") or device.startswith("/"):
        baud = DEFAULT_SERIAL_BAUD
        if baud_s:
            if not baud_s.isdigit() or int(baud_s) not in _BAUDS or not _BAUDS[int(baud_s)]:
                raise LinkError(f"--connect {url!r}: unsupported baud rate {baud_s!r}")
            baud = int(baud_s)
        return ConnectionSpec("serial", device=device, baud=baud)
    raise LinkError(
        f"--connect {url!r}: unknown connection string (use udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT "
        "or /dev/DEVICE[,BAUD])"
    )


_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux value; not exported by Python's socket
_TIMESPEC = struct.Struct("@qq")


class _UdpLink:
    """UDP socket. udpout sends to a fixed peer; udpin listens and sends to the peer the adapter locked onto
    (:meth:`set_peer`: the source of the autopilot's HEARTBEAT), never to whoever sent the last datagram."""

    def __init__(self, spec: ConnectionSpec, url: str) -> None:
        self.url = url
        self.listen = spec.kind == "udpin"
        self.peer: tuple[str, int] | None = None
        self.dropped_no_peer = 0
        try:
            infos = socket.getaddrinfo(spec.host, spec.port, type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise LinkError(f"--connect {url!r}: cannot resolve host {spec.host!r} ({exc.strerror})") from None
        family, _, _, _, addr = infos[0]
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._timestamps = True
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            except OSError:
                self._timestamps = False
            # A deep receive buffer so a scheduling hiccup of the loop never drops telemetry.
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            if self.listen:
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self.sock.bind(addr)
            else:
                self.peer = addr[:2]
            self.sock.setblocking(False)
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"--connect {url!r}: {exc.strerror or exc}") from None

    @property
    def local_port(self) -> int:
        return int(self.sock.getsockname()[1])

    def fileno(self) -> int:
        return self.sock.fileno()

    def set_peer(self, addr: tuple[str, int]) -> None:
        self.peer = (addr[0], addr[1])

    def read_available(self) -> list[tuple[bytes, int | None, Any]]:
        out: list[tuple[bytes, int | None, Any]] = []
        while True:
            try:
                data, anc, _flags, addr = self.sock.recvmsg(65535, 64)
            except (BlockingIOError, InterruptedError):
                return out
            except ConnectionRefusedError:  # ICMP port unreachable from an earlier send: nobody listens yet
                continue
            stamp = None
            for level, typ, cdata in anc:
                if level == socket.SOL_SOCKET and typ == _SO_TIMESTAMPNS and len(cdata) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(cdata)
                    stamp = sec * 1_000_000_000 + nsec
            out.append((data, stamp, addr[:2]))

    def write(self, data: bytes) -> bool:
        if self.peer is None:
            self.dropped_no_peer += 1
            return False
        try:
            self.sock.sendto(data, self.peer)
            return True
        except (BlockingIOError, ConnectionRefusedError, InterruptedError):
            return False
        except OSError as exc:
            if exc.errno in (errno.ENETUNREACH, errno.EHOSTUNREACH, errno.ENOBUFS):
                return False
            raise LinkError(f"{self.url}: send failed: {exc.strerror or exc}") from None

    def close(self) -> None:
        self.sock.close()


class _TcpLink:
    def __init__(self, spec: ConnectionSpec, url: str, connect_timeout_s: float = 3.0) -> None:
        self.url = url
        try:
            self.sock = socket.create_connection((spec.host, spec.port), timeout=connect_timeout_s)
        except OSError as exc:
            raise LinkError(f"--connect {url!r}: cannot connect ({exc.strerror or exc})") from None
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.setblocking(False)

    def fileno(self) -> int:
        return self.sock.fileno()

    def read_available(self) -> list[tuple[bytes, int | None, Any]]:
        out: list[tuple[bytes, int | None, Any]] = []
        while True:
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError as exc:
                raise LinkError(f"{self.url}: receive failed: {exc.strerror or exc}") from None
            if not data:
                raise LinkError(f"{self.url}: connection closed by the vehicle")
            out.append((data, None, None))

    def write(self, data: bytes) -> bool:
        try:
            self.sock.sendall(data)
            return True
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as exc:
            raise LinkError(f"{self.url}: send failed: {exc.strerror or exc}") from None

    def close(self) -> None:
        self.sock.close()


class _SerialLink:
    """Raw termios serial port (8N1, no flow control), non-blocking."""

    def __init__(self, spec: ConnectionSpec, url: str) -> None:
        self.url = url
        try:
            self.fd = os.open(spec.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except FileNotFoundError:
            raise LinkError(f"--connect {url!r}: serial device {spec.device} does not exist") from None
        except OSError as exc:
            raise LinkError(f"--connect {url!r}: cannot open serial device {spec.device} ({exc.strerror})") from None
        try:
            attrs = termios.tcgetattr(self.fd)
        except termios.error:
            os.close(self.fd)
            raise LinkError(f"--connect {url!r}: {spec.device} is not a serial device") from None
        speed = _BAUDS[spec.baud]
        attrs[0] = 0  # iflag: raw
        attrs[1] = 0  # oflag: raw
        attrs[2] = termios.CS8 | termios.CREAD | termios.CLOCAL  # cflag: 8N1, ignore modem lines
        attrs[3] = 0  # lflag: no echo, no canonical mode, no signals
        attrs[4] = attrs[5] = speed
        attrs[6][termios.VMIN] = 0
        attrs[6][termios.VTIME] = 0
        try:
            termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        except termios.error as exc:
            os.close(self.fd)
            raise LinkError(f"--connect {url!r}: cannot configure {spec.device} at {spec.baud} baud ({exc})") from None

    def fileno(self) -> int:
        return self.fd

    def read_available(self) -> list[tuple[bytes, int | None, Any]]:
        out: list[tuple[bytes, int | None, Any]] = []
        while True:
            try:
                data = os.read(self.fd, 4096)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError as exc:
                raise LinkError(f"{self.url}: serial read failed: {exc.strerror}") from None
            if not data:
                return out
            out.append((data, None, None))

    def write(self, data: bytes) -> bool:
        try:
            return os.write(self.fd, data) == len(data)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as exc:
            raise LinkError(f"{self.url}: serial write failed: {exc.strerror}") from None

    def close(self) -> None:
        os.close(self.fd)


def open_link(url: str) -> Link:
    """Open a connection string (see :func:`parse_connection`). Raises LinkError with one clear line."""
    spec = parse_connection(url)
    if spec.kind in ("udpin", "udpout"):
        return _UdpLink(spec, url)
    if spec.kind == "tcp":
        return _TcpLink(spec, url)
    return _SerialLink(spec, url)


# --------------------------------------------------------------------------------------------------
# The stateful adapter
# --------------------------------------------------------------------------------------------------


@dataclass
class RxFrame:
    """A decoded frame plus when this host read it (log-epoch ns) and, for UDP, when the kernel got it."""

    frame: DecodedFrame
    rx_ns: int
    kernel_rx_unix_ns: int | None = None


@dataclass
class PendingCommand:
    command: int
    params: tuple[float, ...]
    first_sent_ns: int
    last_sent_ns: int
    attempts: int = 1


@dataclass
class CommandOutcome:
    command: int
    result: int | None  # None: timed out
    attempts: int
    elapsed_ns: int

    @property
    def accepted(self) -> bool:
        return self.result == MAV_RESULT_ACCEPTED

    def describe(self) -> str:
        name = mav_cmd_name(self.command)
        if self.result is None:
            return f"{name}: no COMMAND_ACK after {self.attempts} attempts"
        return f"{name}: {mav_result_name(self.result)}"


@dataclass
class AdapterConfig:
    sysid: int = 0  # 0: take the vehicle's sysid from its first HEARTBEAT
    target_compid: int = AUTOPILOT_COMPID
    profile: str = "hil"
    rate_hz: float = 250.0
    heartbeat_period_ns: int = 1_000_000_000
    timesync_period_ns: int = 1_000_000_000
    command_timeout_ns: int = 500_000_000
    command_retries: int = 3
    rate_check_window_ns: int = 2_000_000_000
    rate_min_fraction: float = 0.9
    # further streams to request after ATTITUDE (rate 0 = switch the stream off)
    extra_streams_hz: dict = field(default_factory=lambda: {"LOCAL_POSITION_NED": 50.0})
    follow_tolerance: float = 0.02
    peer_relock_ns: int = 3_000_000_000  # udpin: a peer silent this long may be replaced (vehicle restart)
    signing_key: Any = None  # vtol_companion.security.SigningKey: sign everything, accept only signed frames
    follow_timeout_ns: int = 1_000_000_000


class MavlinkAdapter:
    """Identity, housekeeping and command/ACK handling on top of a :class:`Link`.

    Non-blocking throughout: :meth:`drain` reads and decodes everything pending; :meth:`service` sends
    what is due (heartbeat, TIMESYNC, re-requests, command retries) and returns the frames it sent so the
    caller records them. Times passed in are the caller's clock (log-epoch ns).
    """

    def __init__(self, link: Link, airframe: Any, config: AdapterConfig) -> None:
        if config.profile not in PROFILES:
            raise LinkError(f"output profile {config.profile!r} unknown (use one of {', '.join(PROFILES)})")
        if config.profile == "px4" and airframe.n_rotors > 6:
            raise LinkError(f"px4 profile drives at most 6 actuators, the airframe has {airframe.n_rotors}")
        self.link = link
        self.config = config
        self.airframe = airframe
        self.decoder = FrameDecoder(datagrams=isinstance(link, _UdpLink), signing_key=config.signing_key)
        self._locks_peer = isinstance(link, _UdpLink) and link.listen
        self._peer: Any = None
        self._peer_heard_ns = 0
        self.foreign_source_datagrams = 0
        self._tx_log: list[bytes] = []
        self._stream_queue: list[tuple[str, float]] = []
        self.vehicle_sysid = config.sysid or 0
        self.encoder: FrameEncoder | None = (
            FrameEncoder(config.sysid, signing_key=config.signing_key) if config.sysid else None
        )
        self._anon_encoder: FrameEncoder | None = None  # HEARTBEAT before the vehicle's sysid is known
        self.vehicle_heartbeat: Heartbeat | None = None
        self.last_heartbeat_rx_ns: int | None = None
        self.pending: dict[int, PendingCommand] = {}
        self.outcomes: deque[CommandOutcome] = deque(maxlen=64)
        self.status_texts: deque[StatusText] = deque(maxlen=32)
        self.tx_counts: dict[str, int] = {}
        self.tx_bytes = 0
        self.tx_failed = 0
        self._next_heartbeat_ns: int | None = None
        self._next_timesync_ns: int | None = None
        self.link_latency_ns: int | None = None  # TIMESYNC round trip / 2
        self._timesync_sent: deque[int] = deque(maxlen=16)
        self._stream_rates: dict[str, float] = {}
        self._rate_window_start_ns: int | None = None
        self._rate_window_count = 0
        self.attitude_rate_hz: float | None = None
        self.rate_rerequests = 0
        self._legacy_m = (
            legacy_mixer_matrix(
                [r.position_m_frd for r in airframe.rotors], [r.spin_sign_z_frd for r in airframe.rotors]
            )
            if config.profile == "px4-legacy"
            else None
        )
        # px4 output-follow check: recent commands vs ACTUATOR_OUTPUT_STATUS.
        self._recent_cmds: deque[tuple[int, np.ndarray]] = deque(maxlen=200)
        self.outputs_following: bool | None = None
        self._first_motor_cmd_ns: int | None = None
        self._last_follow_ns: int | None = None

    # ---- identity -------------------------------------------------------------------------------
    @property
    def target(self) -> tuple[int, int]:
        return (self.vehicle_sysid, self.config.target_compid)

    @property
    def identified(self) -> bool:
        return self.encoder is not None and self.vehicle_heartbeat is not None

    def _adopt_vehicle(self, frame: DecodedFrame, now_ns: int) -> None:
        if frame.compid != self.config.target_compid:
            return
        if self.vehicle_sysid and frame.sysid != self.vehicle_sysid:
            return
        if not self.vehicle_sysid:
            self.vehicle_sysid = frame.sysid
        if self.encoder is None:
            self.encoder = FrameEncoder(self.vehicle_sysid, signing_key=self.config.signing_key)
        self.vehicle_heartbeat = frame.telemetry
        self.last_heartbeat_rx_ns = now_ns

    def is_vehicle(self, frame: DecodedFrame) -> bool:
        return frame.sysid == self.vehicle_sysid and frame.compid == self.config.target_compid

    # ---- rx --------------------------------------------------------------------------------------
    def drain(self, now_ns: int) -> list[RxFrame]:
        """Read and decode every pending frame (never blocks) and update link state from them.

        On a listening UDP link the adapter locks onto the source address of the first datagram carrying
        the autopilot's HEARTBEAT: commands go there only, and datagrams from any other address are
        dropped and counted (``foreign_source_datagrams``), so a stray or hostile sender can neither inject
        telemetry nor redirect the motor commands. If the locked peer stays silent for
        ``peer_relock_ns`` the next autopilot HEARTBEAT from anywhere re-locks (the vehicle restarted).
        """
        out: list[RxFrame] = []
        for data, kstamp, source in self.link.read_available():
            if self._locks_peer and source is not None:
                if self._peer is not None and source != self._peer:
                    if now_ns - self._peer_heard_ns < self.config.peer_relock_ns:
                        self.foreign_source_datagrams += 1
                        continue
                    frames = self.decoder.feed(data)
                    if not any(self._is_autopilot_heartbeat(f) for f in frames):
                        self.foreign_source_datagrams += 1
                        continue
                    self._lock_peer(source, now_ns)
                else:
                    frames = self.decoder.feed(data)
                    if self._peer is None:
                        if not any(self._is_autopilot_heartbeat(f) for f in frames):
                            # not locked yet: keep the frames (they are recorded) but send nothing back
                            self._record_frames(out, frames, now_ns, kstamp)
                            continue
                        self._lock_peer(source, now_ns)
                    self._peer_heard_ns = now_ns
            else:
                frames = self.decoder.feed(data)
            self._record_frames(out, frames, now_ns, kstamp)
        return out

    def _record_frames(self, out: list[RxFrame], frames: list[DecodedFrame], now_ns: int, kstamp: int | None) -> None:
        for frame in frames:
            out.append(RxFrame(frame, now_ns, kstamp))
            self._observe(frame, now_ns, kstamp)

    def _is_autopilot_heartbeat(self, f: DecodedFrame) -> bool:
        return (
            isinstance(f.telemetry, Heartbeat)
            and f.compid == self.config.target_compid
            and (not self.config.sysid or f.sysid == self.config.sysid)
        )

    def _lock_peer(self, source: Any, now_ns: int) -> None:
        self._peer = source
        self._peer_heard_ns = now_ns
        self.link.set_peer(source)  # type: ignore[attr-defined]

    def _observe(self, frame: DecodedFrame, now_ns: int, kernel_rx_ns: int | None = None) -> None:
        tel = frame.telemetry
        if isinstance(tel, Heartbeat):
            self._adopt_vehicle(frame, now_ns)
            return
        if not self.vehicle_sysid or not self.is_vehicle(frame):
            if isinstance(tel, Timesync) and tel.tc1 == 0 and self.encoder is not None:
                self._send_raw("TIMESYNC", self.encoder.timesync(now_ns, tel.ts1))
            return
        if isinstance(tel, Attitude):
            self._rate_window_count += 1
        elif isinstance(tel, CommandAck):
            pend = self.pending.get(tel.command)
            if pend is not None and tel.result != MAV_RESULT_IN_PROGRESS:
                del self.pending[tel.command]
                self.outcomes.append(
                    CommandOutcome(tel.command, tel.result, pend.attempts, now_ns - pend.first_sent_ns)
                )
        elif isinstance(tel, Timesync):
            if tel.tc1 == 0 and self.encoder is not None:  # the vehicle asks: answer with our time
                self._send_raw("TIMESYNC", self.encoder.timesync(now_ns, tel.ts1))
            elif tel.ts1 in self._timesync_sent:
                # The kernel's receive stamp (UDP) is when the reply arrived; the drain can be up to a tick
                # later. Both it and ts1 are Unix-epoch ns (the log epoch is anchored to it once).
                arrived = kernel_rx_ns if kernel_rx_ns is not None and kernel_rx_ns >= tel.ts1 else now_ns
                self.link_latency_ns = (arrived - tel.ts1) // 2
                self._timesync_sent.remove(tel.ts1)
        elif isinstance(tel, StatusText):
            self.status_texts.append(tel)
        elif isinstance(tel, ActuatorOutputStatus) and self.config.profile == "px4":
            self._check_follow(tel, now_ns)

    # ---- tx --------------------------------------------------------------------------------------
    def _send_raw(self, name: str, buf: bytes) -> bytes:
        self._tx_log.append(buf)
        if self.link.write(buf):
            self.tx_counts[name] = self.tx_counts.get(name, 0) + 1
            self.tx_bytes += len(buf)
        else:
            self.tx_failed += 1
        return buf

    def take_tx(self) -> list[bytes]:
        """Frames sent since the last call (housekeeping included), for the recorder."""
        out, self._tx_log = self._tx_log, []
        return out

    def send_heartbeat(self) -> None:
        enc = self.encoder
        if enc is None:
            if self._anon_encoder is None:
                self._anon_encoder = FrameEncoder(255, signing_key=self.config.signing_key)
            enc = self._anon_encoder
        self._send_raw("HEARTBEAT", enc.heartbeat())

    def send_command(self, command: int, params: Sequence[float], now_ns: int) -> None:
        """Send a COMMAND_LONG and track its ACK (one outstanding instance per command id)."""
        assert self.encoder is not None, "send_command before the vehicle was identified"
        self.pending[command] = PendingCommand(command, tuple(float(p) for p in params), now_ns, now_ns)
        self._send_raw("COMMAND_LONG", self.encoder.command_long(self.target, command, params))

    def take_outcomes(self) -> list[CommandOutcome]:
        out = list(self.outcomes)
        self.outcomes.clear()
        return out

    def request_stream(self, msg_name: str, rate_hz: float, now_ns: int) -> None:
        interval_us = -1.0 if rate_hz <= 0 else 1e6 / rate_hz
        self._stream_rates[msg_name] = rate_hz
        self.send_command(MAV_CMD_SET_MESSAGE_INTERVAL, [message_id(msg_name), interval_us], now_ns)

    def request_streams(self, now_ns: int) -> None:
        """ATTITUDE at the loop rate, plus LOCAL_POSITION_NED and (px4) ACTUATOR_OUTPUT_STATUS.

        SET_MESSAGE_INTERVAL is one command id, so these go out one after another as ACKs arrive; see
        :meth:`service`.
        """
        self._stream_queue = [("ATTITUDE", self.config.rate_hz)]
        for name, hz in self.config.extra_streams_hz.items():
            self._stream_queue.append((name, hz))
        if self.config.profile == "px4":
            self._stream_queue.append(("ACTUATOR_OUTPUT_STATUS", min(self.config.rate_hz, 100.0)))
        self._rate_window_start_ns = now_ns
        self._rate_window_count = 0

    def streams_requested(self) -> bool:
        return not self._stream_queue and MAV_CMD_SET_MESSAGE_INTERVAL not in self.pending

    def service(self, now_ns: int) -> None:
        """Housekeeping that is due now: heartbeat, TIMESYNC, queued stream requests, retries, rate check."""
        if self._next_heartbeat_ns is None or now_ns >= self._next_heartbeat_ns:
            self.send_heartbeat()
            self._next_heartbeat_ns = now_ns + self.config.heartbeat_period_ns
        if self.encoder is None:
            return
        if self._next_timesync_ns is None or now_ns >= self._next_timesync_ns:
            self._timesync_sent.append(now_ns)
            self._send_raw("TIMESYNC", self.encoder.timesync(0, now_ns))
            self._next_timesync_ns = now_ns + self.config.timesync_period_ns
        if self._stream_queue and MAV_CMD_SET_MESSAGE_INTERVAL not in self.pending:
            name, hz = self._stream_queue.pop(0)
            self.request_stream(name, hz, now_ns)
        for cmd, pend in list(self.pending.items()):
            if now_ns - pend.last_sent_ns < self.config.command_timeout_ns:
                continue
            if pend.attempts >= self.config.command_retries:
                del self.pending[cmd]
                self.outcomes.append(CommandOutcome(cmd, None, pend.attempts, now_ns - pend.first_sent_ns))
                continue
            pend.attempts += 1
            pend.last_sent_ns = now_ns
            self._send_raw("COMMAND_LONG", self.encoder.command_long(self.target, cmd, pend.params, pend.attempts - 1))
        self._check_rate(now_ns)

    def _check_rate(self, now_ns: int) -> None:
        if self._rate_window_start_ns is None or "ATTITUDE" not in self._stream_rates:
            return
        span = now_ns - self._rate_window_start_ns
        if span < self.config.rate_check_window_ns:
            return
        self.attitude_rate_hz = self._rate_window_count * 1e9 / span
        requested = self._stream_rates["ATTITUDE"]
        # Another client (a ground station) may have reset the rate, or the vehicle dropped it: ask again.
        if self.attitude_rate_hz < self.config.rate_min_fraction * requested and not self._stream_queue:
            self._stream_queue.append(("ATTITUDE", requested))
            self.rate_rerequests += 1
        self._rate_window_start_ns = now_ns
        self._rate_window_count = 0

    def send_motor_command(self, motor_cmd_norm: np.ndarray, now_ns: int, armed: bool = True) -> bytes:
        """Exactly one frame per call, in the configured output profile."""
        assert self.encoder is not None, "motor command before the vehicle was identified"
        c = np.clip(np.asarray(motor_cmd_norm, dtype=float), 0.0, 1.0)
        prof = self.config.profile
        if prof == "hil":
            buf = self.encoder.hil_actuator_controls(c, now_ns // 1000, armed)
            name = "HIL_ACTUATOR_CONTROLS"
        elif prof == "px4":
            # DO_SET_ACTUATOR is ACKed; those ACKs are not tracked per tick (250-500 Hz): the output-follow
            # check on ACTUATOR_OUTPUT_STATUS is what tells whether the outputs move.
            buf = self.encoder.do_set_actuator(self.target, c)
            name = "COMMAND_LONG"
            self._recent_cmds.append((now_ns, c))
            if self._first_motor_cmd_ns is None:
                self._first_motor_cmd_ns = now_ns
        else:
            assert self._legacy_m is not None
            wrench = self._legacy_m @ (c * c)
            buf = self.encoder.set_actuator_control_target(self.target, wrench, now_ns // 1000)
            name = "SET_ACTUATOR_CONTROL_TARGET"
        return self._send_raw(name, buf)

    # ---- px4 output-follow check -----------------------------------------------------------------
    def _check_follow(self, aos: ActuatorOutputStatus, now_ns: int) -> None:
        n = self.airframe.n_rotors
        if aos.active < n or not self._recent_cmds:
            return
        vals = np.asarray(aos.actuator[:n])
        tol = self.config.follow_tolerance
        # Outputs may be reported normalised (0..1), as actuator values (-1..1) or as PWM (1000..2000 us).
        for _, c in reversed(self._recent_cmds):
            for cand, scale in ((c, 1.0), (2 * c - 1, 2.0), (1000 + 1000 * c, 1000.0)):
                if np.max(np.abs(vals - cand)) <= tol * scale:
                    self.outputs_following = True
                    self._last_follow_ns = now_ns
                    return

    def follow_status(self, now_ns: int) -> bool | None:
        """px4 profile: True when ACTUATOR_OUTPUT_STATUS showed a recent command, False when it has not
        for ``follow_timeout`` while commands were streaming, None when undecided (or another profile)."""
        if self.config.profile != "px4" or self._first_motor_cmd_ns is None:
            return None
        ref = self._last_follow_ns if self._last_follow_ns is not None else self._first_motor_cmd_ns
        if now_ns - ref > self.config.follow_timeout_ns:
            self.outputs_following = False
        return self.outputs_following

    def status(self, now_ns: int) -> dict:
        hb = self.vehicle_heartbeat
        return {
            "vehicle_sysid": self.vehicle_sysid,
            "vehicle_armed": bool(hb.armed) if hb else False,
            "heartbeat_age_ns": (now_ns - self.last_heartbeat_rx_ns) if self.last_heartbeat_rx_ns else -1,
            "attitude_rate_hz": self.attitude_rate_hz if self.attitude_rate_hz is not None else -1.0,
            "attitude_rate_requested_hz": self._stream_rates.get("ATTITUDE", 0.0),
            "rate_rerequests": self.rate_rerequests,
            "link_latency_ns": self.link_latency_ns if self.link_latency_ns is not None else -1,
            "outputs_following": {True: "yes", False: "no", None: "unknown"}[self.follow_status(now_ns)],
            "rx_frames": self.decoder.counters["frames"],
            "rx_bad_data": self.decoder.counters["bad_data"],
            "rx_nonfinite": self.decoder.counters["nonfinite"],
            "rx_implausible": self.decoder.counters["implausible"],
            "rx_foreign_source": self.foreign_source_datagrams,
            "rx_signature_rejected": self.decoder.counters["signature_rejected"],
            **{f"signing_{k}": v for k, v in self.decoder.signing_stats().items()},
            "tx_bytes": self.tx_bytes,
            "tx_failed": self.tx_failed,
            "pending_commands": [mav_cmd_name(c) for c in self.pending],
        }

    def close(self) -> None:
        self.link.close()
