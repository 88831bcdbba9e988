"""A minimal ground-station-side client of the SITL face, for benchmarks and diagnostics."""

from __future__ import annotations

import socket
import time

from sitl_plant.waiting import ReadableWait
from sitl_plant.wire import COMPID, SYSID, DatagramDecoder, FaceStats, fast_pack, mavlink


class ProbeClient:
    """A minimal ground-station-side client of the face, for benchmarks and diagnostics.

    Sends as sysid 255 / compid 190 over its own UDP socket to ``(host, port)``; decodes what comes back
    with the same frame splitter as the face. ``spin_s``: how long a receive polls before it sleeps, while
    replies come that fast (:class:`~sitl_plant.waiting.ReadableWait`, the lockstep SITL's own wait).
    """

    def __init__(self, host: str, port: int, timeout_s: float = 2.0, spin_s: float = 0.0) -> None:
        self.addr = (host, port)
        self.timeout_s = timeout_s
        self._mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=mavlink.MAV_COMP_ID_MISSIONPLANNER)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.setblocking(False)  # receive() waits in its ReadableWait
        self._waiter = ReadableWait(self._sock.fileno(), round(spin_s * 1e9))
        self._stats = FaceStats()
        rx_mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        rx_mav.robust_parsing = True
        self._splitter = DatagramDecoder(rx_mav, self._stats)
        self._wanted: dict[str, frozenset[int]] = {}  # message type -> the id set wait_for decodes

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
        msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{message_name}")
        self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)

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
        """One datagram's decoded messages (waits up to the timeout; [] on timeout)."""
        if not self._waiter.wait(self.timeout_s):
            return []
        try:
            data = self._sock.recv(65535)
        except BlockingIOError:
            return []
        return self._splitter.decode(data, only_ids)

    def wait_for(self, mtype: str, timeout_s: float | None = None):
        """Return the next message of type ``mtype`` (others are dropped undecoded); None on timeout."""
        wanted = self._wanted.get(mtype)
        if wanted is None:
            wanted = self._wanted[mtype] = frozenset({getattr(mavlink, f"MAVLINK_MSG_ID_{mtype}")})
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while time.monotonic() < deadline:
            for msg in self.receive(wanted):
                if msg.get_type() == mtype:
                    return msg
        return None
