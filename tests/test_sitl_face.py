"""The MAVLink face in-process: URL parsing, the px4-legacy mixer, framing, and frame-level robustness."""

from __future__ import annotations

import contextlib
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


@contextlib.contextmanager
def _face_and_sender(hover: bool = False):
    """A face on loopback and ``send(msg)``: one datagram to it from a ground station (sysid 255); closed after."""
    plant = Plant(load_airframe("f450"))
    if hover:
        plant.reset_hover()
    face = MavlinkFace(parse_endpoint("udpin:127.0.0.1:0"), plant)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = mavlink.MAVLink(None, 255, 190)
    try:
        yield face, lambda msg: client.sendto(msg.pack(tx), face.local_address)
    finally:
        client.close()
        face.close()


def test_nonfinite_and_disarmed_motor_commands_do_not_reach_the_motors():
    with _face_and_sender(hover=True) as (face, send):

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


def test_fast_decoders_match_pymavlink_and_reject_bad_crc():
    from sitl_plant.wire import _FastAttitude, _FastHil

    tx = mavlink.MAVLink(None, 42, 191)
    for controls in ([0.0] * 16, [0.1, 0.2, 0.3, 0.4] + [0.0] * 12, [float(i) / 16 for i in range(16)]):
        frame = mavlink.MAVLink_hil_actuator_controls_message(123, controls, 7, 5).pack(tx)
        ref = mavlink.MAVLink(None).decode(bytearray(frame))
        got = _FastHil.decode(frame)
        assert list(got.controls) == ref.controls
        assert (got.time_usec, got.mode, got.flags) == (ref.time_usec, ref.mode, ref.flags)
        assert (got.get_srcSystem(), got.get_srcComponent(), got.get_type()) == (42, 191, ref.get_type())
        bad = frame[:-1] + bytes([frame[-1] ^ 1])
        assert _FastHil.decode(bad) is None
    fields = ("time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")
    for values in ((0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (4, 0.0, 0.0, 0.0, 0.0, 0.0, -0.5), (2**32 - 1, *range(1, 7))):
        frame = mavlink.MAVLink_attitude_message(*values).pack(tx)
        ref = mavlink.MAVLink(None).decode(bytearray(frame))
        got = _FastAttitude.decode(frame)
        assert [getattr(got, f) for f in fields] == [getattr(ref, f) for f in fields]
        assert (got.get_srcSystem(), got.get_srcComponent(), got.get_type()) == (42, 191, ref.get_type())
        assert _FastAttitude.decode(frame[:-2] + bytes([frame[-2] ^ 4, frame[-1]])) is None


def test_the_decoder_skips_unwanted_frames_and_decodes_wanted_ones_fast_or_by_pymavlink():
    from sitl_plant.wire import DatagramDecoder, FaceStats, _FastAttitude

    tx = mavlink.MAVLink(None, 1, 1)
    att = mavlink.MAVLink_attitude_message(8, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6).pack(tx)
    quat = mavlink.MAVLink_attitude_quaternion_message(8, 1, 0, 0, 0, 0.4, 0.5, 0.6, [0.0] * 4).pack(tx)
    dec = DatagramDecoder(mavlink.MAVLink(None), FaceStats())
    only_att = frozenset({mavlink.MAVLINK_MSG_ID_ATTITUDE})
    got = dec.decode(att + quat, only_att)
    assert len(got) == 1 and isinstance(got[0], _FastAttitude) and dec.stats.frames == 1
    got = dec.decode(att + quat)
    assert [m.get_type() for m in got] == ["ATTITUDE", "ATTITUDE_QUATERNION"] and dec.stats.frames == 3


def test_scalar_signal_is_the_output_mappings_signal_bit_for_bit():
    from sitl_plant.face_outputs import scalar_signal
    from vtol_companion.motor_output import OutputMapping

    rng = np.random.default_rng(0)
    edges = [0.0, -0.0, 1.0, math.nan, math.inf, -math.inf, 1e-300, 1.0 - 1e-16, 1.0 + 1e-16, -1e-9]
    cs = np.concatenate([rng.uniform(-0.2, 1.2, 3000), edges])
    for mapping in (
        OutputMapping(),
        OutputMapping(curve="thrust", range_lo=0.0),
        OutputMapping(curve="rotor_speed"),
        OutputMapping(thr_mdl_fac=0.3),
    ):
        signal = scalar_signal(mapping)
        with np.errstate(invalid="ignore"):
            want = mapping.signal(cs)
        got = np.array([signal(float(c)) for c in cs])
        assert got.view(np.int64).tolist() == want.view(np.int64).tolist(), mapping.describe()


def test_telemetry_follows_each_clients_schedule_through_interval_changes():
    """Per client and stream: sim-clock streams by plant time, wall-clock ones by wall time; an interval change
    takes effect at once, and a second client gets its own schedule."""
    from sitl_plant.face_telemetry import STREAMS
    from sitl_plant.wire import DatagramDecoder, FaceStats

    plant = Plant(load_airframe("f450"))
    plant.reset_hover()
    wall = [0]
    face = MavlinkFace(parse_endpoint("udpin:127.0.0.1:0"), plant, wall_clock_ns=lambda: wall[0])
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    tx = mavlink.MAVLink(None, 255, 190)
    decoder = DatagramDecoder(mavlink.MAVLink(None), FaceStats())
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
            s.settimeout(0.5)

        def ask(s, name, interval_us):
            msg_id = STREAMS[name][0]
            s.sendto(mavlink.MAVLink_command_long_message(1, 1, 511, 0, msg_id, interval_us, 0, 0, 0, 0, 0).pack(tx),
                     face.local_address)  # fmt: skip

        def received(s):
            counts: dict[str, int] = {}
            s.setblocking(False)
            try:
                while True:
                    for m in decoder.decode(s.recv(65535)):
                        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
            except BlockingIOError:
                pass
            return counts

        def run(steps, step_ns):
            """Both clocks on by steps; what each client received meanwhile (read as it goes: no buffer fills)."""
            totals: list[dict[str, int]] = [{}, {}]
            for k in range(steps):
                plant.hold(step_ns)
                wall[0] += step_ns
                face.send_due()
                if k % 10 == 9 or k == steps - 1:
                    time.sleep(0.001)  # loopback delivery
                    for s, tot in zip(socks, totals, strict=True):
                        for name, n in received(s).items():
                            tot[name] = tot.get(name, 0) + n
            return totals

        socks[0].sendto(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(tx), face.local_address)
        time.sleep(0.05)
        list(face.poll())
        face.send_due()  # the first instant: every stream on is due
        first = received(socks[0])
        assert first["ATTITUDE"] == 1 and first["HEARTBEAT"] == 1 and "HIGHRES_IMU" not in first
        got, _ = run(100, 1_000_000)  # 100 ms of both clocks
        assert got["ATTITUDE"] == 25 and got["LOCAL_POSITION_NED"] == 5 and "HEARTBEAT" not in got
        ask(socks[0], "HIGHRES_IMU", 10_000)
        ask(socks[0], "ATTITUDE", -1)
        ask(socks[1], "ATTITUDE", 2_000)  # a second client, learned from its command
        time.sleep(0.05)
        list(face.poll())
        received(socks[0])
        received(socks[1])
        got0, got1 = run(100, 1_000_000)
        assert got0["HIGHRES_IMU"] in (10, 11) and "ATTITUDE" not in got0
        assert got1["ATTITUDE"] in (50, 51) and "HIGHRES_IMU" not in got1
        assert face.next_due_ns() is not None and face.next_due_ns() > plant.t_ns
        got0, got1 = run(1000, 1_000_000)  # 1 s of wall clock: one HEARTBEAT each
        assert got0["HEARTBEAT"] == 1 and got1["HEARTBEAT"] == 1 and got1["ATTITUDE"] == 500
    finally:
        for s in socks:
            s.close()
        face.close()


def test_a_measurement_fills_every_field_of_its_dataclass():
    """Plant.measure builds its frozen dataclass in one step: every field set, equal to one built normally."""
    import dataclasses

    from sitl_plant.dynamics import Measurement, PlantConfig

    plant = Plant(load_airframe("f450"), PlantConfig(gyro_noise_std_radps=0.1, attitude_noise_std_rad=0.01))
    plant.reset_hover()
    plant.advance([0.71, 0.7, 0.7, 0.69], 10_000_000)
    m = plant.measure()
    names = [f.name for f in dataclasses.fields(Measurement)]
    assert list(vars(m)) == names
    assert m == Measurement(**{n: getattr(m, n) for n in names})
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.p_radps = 0.0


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


def test_the_lockstep_wait_spins_only_while_the_other_side_answers_within_the_spin():
    from sitl_plant.waiting import ReadableWait

    rx, tx = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    try:
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        waits = {spin: ReadableWait(rx.fileno(), spin) for spin in (0, 200_000_000)}
        for spin, w in waits.items():
            assert not w.spinning and w.spins == 0  # the first wait sleeps
            for _ in range(3):  # a datagram already there: a short wait, so the next one spins (if it may)
                tx.sendto(b"x", rx.getsockname())
                time.sleep(0.02)
                assert w.wait(1.0)
                rx.recv(16)
                assert w.spinning == (spin > 0)
            assert w.spins == (2 if spin else 0)
        w = waits[200_000_000]
        assert not w.wait(0.25)  # nothing comes: the spin (0.2 s), then the sleep, ends in the timeout
        assert not w.spinning  # an answer slower than the spin: the next wait sleeps at once
    finally:
        rx.close()
        tx.close()


def test_a_stream_asked_for_between_instants_joins_the_grid_of_the_others():
    """A sim-clock stream starts at the next multiple of its interval, whenever it was asked for: the truth
    asked for a physics step after ATTITUDE still leaves in ATTITUDE's datagrams."""
    from sitl_plant.face_telemetry import STREAMS
    from sitl_plant.wire import DatagramDecoder, FaceStats

    plant = Plant(load_airframe("f450"))
    plant.reset_hover()
    face = MavlinkFace(parse_endpoint("udpin:127.0.0.1:0"), plant, wall_clock_ns=lambda: 0)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = mavlink.MAVLink(None, 255, 190)
    decoder = DatagramDecoder(mavlink.MAVLink(None), FaceStats())
    try:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(0.5)
        sock.sendto(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(tx), face.local_address)
        time.sleep(0.05)
        list(face.poll())
        plant.hold(1_000_000)  # one physics step past ATTITUDE's instant at 0
        truth_id = STREAMS["HIL_STATE_QUATERNION"][0]
        sock.sendto(mavlink.MAVLink_command_long_message(1, 1, 511, 0, truth_id, 4000, 0, 0, 0, 0, 0).pack(tx),
                    face.local_address)  # fmt: skip
        time.sleep(0.05)
        list(face.poll())
        sock.setblocking(False)
        with_truth = []
        for _ in range(40):
            plant.hold(1_000_000)
            face.send_due()
            time.sleep(0.0005)
            try:
                while True:
                    types = [m.get_type() for m in decoder.decode(sock.recv(65535))]
                    if "HIL_STATE_QUATERNION" in types:
                        with_truth.append(types)
            except BlockingIOError:
                pass
        assert len(with_truth) == 10 and all("ATTITUDE" in types for types in with_truth), with_truth
    finally:
        sock.close()
        face.close()


@pytest.mark.parametrize(
    "functions",
    [
        [301, 302, 303, 304, 101, 102, 103, 104],  # the default
        [101, 102, 103, 104, 301, 302, 303, 304],  # the autopilot on the rotors
        [302, 301, 305, 0, 104, 306, 0, 112],  # swapped, Actuator Set 5/6 and Motor 12 beyond 4 rotors, none
    ],
)
def test_actuator_output_status_reads_each_output_function_as_output_value_does(functions):
    # Guards the planned per-output reading of actuator_outputs_us (a hot path of ACTUATOR_OUTPUT_STATUS):
    # the same PWM, float for float, as reading every output through _output_value.
    from sitl_plant.face_outputs import PWM_MAX_US, PWM_MIN_US, _is_motor

    plant = Plant(load_airframe("f450"))
    plant.reset_hover()
    face = MavlinkFace(parse_endpoint("udpin:127.0.0.1:0"), plant)
    try:
        for i, f in enumerate(functions):
            face.params[f"PWM_MAIN_FUNC{i + 1}"] = (float(f), face.params[f"PWM_MAIN_FUNC{i + 1}"][1])
        face._apply_functions()
        face._arm_disarm(1.0, 0.0)
        face.actuator_set = [0.1, 0.55, 0.9, 0.0]
        got = face.actuator_outputs_us()
        mid, half = (PWM_MIN_US + PWM_MAX_US) / 2.0, (PWM_MAX_US - PWM_MIN_US) / 2.0
        lo, span, signal = face._value_lo, face._value_span, face._signal
        want = []
        for f in face.functions:
            c = face._output_value(f)
            if c is None:
                want.append(0.0)
            elif _is_motor(f):
                want.append(PWM_MIN_US + (PWM_MAX_US - PWM_MIN_US) * signal(c))
            else:
                want.append(mid + half * (lo + span * signal(c)))
        assert got == want + [0.0] * 24
        assert len(set(got[:8])) > 3  # the functions really differ
    finally:
        face.close()


@pytest.mark.parametrize("airframe_name", ["f450", "f450-x", "px4-sih-quadx"])
def test_the_autopilots_products_by_dot_equal_matmul(airframe_name):
    # Guards Autopilot.command_x's ndarray.dot (chosen over @ for speed): the same floats as @ would give.
    from sitl_plant.autopilot import Autopilot

    ap = Autopilot(load_airframe(airframe_name))
    rng = np.random.default_rng(4)
    for _ in range(2000):
        v = rng.normal(size=3) * 10.0 ** rng.integers(-3, 3)
        w = rng.normal(size=4) * 10.0 ** rng.integers(-3, 3)
        assert ap._inertia.dot(v).tolist() == (ap._inertia @ v).tolist()
        assert ap._pinv.dot(w).tolist() == (ap._pinv @ w).tolist()


def _actuator_set_driver(face, send_now):
    """(arm, set_rotors) for a face from _face_and_sender, each message delivered and polled; set_rotors(c)
    is a DO_SET_ACTUATOR of the value the airframe's command mapping gives for rotor command c."""

    def send(msg):
        send_now(msg)
        time.sleep(0.05)
        list(face.poll())

    def arm(on: bool):
        send(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1.0 if on else 0.0, 0, 0, 0, 0, 0, 0))

    def set_rotors(c: float):
        value = float(face.plant.airframe.output.values(np.array([c]))[0])
        send(mavlink.MAVLink_command_long_message(1, 1, 187, 0, *[value] * 4, math.nan, math.nan, 0.0))

    return arm, set_rotors


