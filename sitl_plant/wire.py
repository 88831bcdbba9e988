"""The SITL's MAVLink framing: the dialect, the datagram decoder and the struct fast path of the loop-rate frames.

The only module of ``sitl_plant`` that imports pymavlink; the face and the probe client use what it exports.
It is the autopilot's side of the link (it packs telemetry and parses commands the controller's codec never
handles), and it is written independently of ``vtol_companion.mavlink.codec`` on purpose, like the plant's
dynamics and the controller's model: the SITL tests then check the codec's framing against another
implementation, and both take their layouts, CRC-extra bytes and CRC from pymavlink.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from typing import Any

from vtol_companion.security import SignatureVerifier

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: MAVLink 2 framing
from pymavlink.dialects.v20 import common as mavlink

SYSID = 1
COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1

_HEADER_V2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


def _crc_x25(data: bytes) -> int:
    return mavlink.x25crc(data).crc


# MAVLink's CRC-16/MCRF4XX: the C function pymavlink's x25crc wraps when fastcrc is installed, called directly
# (x25crc builds an object and accumulates through two Python calls per frame), else x25crc itself
crc16 = getattr(mavlink, "mcrf4xx", None) or _crc_x25


_EXTRA = {}  # message class -> its CRC-extra byte, as bytes
_PACKERS: dict[Any, tuple[Any, bytes, bytes]] = {}  # message class -> (payload packer, id bytes, CRC extra)


def _packer(msg_cls) -> tuple[Any, bytes, bytes]:
    mid = msg_cls.id
    extra = _EXTRA.setdefault(msg_cls, bytes((msg_cls.crc_extra,)))
    return _PACKERS.setdefault(msg_cls, (msg_cls.unpacker.pack, bytes((mid & 0xFF, mid >> 8 & 0xFF, mid >> 16)), extra))


def fast_pack(mav, msg_cls, *wire_values) -> bytes:
    """Frame one unsigned MAVLink 2 message from its payload values in wire order (arrays flattened).

    Byte-identical to ``msg_cls(...).pack(mav)`` (a test checks it) for the fixed-layout messages sent at
    the loop rate, at a fraction of the cost: pymavlink builds a message object, a header object and
    three buffers per frame. Uses pymavlink's own layout (``unpacker``, ``crc_extra``, ``id``) and CRC.
    Does not advance ``mav.seq``.
    """
    pack, mid, extra = _PACKERS.get(msg_cls) or _packer(msg_cls)
    payload = pack(*wire_values).rstrip(b"\0") or b"\0"  # MAVLink 2 zero truncation
    body = bytes((len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent)) + mid + payload
    return b"\xfd" + body + _CRC.pack(crc16(body + extra))


class _FastFrame:
    """A message of one fixed-layout type decoded without pymavlink's generic decoder: the CRC checked with
    the message's CRC extra and the zero-truncated payload unpacked with pymavlink's own layout; it offers
    the attributes and accessors its users read. Tests check each subclass against pymavlink."""

    __slots__ = ("src_component", "src_system")
    msg_cls: Any  # the pymavlink message class
    msg_type = ""
    # from msg_cls, set below for each subclass: its CRC-extra byte, payload size, layout and a zero payload
    crc_extra = b""
    size = 0
    unpack: Any = None
    unpack_from: Any = None
    zeros = b""

    def get_type(self) -> str:
        return self.msg_type

    def get_srcSystem(self) -> int:
        return self.src_system

    def get_srcComponent(self) -> int:
        return self.src_component

    @classmethod
    def _values(cls, frame: bytes) -> tuple | None:
        """The payload's values in wire order; None if the CRC is wrong (the caller then lets pymavlink
        reject the frame and count it)."""
        plen = frame[1]
        end = 10 + plen
        if crc16(frame[1:end] + cls.crc_extra) != frame[end] | frame[end + 1] << 8:
            return None
        if plen >= cls.size:
            return cls.unpack_from(frame, 10)
        return cls.unpack(frame[10:end] + cls.zeros[plen:])  # the truncated zeros back


class _FastHil(_FastFrame):
    """HIL_ACTUATOR_CONTROLS, what the face receives every lockstep tick."""

    __slots__ = ("controls", "flags", "mode", "time_usec")
    msg_cls = mavlink.MAVLink_hil_actuator_controls_message
    msg_type = "HIL_ACTUATOR_CONTROLS"

    @classmethod
    def decode(cls, frame: bytes) -> _FastHil | None:
        vals = cls._values(frame)  # wire order: time_usec, flags, controls[16], mode
        if vals is None:
            return None
        m = cls()
        m.time_usec, m.flags, m.controls, m.mode = vals[0], vals[1], vals[2:18], vals[18]
        m.src_system, m.src_component = frame[5], frame[6]
        return m


class _FastAttitude(_FastFrame):
    """ATTITUDE, what a lockstep client (the probe) waits for every tick."""

    __slots__ = ("pitch", "pitchspeed", "roll", "rollspeed", "time_boot_ms", "yaw", "yawspeed")
    msg_cls = mavlink.MAVLink_attitude_message
    msg_type = "ATTITUDE"

    @classmethod
    def decode(cls, frame: bytes) -> _FastAttitude | None:
        vals = cls._values(frame)
        if vals is None:
            return None
        m = cls()
        m.time_boot_ms, m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed = vals
        m.src_system, m.src_component = frame[5], frame[6]
        return m


_FAST_DECODERS = {c.msg_cls.id: c.decode for c in (_FastHil, _FastAttitude)}
for _c in (_FastHil, _FastAttitude):
    _c.crc_extra = _EXTRA[_c.msg_cls] = bytes((_c.msg_cls.crc_extra,))
    _layout = _c.msg_cls.unpacker
    _c.size, _c.unpack, _c.unpack_from = _layout.size, _layout.unpack, _layout.unpack_from
    _c.zeros = bytes(_c.size)


@dataclass
class FaceStats:
    """Counters (also reported in SYS_STATUS and on exit)."""

    datagrams: int = 0
    frames: int = 0
    bad_frames: int = 0  # not MAVLink, bad CRC, truncated, bad flags
    unknown_messages: int = 0  # valid frame of a message id this dialect does not know
    handler_errors: int = 0  # a valid message whose fields made a handler fail (dropped)
    motor_commands: int = 0
    ignored_disarmed: int = 0
    bad_motor_commands: int = 0  # non-finite values, wrong group
    command_timeouts: int = 0
    commands_long: int = 0
    clients_learned: int = 0
    not_allowed: int = 0  # a command from a sender outside --allow (ignored, not answered)
    signature_rejected: int = 0  # --signing-key: unsigned (and not exempt), wrongly signed or replayed frames
    param_sets: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class DatagramDecoder:
    """Splits a datagram into MAVLink 1/2 frames and decodes them with ``mav`` (its signing included),
    counting what is invalid in ``stats``. The plant's face and the ProbeClient each own one."""

    def __init__(self, mav: Any, stats: FaceStats, verifier: SignatureVerifier | None = None) -> None:
        self._mav = mav
        self.stats = stats
        self.verifier = verifier

    def decode(self, data: bytes, only_ids: frozenset[int] | None = None) -> list:
        """Split a datagram into MAVLink 1/2 frames and decode each; count and skip anything invalid.

        ``only_ids``: decode only these message ids and skip the other frames unchecked (a client that
        needs one message need not pay for decoding the rest).
        """
        n = len(data)
        if n >= 12 and data[0] == 0xFD and not data[2] and n == 12 + data[1] and self._mav.signing.secret_key is None:
            # the loop rate's datagram: one unsigned frame of a fast-path message (else the general path below)
            msg_id = data[7] | data[8] << 8 | data[9] << 16
            fast_decode = _FAST_DECODERS.get(msg_id)
            if fast_decode is not None and (only_ids is None or msg_id in only_ids):
                fast = fast_decode(data)
                if fast is not None:
                    self.stats.frames += 1
                    return [fast]
        out = []
        i = 0
        while i < n:
            magic = data[i]
            if magic == 0xFD:
                if n - i < 10:
                    self.stats.bad_frames += 1
                    break
                length = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
                bad_flags = data[i + 2] & ~0x01
            elif magic == 0xFE:
                if n - i < 6:
                    self.stats.bad_frames += 1
                    break
                length, bad_flags = 8 + data[i + 1], 0
            else:
                # resynchronise on the next start marker; the skipped bytes count as one bad frame
                j = i + 1
                while j < n and data[j] not in (0xFD, 0xFE):
                    j += 1
                self.stats.bad_frames += 1
                i = j
                continue
            frame = data[i : i + length]
            if len(frame) < length or bad_flags:
                self.stats.bad_frames += 1
                i += 1 if bad_flags else length
                continue
            v2 = magic == 0xFD
            msg_id = frame[7] | frame[8] << 8 | frame[9] << 16 if v2 else frame[5]
            if only_ids is not None and msg_id not in only_ids:
                i += length
                continue
            # fast path only without signing: with a key, every frame must pass pymavlink's checks
            fast_decode = _FAST_DECODERS.get(msg_id) if v2 else None
            if fast_decode is not None and not frame[2] & 0x01 and self._mav.signing.secret_key is None:
                fast = fast_decode(frame)
                if fast is not None:
                    i += length
                    self.stats.frames += 1
                    out.append(fast)
                    continue
            try:
                msg = self._mav.decode(bytearray(frame))
            except Exception as exc:
                if self.verifier is not None and "signature" in str(exc):
                    # the CRC was good (pymavlink checks it first), so the frame boundary is right: skip it whole
                    self.stats.signature_rejected += 1
                    i += length
                    continue
                # bad CRC or payload: skip one byte and look for the next frame start
                self.stats.bad_frames += 1
                i += 1
                continue
            i += length
            self.stats.frames += 1
            if isinstance(msg, mavlink.MAVLink_unknown):
                self.stats.unknown_messages += 1
                continue
            out.append(msg)
        return out
