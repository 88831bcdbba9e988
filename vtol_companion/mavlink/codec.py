"""MAVLink 2 frames <-> the project's telemetry types: one decoder and one encoder, pure bytes <-> values.

:class:`FrameDecoder` turns datagrams or serial chunks into :class:`~vtol_companion.telemetry.DecodedFrame`
values; :class:`FrameEncoder` packs the companion's outgoing frames. Each has one API and two paths: the
frames that arrive or leave every tick (ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
ACTUATOR_OUTPUT_STATUS, HEARTBEAT in; HIL_ACTUATOR_CONTROLS, COMMAND_LONG, SET_ACTUATOR_CONTROL_TARGET out)
go through struct directly, everything else (and every signed frame) through pymavlink.
tests/test_adapter_fastpath.py checks the two paths bit for bit against each other. This is the one module
of vtol_companion that imports pymavlink, and the one source module allowed past the ~500-line rule (up to
~900): the struct fast path has to sit beside the pymavlink path it must equal.
"""

from __future__ import annotations

import math
import operator
import os
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

# pymavlink picks MAVLink 1 or 2 from this variable at import time; it must be set before the import.
os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2

from vtol_companion.errors import ConfigError, LinkError
from vtol_companion.telemetry import (
    COMPANION_COMPID,
    CommandAck,
    DecodedFrame,
    MessageInterval,
    ParamValue,
    StatusText,
    Timesync,
    actuator_output_status_telemetry,
    attitude_telemetry,
    heartbeat_telemetry,
    local_position_telemetry,
    no_telemetry,
)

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
MAV_CMD_DO_SET_MODE = mavlink2.MAV_CMD_DO_SET_MODE
MAV_CMD_NAV_LAND = mavlink2.MAV_CMD_NAV_LAND
MAV_RESULT_ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
MAV_RESULT_IN_PROGRESS = mavlink2.MAV_RESULT_IN_PROGRESS

# Parameter types (MAV_PARAM_TYPE_*) by name, and how each one's value sits in PARAM_SET/PARAM_VALUE's float
# field: REAL32 as the float, every integer type as its own bytes (byte-wise encoding, what PX4 and
# QGroundControl do; a float conversion of 301 would be read back as 1134985216).
PARAM_TYPES = {
    "UINT8": mavlink2.MAV_PARAM_TYPE_UINT8,
    "INT8": mavlink2.MAV_PARAM_TYPE_INT8,
    "UINT16": mavlink2.MAV_PARAM_TYPE_UINT16,
    "INT16": mavlink2.MAV_PARAM_TYPE_INT16,
    "UINT32": mavlink2.MAV_PARAM_TYPE_UINT32,
    "INT32": mavlink2.MAV_PARAM_TYPE_INT32,
    "REAL32": mavlink2.MAV_PARAM_TYPE_REAL32,
}
PARAM_TYPE_NAMES = {v: k for k, v in PARAM_TYPES.items()}
_PARAM_INT_FORMATS = {
    mavlink2.MAV_PARAM_TYPE_UINT8: ("<B3x", 0, 0xFF),
    mavlink2.MAV_PARAM_TYPE_INT8: ("<b3x", -0x80, 0x7F),
    mavlink2.MAV_PARAM_TYPE_UINT16: ("<H2x", 0, 0xFFFF),
    mavlink2.MAV_PARAM_TYPE_INT16: ("<h2x", -0x8000, 0x7FFF),
    mavlink2.MAV_PARAM_TYPE_UINT32: ("<I", 0, 0xFFFFFFFF),
    mavlink2.MAV_PARAM_TYPE_INT32: ("<i", -0x80000000, 0x7FFFFFFF),
}