def test_a_do_set_actuator_value_survives_a_disarm_and_comes_back_at_the_next_arming_as_in_px4():
    # PX4's Actuator-Set outputs keep the last DO_SET_ACTUATOR value across a disarm and give it again at the
    # next arming (src/lib/mixer_module FunctionActuatorSet: only a new command changes it): a companion that
    # stops leaves that value for whoever re-arms. Disarmed, the outputs are at their disarmed value.
    with _face_and_sender() as (face, send_now):
        arm, set_rotors = _actuator_set_driver(face, send_now)
        arm(True)
        assert face.motor_cmd == [0.0] * 4  # never commanded: the arming's idle
        set_rotors(0.6)
        assert face.motor_cmd == pytest.approx([0.6] * 4)
        arm(False)
        assert not face.armed and face.motor_cmd == [0.0] * 4
        arm(True)
        assert face.motor_cmd == pytest.approx([0.6] * 4), "the latched value again, as PX4 gives it"


def test_a_do_set_actuator_sent_disarmed_is_accepted_moves_nothing_and_is_what_the_next_arming_gives():
    # PX4 answers a DO_SET_ACTUATOR ACCEPTED while disarmed (seen on PX4 SITL) and its Actuator-Set function stores
    # the value (it reads every vehicle_command, armed or not). The companion relies on that: after the autopilot
    # disarms under it, one idle command is what a pilot's re-arm must meet, not the last flight command.
    with _face_and_sender() as (face, send_now):
        acks = []
        face._ack = lambda command, result, client: acks.append((command, result))  # (the reply itself: test_sitl_udp)
        arm, set_rotors = _actuator_set_driver(face, send_now)
        arm(True)
        set_rotors(0.6)
        arm(False)
        set_rotors(0.0)  # disarmed: the companion's idle command
        assert acks[-1] == (187, mavlink.MAV_RESULT_ACCEPTED)
        assert face.motor_cmd == [0.0] * 4 and face.stats.ignored_disarmed == 1
        arm(True)
        assert face.motor_cmd == pytest.approx([0.0] * 4), "the value sent disarmed, not the flight's 0.6"
        arm(False)
        set_rotors(0.3)  # (never armed with this one before: stored all the same)
        arm(True)
        assert face.motor_cmd == pytest.approx([0.3] * 4)
