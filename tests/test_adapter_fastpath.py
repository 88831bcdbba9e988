"""The struct fast paths of vtol_companion.mavlink.codec against pymavlink's own decoding and packing.

FrameDecoder decodes hot unsigned MAVLink 2 frames of UDP datagrams (ATTITUDE, ATTITUDE_QUATERNION,
LOCAL_POSITION_NED, ACTUATOR_OUTPUT_STATUS, HEARTBEAT) without pymavlink, and FrameEncoder packs the per-tick
command frames with struct. Both must be indistinguishable from the pymavlink path (``fast_path=False``): the
same DecodedFrame lists (field order and value types included) and counters for any datagram sequence, and
byte-identical frames on one sequence counter.
"""

from __future__ import annotations

import json
import math
import os
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2

from vtol_companion.mavlink.codec import MAV_CMD_DO_SET_ACTUATOR, FrameDecoder, FrameEncoder
from vtol_companion.security import SigningKey
from vtol_companion.telemetry import ActuatorOutputStatus, Attitude, DecodedFrame

_SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
KEY = bytes(range(1, 33))

# float32 values, with the special ones and the plausibility edges drawn often
f32 = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.sampled_from([0.0, -0.0, math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, math.pi, 35.0, 35.1, 1e6]),
)
u8 = st.integers(0, 255)
u32 = st.integers(0, 2**32 - 1)
small_f = st.floats(-2.0, 2.0, width=32)


def _sender(sysid: int, compid: int, seq: int, signed: bool = False) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(None, sysid, compid)
    mav.seq = seq
    if signed:
        mav.signing.secret_key = KEY
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 1
        mav.signing.timestamp = 400_000_000_000
    return mav


def _raw_v2(msg_id: int, payload: bytes, seq: int = 0, sysid: int = 1, compid: int = 1, flags: int = 0) -> bytes:
    """A MAVLink 2 frame by hand (any payload length: truncated further than zeros, or longer), correct CRC."""
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), flags, 0, seq, sysid, compid, msg_id & 0xFFFF, msg_id >> 16)
    cls = mavlink2.mavlink_map.get(msg_id)
    extra = bytes([cls.crc_extra]) if cls is not None else b"\x00"
    crc = mavlink2.x25crc(hdr[1:] + payload + extra).crc
    return hdr + payload + struct.pack("<H", crc)


@st.composite
def frames(draw) -> bytes:
    """One frame: mostly hot ones, with other ids, MAVLink 1, signed, odd lengths and bad CRCs mixed in."""
    sysid, compid, seq = draw(st.integers(1, 255)), draw(u8), draw(u8)
    kind = draw(
        st.sampled_from(
            ["att", "att", "att", "lpos", "hb", "sys_status", "ack", "statustext", "quat", "aos", "hil", "v1_att",
             "signed_att", "short_att", "long_att", "flags2_att", "unknown_id"]
        )
    )  # fmt: skip
    mav = _sender(sysid, compid, seq, signed=kind == "signed_att")
    if kind in ("att", "signed_att", "v1_att"):
        msg = mav.attitude_encode(draw(u32), *[draw(f32) for _ in range(6)])
        raw = bytes(msg.pack(mav, force_mavlink1=kind == "v1_att"))
    elif kind == "lpos":
        raw = bytes(mav.local_position_ned_encode(draw(u32), *[draw(f32) for _ in range(6)]).pack(mav))
    elif kind == "hb":
        raw = bytes(mav.heartbeat_encode(draw(u8), draw(u8), draw(u8), draw(u32), draw(u8), draw(u8)).pack(mav))
    elif kind == "sys_status":
        raw = bytes(mav.sys_status_encode(*[draw(st.integers(0, 100)) for _ in range(13)]).pack(mav))
    elif kind == "ack":
        raw = bytes(mav.command_ack_encode(draw(st.integers(0, 65535)), draw(u8)).pack(mav))
    elif kind == "statustext":
        raw = bytes(mav.statustext_encode(draw(u8), draw(st.binary(max_size=50))).pack(mav))
    elif kind == "quat":
        vals = [draw(f32) for _ in range(7)]
        raw = bytes(mav.attitude_quaternion_encode(draw(u32), *vals, [draw(f32) for _ in range(4)]).pack(mav))
    elif kind == "aos":
        act = [draw(f32) for _ in range(32)]
        raw = bytes(mav.actuator_output_status_encode(draw(st.integers(0, 2**64 - 1)), draw(u32), act).pack(mav))
    elif kind == "hil":  # an array message that stays on pymavlink's path
        ctl = [draw(small_f) for _ in range(16)]
        raw = bytes(mav.hil_actuator_controls_encode(draw(st.integers(0, 2**64 - 1)), ctl, draw(u8), 0).pack(mav))
    elif kind in ("short_att", "long_att", "flags2_att"):
        full = mavlink2.MAVLink_attitude_message.unpacker.pack(draw(u32), *[draw(f32) for _ in range(6)])
        if kind == "short_att":  # a sender truncating further than the trailing zeros (or to nothing)
            payload = full[: draw(st.integers(0, len(full)))]
        elif kind == "long_att":  # extension bytes this dialect does not know
            payload = full + draw(st.binary(min_size=1, max_size=20))
        else:
            payload = full
        raw = _raw_v2(30, payload, seq, sysid, compid, flags=2 if kind == "flags2_att" else 0)
    else:  # an id the dialect does not know
        raw = _raw_v2(draw(st.integers(60000, 2**24 - 1)), draw(st.binary(max_size=30)), seq, sysid, compid)
    if draw(st.integers(0, 9)) == 0:  # a corrupted CRC (or payload byte)
        pos = draw(st.integers(1, len(raw) - 1))
        raw = raw[:pos] + bytes([raw[pos] ^ (1 << draw(st.integers(0, 7)))]) + raw[pos + 1 :]
    return raw


