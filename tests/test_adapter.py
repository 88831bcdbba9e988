"""The MAVLink adapter: connection strings, the pure decoder/encoder, output profiles and the housekeeping
(ACKs, retries, stream-rate supervision, TIMESYNC, the px4 output-follow check) over an in-memory link."""

from __future__ import annotations

import math
import os
import select
import socket
import time

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2

from vtol_companion.airframe import load_airframe
from vtol_companion.errors import LinkError
from vtol_companion.mavlink.adapter import AdapterConfig, MavlinkAdapter
from vtol_companion.mavlink.codec import FrameDecoder, decode_frame
from vtol_companion.mavlink.links import open_link, parse_connection
from vtol_companion.mavlink.profiles import legacy_mixer_matrix
from vtol_companion.motor_output import px4_pwm_us
from vtol_companion.telemetry import Attitude


def vehicle(sysid: int = 1, compid: int = 1):
    mav = mavlink2.MAVLink(None, sysid, compid)
    return mav


def pack(mav, msg) -> bytes:
    buf = bytes(msg.pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return buf


class MemLink:
    """A Link whose peer is the test: ``inbox`` is what the vehicle sends, ``sent`` what we wrote."""

    url = "mem:"

    def __init__(self) -> None:
        self.inbox: list[bytes] = []
        self.sent: list[bytes] = []

    def fileno(self) -> int:
        return -1

    def read_available(self):
        out, self.inbox = [(b, None, None) for b in self.inbox], []
        return out

    def write(self, data: bytes) -> bool:
        self.sent.append(data)
        return True

    def close(self) -> None:
        pass

    def sent_msgs(self):
        dec = FrameDecoder()
        return [f for b in self.sent for f in dec.feed(b)]


# ---- connection strings ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "kind", "host", "port", "device", "baud"),
    [
        ("udpin:0.0.0.0:14540", "udpin", "0.0.0.0", 14540, "", 0),
        ("udp:127.0.0.1:14550", "udpin", "127.0.0.1", 14550, "", 0),
        ("udpout:localhost:14550", "udpout", "localhost", 14550, "", 0),
        ("tcp:10.0.0.2:5760", "tcp", "10.0.0.2", 5760, "", 0),
        ("/dev/ttyAMA0,921600", "serial", "", 0, "/dev/ttyAMA0", 921600),
        ("/dev/ttyACM0", "serial", "", 0, "/dev/ttyACM0", 921600),
        ("serial:/dev/ttyS1:57600", "serial", "", 0, "/dev/ttyS1", 57600),
    ],
)
def test_connection_strings_parse(url, kind, host, port, device, baud):
    spec = parse_connection(url)
    assert (spec.kind, spec.host, spec.port, spec.device, spec.baud) == (kind, host, port, device, baud)


@pytest.mark.parametrize(
    ("url", "words"),
    [
        ("", "empty"),
        ("bogus", "unknown connection string"),
        ("udpin:127.0.0.1", "expected udpin:HOST:PORT"),
        ("udpout:127.0.0.1:0", "port 0"),
        ("tcp:host:99999", "port 99999"),
        ("/dev/ttyAMA0,12345", "baud rate '12345'"),
    ],
)
def test_bad_connection_strings_name_the_problem(url, words):
    with pytest.raises(LinkError, match=words):
        parse_connection(url)


def test_missing_serial_device_is_a_link_error(tmp_path):
    with pytest.raises(LinkError, match="does not exist"):
        open_link(f"{tmp_path}/ttyNOPE,921600")
    plain = tmp_path / "not-a-tty"
    plain.write_bytes(b"")
    with pytest.raises(LinkError, match="not a serial device"):
        open_link(f"{plain},115200")


def test_udp_links_talk_over_loopback_with_kernel_timestamps():
    server = open_link("udpin:127.0.0.1:0")
    try:
        port = server.local_port
        client = open_link(f"udpout:127.0.0.1:{port}")
        try:
            assert not server.write(b"nobody yet")  # udpin answers only a peer it has heard from
            assert client.write(b"hello")
            assert select.select([server.fileno()], [], [], 2.0)[0]
            got = server.read_available()
            assert got and got[0][0] == b"hello"
            assert got[0][1] is None or abs(got[0][1] - time.time_ns()) < 5e9  # kernel stamp, Unix ns
            assert not server.write(b"still nobody")  # hearing a datagram does not make its sender the peer
            server.set_peer(got[0][2])
            assert server.write(b"back")
            assert select.select([client.fileno()], [], [], 2.0)[0]
            back = client.read_available()
            assert back[0][0] == b"back"
        finally:
            client.close()
    finally:
        server.close()


