"""The plant's MAVLink face: what a PX4-like autopilot (sysid 1, compid 1) shows on a UDP socket.

The only module of ``sitl_plant`` that imports pymavlink. It owns a raw UDP socket (so it can serve
several clients at once), decodes every datagram frame by frame (garbage and bad CRC are dropped and
counted, never raised), answers commands, turns the three motor-command profiles into normalised motor
commands c in [0, 1], and sends telemetry to every client it has heard from.

It does not own time: the simulated time is the plant's ``t_ns`` (telemetry timestamps, message
intervals, the command timeout, TIMESYNC), and a wall clock is injected for HEARTBEAT and SYS_STATUS
(1 Hz of real time in every mode, so a ground station's link-loss logic sees a steady heartbeat).
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import struct
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sitl_plant.dynamics import Measurement, Plant
from vtol_companion.airframe import Airframe
from vtol_companion.errors import ConfigError, LinkError
from vtol_companion.security import (
    PX4_UNSIGNED_ALLOWED_MSG_IDS,
    AllowList,
    SignatureVerifier,
    SigningKey,
    install_signing,
    signing_stats,
)

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: MAVLink 2 framing
from pymavlink.dialects.v20 import common as mavlink

SYSID = 1
COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1
FORCE_MAGIC = 21196  # param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in the air (PX4, ArduPilot)
PWM_DISARMED_US = 900.0  # ACTUATOR_OUTPUT_STATUS while disarmed (PX4's PWM_MAIN_DISx default)
PWM_MIN_US = 1000.0  # c = 0 while armed (idle)
PWM_MAX_US = 2000.0  # c = 1
PX4_MAIN_MODE_OFFBOARD = 6  # PX4 custom_mode bits 16-23
MAX_CLIENTS = 32
CLIENT_EXPIRY_NS = 30_000_000_000  # forget a learned client silent this long (wall clock)
PROFILES = ("any", "hil", "px4", "px4-legacy")
RANGE_TOL = 1e-6  # motor commands this far outside their range are rounding, clamped; further out: refused

# Telemetry streams: name -> (message id, default interval in us or -1 = off, clock).
STREAMS: dict[str, tuple[int, int, str]] = {
    "HEARTBEAT": (mavlink.MAVLINK_MSG_ID_HEARTBEAT, 1_000_000, "wall"),
    "SYS_STATUS": (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 1_000_000, "wall"),
    "ATTITUDE": (mavlink.MAVLINK_MSG_ID_ATTITUDE, 4_000, "sim"),
    "ATTITUDE_QUATERNION": (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 4_000, "sim"),
    "LOCAL_POSITION_NED": (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20_000, "sim"),
    "ACTUATOR_OUTPUT_STATUS": (mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, 20_000, "sim"),
    "HIGHRES_IMU": (mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, -1, "sim"),
}
_STREAM_BY_ID = {v[0]: k for k, v in STREAMS.items()}


# -- fast framing of the hot telemetry messages ------------------------------------------------------------

_HEADER_V2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


def fast_pack(mav, msg_cls, *wire_values) -> bytes:
    """Frame one unsigned MAVLink 2 message from its payload values in wire order (arrays flattened).

    Byte-identical to ``msg_cls(...).pack(mav)`` (a test checks it) for the fixed-layout messages sent at
    the loop rate, at a fraction of the cost: pymavlink builds a message object, a header object and
    three buffers per frame. Uses pymavlink's own layout (``unpacker``, ``crc_extra``, ``id``) and CRC.
    Does not advance ``mav.seq``.
    """
    payload = msg_cls.unpacker.pack(*wire_values).rstrip(b"\0") or b"\0"  # MAVLink 2 zero truncation
    mid = msg_cls.id
    header = _HEADER_V2.pack(
        0xFD, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, mid & 0xFFFF, mid >> 16
    )
    crc = mavlink.x25crc(header[1:] + payload + bytes((msg_cls.crc_extra,))).crc
    return header + payload + _CRC.pack(crc)


_HIL_ID = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
_HIL_CLS = mavlink.MAVLink_hil_actuator_controls_message


class _FastHil:
    """HIL_ACTUATOR_CONTROLS decoded without pymavlink's generic decoder (the lockstep hot path).

    Checks the CRC (with the message's CRC extra) and unpacks the zero-truncated payload with pymavlink's
    own layout; offers the attributes and accessors the face uses. A test checks it against pymavlink.
    """

    __slots__ = ("controls", "flags", "mode", "src_component", "src_system", "time_usec")

    @staticmethod
    def get_type() -> str:
        return "HIL_ACTUATOR_CONTROLS"

    def get_srcSystem(self) -> int:
        return self.src_system

    def get_srcComponent(self) -> int:
        return self.src_component

    @classmethod
    def decode(cls, frame: bytes) -> _FastHil | None:
        """None if the CRC is wrong (the caller then lets pymavlink reject it and count it)."""
        plen = frame[1]
        end = 10 + plen
        (crc,) = _CRC.unpack_from(frame, end)
        if mavlink.x25crc(frame[1:end] + bytes((_HIL_CLS.crc_extra,))).crc != crc:
            return None
        size = _HIL_CLS.unpacker.size
        payload = frame[10:end]
        payload = payload + bytes(size - plen) if plen < size else payload[:size]
        vals = _HIL_CLS.unpacker.unpack(payload)  # wire order: time_usec, flags, controls[16], mode
        m = cls()
        m.time_usec, m.flags, m.controls, m.mode = vals[0], vals[1], vals[2:18], vals[18]
        m.src_system, m.src_component = frame[5], frame[6]
        return m


# -- connection URLs ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Endpoint:
    """``udpin`` binds host:port and learns clients; ``udpout`` also pushes to host:port from the start."""

    mode: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


def parse_endpoint(url: str) -> Endpoint:
    """Parse ``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` (``udp:`` = udpin; ``://`` also accepted)."""
    text = url.strip()
    scheme, sep, rest = text.partition(":")
    if not sep:
        raise ConfigError(f"--listen {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    rest = rest.removeprefix("//")
    scheme = {"udp": "udpin"}.get(scheme, scheme)
    if scheme not in ("udpin", "udpout"):
        raise ConfigError(f"--listen {url!r}: scheme {scheme!r} is not supported (use udpin: or udpout:)")
    host, sep, port_s = rest.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"--listen {url!r}: expected {scheme}:HOST:PORT")
    try:
        port = int(port_s)
    except ValueError:
        raise ConfigError(f"--listen {url!r}: port {port_s!r} is not an integer") from None
    if not 0 <= port <= 65535 or (scheme == "udpout" and port == 0):
        raise ConfigError(f"--listen {url!r}: port {port} is out of range")
    return Endpoint(scheme, host, port)


# -- mixer for SET_ACTUATOR_CONTROL_TARGET -------------------------------------------------------------------


class TorqueMixer:
    """Normalised wrench [roll, pitch, yaw, thrust] -> motor commands c (px4-legacy profile).

    With t_i = c_i^2 the rotor thrust as a fraction of its maximum, w = M_n t where
    roll_i = -y_i / (sum|y| / 2), pitch_i = x_i / (sum|x| / 2), yaw_i = -s_i / (N / 2), thrust_i = 1 / N.
    The plant solves t = pinv(M_n) w, clamps t to [0, 1] and takes c = sqrt(t).
    """

    def __init__(self, airframe: Airframe) -> None:
        n = airframe.n_rotors
        xs = np.array([r.position_m_frd[0] for r in airframe.rotors])
        ys = np.array([r.position_m_frd[1] for r in airframe.rotors])
        spins = np.array([r.spin_sign_z_frd for r in airframe.rotors], dtype=float)
        sx, sy = np.sum(np.abs(xs)) / 2, np.sum(np.abs(ys)) / 2
        self.M_n = np.vstack([-ys / sy, xs / sx, -spins / (n / 2), np.full(n, 1.0 / n)])
        self._pinv = [[float(v) for v in row] for row in np.linalg.pinv(self.M_n)]

    def commands(self, wrench: list[float]) -> list[float]:
        out = []
        for row in self._pinv:
            t = row[0] * wrench[0] + row[1] * wrench[1] + row[2] * wrench[2] + row[3] * wrench[3]
            out.append(math.sqrt(0.0 if t < 0.0 else 1.0 if t > 1.0 else t))
        return out


# -- the face ----------------------------------------------------------------------------------------------

# What --allow restricts: everything that changes the vehicle. Telemetry requests ride on COMMAND_LONG too, so
# a sender outside the list gets the default streams but cannot change them (nor arm, nor drive the motors).
_COMMAND_TYPES = frozenset({"HIL_ACTUATOR_CONTROLS", "SET_ACTUATOR_CONTROL_TARGET", "COMMAND_LONG", "COMMAND_INT"})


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

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class _Client:
    addr: tuple[str, int]
    permanent: bool
    last_heard_wall_ns: int
    sysid: int = 0
    compid: int = 0
    interval_ns: dict[str, int | None] = field(default_factory=dict)  # None: stream off
    next_due_ns: dict[str, int] = field(default_factory=dict)
    last_sent_ns: dict[str, int] = field(default_factory=dict)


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
        out = []
        i, n = 0, len(data)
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
            if magic == 0xFD:
                msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
                # fast path only without signing: with a key, every frame must pass pymavlink's checks
                if msg_id == _HIL_ID and not frame[2] & 0x01 and self._mav.signing.secret_key is None:
                    fast = _FastHil.decode(frame)
                    if fast is not None:
                        i += length
                        self.stats.frames += 1
                        out.append(fast)
                        continue
            else:
                msg_id = frame[5]
            if only_ids is not None and msg_id not in only_ids:
                i += length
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


class MavlinkFace:
    """Autopilot personality over UDP. Drive it with :meth:`poll`, :meth:`check_timeout`, :meth:`send_due`."""

    def __init__(
        self,
        endpoint: Endpoint,
        plant: Plant,
        *,
        command_timeout_ns: int = 200_000_000,
        min_interval_ns: int | None = None,
        profile: str = "any",
        arm_command: list[float] | None = None,
        wall_clock_ns: Callable[[], int] = time.monotonic_ns,
        on_arm: Callable[[bool], None] | None = None,
        log: Callable[[str], None] | None = None,
        signing_key: SigningKey | None = None,
        allow: AllowList | None = None,
    ) -> None:
        if profile not in PROFILES:
            raise ConfigError(f"--profile {profile!r}: must be one of {', '.join(PROFILES)}")
        if command_timeout_ns <= 0:
            raise ConfigError(f"--command-timeout must be > 0 s, got {command_timeout_ns / 1e9!r}")
        self.endpoint = endpoint
        self.plant = plant
        self.n = plant.n_rotors
        self.command_timeout_ns = int(command_timeout_ns)
        self.min_interval_ns = int(min_interval_ns if min_interval_ns is not None else plant.physics_step_ns)
        self.profile = profile
        self.arm_command = list(arm_command) if arm_command is not None else [0.0] * self.n
        self.wall_clock_ns = wall_clock_ns
        self.on_arm = on_arm
        self.log = log or (lambda _msg: None)
        self.mixer = TorqueMixer(plant.airframe)
        self.stats = FaceStats()
        self.armed = False
        self.motor_cmd: list[float] = [0.0] * self.n  # what the motors are told now (normalised c)
        self.last_cmd_t_ns = 0
        self.timed_out = False
        self._mav = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
        self._mav.robust_parsing = True
        # Signing (docs/signing.md): everything sent is signed; only correctly signed, fresh frames are
        # decoded, except PX4's always-unsigned messages (HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE, COLLISION).
        self.signing_key = signing_key
        self.verifier: SignatureVerifier | None = None
        if signing_key is not None:
            self.verifier = install_signing(
                self._mav, signing_key, allowed_unsigned_msg_ids=PX4_UNSIGNED_ALLOWED_MSG_IDS
            )
        self._decoder = DatagramDecoder(self._mav, self.stats, self.verifier)
        self.allow = allow  # None: every sender may command (the default, as an unsigned PX4 link)
        self._clients: dict[tuple[str, int], _Client] = {}
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if endpoint.mode == "udpin":
                self._sock.bind((endpoint.host, endpoint.port))
            else:
                self._sock.bind(("0.0.0.0", 0))
        except OSError as exc:
            self._sock.close()
            raise LinkError(f"--listen {endpoint}: cannot bind: {exc.strerror or exc}") from exc
        except (socket.gaierror, UnicodeError) as exc:  # pragma: no cover - resolver specific
            self._sock.close()
            raise LinkError(f"--listen {endpoint}: cannot resolve host: {exc}") from exc
        self._sock.setblocking(False)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.local_address: tuple[str, int] = self._sock.getsockname()
        if endpoint.mode == "udpout":
            try:
                addr = socket.getaddrinfo(endpoint.host, endpoint.port, socket.AF_INET, socket.SOCK_DGRAM)[0][4]
            except socket.gaierror as exc:
                self._sock.close()
                raise LinkError(f"--listen {endpoint}: cannot resolve host: {exc}") from exc
            self._add_client((addr[0], addr[1]), permanent=True)

    # -- plumbing ------------------------------------------------------------------------------------------

    def fileno(self) -> int:
        return self._sock.fileno()

    def close(self) -> None:
        self._sock.close()

    @property
    def clients(self) -> list[tuple[str, int]]:
        return list(self._clients)

    def _add_client(self, addr: tuple[str, int], permanent: bool = False) -> _Client:
        if len(self._clients) >= MAX_CLIENTS:
            # forget the least recently heard learned client (a fuzzer must not grow this without bound)
            victims = [c for c in self._clients.values() if not c.permanent]
            if victims:
                del self._clients[min(victims, key=lambda c: c.last_heard_wall_ns).addr]
        c = _Client(addr=addr, permanent=permanent, last_heard_wall_ns=self.wall_clock_ns())
        now_sim, now_wall = self.plant.t_ns, self.wall_clock_ns()
        for name, (_, default_us, clock) in STREAMS.items():
            c.interval_ns[name] = None if default_us < 0 else default_us * 1000
            c.next_due_ns[name] = now_wall if clock == "wall" else now_sim
        self._clients[addr] = c
        self.stats.clients_learned += 1
        self.log(f"client {addr[0]}:{addr[1]} {'(udpout)' if permanent else 'learned'}")
        return c

    def _pack(self, msg) -> bytes:
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        return buf

    def _send(self, msg, addrs) -> None:
        buf = self._pack(msg)
        for a in addrs:
            # a vanished client (ICMP unreachable, full buffer) must not stop the vehicle
            with contextlib.suppress(OSError):
                self._sock.sendto(buf, a)

    def _send_all(self, msg) -> None:
        self._send(msg, list(self._clients))

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> None:
        self.log(f"STATUSTEXT: {text}")
        self._send_all(mavlink.MAVLink_statustext_message(severity, text.encode()[:50]))

    # -- receive -------------------------------------------------------------------------------------------

    def poll(self) -> Iterator[bool]:
        """Drain the socket; handle every frame in order. Yields once per motor command (a lockstep tick).

        The caller may advance the plant at each yield, so commands take effect in the order received.
        """
        while True:
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self.stats.datagrams += 1
            for msg in self._decode_datagram(data):
                client = self._clients.get(addr) or self._add_client(addr)
                client.last_heard_wall_ns = self.wall_clock_ns()
                client.sysid, client.compid = msg.get_srcSystem(), msg.get_srcComponent()
                try:
                    tick = self._handle(msg, client)
                except Exception as exc:  # a decodable but hostile message must never stop the plant
                    self.stats.handler_errors += 1
                    self.log(f"dropped {msg.get_type()}: {type(exc).__name__}: {exc}")
                    if msg.get_type() == "COMMAND_LONG":  # never leave a command unanswered
                        with contextlib.suppress(Exception):
                            self._ack(msg.command, mavlink.MAV_RESULT_FAILED, client)
                    continue
                if tick:
                    yield True

    def _decode_datagram(self, data: bytes, only_ids: frozenset[int] | None = None) -> list:
        return self._decoder.decode(data, only_ids)

    def _handle(self, msg, client: _Client) -> bool:
        mtype = msg.get_type()
        if (
            self.allow is not None
            and mtype in _COMMAND_TYPES
            and not self.allow.permits(msg.get_srcSystem(), msg.get_srcComponent())
        ):
            # not ours to obey: no effect, no ACK (an ACK would only tell a stranger we listen), counted
            self.stats.not_allowed += 1
            return False
        if mtype == "HIL_ACTUATOR_CONTROLS":
            if self.profile not in ("any", "hil"):
                return False
            return self._motor_command(list(msg.controls[: self.n]))
        if mtype == "SET_ACTUATOR_CONTROL_TARGET":
            if self.profile not in ("any", "px4-legacy") or not self._for_us(msg):
                return False
            if msg.group_mlx != 0:
                self.stats.bad_motor_commands += 1
                return False
            wrench = [float(v) for v in msg.controls[:4]]
            lim = 1.0 + RANGE_TOL  # group 0: roll, pitch, yaw in [-1, 1], thrust in [0, 1]
            if not (all(-lim <= v <= lim for v in wrench[:3]) and -RANGE_TOL <= wrench[3] <= lim):
                self.stats.motor_commands += 1
                self.stats.bad_motor_commands += 1
                return True
            return self._motor_command(self.mixer.commands(wrench))
        if mtype == "COMMAND_LONG":
            if not self._for_us(msg):
                return False
            self.stats.commands_long += 1
            return self._command_long(msg, client)
        if mtype == "COMMAND_INT":
            if self._for_us(msg):
                self._ack(msg.command, mavlink.MAV_RESULT_UNSUPPORTED, client)
            return False
        if mtype == "TIMESYNC":
            if msg.tc1 == 0:  # a request; tc1 != 0 is someone's reply
                self._send(mavlink.MAVLink_timesync_message(self.plant.t_ns, msg.ts1), [client.addr])
            return False
        return False

    @staticmethod
    def _for_us(msg) -> bool:
        return msg.target_system in (0, SYSID) and msg.target_component in (0, COMPID)

    def _motor_command(self, values: list[float]) -> bool:
        """Apply normalised commands c in [0, 1] if armed. Always a lockstep tick.

        A command with any value non-finite or outside [0, 1] (beyond a rounding tolerance) is invalid: it
        is refused whole and counted, the motors keep the previous command (and the command timeout keeps
        running), so a broken or hostile sender cannot get full throttle by sending 1e9.
        """
        self.stats.motor_commands += 1
        if len(values) != self.n or not all(-RANGE_TOL <= v <= 1.0 + RANGE_TOL for v in values):  # False for NaN
            self.stats.bad_motor_commands += 1
            return True
        if not self.armed:
            self.stats.ignored_disarmed += 1
            return True
        self.motor_cmd = [0.0 if v < 0.0 else 1.0 if v > 1.0 else float(v) for v in values]
        self.last_cmd_t_ns = self.plant.t_ns
        if self.timed_out:
            self.timed_out = False
            self.statustext("motor commands resumed", mavlink.MAV_SEVERITY_INFO)
        return True

    def _ack(self, command: int, result: int, client: _Client) -> None:
        msg = mavlink.MAVLink_command_ack_message(command, result, 0, 0, client.sysid, client.compid)
        self._send(msg, [client.addr])

    def _command_long(self, msg, client: _Client) -> bool:
        cmd = msg.command
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        R = mavlink
        if cmd == R.MAV_CMD_DO_SET_ACTUATOR:
            if self.profile not in ("any", "px4"):
                self._ack(cmd, R.MAV_RESULT_DENIED, client)
                return False
            result, values = self._set_actuator_values(p)
            if values is None:
                self.stats.motor_commands += 1
                self.stats.bad_motor_commands += 1
                self._ack(cmd, result, client)
                return True
            if not self.armed:
                self._ack(cmd, R.MAV_RESULT_DENIED, client)
            else:
                self._ack(cmd, R.MAV_RESULT_ACCEPTED, client)
            return self._motor_command(values)
        if cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            self._ack(cmd, self._arm_disarm(p[0], p[1]), client)
            return False
        if cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._ack(cmd, self._set_interval(p[0], p[1], client), client)
            return False
        if cmd == R.MAV_CMD_GET_MESSAGE_INTERVAL:
            ok = self._send_message_interval(p[0], client)
            self._ack(cmd, R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_DENIED, client)
            return False
        if cmd == R.MAV_CMD_REQUEST_MESSAGE:
            self._ack(cmd, self._request_message(p[0], p[1], client), client)
            return False
        if cmd == R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(cmd, R.MAV_RESULT_ACCEPTED, client)
            self._send(self._autopilot_version(), [client.addr])
            return False
        self._ack(cmd, R.MAV_RESULT_UNSUPPORTED, client)
        return False

    def _set_actuator_values(self, p: list[float]) -> tuple[int, list[float] | None]:
        """DO_SET_ACTUATOR: param1..6 = 2c - 1 for actuators 6k+1..6k+6 (param7 = k); NaN = unchanged."""
        k = p[6]
        if not math.isfinite(k) or k < 0 or k != int(k):
            return mavlink.MAV_RESULT_DENIED, None
        values = list(self.motor_cmd)
        for i in range(6):
            j = 6 * int(k) + i
            v = p[i]
            if math.isnan(v):
                continue
            if not -1.0 - RANGE_TOL <= v <= 1.0 + RANGE_TOL:  # the range of DO_SET_ACTUATOR (inf included)
                return mavlink.MAV_RESULT_DENIED, None
            if j < self.n:
                values[j] = (v + 1.0) / 2.0
        return mavlink.MAV_RESULT_ACCEPTED, values

    def _arm_disarm(self, p1: float, p2: float) -> int:
        R = mavlink
        if p1 == 1.0:
            if not self.armed:
                self.armed = True
                self.motor_cmd = list(self.arm_command)
                self.last_cmd_t_ns = self.plant.t_ns
                self.timed_out = False
                self.log("armed")
                if self.on_arm:
                    self.on_arm(True)
            return R.MAV_RESULT_ACCEPTED
        if p1 == 0.0:
            if not self.armed:
                return R.MAV_RESULT_ACCEPTED
            if not self.plant.on_ground and p2 != FORCE_MAGIC:
                self.statustext("disarm denied: not landed (param2=21196 forces)")
                return R.MAV_RESULT_DENIED
            self.armed = False
            self.motor_cmd = [0.0] * self.n
            self.log("disarmed")
            if self.on_arm:
                self.on_arm(False)
            return R.MAV_RESULT_ACCEPTED
        return R.MAV_RESULT_DENIED

    def _set_interval(self, msg_id: float, interval_us: float, client: _Client) -> int:
        name = _STREAM_BY_ID.get(int(msg_id)) if math.isfinite(msg_id) else None
        if name is None or not math.isfinite(interval_us):
            return mavlink.MAV_RESULT_DENIED
        if interval_us == -1:
            client.interval_ns[name] = None
        elif interval_us == 0:
            default_us = STREAMS[name][1]
            client.interval_ns[name] = None if default_us < 0 else default_us * 1000
        elif interval_us > 0:
            client.interval_ns[name] = max(round(interval_us * 1000), self.min_interval_ns)
        else:
            return mavlink.MAV_RESULT_DENIED
        now = self.wall_clock_ns() if STREAMS[name][2] == "wall" else self.plant.t_ns
        client.next_due_ns[name] = now
        return mavlink.MAV_RESULT_ACCEPTED

    def _send_message_interval(self, msg_id: float, client: _Client) -> bool:
        name = _STREAM_BY_ID.get(int(msg_id)) if math.isfinite(msg_id) else None
        if name is None:
            return False
        iv = client.interval_ns[name]
        interval_us = -1 if iv is None else iv // 1000
        self._send(mavlink.MAVLink_message_interval_message(int(msg_id), interval_us), [client.addr])
        return True

    def _request_message(self, msg_id: float, p2: float, client: _Client) -> int:
        R = mavlink
        if not math.isfinite(msg_id):
            return R.MAV_RESULT_DENIED
        mid = int(msg_id)
        if mid == R.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
            return R.MAV_RESULT_ACCEPTED if self._send_message_interval(p2, client) else R.MAV_RESULT_DENIED
        if mid == R.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._send(self._autopilot_version(), [client.addr])
            return R.MAV_RESULT_ACCEPTED
        name = _STREAM_BY_ID.get(mid)
        if name is None:
            return R.MAV_RESULT_DENIED
        meas = self.plant.measure() if STREAMS[name][2] == "sim" else None
        with contextlib.suppress(OSError):
            self._sock.sendto(self._frame(name, meas), client.addr)
        return R.MAV_RESULT_ACCEPTED

    # -- timeout and telemetry -----------------------------------------------------------------------------

    def check_timeout(self) -> None:
        """Idle the motors if armed and no motor command arrived for the timeout (simulated time)."""
        if self.armed and not self.timed_out and self.plant.t_ns - self.last_cmd_t_ns > self.command_timeout_ns:
            self.timed_out = True
            self.motor_cmd = [0.0] * self.n
            self.stats.command_timeouts += 1
            self.statustext(f"motor command timeout {self.command_timeout_ns / 1e9:.2f}s: motors idle")

    def next_due_ns(self) -> int | None:
        """Earliest simulated time at which a sim-clock stream is due for some client (None: nothing on)."""
        best = None
        for c in self._clients.values():
            for name, (_, _, clock) in STREAMS.items():
                if clock == "sim" and c.interval_ns[name] is not None:
                    t = c.next_due_ns[name]
                    if best is None or t < best:
                        best = t
        return best

    def send_due(self) -> None:
        """Send every stream that is due (sim-clock streams by plant time, wall-clock ones by wall time)."""
        if not self._clients:
            return
        now_sim, now_wall = self.plant.t_ns, self.wall_clock_ns()
        due: dict[str, list[tuple[str, int]]] = {}
        expired = []
        for addr, c in self._clients.items():
            if not c.permanent and now_wall - c.last_heard_wall_ns > CLIENT_EXPIRY_NS:
                expired.append(addr)
                continue
            for name, iv in c.interval_ns.items():
                if iv is None:
                    continue
                now = now_sim if STREAMS[name][2] == "sim" else now_wall
                t = c.next_due_ns[name]
                if now >= t and c.last_sent_ns.get(name) != now:  # never twice with one timestamp
                    c.last_sent_ns[name] = now
                    due.setdefault(name, []).append(addr)
                    # Keep the schedule's grid through small delays (a late wake-up on a busy machine must
                    # not cost a message: the next one follows one physics step later); after a real
                    # stall, or when the lockstep period exceeds the interval, resynchronise instead.
                    t += iv
                    c.next_due_ns[name] = t if t > now - 2 * iv else now + iv
        for addr in expired:
            self.log(f"client {addr[0]}:{addr[1]} silent for {CLIENT_EXPIRY_NS // 1_000_000_000} s: forgotten")
            del self._clients[addr]
        if not due:
            return
        # one sensor sample per instant: ATTITUDE and ATTITUDE_QUATERNION carry the same noisy reading
        meas = self.plant.measure() if any(STREAMS[name][2] == "sim" for name in due) else None
        # One datagram per client with all its due frames (as PX4 does): one sendto and one wake-up of
        # the client per tick instead of one per message, which is most of the cost on loopback.
        per_client: dict[tuple[str, int], list[bytes]] = {}
        for name, addrs in due.items():
            buf = self._frame(name, meas)
            for a in addrs:
                per_client.setdefault(a, []).append(buf)
        for a, bufs in per_client.items():
            with contextlib.suppress(OSError):
                self._sock.sendto(b"".join(bufs), a)

    def _frame(self, name: str, meas: Measurement | None) -> bytes:
        """The wire bytes of one telemetry message (the loop-rate ones through :func:`fast_pack`)."""
        R, mav = mavlink, self._mav
        if mav.signing.sign_outgoing:  # fast_pack writes unsigned frames only
            return self._pack(self._build(name, meas))
        t_ns = self.plant.t_ns
        t_ms = (t_ns // 1_000_000) & 0xFFFFFFFF
        m = meas
        if name == "ATTITUDE":
            buf = fast_pack(
                mav,
                R.MAVLink_attitude_message,
                t_ms,
                m.roll_rad,
                m.pitch_rad,
                m.yaw_rad,
                m.p_radps,
                m.q_radps,
                m.r_radps,
            )
        elif name == "ATTITUDE_QUATERNION":
            w, x, y, z = m.quat_wxyz
            cls = R.MAVLink_attitude_quaternion_message
            buf = fast_pack(mav, cls, t_ms, w, x, y, z, m.p_radps, m.q_radps, m.r_radps, 0.0, 0.0, 0.0, 0.0)
        elif name == "LOCAL_POSITION_NED":
            buf = fast_pack(mav, R.MAVLink_local_position_ned_message, t_ms, *m.position_ned_m, *m.velocity_ned_mps)
        elif name == "ACTUATOR_OUTPUT_STATUS":
            cls = R.MAVLink_actuator_output_status_message
            buf = fast_pack(mav, cls, t_ns // 1000, self.n, *self.actuator_outputs_us())
        else:
            return self._pack(self._build(name, meas))
        mav.seq = (mav.seq + 1) % 256
        return buf

    def _build(self, name: str, meas: Measurement | None):
        R = mavlink
        t_ns = self.plant.t_ns
        t_ms = (t_ns // 1_000_000) & 0xFFFFFFFF
        if name == "ATTITUDE":
            m = meas
            return R.MAVLink_attitude_message(t_ms, m.roll_rad, m.pitch_rad, m.yaw_rad, m.p_radps, m.q_radps, m.r_radps)
        if name == "ATTITUDE_QUATERNION":
            m = meas
            w, x, y, z = m.quat_wxyz
            return R.MAVLink_attitude_quaternion_message(
                t_ms, w, x, y, z, m.p_radps, m.q_radps, m.r_radps, [0.0, 0.0, 0.0, 0.0]
            )
        if name == "LOCAL_POSITION_NED":
            (x, y, z), (vx, vy, vz) = meas.position_ned_m, meas.velocity_ned_mps
            return R.MAVLink_local_position_ned_message(t_ms, x, y, z, vx, vy, vz)
        if name == "ACTUATOR_OUTPUT_STATUS":
            return R.MAVLink_actuator_output_status_message(t_ns // 1000, self.n, self.actuator_outputs_us())
        if name == "HIGHRES_IMU":
            ax, ay, az = self.plant.specific_force_body_mps2()
            p, q, r, alt = meas.p_radps, meas.q_radps, meas.r_radps, -meas.position_ned_m[2]
            # fields_updated: acc (0-2), gyro (3-5), pressure_alt (11)
            return R.MAVLink_highres_imu_message(
                t_ns // 1000, ax, ay, az, p, q, r, 0.0, 0.0, 0.0, 0.0, 0.0, alt, 25.0, 0b1000_0011_1111, 0
            )
        if name == "HEARTBEAT":
            base = R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (R.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            status = R.MAV_STATE_ACTIVE if self.armed else R.MAV_STATE_STANDBY
            return R.MAVLink_heartbeat_message(
                R.MAV_TYPE_QUADROTOR, R.MAV_AUTOPILOT_PX4, base, PX4_MAIN_MODE_OFFBOARD << 16, status, 3
            )
        if name == "SYS_STATUS":
            sensors = R.MAV_SYS_STATUS_SENSOR_3D_GYRO | R.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            sensors |= R.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            st = self.stats

            def u16(v: int) -> int:
                return min(int(v), 65535)

            drop = u16(10000 * st.bad_frames / max(1, st.frames + st.bad_frames))
            return R.MAVLink_sys_status_message(
                sensors, sensors, sensors, 0, 12600, -1, -1, drop,
                u16(st.bad_frames), u16(st.ignored_disarmed), u16(st.command_timeouts), u16(st.bad_motor_commands),
                u16(st.signature_rejected + st.not_allowed),
            )  # fmt: skip
        raise KeyError(name)  # pragma: no cover - STREAMS and _build list the same names

    def security_stats(self) -> dict[str, int]:
        """Signing counters (empty without --signing-key): signed_ok, bad_signature, replayed, stale, ..."""
        if self.verifier is None:
            return {}
        return signing_stats(self._mav, self.verifier)

    def actuator_outputs_us(self) -> list[float]:
        """PX4-style PWM: 900 us disarmed, 1000 + 1000 c armed (c = 0 is idle); 32 entries."""
        if self.armed:
            vals = [PWM_MIN_US + (PWM_MAX_US - PWM_MIN_US) * c for c in self.motor_cmd]
        else:
            vals = [PWM_DISARMED_US] * self.n
        return vals + [0.0] * (32 - self.n)

    def _autopilot_version(self):
        R = mavlink
        caps = R.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        zero8 = [0] * 8
        return R.MAVLink_autopilot_version_message(caps, 0x01000000, 0, 0, 0, zero8, zero8, zero8, 0, 0, 1)


def debug_log(quiet: bool) -> Callable[[str], None]:
    """A logger writing ``vtol-sitl: ...`` lines to stderr (silent when quiet)."""
    if quiet:
        return lambda _msg: None

    def log(msg: str) -> None:
        print(f"vtol-sitl: {msg}", file=sys.stderr, flush=True)

    return log


class ProbeClient:
    """A minimal ground-station-side client of the face, for benchmarks and diagnostics.

    Sends as sysid 255 / compid 190 over its own UDP socket to ``(host, port)``; decodes what comes back
    with the same frame splitter as the face. Kept here so that pymavlink stays confined to this module.
    """

    def __init__(self, host: str, port: int, timeout_s: float = 2.0) -> None:
        self.addr = (host, port)
        self.timeout_s = timeout_s
        self._mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=mavlink.MAV_COMP_ID_MISSIONPLANNER)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.settimeout(timeout_s)
        self._stats = FaceStats()
        rx_mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        rx_mav.robust_parsing = True
        self._splitter = DatagramDecoder(rx_mav, self._stats)

    def close(self) -> None:
        self._sock.close()

    def send(self, msg) -> None:
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self._sock.sendto(buf, self.addr)

    def heartbeat(self) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))

    def command_long(self, command: int, *params: float) -> None:
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(SYSID, COMPID, command, 0, *p))

    def arm(self, armed: bool = True) -> None:
        self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if armed else 0.0)

    def set_interval(self, message_name: str, interval_us: float) -> None:
        self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, STREAMS[message_name][0], interval_us)

    def hil_controls(self, c: list[float], time_usec: int = 0) -> None:
        controls = [float(v) for v in c] + [0.0] * (16 - len(c))
        if self._mav.signing.sign_outgoing:
            self.send(mavlink.MAVLink_hil_actuator_controls_message(time_usec, controls, 0, 0))
            return
        # wire order of HIL_ACTUATOR_CONTROLS: time_usec, flags, controls[16], mode
        buf = fast_pack(self._mav, mavlink.MAVLink_hil_actuator_controls_message, time_usec, 0, *controls, 0)
        self._mav.seq = (self._mav.seq + 1) % 256
        self._sock.sendto(buf, self.addr)

    def receive(self, only_ids: frozenset[int] | None = None) -> list:
        """One datagram's decoded messages (blocks up to the timeout; [] on timeout)."""
        try:
            data, _ = self._sock.recvfrom(65535)
        except TimeoutError:
            return []
        return self._splitter.decode(data, only_ids)

    def wait_for(self, mtype: str, timeout_s: float | None = None):
        """Return the next message of type ``mtype`` (others are dropped undecoded); None on timeout."""
        wanted = frozenset({getattr(mavlink, f"MAVLINK_MSG_ID_{mtype}")})
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while time.monotonic() < deadline:
            for msg in self.receive(wanted):
                if msg.get_type() == mtype:
                    return msg
        return None