def _strict(frames_out: list[DecodedFrame]) -> list:
    """Everything of the frames, with field order and value types (dict == ignores order, 1 == 1.0)."""
    return [
        (f.raw, type(f.raw), f.msg_name, f.msg_id, f.sysid, f.compid, f.seq, f.rejected, repr(f.telemetry),
         [(k, type(v), v, [type(x) for x in v] if isinstance(v, list) else None) for k, v in f.fields.items()])
        for f in frames_out
    ]  # fmt: skip


def _both(datagrams: list[bytes]) -> tuple[FrameDecoder, list, FrameDecoder, list]:
    fast, slow = FrameDecoder(datagrams=True), FrameDecoder(datagrams=True, fast_path=False)
    assert fast.fast_path and not slow.fast_path
    out_f = [fast.feed(d) for d in datagrams]
    out_s = [slow.feed(d) for d in datagrams]
    return fast, out_f, slow, out_s


def _assert_same(datagrams: list[bytes]) -> None:
    fast, out_f, slow, out_s = _both(datagrams)
    assert out_f == out_s
    assert [_strict(o) for o in out_f] == [_strict(o) for o in out_s]
    assert fast.counters == slow.counters


@given(st.lists(st.lists(frames(), min_size=1, max_size=4).map(b"".join), min_size=1, max_size=5))
@_SETTINGS
def test_fast_decoder_equals_pymavlink_for_mixed_datagrams(datagrams):
    _assert_same(datagrams)


@given(u32, f32, f32, f32, f32, f32, f32, st.integers(1, 255), u8, u8)
@_SETTINGS
def test_fast_decoder_equals_pymavlink_for_attitude(t_ms, roll, pitch, yaw, p, q, r, sysid, compid, seq):
    mav = _sender(sysid, compid, seq)
    raw = bytes(mav.attitude_encode(t_ms, roll, pitch, yaw, p, q, r).pack(mav))
    _assert_same([raw])


@given(u32, f32, f32, f32, f32, f32, f32)
@_SETTINGS
def test_fast_decoder_equals_pymavlink_for_local_position(t_ms, x, y, z, vx, vy, vz):
    mav = _sender(1, 1, 0)
    _assert_same([bytes(mav.local_position_ned_encode(t_ms, x, y, z, vx, vy, vz).pack(mav))])


@given(u8, u8, u8, u32, u8, u8)
@_SETTINGS
def test_fast_decoder_equals_pymavlink_for_heartbeat(mav_type, autopilot, base_mode, custom_mode, status, version):
    mav = _sender(1, 1, 0)
    _assert_same([bytes(mav.heartbeat_encode(mav_type, autopilot, base_mode, custom_mode, status, version).pack(mav))])


@given(u32, st.lists(f32, min_size=11, max_size=11))
@_SETTINGS
def test_fast_decoder_equals_pymavlink_for_attitude_quaternion(t_ms, v):
    mav = _sender(1, 1, 0)
    _assert_same([bytes(mav.attitude_quaternion_encode(t_ms, *v[:7], v[7:]).pack(mav))])