@pytest.mark.parametrize(
    ("sent", "first_read"),
    [
        ([b"a", b"b", b"c"], 3),  # FIONREAD after each says another is queued: all in one read
        ([b"", b"", b"x"], 3),  # after an empty datagram recvmsg itself looks again
        ([b"a", b"", b"b"], 1),  # FIONREAD cannot tell a queued empty datagram from none: the next read has it
    ],
)
def test_udp_read_available_gets_every_datagram_without_a_failing_recv(sent, first_read):
    server = open_link("udpin:127.0.0.1:0")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for d in sent:
            tx.sendto(d, ("127.0.0.1", server.local_port))
        assert select.select([server.fileno()], [], [], 2.0)[0]
        time.sleep(0.05)  # loopback delivers at once; this only guards against a slow machine
        got = [g[0] for g in server.read_available()]
        assert len(got) == first_read
        got += [g[0] for g in server.read_available()]
        assert got == sent and server.read_available() == []
    finally:
        tx.close()
        server.close()


# ---- decoder ------------------------------------------------------------------------------------


def test_decoder_converts_attitude_and_keeps_the_exact_bytes():
    mav = vehicle()
    raw = pack(mav, mav.attitude_encode(1234, 0.1, -0.2, 0.3, 0.4, -0.5, 0.6))
    (frame,) = FrameDecoder().feed(raw)
    assert frame.raw == raw
    assert (frame.msg_name, frame.sysid, frame.compid) == ("ATTITUDE", 1, 1)
    att = frame.telemetry
    assert isinstance(att, Attitude)
    assert att.t_boot_ns == 1234 * 1_000_000
    assert att.p_radps == pytest.approx(0.4) and att.r_radps == pytest.approx(0.6)
    assert decode_frame(raw) == frame  # replay's standalone decode gives the same value


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_attitude_never_becomes_telemetry(bad):
    mav = vehicle()
    dec = FrameDecoder()
    (frame,) = dec.feed(pack(mav, mav.attitude_encode(1, 0.0, bad, 0.0, 0.0, 0.0, 0.0)))
    assert frame.telemetry is None and frame.rejected == "nonfinite"
    assert frame.fields["pitch"] is None  # JSON-safe for the recorder
    assert dec.counters["nonfinite"] == 1


def test_garbage_between_frames_is_counted_not_raised():
    mav = vehicle()
    a = pack(mav, mav.attitude_encode(1, 0, 0, 0, 0, 0, 0))
    b = pack(mav, mav.local_position_ned_encode(2, 1.0, 2.0, -3.0, 0.1, 0.2, -0.3))
    dec = FrameDecoder()
    frames = dec.feed(a + b"\x00garbage\xff" + b)
    assert [f.msg_name for f in frames] == ["ATTITUDE", "LOCAL_POSITION_NED"]
    assert frames[1].telemetry.z_m == pytest.approx(-3.0)
    assert dec.counters["bad_data"] >= 1


# ---- encoder and profiles -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def f450():
    return load_airframe("f450")


def _adapter(f450, profile="hil", **kw):
    link = MemLink()
    ad = MavlinkAdapter(link, f450, AdapterConfig(sysid=1, profile=profile, **kw))
    mav = vehicle()
    link.inbox.append(pack(mav, mav.heartbeat_encode(2, 12, 0, 0, 3)))
    ad.drain(0)
    return ad, link, mav


def test_companion_identity_and_heartbeat(f450):
    ad, link, _ = _adapter(f450)
    ad.service(0)
    hb = next(f for f in link.sent_msgs() if f.msg_name == "HEARTBEAT")
    assert (hb.sysid, hb.compid) == (1, 191)
    assert hb.fields["type"] == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.fields["autopilot"] == mavlink2.MAV_AUTOPILOT_INVALID
    assert hb.raw[0] == 0xFD  # MAVLink 2
    link.sent.clear()
    ad.service(500_000_000)
    assert not [f for f in link.sent_msgs() if f.msg_name == "HEARTBEAT"]  # 1 Hz, not every call
    ad.service(1_000_000_000)
    assert [f for f in link.sent_msgs() if f.msg_name == "HEARTBEAT"]


