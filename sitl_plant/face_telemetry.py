"""The telemetry side of the SITL face: the streams, their schedules per client, and their frames.

:class:`TelemetryStreams` is the part of :class:`~sitl_plant.mavlink_face.MavlinkFace` that sends: every
stream that is due for a client (sim-clock streams by plant time, wall-clock ones by wall time), one
datagram per client per call, the loop-rate messages through the struct fast path.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

from sitl_plant.autopilot import Autopilot, custom_mode
from sitl_plant.dynamics import Measurement, Plant
from sitl_plant.wire import FaceStats, fast_pack, mavlink

CLIENT_EXPIRY_NS = 30_000_000_000  # forget a learned client silent this long (wall clock)

# Telemetry streams: name -> (message id, default interval in us or -1 = off, clock).
STREAMS: dict[str, tuple[int, int, str]] = {
    "HEARTBEAT": (mavlink.MAVLINK_MSG_ID_HEARTBEAT, 1_000_000, "wall"),
    "SYS_STATUS": (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 1_000_000, "wall"),
    "ATTITUDE": (mavlink.MAVLINK_MSG_ID_ATTITUDE, 4_000, "sim"),
    "ATTITUDE_QUATERNION": (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 4_000, "sim"),
    "LOCAL_POSITION_NED": (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20_000, "sim"),
    "ACTUATOR_OUTPUT_STATUS": (mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, 20_000, "sim"),
    "EXTENDED_SYS_STATE": (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 200_000, "sim"),
    "HIGHRES_IMU": (mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, -1, "sim"),
    # the simulator's ground truth (off until asked for, as PX4 SITL streams SIH's): true attitude and body rates,
    # so a flight's log can be judged on the true rates (vtol_companion.logtools.truth), not the noisy ATTITUDE
    "HIL_STATE_QUATERNION": (mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, -1, "sim"),
}
TRUTH_ALT_ORIGIN_MM = 0  # HIL_STATE_QUATERNION alt (mm) at NED z = 0; lat/lon are 0 (the SITL has no geodesy)
STREAM_BY_ID = {v[0]: k for k, v in STREAMS.items()}


def reschedule(c: Any) -> None:
    """After a client's stream intervals changed: its list of streams on, then :func:`reschedule_due`."""
    c.streams_on = [(name, iv, STREAMS[name][2] == "sim") for name, iv in c.interval_ns.items() if iv is not None]
    reschedule_due(c)


def reschedule_due(c: Any) -> None:
    """A client's earliest due instant per clock (None: no stream on that clock), from its schedule: what
    :meth:`TelemetryStreams.send_due` compares with the clocks before it looks at any stream."""
    t_sim = t_wall = None
    for name, _, on_sim in c.streams_on:
        t = c.next_due_ns[name]
        if on_sim:
            t_sim = t if t_sim is None or t < t_sim else t_sim
        else:
            t_wall = t if t_wall is None or t < t_wall else t_wall
    c.sim_due_ns, c.wall_due_ns = t_sim, t_wall