@given(st.integers(0, 2**64 - 1), st.one_of(st.integers(0, 40), u32), st.lists(f32, min_size=32, max_size=32))
@_SETTINGS
def test_fast_decoder_equals_pymavlink_for_actuator_output_status(time_usec, active, actuator):
    mav = _sender(1, 1, 0)
    _assert_same([bytes(mav.actuator_output_status_encode(time_usec, active, actuator).pack(mav))])


def test_fast_path_really_skips_pymavlink_for_hot_frames(monkeypatch):
    mav = _sender(1, 1, 7)
    raw = bytes(mav.attitude_encode(10, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0).pack(mav))  # trailing zeros truncated
    assert raw[1] < mavlink2.MAVLink_attitude_message.unpacker.size
    others = [
        mav.attitude_quaternion_encode(10, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3),
        mav.local_position_ned_encode(10, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0),
        mav.actuator_output_status_encode(10_000, 4, [1500.0] * 4 + [0.0] * 28),
        mav.heartbeat_encode(2, 12, 129, 0, 4),
    ]
    dgram = raw + b"".join(bytes(m.pack(mav)) for m in others)
    dec = FrameDecoder(datagrams=True)
    monkeypatch.setattr(dec._mav, "parse_buffer", lambda _data: pytest.fail("pymavlink parser called"))
    frames_out = dec.feed(dgram)
    frame = frames_out[0]
    assert frame.msg_name == "ATTITUDE" and frame.seq == 7 and frame.raw == raw
    assert frame.telemetry == Attitude(10_000_000, *[float(np.float32(v)) for v in (0.1, -0.2, 0.3)], 0.0, 0.0, 0.0)
    assert [f.msg_name for f in frames_out[1:]] == [
        "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ACTUATOR_OUTPUT_STATUS", "HEARTBEAT"
    ]  # fmt: skip
    assert frames_out[3].telemetry == ActuatorOutputStatus(10_000_000, 4, (1500.0,) * 4)
    assert frames_out[4].telemetry.armed and dec.counters["frames"] == 5
    monkeypatch.undo()
    assert frames_out == FrameDecoder(datagrams=True, fast_path=False).feed(dgram)


def test_a_pymavlink_exception_mid_datagram_drops_it_whole_as_the_slow_path_does(monkeypatch):
    mav = _sender(1, 1, 0)
    att = bytes(mav.attitude_encode(1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1).pack(mav))
    ack = bytes(mav.command_ack_encode(400, 0).pack(mav))
    decoders = FrameDecoder(datagrams=True), FrameDecoder(datagrams=True, fast_path=False)

    def boom(_data):
        raise ValueError("pymavlink bug")

    for dec in decoders:
        monkeypatch.setattr(dec._mav, "parse_buffer", boom)
        assert dec.feed(att + ack + att) == []
    assert decoders[0].counters == decoders[1].counters == {**decoders[1].counters, "bad_data": 1, "frames": 0}
    for dec in decoders:
        monkeypatch.undo()
        assert [f.msg_name for f in dec.feed(att + ack)] == ["ATTITUDE", "COMMAND_ACK"]
    assert decoders[0].counters == decoders[1].counters


def test_stream_mode_and_signed_links_keep_the_pymavlink_path():
    assert not FrameDecoder().fast_path  # serial / TCP, and decode_frame for log replay
    assert not FrameDecoder(datagrams=True, signing_key=SigningKey(KEY)).fast_path
    assert not FrameEncoder(1, signing_key=SigningKey(KEY)).fast_path
    assert FrameEncoder(1).fast_path


# ------------------------------------------------------------------------------------------------ encoder

cmd = st.one_of(st.floats(0.0, 1.0), st.sampled_from([0.0, 1.0, math.nan, 0.5]))