def test_hil_profile_sends_normalised_commands(f450):
    ad, link, _ = _adapter(f450, "hil")
    ad.send_motor_command(np.array([0.1, 0.5, 0.9, 1.2]), 5_000_000)
    (f,) = link.sent_msgs()
    assert f.msg_name == "HIL_ACTUATOR_CONTROLS"
    assert f.fields["controls"][:4] == pytest.approx([0.1, 0.5, 0.9, 1.0])  # clamped to [0, 1]
    assert f.fields["controls"][4:] == [0.0] * 12
    assert f.fields["mode"] & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED


def test_px4_profile_sends_do_set_actuator_through_the_command_mapping(f450):
    ad, link, _ = _adapter(f450, "px4")
    c = np.array([0.0, 0.25, 0.5, 1.0])
    ad.send_motor_command(c, 0)
    (f,) = link.sent_msgs()
    assert f.msg_name == "COMMAND_LONG" and f.fields["command"] == mavlink2.MAV_CMD_DO_SET_ACTUATOR
    # the default mapping (real ESCs): -1..1 on the thrust curve f = 0.65, so thrust c^2 at every command
    x = (np.array([f.fields[f"param{i}"] for i in range(1, 5)]) + 1.0) / 2.0
    assert 0.35 * x + 0.65 * x * x == pytest.approx(c * c, abs=1e-6)
    assert f.fields["param5"] is None and f.fields["param6"] is None  # NaN: leave outputs 5-6 alone
    assert f.fields["param7"] == 0.0
    # the PX4 SITL preset of px4-sih-quadx: value = c^2 (SIH's thrust is linear in the value)
    ad, link, _ = _adapter(load_airframe("px4-sih-quadx"), "px4")
    ad.send_motor_command(c, 0)
    (f,) = link.sent_msgs()
    assert [f.fields[f"param{i}"] for i in range(1, 5)] == pytest.approx(c * c)


def test_px4_legacy_profile_round_trips_through_the_plant_mixer(f450):
    """The plant's side of the px4-legacy convention (mavlink.profiles.legacy_mixer_matrix): t = clamp(pinv(M_n) w,
    0, 1), c = sqrt(t)."""
    ad, link, _ = _adapter(f450, "px4-legacy")
    c = np.array([0.55, 0.62, 0.58, 0.66])
    ad.send_motor_command(c, 0)
    (f,) = link.sent_msgs()
    assert f.msg_name == "SET_ACTUATOR_CONTROL_TARGET" and f.fields["group_mlx"] == 0
    w = np.array(f.fields["controls"][:4])
    M = legacy_mixer_matrix([r.position_m_frd for r in f450.rotors], [r.spin_sign_z_frd for r in f450.rotors])
    t = np.clip(np.linalg.pinv(M) @ w, 0, 1)
    assert np.sqrt(t) == pytest.approx(c, abs=1e-6)
    # roll right needs the left rotor (4) up: positive roll torque for W4 > W2 (eq. 13)
    assert w[0] > 0 and w[3] == pytest.approx(np.mean(c**2), rel=1e-6)


def test_px4_output_follow_check(f450):
    ad, link, mav = _adapter(f450, "px4")
    c = np.array([0.5, 0.5, 0.5, 0.5])
    ad.send_motor_command(c, 0)
    assert ad.follow_status(0) is None  # undecided
    # outputs sitting at the disarmed value: an ACK would say nothing, ACTUATOR_OUTPUT_STATUS does
    link.inbox.append(pack(mav, mav.actuator_output_status_encode(1000, 4, [900.0] * 4 + [0.0] * 28)))
    ad.drain(10_000_000)
    assert ad.follow_status(1_500_000_000) is False
    pwm = float(px4_pwm_us(f450.output.values(c))[0])  # the mapping's value for c, as PX4 reports it in PWM
    assert pwm == pytest.approx(1406.9, abs=0.1)
    link.inbox.append(pack(mav, mav.actuator_output_status_encode(2000, 4, [1500.0] * 4 + [0.0] * 28)))
    ad.send_motor_command(c, 1_500_000_000)
    ad.drain(1_510_000_000)
    assert ad.follow_status(2_600_000_000) is False  # 1500 us is 2c - 1 = 0, not this mapping's value
    link.inbox.append(pack(mav, mav.actuator_output_status_encode(3000, 4, [pwm] * 4 + [0.0] * 28)))
    ad.send_motor_command(c, 2_600_000_000)
    ad.drain(2_610_000_000)
    assert ad.follow_status(2_620_000_000) is True