def param_value_bytes(value: float, param_type: int) -> bytes:
    """The 4 bytes of the float field that carry ``value`` of ``param_type``; LinkError when it does not fit."""
    if param_type == mavlink2.MAV_PARAM_TYPE_REAL32:
        if not math.isfinite(value):
            raise LinkError(f"parameter value {value!r}: must be finite")
        return struct.pack("<f", float(value))
    if param_type not in _PARAM_INT_FORMATS:
        raise LinkError(f"parameter type {param_type}: not supported (use {', '.join(PARAM_TYPES)})")
    fmt, lo, hi = _PARAM_INT_FORMATS[param_type]
    if isinstance(value, float) and not value.is_integer():
        raise LinkError(f"parameter value {value!r}: {PARAM_TYPE_NAMES[param_type]} needs an integer")
    iv = int(value)
    if not lo <= iv <= hi:
        raise LinkError(f"parameter value {iv}: out of range for {PARAM_TYPE_NAMES[param_type]} ({lo}..{hi})")
    return struct.pack(fmt, iv)


def param_value_from_bytes(raw4: bytes, param_type: int) -> int | float:
    """The value a PARAM_VALUE's float field carries (its 4 bytes, little-endian), per ``param_type``."""
    raw4 = raw4[:4].ljust(4, b"\x00")
    if param_type in _PARAM_INT_FORMATS:
        return struct.unpack(_PARAM_INT_FORMATS[param_type][0], raw4)[0]
    return struct.unpack("<f", raw4)[0]


def _param_name(raw: Any) -> str:
    text = raw if isinstance(raw, str) else bytes(raw).decode("ascii", "replace")
    return text.split("\x00", 1)[0]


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