@given(
    st.integers(1, 255), u8, st.lists(cmd, min_size=1, max_size=20), st.integers(0, 2**64 - 1), st.booleans(),
    st.integers(1, 255), u8, st.integers(0, 600),
)  # fmt: skip
@_SETTINGS
def test_fast_encoder_frames_are_byte_identical_to_pymavlink(sysid, seq0, c, time_usec, armed, tsys, tcomp, calls):
    fast, slow = FrameEncoder(sysid, fast_path=True), FrameEncoder(sysid, fast_path=False)
    fast._mav.seq = slow._mav.seq = seq0
    motor = np.asarray(c, dtype=float)
    target = (tsys, tcomp)
    # every per-tick frame, with slow-path housekeeping frames in between: one sequence counter, wrapping
    wrench = motor[:4] if len(motor) >= 4 else np.ones(4)
    for k in range(calls % 40 + 3):
        for enc_out in (
            lambda e: e.hil_actuator_controls(motor, time_usec, armed),
            lambda e: e.do_set_actuator(target, motor[:8]),
            lambda e: e.set_actuator_control_target(target, wrench, time_usec),
            lambda e, k=k: e.heartbeat() if k % 3 == 0 else e.timesync(k, time_usec % 2**63),  # int64 fields
        ):
            assert enc_out(fast) == enc_out(slow)
    assert fast._mav.seq == slow._mav.seq


@given(st.lists(f32, max_size=9), st.integers(0, 65535), u8, st.integers(1, 255), u8, u8)
@_SETTINGS
def test_fast_command_long_is_byte_identical_to_pymavlink(params, command, confirmation, sysid, tsys, tcomp):
    fast, slow = FrameEncoder(sysid, fast_path=True), FrameEncoder(sysid, fast_path=False)
    for seq in (0, 254, 255):
        fast._mav.seq = slow._mav.seq = seq
        assert fast.command_long((tsys, tcomp), command, params, confirmation) == slow.command_long(
            (tsys, tcomp), command, params, confirmation
        )
        assert fast._mav.seq == slow._mav.seq == (seq + 1) % 256


def test_all_zero_payload_keeps_one_byte_as_pymavlink_does():
    fast, slow = FrameEncoder(1, fast_path=True), FrameEncoder(1, fast_path=False)
    zero = np.zeros(4)
    a, b = fast.set_actuator_control_target((0, 0), zero, 0), slow.set_actuator_control_target((0, 0), zero, 0)
    assert a == b and a[1] == 1
    assert fast.hil_actuator_controls(zero, 0, False) == slow.hil_actuator_controls(zero, 0, False)


def test_fast_encoded_frames_decode_back():
    enc = FrameEncoder(3)
    frames_out = FrameDecoder().feed(
        enc.hil_actuator_controls(np.array([0.25, 0.5]), 123, True) + enc.do_set_actuator((1, 1), np.array([0.5]))
    )
    assert [f.msg_name for f in frames_out] == ["HIL_ACTUATOR_CONTROLS", "COMMAND_LONG"]
    assert frames_out[0].fields["controls"][:3] == [0.25, 0.5, 0.0] and frames_out[0].sysid == 3
    assert frames_out[1].fields["command"] == MAV_CMD_DO_SET_ACTUATOR and frames_out[1].fields["param2"] is None
    assert [f.seq for f in frames_out] == [0, 1]


# ------------------------------------------------------------------------------------------------ bench


def test_bench_codec_short_run(capsys):
    from vtol_companion.cli import main

    argv = ["--codec-calls", "100", "--codec-sleep-ms", "0", "--codec-profile", "px4"]
    assert main(["bench", "--only", "codec", "--json", *argv]) == 0
    r = json.loads(capsys.readouterr().out)["benchmarks"]["codec"]
    assert set(r["hot"]) == {
        "decode attitude", "decode attitude+local_position", "decode attitude+quaternion",
        "encode hil", "encode px4", "encode px4-legacy",
    }  # fmt: skip
    assert set(r["after_sleep"]) == {"decode attitude", "encode px4"}
    for table in (r["hot"], r["after_sleep"]):
        for e in table.values():
            assert e["fast"]["n"] == e["pymavlink"]["n"] == 100 and e["speedup_median_x"] > 0


@pytest.mark.parametrize(
    "argv, needle",
    [(["--codec-calls", "5"], "--codec-calls"), (["--codec-profile", "nope"], "--codec-profile")],
)
def test_bench_codec_bad_options(capsys, argv, needle):
    from vtol_companion.cli import main

    assert main(["bench", "--only", "codec", *argv]) == 2
    assert needle in capsys.readouterr().err


def test_the_pure_telemetry_constants_are_the_dialects() -> None:
    """vtol_companion.telemetry spells out the few MAVLink ids the core needs (it must not import pymavlink)."""
    from vtol_companion import telemetry

    assert telemetry.COMPANION_COMPID == mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
    assert telemetry.AUTOPILOT_COMPID == mavlink2.MAV_COMP_ID_AUTOPILOT1
    assert telemetry.MAV_MODE_FLAG_SAFETY_ARMED == mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