# ---- commands, ACKs, rates, TIMESYNC -----------------------------------------------------------------


def test_command_ack_resolves_and_timeouts_retry_then_give_up(f450):
    ad, link, mav = _adapter(f450, command_timeout_ns=100, command_retries=3)
    ad.send_command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], 0)
    link.inbox.append(pack(mav, mav.command_ack_encode(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0)))
    ad.drain(50)
    (o,) = ad.take_outcomes()
    assert o.accepted and o.attempts == 1
    link.sent.clear()
    ad.send_command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [0.0], 1000)
    for t in (1100, 1200, 1300):
        ad.service(t)
    cmds = [f for f in link.sent_msgs() if f.msg_name == "COMMAND_LONG"]
    assert len(cmds) == 3 and [c.fields["confirmation"] for c in cmds] == [0, 1, 2]
    (o,) = ad.take_outcomes()
    assert o.result is None and "no COMMAND_ACK after 3 attempts" in o.describe()


def test_streams_requested_in_turn_and_rerequested_when_slow(f450):
    ad, link, mav = _adapter(f450, rate_hz=250.0, rate_check_window_ns=1_000_000_000)
    ad.request_streams(0)
    ad.service(0)

    def ack_all(t):
        for f in link.sent_msgs():
            if f.msg_name == "COMMAND_LONG":
                link.inbox.append(pack(mav, mav.command_ack_encode(f.fields["command"], 0)))
        link.sent.clear()
        ad.drain(t)
        ad.service(t)

    reqs = []
    for t in range(1, 4):
        reqs += [f for f in link.sent_msgs() if f.msg_name == "COMMAND_LONG"]
        ack_all(t)
    assert [(r.fields["param1"], r.fields["param2"]) for r in reqs[:2]] == [(30.0, 4000.0), (32.0, 20000.0)]
    assert ad.streams_requested()
    # 200 Hz arrives where 250 Hz was asked (< 90 %): asked again after the window
    for k in range(200):
        link.inbox.append(pack(mav, mav.attitude_encode(k, 0, 0, 0, 0, 0, 0)))
    ad.drain(500_000_000)
    ad.service(1_000_000_003)
    assert ad.attitude_rate_hz == pytest.approx(200, rel=0.01)
    ad.service(1_000_000_004)
    again = [f for f in link.sent_msgs() if f.msg_name == "COMMAND_LONG" and f.fields["param1"] == 30.0]
    assert again and ad.rate_rerequests == 1


def test_timesync_measures_round_trip_and_answers_requests(f450):
    ad, link, mav = _adapter(f450)
    ad.service(1_000_000)
    ts = next(f for f in link.sent_msgs() if f.msg_name == "TIMESYNC")
    assert ts.fields["tc1"] == 0 and ts.fields["ts1"] == 1_000_000
    link.sent.clear()
    link.inbox.append(pack(mav, mav.timesync_encode(777, 1_000_000)))  # the vehicle's reply
    link.inbox.append(pack(mav, mav.timesync_encode(0, 4242)))  # the vehicle's own request
    ad.drain(1_600_000)
    assert ad.link_latency_ns == 300_000
    reply = next(f for f in link.sent_msgs() if f.msg_name == "TIMESYNC")
    assert reply.fields["ts1"] == 4242 and reply.fields["tc1"] == 1_600_000