def _finite_json(value: Any) -> Any:
    """JSON-safe copy of a pymavlink field: NaN/inf -> None, bytes -> list of ints."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, bytes | bytearray):
        return list(value)
    if isinstance(value, list | tuple):
        return [_finite_json(v) for v in value]
    return value


def _to_telemetry(msg: Any) -> tuple[Any, str]:
    """pymavlink message -> (telemetry value or None, rejection reason "nonfinite"/"implausible" or "")."""
    name = msg.get_type()
    if name == "ATTITUDE":
        return attitude_telemetry(
            msg.time_boot_ms, msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed
        )
    if name == "LOCAL_POSITION_NED":
        return local_position_telemetry(msg.time_boot_ms, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
    if name == "ACTUATOR_OUTPUT_STATUS":
        return actuator_output_status_telemetry(msg.time_usec, msg.active, msg.actuator)
    if name == "HEARTBEAT":
        return heartbeat_telemetry(msg.type, msg.autopilot, msg.base_mode, msg.custom_mode, msg.system_status)
    if name == "COMMAND_ACK":
        return CommandAck(int(msg.command), int(msg.result)), ""
    if name == "TIMESYNC":
        return Timesync(int(msg.tc1), int(msg.ts1)), ""
    if name == "STATUSTEXT":
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
        return StatusText(int(msg.severity), text.rstrip("\x00")), ""
    if name == "MESSAGE_INTERVAL":
        return MessageInterval(int(msg.message_id), int(msg.interval_us)), ""
    if name == "PARAM_VALUE":
        buf = bytes(msg.get_msgbuf())  # the value's own bytes: MAVLink 2 payload from byte 10, trailing zeros cut
        raw4 = buf[10 : 10 + min(4, buf[1])] if buf[:1] == b"\xfd" else buf[6:10]
        value = param_value_from_bytes(raw4, int(msg.param_type))
        param = ParamValue(_param_name(msg.param_id), value, int(msg.param_type), msg.param_index, msg.param_count)
        return param, ""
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
        _hot_rx(mavlink2.MAVLink_attitude_message, attitude_telemetry),
        _hot_rx(mavlink2.MAVLink_attitude_quaternion_message, no_telemetry),
        _hot_rx(mavlink2.MAVLink_local_position_ned_message, local_position_telemetry),
        _hot_rx(mavlink2.MAVLink_actuator_output_status_message, actuator_output_status_telemetry),
        _hot_rx(mavlink2.MAVLink_heartbeat_message, heartbeat_telemetry),
    )
}
_BAD_CRC = object()  # marker in the fast path's per-datagram output list
_new = object.__new__
_set_dict = object.__setattr__


def _decoded_frame(
    raw: bytes, msg_name: str, msg_id: int, sysid: int, compid: int, seq: int, fields: dict, telemetry: Any,
    rejected: str,
) -> DecodedFrame:  # fmt: skip
    """A DecodedFrame built without the frozen dataclass's ``__init__`` (nine ``object.__setattr__`` calls,
    ~1.4 us of a ~9 us hot decode): the same instance dict in one assignment. The fast path decodes every
    frame of every tick; tests/test_adapter_fastpath.py compares its frames with pymavlink's for equality."""
    frame = _new(DecodedFrame)
    _set_dict(
        frame,
        "__dict__",
        {
            "raw": raw,
            "msg_name": msg_name,
            "msg_id": msg_id,
            "sysid": sysid,
            "compid": compid,
            "seq": seq,
            "fields": fields,
            "telemetry": telemetry,
            "rejected": rejected,
        },
    )
    return frame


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
        # pymavlink's parser state is cleared before each datagram; when no parse ran since the last clear it is
        # already the cleared state (and holds no bytes to count), so the clear is skipped: a datagram of hot
        # frames alone never touches it
        self._parser_clean = False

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
        self._parser_clean = True

    def feed(self, data: bytes) -> list[DecodedFrame]:
        if self.datagrams:
            if not self._parser_clean:
                self._reset()
            n = len(data)
            # The common datagram: one unsigned MAVLink 2 frame of a hot type, whole (a PX4 sends one frame per
            # datagram; the SITL bundles a tick's frames). The same as the tiled walk below, minus the walk.
            if self.fast_path and n >= 12 and data[0] == 0xFD and data[2] == 0 and n == 12 + data[1]:
                spec = _HOT_RX.get(data[7] | data[8] << 8 | data[9] << 16)
                if spec is not None:
                    item = self._decode_hot(data, 0, n, spec)
                    counters = self.counters
                    if item is _BAD_CRC:
                        counters["bad_data"] += 1
                        return []
                    counters["frames"] += 1
                    if item.rejected:
                        counters[item.rejected] += 1
                    return [item]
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
                        self._parser_clean = False
                        items.extend(mav.parse_buffer(data[slow_from:i]) or ())
                        slow_from = -1
                    items.append(self._decode_hot(data, i, end, spec))
                i = end
            if slow_from >= 0:
                self._parser_clean = False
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
        short = spec.wire_len - (end - 12 - i)
        if short <= 0:  # whole (or longer than this dialect knows: newer extensions, which pymavlink ignores)
            wire = spec.unpacker.unpack_from(data, i + 10)
        else:  # MAVLink 2 drops trailing zero bytes of the payload: put them back
            wire = spec.unpacker.unpack(data[i + 10 : end - 2] + bytes(short))
        vals: Any = wire
        if spec.layout is not None:
            vals = [wire[a] if k == 1 else list(wire[a : a + k]) for a, k in spec.layout]
        fields = dict(zip(spec.fieldnames, vals, strict=True))
        # One sum screens every float: finite means all are (then ``fields`` is already JSON-safe); NaN, inf or
        # an overflowing sum of doubles take the exact per-value conversion _fields applies (NaN/inf -> None).
        if spec.wire_floats is not None and not math.isfinite(sum(spec.wire_floats(wire))):
            fields = {k: _finite_json(v) for k, v in fields.items()}
        telemetry, rejected = spec.telemetry(*vals)
        raw = data if i == 0 and end == len(data) and type(data) is bytes else bytes(data[i:end])
        return _decoded_frame(
            raw, spec.msg_name, spec.msg_id, data[i + 5], data[i + 6], data[i + 4], fields, telemetry, rejected
        )

    def _feed_pymavlink(self, data: bytes) -> list[DecodedFrame]:
        out: list[DecodedFrame] = []
        self._parser_clean = False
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

_U16 = struct.Struct("<H")
# Wire-order payload layouts (pymavlink's unpacker of each class: fields sorted by type size).
_COMMAND_LONG = mavlink2.MAVLink_command_long_message.unpacker  # param1..7, command, target sys/comp, confirmation
_HIL_ACTUATOR_CONTROLS = mavlink2.MAVLink_hil_actuator_controls_message.unpacker  # time_usec, flags, controls, mode
_SET_ACTUATOR_CONTROL_TARGET = mavlink2.MAVLink_set_actuator_control_target_message.unpacker  # t, controls, grp, tgt
_PARAM_SET_TAIL = struct.Struct("<BB16sB")  # PARAM_SET after its 4-byte value: target sys/comp, param_id, type
PARAM_ID_LEN = 16


