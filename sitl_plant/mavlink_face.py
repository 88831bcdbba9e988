"""The plant's MAVLink face: what a PX4-like autopilot (sysid 1, compid 1) shows on a UDP socket.

It owns a raw UDP socket (so it can serve several clients at once), decodes every datagram frame by frame
with :class:`~sitl_plant.wire.DatagramDecoder` (garbage and bad CRC are dropped and counted, never raised),
answers commands, turns the three motor-command profiles into normalised motor commands c in [0, 1], and
sends telemetry to every client it has heard from (:class:`~sitl_plant.face_telemetry.TelemetryStreams`).

It does not own time: the simulated time is the plant's ``t_ns`` (telemetry timestamps, message
intervals, the optional command timeout, TIMESYNC), and a wall clock is injected for HEARTBEAT and SYS_STATUS
(1 Hz of real time in every mode, so a ground station's link-loss logic sees a steady heartbeat).

As PX4 (measured against PX4 SITL): motor commands persist with no timeout (``command_timeout_ns`` adds
one, 0 = none), a disarm in the air is refused with TEMPORARILY_REJECTED and PX4's STATUSTEXT unless forced,
and the outputs, parameters and modes are PX4's (:class:`~sitl_plant.face_outputs.FaceOutputs`).
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from sitl_plant.dynamics import Plant
from sitl_plant.endpoint import Endpoint
from sitl_plant.face_outputs import FaceOutputs
from sitl_plant.face_telemetry import STREAM_BY_ID, STREAMS, TelemetryStreams, reschedule
from sitl_plant.wire import COMPID, SYSID, DatagramDecoder, FaceStats, mavlink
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

FORCE_MAGIC = 21196  # param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in the air (PX4, ArduPilot)
DISARM_DENIED_TEXT = "Disarming denied: not landed"  # PX4 commander's words
MAX_CLIENTS = 32
PROFILES = ("any", "hil", "px4", "px4-legacy")
RANGE_TOL = 1e-6  # motor commands this far outside their range are rounding, clamped; further out: refused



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
_COMMAND_TYPES = frozenset(
    {"HIL_ACTUATOR_CONTROLS", "SET_ACTUATOR_CONTROL_TARGET", "COMMAND_LONG", "COMMAND_INT", "PARAM_SET"}
)
_PARAM_TYPES = frozenset({"PARAM_SET", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST"})


def _on_grid(t_ns: int, interval_ns: int | None) -> int:
    """A simulated-clock stream's first due instant from ``t_ns``: the next multiple of its interval. Streams of
    commensurate intervals then share instants, whenever each was asked for (ATTITUDE and the truth requested
    one physics step apart leave in one datagram, not a step apart for the whole flight)."""
    return t_ns if not interval_ns else t_ns + (-t_ns) % interval_ns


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
    # derived from the two above by face_telemetry.reschedule (kept there in step with every change)
    streams_on: list[tuple[str, int, bool]] = field(default_factory=list)  # (name, interval, on the sim clock)
    sim_due_ns: int | None = None  # earliest next_due_ns of a stream on the simulated clock
    wall_due_ns: int | None = None  # likewise on the wall clock


class MavlinkFace(TelemetryStreams, FaceOutputs):
    """Autopilot personality over UDP. Drive it with :meth:`poll`, :meth:`check_timeout`, :meth:`send_due`."""

    def __init__(
        self,
        endpoint: Endpoint,
        plant: Plant,
        *,
        command_timeout_ns: int = 0,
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
        if command_timeout_ns < 0:
            raise ConfigError(f"--command-timeout must be >= 0 s (0: none), got {command_timeout_ns / 1e9!r}")
        self.endpoint = endpoint
        self.plant = plant
        self.n = plant.n_rotors
        self.command_timeout_ns = int(command_timeout_ns)
        self.min_interval_ns = int(min_interval_ns if min_interval_ns is not None else plant.physics_step_ns)
        self.profile = profile
        self.arm_command = list(arm_command) if arm_command is not None else [0.0] * self.n
        self.actuator_set_latched = False  # a DO_SET_ACTUATOR value was stored (kept across disarm and arm, as PX4)
        self.wall_clock_ns = wall_clock_ns
        self.on_arm = on_arm
        self.log = log or (lambda _msg: None)
        self.mixer = TorqueMixer(plant.airframe)
        self.stats = FaceStats()
        self.armed = False
        self.motor_cmd: list[float] = [0.0] * self.n  # what the rotors are told now (normalised c)
        self.last_cmd_t_ns = 0
        self.timed_out = False
        self._init_outputs()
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
        self._rx_poll = select.poll()  # poll(): is another datagram queued?
        self._rx_poll.register(self._sock.fileno(), select.POLLIN)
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
            iv = None if default_us < 0 else default_us * 1000
            c.interval_ns[name] = iv
            c.next_due_ns[name] = now_wall if clock == "wall" else _on_grid(now_sim, iv)
        reschedule(c)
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

    def poll(self, max_datagrams: int = 0) -> Iterator[bool]:
        """Drain the socket (at most ``max_datagrams``; 0: all queued); handle every frame in order. Yields once
        per motor command (a lockstep tick).

        The caller may advance the plant at each yield, so commands take effect in the order received.
        """
        recvfrom, pending = self._sock.recvfrom, self._rx_poll.poll
        taken = 0
        while True:
            # after a datagram, ask whether another is queued (poll, ~1 us) rather than let recvfrom fail with
            # EAGAIN (a syscall and an exception, ~4 us): the end of every drain
            if taken and (taken == max_datagrams or not pending(0)):
                return
            taken += 1
            try:
                data, addr = recvfrom(65535)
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
        if mtype in _PARAM_TYPES:
            if self._for_us(msg):
                self._param_message(msg, client)
            return False
        if mtype == "TIMESYNC":
            if msg.tc1 == 0:  # a request; tc1 != 0 is someone's reply
                # tc1 = 0 would read as a request: at simulated time 0 (a client asking before the first
                # physics step) answer 1 ns instead
                self._send(mavlink.MAVLink_timesync_message(max(self.plant.t_ns, 1), msg.ts1), [client.addr])
            return False
        return False

    @staticmethod
    def _for_us(msg) -> bool:
        return msg.target_system in (0, SYSID) and msg.target_component in (0, COMPID)

    def _motor_command(self, values: list[float], latch: bool = False) -> bool:
        """Apply normalised commands c in [0, 1] if armed (``latch``, a DO_SET_ACTUATOR's: disarmed, store them for
        the next arming, as PX4). Always a lockstep tick.

        A command with any value non-finite or outside [0, 1] (beyond a rounding tolerance) is invalid: it
        is refused whole and counted, the motors keep the previous command (and the command timeout keeps
        running), so a broken or hostile sender cannot get full throttle by sending 1e9.
        """
        self.stats.motor_commands += 1
        hi = 1.0 + RANGE_TOL
        valid = len(values) == self.n
        clamped = []
        for v in values:
            if not -RANGE_TOL <= v <= hi:  # also NaN
                valid = False
                break
            clamped.append(0.0 if v < 0.0 else 1.0 if v > 1.0 else float(v))
        if not valid:
            self.stats.bad_motor_commands += 1
            return True
        if not self.armed:
            self.stats.ignored_disarmed += 1  # (the motors do not move)
            if latch:  # PX4's Actuator-Set function stores a DO_SET_ACTUATOR value disarmed and gives it at arming
                self.actuator_set, self.actuator_set_latched = clamped, True
            return True
        self.actuator_set = clamped
        self.actuator_set_latched = self.actuator_set_latched or latch
        self.last_cmd_t_ns = self.plant.t_ns
        self.update_outputs()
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
            # ACCEPTED armed or not, as PX4 (checked on PX4 SITL): a value sent disarmed is stored for the arming
            self._ack(cmd, R.MAV_RESULT_ACCEPTED, client)
            return self._motor_command(values, latch=True)
        if cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm_disarm(p[0], p[1])
            self._ack(cmd, result, client)
            if result == R.MAV_RESULT_TEMPORARILY_REJECTED:  # after the ACK, as PX4's commander sends it
                self.statustext(DISARM_DENIED_TEXT, R.MAV_SEVERITY_CRITICAL)
            return False
        result = self._mode_command(cmd, p)
        if result is not None:
            self._ack(cmd, result, client)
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
        """DO_SET_ACTUATOR: param1..6 are the values of actuators 6k+1..6k+6 (param7 = k), NaN = unchanged; a
        value becomes the rotor command through the airframe's command mapping (its ``[output]`` table)."""
        k = p[6]
        if not math.isfinite(k) or k < 0 or k != int(k):
            return mavlink.MAV_RESULT_DENIED, None
        values = list(self.actuator_set)
        for i in range(6):
            j = 6 * int(k) + i
            v = p[i]
            if math.isnan(v):
                continue
            if not -1.0 - RANGE_TOL <= v <= 1.0 + RANGE_TOL:  # the range of DO_SET_ACTUATOR (inf included)
                return mavlink.MAV_RESULT_DENIED, None
            if j < self.n:
                values[j] = self.plant.airframe.output.command(v)
        return mavlink.MAV_RESULT_ACCEPTED, values

    def _arm_disarm(self, p1: float, p2: float) -> int:
        R = mavlink
        if p1 == 1.0:
            if not self.armed:
                self.armed = True
                if self.actuator_set_latched:
                    # as PX4's Actuator-Set outputs: the last DO_SET_ACTUATOR value again (PX4 ramps to it in 0.5 s)
                    self.update_outputs()
                else:
                    self.actuator_set = list(self.arm_command)
                    self.motor_cmd = list(self.arm_command)
                self.last_cmd_t_ns = self.plant.t_ns
                self.timed_out = False
                self.enter_mode(self.autopilot.mode)  # the hold point: where it armed
                self.log("armed")
                if self.on_arm:
                    self.on_arm(True)
            return R.MAV_RESULT_ACCEPTED
        if p1 == 0.0:
            if not self.armed:
                return R.MAV_RESULT_ACCEPTED
            if not self.plant.on_ground and p2 != FORCE_MAGIC:
                return R.MAV_RESULT_TEMPORARILY_REJECTED
            self._disarm("disarmed")
            return R.MAV_RESULT_ACCEPTED
        return R.MAV_RESULT_DENIED

    def _set_interval(self, msg_id: float, interval_us: float, client: _Client) -> int:
        name = STREAM_BY_ID.get(int(msg_id)) if math.isfinite(msg_id) else None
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
        wall = STREAMS[name][2] == "wall"
        client.next_due_ns[name] = self.wall_clock_ns() if wall else _on_grid(self.plant.t_ns, client.interval_ns[name])
        reschedule(client)
        return mavlink.MAV_RESULT_ACCEPTED

    def _send_message_interval(self, msg_id: float, client: _Client) -> bool:
        name = STREAM_BY_ID.get(int(msg_id)) if math.isfinite(msg_id) else None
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
        name = STREAM_BY_ID.get(mid)
        if name is None:
            return R.MAV_RESULT_DENIED
        meas = self.plant.measure() if STREAMS[name][2] == "sim" else None
        with contextlib.suppress(OSError):
            self._sock.sendto(self._frame(name, meas), client.addr)
        return R.MAV_RESULT_ACCEPTED

    # -- timeout and telemetry -----------------------------------------------------------------------------

    def _disarm(self, why: str) -> None:
        self.armed = False
        if not self.actuator_set_latched:  # (PX4 keeps a DO_SET_ACTUATOR value across a disarm: see arming)
            self.actuator_set = [0.0] * self.n
        self.motor_cmd = [0.0] * self.n
        self._landed_since_ns = None
        self._apply_functions()
        self.log(why)
        if self.on_arm:
            self.on_arm(False)

    def check_timeout(self) -> None:
        """With a command timeout: idle the Actuator-Set outputs if armed and no motor command arrived for
        that long (simulated time). PX4 has no such timeout; it is off by default."""
        if (
            self.command_timeout_ns
            and self.armed
            and not self.timed_out
            and self.plant.t_ns - self.last_cmd_t_ns > self.command_timeout_ns
        ):
            self.timed_out = True
            self.actuator_set = [0.0] * self.n
            self.update_outputs()
            self.stats.command_timeouts += 1
            self.statustext(f"motor command timeout {self.command_timeout_ns / 1e9:.2f}s: motors idle")

    def security_stats(self) -> dict[str, int]:
        """Signing counters (empty without --signing-key): signed_ok, bad_signature, replayed, stale, ..."""
        if self.verifier is None:
            return {}
        return signing_stats(self._mav, self.verifier)