def test_vehicle_sysid_is_learned_from_the_autopilot_heartbeat(f450):
    link = MemLink()
    ad = MavlinkAdapter(link, f450, AdapterConfig(sysid=0))
    gcs = vehicle(255, 190)
    link.inbox.append(pack(gcs, gcs.heartbeat_encode(6, 8, 0, 0, 4)))  # a ground station: not the vehicle
    ad.drain(0)
    assert not ad.identified
    ap = vehicle(7, 1)
    link.inbox.append(pack(ap, ap.heartbeat_encode(2, 12, mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, 0, 4)))
    ad.drain(1)
    assert ad.identified and ad.vehicle_sysid == 7 and ad.vehicle_heartbeat.armed
    ad.send_heartbeat()
    assert link.sent_msgs()[-1].sysid == 7  # the companion uses the vehicle's sysid


def test_a_heartbeat_with_the_vehicles_ids_but_not_an_autopilots_is_not_the_vehicles(f450):
    # e.g. a ground station or a second companion misconfigured with sysid 1 / compid 1: its (disarmed) HEARTBEAT
    # must not become the vehicle's arming state, which ends control (runtime/loop.py) and decides the hand-back
    ad, link, mav = _adapter(f450)
    link.inbox.append(pack(mav, mav.heartbeat_encode(2, 12, mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, 0, 4)))
    ad.drain(1)
    assert ad.vehicle_heartbeat.armed
    for mav_type, autopilot in ((6, 12), (18, 12), (2, mavlink2.MAV_AUTOPILOT_INVALID)):  # GCS, onboard, invalid
        link.inbox.append(pack(mav, mav.heartbeat_encode(mav_type, autopilot, 0, 0, 4)))
        ad.drain(2)
        assert ad.vehicle_heartbeat.armed, (mav_type, autopilot)
    link.inbox.append(pack(mav, mav.heartbeat_encode(2, 12, 0, 0, 3)))  # the autopilot's own disarm counts
    ad.drain(3)
    assert not ad.vehicle_heartbeat.armed


def test_the_landed_state_is_the_latest_recent_extended_sys_state_and_undefined_is_none(f450):
    ad, link, mav = _adapter(f450)
    assert ad.landed_state(0) is None  # not streamed
    link.inbox.append(pack(mav, mav.extended_sys_state_encode(0, mavlink2.MAV_LANDED_STATE_ON_GROUND)))
    ad.drain(10)
    assert ad.landed_state(10) == mavlink2.MAV_LANDED_STATE_ON_GROUND
    assert ad.landed_state(10 + 2_000_000_000) is None  # not lately
    link.inbox.append(pack(mav, mav.extended_sys_state_encode(0, mavlink2.MAV_LANDED_STATE_UNDEFINED)))
    ad.drain(20)  # an autopilot without a land detector: not a refusal to wait for
    assert ad.landed_state(20) == mavlink2.MAV_LANDED_STATE_ON_GROUND
    link.inbox.append(pack(mav, mav.extended_sys_state_encode(0, mavlink2.MAV_LANDED_STATE_LANDING)))
    ad.drain(30)
    assert ad.landed_state(30) == mavlink2.MAV_LANDED_STATE_LANDING


def test_unknown_profile_is_refused(f450):
    with pytest.raises(LinkError, match="profile 'pwm'"):
        MavlinkAdapter(MemLink(), f450, AdapterConfig(sysid=1, profile="pwm"))


def test_udpin_locks_onto_the_autopilot_and_ignores_other_senders(f450):
    """A stray or hostile sender can neither inject telemetry nor redirect the motor commands."""
    link = open_link("udpin:127.0.0.1:0")
    ad = MavlinkAdapter(link, f450, AdapterConfig(sysid=0))
    vsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    hsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vsock.bind(("127.0.0.1", 0))
    hsock.bind(("127.0.0.1", 0))
    try:
        dest = ("127.0.0.1", link.local_port)
        v, h = vehicle(1, 1), vehicle(1, 1)  # the hostile sender even claims the vehicle's identity
        vsock.sendto(pack(v, v.heartbeat_encode(2, 12, 0, 0, 4)), dest)
        time.sleep(0.05)
        ad.drain(1_000)
        assert ad.identified
        hsock.sendto(
            pack(h, h.heartbeat_encode(2, 12, 0, 0, 4)) + pack(h, h.attitude_encode(9, 1, 1, 1, 9, 9, 9)), dest
        )
        vsock.sendto(pack(v, v.attitude_encode(10, 0.1, 0, 0, 0, 0, 0)), dest)
        time.sleep(0.05)
        frames = ad.drain(2_000)
        assert [f.frame.telemetry.roll_rad for f in frames] == [pytest.approx(0.1)]
        assert ad.foreign_source_datagrams == 1
        ad.send_motor_command(np.full(4, 0.5), 3_000)
        vsock.settimeout(1.0)
        assert decode_frame(vsock.recv(2048)).msg_name == "HIL_ACTUATOR_CONTROLS"
        hsock.setblocking(False)
        with pytest.raises(BlockingIOError):
            hsock.recv(2048)
        # the vehicle falls silent for longer than peer_relock: its HEARTBEAT from elsewhere re-locks
        hsock.sendto(pack(h, h.heartbeat_encode(2, 12, 0, 0, 4)), dest)
        time.sleep(0.05)
        ad.drain(2_000 + ad.config.peer_relock_ns + 1)
        assert ad.foreign_source_datagrams == 1 and link.peer == hsock.getsockname()
    finally:
        vsock.close()
        hsock.close()
        link.close()