def _param_id(name: str) -> bytes:
    raw = name.encode("ascii")
    if not raw or len(raw) > PARAM_ID_LEN:
        raise LinkError(f"parameter name {name!r}: must be 1-{PARAM_ID_LEN} ASCII characters")
    return raw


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
                mavlink2.MAVLink_param_set_message,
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

    def set_attitude_target(
        self,
        target: tuple[int, int],
        time_boot_ms: int,
        q_wxyz: Sequence[float],
        body_rates_radps: Sequence[float],
        thrust: float,
        type_mask: int,
    ) -> bytes:
        """SET_ATTITUDE_TARGET (offboard attitude or body-rate setpoints for the autopilot's own controllers;
        ``type_mask`` says which fields to ignore: 7 = the body rates, 128 = the attitude)."""
        return self._pack(
            self._mav.set_attitude_target_encode(
                time_boot_ms & 0xFFFFFFFF, target[0], target[1], type_mask, [float(v) for v in q_wxyz],
                *(float(v) for v in body_rates_radps), float(thrust),
            )
        )  # fmt: skip

    def param_request_read(self, target: tuple[int, int], name: str) -> bytes:
        return self._pack(self._mav.param_request_read_encode(target[0], target[1], _param_id(name), -1))

    def param_set(self, target: tuple[int, int], name: str, value: float, param_type: int) -> bytes:
        """PARAM_SET with the value byte-encoded for its type (:func:`param_value_bytes`)."""
        raw4 = param_value_bytes(value, param_type)
        if self.fast_path:  # the payload's bytes exactly, the value field included
            payload = _PARAM_SET_TAIL.pack(target[0], target[1], _param_id(name), param_type)
            return self._pack_fast(mavlink2.MAVLINK_MSG_ID_PARAM_SET, raw4 + payload)
        # pymavlink packs the field from a Python float: exact for every value but the integer patterns that
        # are signalling NaNs as floats (which a float conversion quiets); those cannot go over this path.
        as_float = struct.unpack("<f", raw4)[0]
        if struct.pack("<f", as_float) != raw4:
            raise LinkError(f"parameter {name} = {value!r}: not exactly representable on a signed link")
        return self._pack(self._mav.param_set_encode(target[0], target[1], _param_id(name), as_float, param_type))

    def hil_actuator_controls(self, motor_cmd_norm: Sequence[float], time_usec: int, armed: bool) -> bytes:
        controls = [0.0] * 16
        controls[: len(motor_cmd_norm)] = [float(v) for v in motor_cmd_norm]
        mode = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        if self.fast_path:
            payload = _HIL_ACTUATOR_CONTROLS.pack(time_usec, 0, *controls[:16], mode)
            return self._pack_fast(mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS, payload)
        return self._pack(self._mav.hil_actuator_controls_encode(time_usec, controls, mode, 0))

    def do_set_actuator(self, target: tuple[int, int], values: np.ndarray) -> bytes:
        """DO_SET_ACTUATOR with the actuator values (PX4's -1..1, from the command mapping); NaN leaves an
        output untouched."""
        vals = [float(v) for v in values] + [math.nan] * (6 - len(values))
        return self.command_long(target, MAV_CMD_DO_SET_ACTUATOR, [*vals[:6], 0.0])

    def set_actuator_control_target(self, target: tuple[int, int], wrench_norm: np.ndarray, time_usec: int) -> bytes:
        controls = [0.0] * 8
        controls[:4] = [float(v) for v in wrench_norm]
        if self.fast_path:
            payload = _SET_ACTUATOR_CONTROL_TARGET.pack(time_usec, *controls[:8], 0, target[0], target[1])
            return self._pack_fast(mavlink2.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET, payload)
        return self._pack(self._mav.set_actuator_control_target_encode(time_usec, 0, target[0], target[1], controls))