class TelemetryStreams:
    """Stream scheduling and telemetry frames; the face provides the state below."""

    plant: Plant
    n: int
    armed: bool
    motor_cmd: list[float]
    autopilot: Autopilot
    actuator_outputs_us: Callable[[], list[float]]
    landed_state: Callable[[], int]
    stats: FaceStats
    wall_clock_ns: Callable[[], int]
    log: Callable[[str], None]
    _clients: dict[tuple[str, int], Any]
    _mav: Any
    _sock: Any
    _pack: Callable[[Any], bytes]

    def next_due_ns(self) -> int | None:
        """Earliest simulated time at which a sim-clock stream is due for some client (None: nothing on)."""
        best = None
        for c in self._clients.values():
            t = c.sim_due_ns
            if t is not None and (best is None or t < best):
                best = t
        return best

    def send_due(self) -> None:
        """Send every stream that is due (sim-clock streams by plant time, wall-clock ones by wall time)."""
        if not self._clients:
            return
        now_sim, now_wall = self.plant.t_ns, self.wall_clock_ns()
        due: dict[str, list[tuple[str, int]]] = {}
        expired = []
        sim_due = False
        for addr, c in self._clients.items():
            if not c.permanent and now_wall - c.last_heard_wall_ns > CLIENT_EXPIRY_NS:
                expired.append(addr)
                continue
            t_sim, t_wall = c.sim_due_ns, c.wall_due_ns
            if (t_sim is None or now_sim < t_sim) and (t_wall is None or now_wall < t_wall):
                continue  # nothing of this client's is due yet (the common case between telemetry instants)
            next_due, last_sent = c.next_due_ns, c.last_sent_ns
            t_sim = t_wall = None  # the client's earliest next instants, as reschedule_due finds them
            for name, iv, on_sim in c.streams_on:
                now = now_sim if on_sim else now_wall
                t = next_due[name]
                if now >= t and last_sent.get(name) != now:  # never twice with one timestamp
                    last_sent[name] = now
                    due.setdefault(name, []).append(addr)
                    sim_due = sim_due or on_sim
                    # Keep the schedule's grid through small delays (a late wake-up on a busy machine must
                    # not cost a message: the next one follows one physics step later); after a real
                    # stall, or when the lockstep period exceeds the interval, resynchronise instead.
                    t += iv
                    t = next_due[name] = t if t > now - 2 * iv else now + iv
                if on_sim:
                    t_sim = t if t_sim is None or t < t_sim else t_sim
                else:
                    t_wall = t if t_wall is None or t < t_wall else t_wall
            c.sim_due_ns, c.wall_due_ns = t_sim, t_wall  # reschedule_due(c) in the same pass
        for addr in expired:
            self.log(f"client {addr[0]}:{addr[1]} silent for {CLIENT_EXPIRY_NS // 1_000_000_000} s: forgotten")
            del self._clients[addr]
        if not due:
            return
        # one sensor sample per instant: ATTITUDE and ATTITUDE_QUATERNION carry the same noisy reading
        meas = self.plant.measure() if sim_due else None
        # One datagram per client with all its due frames (as PX4 does): one sendto and one wake-up of
        # the client per tick instead of one per message, which is most of the cost on loopback.
        if len(self._clients) == 1:
            (addr,) = self._clients
            data = b"".join([self._frame(name, meas) for name in due])
            with contextlib.suppress(OSError):
                self._sock.sendto(data, addr)
            return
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
            buf = fast_pack(mav, cls, t_ns // 1000, 2 * self.n, *self.actuator_outputs_us())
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
            return R.MAVLink_actuator_output_status_message(t_ns // 1000, 2 * self.n, self.actuator_outputs_us())
        if name == "EXTENDED_SYS_STATE":
            return R.MAVLink_extended_sys_state_message(R.MAV_VTOL_STATE_MC, self.landed_state())
        if name == "HIGHRES_IMU":
            ax, ay, az = self.plant.specific_force_body_mps2()
            p, q, r, alt = meas.p_radps, meas.q_radps, meas.r_radps, -meas.position_ned_m[2]
            # fields_updated: acc (0-2), gyro (3-5), pressure_alt (11)
            return R.MAVLink_highres_imu_message(
                t_ns // 1000, ax, ay, az, p, q, r, 0.0, 0.0, 0.0, 0.0, 0.0, alt, 25.0, 0b1000_0011_1111, 0
            )
        if name == "HIL_STATE_QUATERNION":
            st = self.plant.state  # the true state, without sensor noise
            vn = st.velocity_ned_mps
            return R.MAVLink_hil_state_quaternion_message(
                t_ns // 1000, [float(v) for v in st.quat_wxyz], *(float(w) for w in st.omega_body_radps), 0, 0,
                TRUTH_ALT_ORIGIN_MM - round(1000.0 * float(st.position_ned_m[2])),
                *(round(100.0 * float(v)) for v in vn), 0, 0, 0, 0, 0,
            )  # fmt: skip
        if name == "HEARTBEAT":
            base = R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (R.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            status = R.MAV_STATE_ACTIVE if self.armed else R.MAV_STATE_STANDBY
            return R.MAVLink_heartbeat_message(
                R.MAV_TYPE_QUADROTOR, R.MAV_AUTOPILOT_PX4, base, custom_mode(self.autopilot.mode), status, 3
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

    def _autopilot_version(self):
        R = mavlink
        caps = R.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        zero8 = [0] * 8
        return R.MAVLink_autopilot_version_message(caps, 0x01000000, 0, 0, 0, zero8, zero8, zero8, 0, 0, 1)