def test_udpout_accepts_only_the_vehicle_it_sends_to_and_counts_spoofed_datagrams(f450):
    """The README's udpout link against a spoofer on the same host: ATTITUDE frames with the vehicle's ids
    and a fake 2 rad/s roll rate, sent to the controller's own port, must never reach the controller."""
    vsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    spoofer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vsock.bind(("127.0.0.1", 0))
    spoofer.bind(("0.0.0.0", 0))
    link = open_link(f"udpout:127.0.0.1:{vsock.getsockname()[1]}")
    try:
        ad = MavlinkAdapter(link, f450, AdapterConfig(sysid=0))
        # bound to the interface that reaches the vehicle (loopback here), not to every interface
        assert link.sock.getsockname()[0] == "127.0.0.1"
        ad.service(0)  # the companion's HEARTBEAT tells the vehicle where it is
        vsock.settimeout(2.0)
        _, companion = vsock.recvfrom(2048)
        v, fake = vehicle(1, 1), vehicle(1, 1)  # the spoofer claims the vehicle's identity
        vsock.sendto(pack(v, v.heartbeat_encode(2, 12, 0, 0, 4)), companion)
        for k in range(20):
            spoofer.sendto(pack(fake, fake.attitude_encode(k, 0, 0, 0, 2.0, 0, 0)), companion)
        vsock.sendto(pack(v, v.attitude_encode(30, 0.1, 0, 0, 0.05, 0, 0)), companion)
        frames, deadline = [], time.monotonic() + 2.0
        while time.monotonic() < deadline and not any(isinstance(f.frame.telemetry, Attitude) for f in frames):
            select.select([link.fileno()], [], [], 0.1)
            frames += ad.drain(1_000)
        time.sleep(0.05)  # every spoofed datagram was sent before the vehicle's last one: all have arrived
        frames += ad.drain(2_000)
        rates = [f.frame.telemetry.p_radps for f in frames if isinstance(f.frame.telemetry, Attitude)]
        assert ad.identified and rates == [pytest.approx(0.05)]
        assert link.foreign_dropped == 20 and ad.status(2_000)["rx_foreign_source"] == 20
    finally:
        link.close()
        vsock.close()
        spoofer.close()


def test_implausible_finite_telemetry_is_rejected():
    mav = vehicle()
    dec = FrameDecoder()
    bad = [
        mav.attitude_encode(1, 1e9, 0, 0, 0, 0, 0),
        mav.attitude_encode(1, 0, 1.7, 0, 0, 0, 0),
        mav.attitude_encode(1, 0, 0, 0, 0, 40.0, 0),
        mav.local_position_ned_encode(1, 0, 0, 3e38, 0, 0, 0),
        mav.local_position_ned_encode(1, 0, 0, -10, 0, 0, 400.0),
    ]
    frames = dec.feed(b"".join(pack(mav, m) for m in bad))
    assert [f.rejected for f in frames] == ["implausible"] * 5 and all(f.telemetry is None for f in frames)
    assert dec.counters["implausible"] == 5
    ok = dec.feed(pack(mav, mav.attitude_encode(1, 3.1, 1.5, 6.0, 30.0, -30.0, 0)))  # extreme but possible
    assert isinstance(ok[0].telemetry, Attitude)
