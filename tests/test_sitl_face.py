"""The MAVLink face in-process: URL parsing, the px4-legacy mixer, framing, and frame-level robustness."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest

from sitl_plant.dynamics import Plant
from sitl_plant.endpoint import parse_endpoint
from sitl_plant.mavlink_face import MavlinkFace, TorqueMixer
from sitl_plant.probe import ProbeClient
from sitl_plant.wire import fast_pack, mavlink
from vtol_companion.airframe import load_airframe
from vtol_companion.errors import ConfigError, LinkError


def test_endpoint_urls():
    assert str(parse_endpoint("udpin:127.0.0.1:0")) == "udpin:127.0.0.1:0"
    assert str(parse_endpoint("udp:0.0.0.0:14550")) == "udpin:0.0.0.0:14550"
    assert str(parse_endpoint("udpout://10.0.0.2:14550")) == "udpout:10.0.0.2:14550"
    for bad, word in [
        ("tcp:1.2.3.4:5", "scheme"),
        ("udpin:host", "HOST:PORT"),
        ("udpin:h:99999", "out of range"),
        ("udpout:h:0", "out of range"),
        ("udpin:h:x", "not an integer"),
        ("nothing", "expected"),
    ]:
        with pytest.raises(ConfigError, match=word):
            parse_endpoint(bad)


def test_binding_a_used_port_is_a_link_error():
    plant = Plant(load_airframe("f450"))
    first = MavlinkFace(parse_endpoint("udpin:127.0.0.1:0"), plant)
    try:
        port = first.local_address[1]
        with pytest.raises(LinkError, match="cannot bind"):
            MavlinkFace(parse_endpoint(f"udpin:127.0.0.1:{port}"), plant)
    finally:
        first.close()


@pytest.mark.parametrize("airframe_name", ["f450", "f450-x"])
def test_mixer_inverts_the_normalised_wrench_convention(airframe_name):
    af = load_airframe(airframe_name)
    mixer = TorqueMixer(af)
    # pure thrust t: every rotor gets c = sqrt(t)
    assert mixer.commands([0, 0, 0, 0.49]) == pytest.approx([0.7] * 4)
    # a small wrench inside the limits is reproduced exactly: M_n (c^2) = w
    w = [0.05, -0.03, 0.02, 0.5]
    t = np.array(mixer.commands(w)) ** 2
    assert mixer.M_n @ t == pytest.approx(w, abs=1e-12)
    # signs: +roll speeds up the rotors on the left (y < 0), +pitch the front ones, +yaw the ccw ones
    c = np.array(mixer.commands([0.1, 0, 0, 0.5]))
    ys = np.array([r.position_m_frd[1] for r in af.rotors])
    assert c[ys < 0].min() > c[ys > 0].max()
    c = np.array(mixer.commands([0, 0.1, 0, 0.5]))
    xs = np.array([r.position_m_frd[0] for r in af.rotors])
    assert c[xs > 0].min() > c[xs < 0].max()
    c = np.array(mixer.commands([0, 0, 0.1, 0.5]))
    ccw = np.array([r.spin == "ccw" for r in af.rotors])
    assert c[ccw].min() > c[~ccw].max()
    # out-of-range thrust is clamped per rotor, never NaN
    assert mixer.commands([0, 0, 0, 5.0]) == [1.0] * 4
    assert mixer.commands([0, 0, 0, -1.0]) == [0.0] * 4


@pytest.mark.parametrize(
    ("cls", "args", "wire"),
    [
        (mavlink.MAVLink_attitude_message, (1234, 0.1, -0.2, 0.3, 0.4, -0.5, 0.6), None),
        (mavlink.MAVLink_attitude_message, (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), None),  # all-zero payload
        (
            mavlink.MAVLink_attitude_quaternion_message,
            (77, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, [0.0, 0.0, 0.0, 0.0]),
            (77, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 0.0),
        ),
        (mavlink.MAVLink_local_position_ned_message, (5, 1.0, -2.0, -10.0, 0.1, 0.2, -0.3), None),
        (
            mavlink.MAVLink_actuator_output_status_message,
            (123456789, 4, [1500.0, 1600.0, 1000.0, 2000.0] + [0.0] * 28),
            (123456789, 4, 1500.0, 1600.0, 1000.0, 2000.0, *([0.0] * 28)),
        ),
        (
            mavlink.MAVLink_hil_actuator_controls_message,
            (42, [0.5, 0.6, 0.7, 0.8] + [0.0] * 12, 0, 0),
            (42, 0, 0.5, 0.6, 0.7, 0.8, *([0.0] * 12), 0),  # wire order: time_usec, flags, controls, mode
        ),
    ],
)
def test_fast_framing_is_byte_identical_to_pymavlink(cls, args, wire):
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.seq = 200
    want = cls(*args).pack(mav)
    assert fast_pack(mav, cls, *(wire or args)) == want
    decoded = mavlink.MAVLink(None).decode(bytearray(want))
    assert decoded.get_type() == cls.msgname


def test_decoder_survives_hostile_datagrams_and_counts_them():
    face = MavlinkFace(parse_endpoint("udpin:127.0.0.1:0"), Plant(load_airframe("f450")))
    try:
        good = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mavlink.MAVLink(None, 255, 190))
        assert [m.get_type() for m in face._decode_datagram(good + good)] == ["HEARTBEAT", "HEARTBEAT"]
        rng = np.random.default_rng(0)
        hostile = [b"", b"\xfd", b"\xfe\x05", good[:-1], good[:3] + b"\x80" + good[4:], b"\x00" * 100]
        hostile += [bytes(rng.integers(0, 256, int(n))) for n in rng.integers(1, 300, 200)]
        hostile += [b"\xfd" + bytes(rng.integers(0, 256, 40)) for _ in range(100)]
        for data in hostile:
            face._decode_datagram(data)  # never raises
        assert face.stats.bad_frames > 200
        # a good frame after garbage in the same datagram is still found (resynchronisation)
        assert [m.get_type() for m in face._decode_datagram(b"junk" + good)] == ["HEARTBEAT"]
    finally:
        face.close()


def test_probe_client_counts_a_corrupt_frame_instead_of_raising():
    """The probe (bench_sitl's client) decodes with its own DatagramDecoder; it once borrowed a half-built
    MavlinkFace whose missing verifier turned a bad CRC into AttributeError."""
    probe = ProbeClient("127.0.0.1", 9)
    try:
        good = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mavlink.MAVLink(None, 1, 1))
        corrupt = good[:-1] + bytes([good[-1] ^ 0xFF])
        assert probe._splitter.decode(corrupt) == []
        assert probe._stats.bad_frames >= 1
        assert [m.get_type() for m in probe._splitter.decode(good)] == ["HEARTBEAT"]
    finally:
        probe.close()


def test_nonfinite_and_disarmed_motor_commands_do_not_reach_the_motors():
    plant = Plant(load_airframe("f450"))
    plant.reset_hover()
    face = MavlinkFace(parse_endpoint("udpin:127.0.0.1:0"), plant)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tx = mavlink.MAVLink(None, 255, 190)

        def send(msg):
            client.sendto(msg.pack(tx), face.local_address)

        def drain():
            time.sleep(0.05)  # loopback delivery; the count below does not depend on timing beyond that
            return sum(1 for _ in face.poll())

        send(mavlink.MAVLink_hil_actuator_controls_message(0, [0.9] * 16, 0, 0))
        assert drain() == 1  # a tick, but ignored: not armed
        assert face.motor_cmd == [0.0] * 4 and face.stats.ignored_disarmed == 1
        send(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        drain()
        assert face.armed
        send(mavlink.MAVLink_hil_actuator_controls_message(0, [math.nan] + [0.5] * 15, 0, 0))
        drain()
        assert face.stats.bad_motor_commands == 1
        assert face.motor_cmd == [0.0] * 4  # armed from the ground: idle until a valid command
        send(mavlink.MAVLink_hil_actuator_controls_message(0, [1.0, 0.0, 0.5, 0.25] + [0.0] * 12, 0, 0))
        drain()
        assert face.motor_cmd == [1.0, 0.0, 0.5, 0.25]
        # out of [0, 1]: refused whole (not clamped), counted, the previous command stays
        for bad in ([1.5, 0.5, 0.5, 0.5], [0.5, -1.0, 0.5, 0.5], [1e9] * 4):
            send(mavlink.MAVLink_hil_actuator_controls_message(0, bad + [0.0] * 12, 0, 0))
            assert drain() == 1  # still a lockstep tick
        assert face.stats.bad_motor_commands == 4
        assert face.motor_cmd == [1.0, 0.0, 0.5, 0.25]
        # px4-legacy: torque outside [-1, 1] or thrust outside [0, 1] is refused too
        send(mavlink.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [2.0, 0, 0, 0.5, 0, 0, 0, 0]))
        send(mavlink.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0, 0, 0, -0.5, 0, 0, 0, 0]))
        drain()
        assert face.stats.bad_motor_commands == 6
        assert face.motor_cmd == [1.0, 0.0, 0.5, 0.25]
        # a rounding hair outside the range is clamped, not refused
        send(mavlink.MAVLink_hil_actuator_controls_message(0, [1.0 + 1e-7, -1e-7, 0.5, 0.5] + [0.0] * 12, 0, 0))
        drain()
        assert face.motor_cmd == [1.0, 0.0, 0.5, 0.5]
        # a command for another system is not ours: no tick, no change
        send(mavlink.MAVLink_set_actuator_control_target_message(0, 0, 7, 1, [0, 0, 0, 0.2, 0, 0, 0, 0]))
        assert drain() == 0
        assert face.motor_cmd == [1.0, 0.0, 0.5, 0.5]
    finally:
        client.close()
        face.close()


def test_fast_hil_decoder_matches_pymavlink_and_rejects_bad_crc():
    from sitl_plant.wire import _FastHil

    tx = mavlink.MAVLink(None, 42, 191)
    for controls in ([0.0] * 16, [0.1, 0.2, 0.3, 0.4] + [0.0] * 12, [float(i) / 16 for i in range(16)]):
        frame = mavlink.MAVLink_hil_actuator_controls_message(123, controls, 7, 5).pack(tx)
        ref = mavlink.MAVLink(None).decode(bytearray(frame))
        got = _FastHil.decode(frame)
        assert list(got.controls) == ref.controls
        assert (got.time_usec, got.mode, got.flags) == (ref.time_usec, ref.mode, ref.flags)
        assert (got.get_srcSystem(), got.get_srcComponent()) == (42, 191)
        bad = frame[:-1] + bytes([frame[-1] ^ 1])
        assert _FastHil.decode(bad) is None


def test_every_stream_frames_identically_on_the_fast_and_the_pymavlink_path_and_signs_when_asked():
    from sitl_plant.dynamics import PlantConfig
    from sitl_plant.face_telemetry import STREAMS

    plant = Plant(load_airframe("f450"), PlantConfig(gyro_noise_std_radps=0.1, attitude_noise_std_rad=0.01))
    plant.reset_hover()
    face = MavlinkFace(parse_endpoint("udpin:127.0.0.1:0"), plant)
    try:
        meas = plant.measure()
        for name in STREAMS:
            face._mav.seq = 9
            fast = face._frame(name, meas)
            face._mav.seq = 9
            assert fast == face._pack(face._build(name, meas)), name
        # with outgoing signing on (as a signing extension would set it) frames carry a signature
        face._mav.signing.secret_key = bytes(range(32))
        face._mav.signing.sign_outgoing = True
        framed = face._frame("ATTITUDE", meas)
        assert framed[2] & 0x01 and len(framed) == 12 + framed[1] + 13
    finally:
        face.close()
