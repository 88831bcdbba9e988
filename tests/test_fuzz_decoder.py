"""Property-based and bulk fuzzing of the controller's pure frame decoder (vtol_companion.mavlink.codec).

What must hold whatever arrives: the decoder never raises, never hands out telemetry with a non-finite
field (a NaN attitude never reaches the controller), counts what it rejects, and a hostile datagram does
not make it lose the genuine frames that follow.
"""

from __future__ import annotations

import math
import os
import struct
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_fuzz_frames import CATEGORIES, hostile_frames

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2

from vtol_companion.mavlink.adapter import AdapterConfig, MavlinkAdapter
from vtol_companion.mavlink.codec import FrameDecoder, decode_frame
from vtol_companion.mavlink.links import open_link
from vtol_companion.telemetry import ActuatorOutputStatus, Attitude, LocalPosition

FUZZ_N = int(os.environ.get("VTOL_FUZZ_FRAMES", "5000"))  # 100000 for the full run (outside CI)
_SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
any_float = st.floats(allow_nan=True, allow_infinity=True, width=32)


def _vehicle() -> mavlink2.MAVLink:
    return mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)


def _attitude(mav, *vals) -> bytes:
    return bytes(mav.attitude_encode(1234, *vals).pack(mav))


def _telemetry_is_finite(tel) -> bool:
    """Finite, and (for ATTITUDE) physically possible: what may reach the controller."""
    if isinstance(tel, Attitude):
        vals = (tel.roll_rad, tel.pitch_rad, tel.yaw_rad, tel.p_radps, tel.q_radps, tel.r_radps)
    elif isinstance(tel, LocalPosition):
        vals = (tel.x_m, tel.y_m, tel.z_m, tel.vx_mps, tel.vy_mps, tel.vz_mps)
    elif isinstance(tel, ActuatorOutputStatus):
        vals = tel.actuator
    else:
        return True
    if isinstance(tel, Attitude) and max(abs(v) for v in vals[3:]) > 35.0:
        return False
    return all(math.isfinite(v) for v in vals)


def _check_frames(frames) -> None:
    for f in frames:
        assert _telemetry_is_finite(f.telemetry), f
        if f.rejected:
            assert f.telemetry is None


@given(st.binary(max_size=600))
@_SETTINGS
def test_arbitrary_bytes_never_raise_nor_yield_nonfinite_telemetry(data):
    dec = FrameDecoder()
    frames = dec.feed(data)
    _check_frames(frames)
    assert dec.counters["frames"] == len(frames)  # every frame returned is counted, none twice


@given(any_float, any_float, any_float, any_float, any_float, any_float)
@_SETTINGS
def test_attitude_is_passed_on_exactly_when_every_field_is_finite_and_possible(roll, pitch, yaw, p, q, r):
    dec = FrameDecoder()
    frames = dec.feed(_attitude(_vehicle(), roll, pitch, yaw, p, q, r))
    assert len(frames) == 1
    finite = all(math.isfinite(v) for v in (roll, pitch, yaw, p, q, r))
    # the limits, written out independently of the adapter: angles within a turn, 2000 deg/s gyro range
    rnd = [float(np.float32(v)) for v in (roll, pitch, yaw, p, q, r)]  # what survives float32 on the wire
    possible = finite and (abs(rnd[0]) <= math.pi + 1e-3 and abs(rnd[1]) <= math.pi / 2 + 1e-3
                           and -math.pi - 1e-3 <= rnd[2] <= 2 * math.pi + 2e-3 and max(map(abs, rnd[3:])) <= 35.0)
    if possible:
        assert isinstance(frames[0].telemetry, Attitude)
        assert frames[0].telemetry.roll_rad == pytest.approx(roll, rel=1e-6, abs=1e-30)
    else:
        assert frames[0].telemetry is None
        assert frames[0].rejected == ("implausible" if finite else "nonfinite")
        assert dec.counters[frames[0].rejected] == 1
    # the recorded field copy is JSON-safe: no NaN/inf leaks into the log either
    assert all(v is None or math.isfinite(v) for k, v in frames[0].fields.items() if isinstance(v, float))


@given(st.lists(any_float, min_size=6, max_size=6), st.lists(any_float, min_size=1, max_size=32))
@_SETTINGS
def test_position_and_actuator_status_reject_nonfinite(pos, outputs):
    mav = _vehicle()
    dec = FrameDecoder()
    f1 = dec.feed(bytes(mav.local_position_ned_encode(5, *pos).pack(mav)))
    padded = outputs + [0.0] * (32 - len(outputs))
    f2 = dec.feed(bytes(mav.actuator_output_status_encode(7, len(outputs), padded).pack(mav)))
    _check_frames(f1 + f2)
    wire = [float(np.float32(v)) for v in pos]
    possible = all(math.isfinite(v) for v in wire) and max(map(abs, wire[:3])) <= 1e6 and max(map(abs, wire[3:])) <= 300
    assert (f1[0].telemetry is None) == (not possible)
    assert (f2[0].telemetry is None) == (not all(math.isfinite(v) for v in outputs))


@given(st.data())
@_SETTINGS
def test_mutated_valid_frames_never_raise_nor_yield_nonfinite(data):
    mav = _vehicle()
    frame = bytearray(_attitude(mav, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03))
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, len(frame) - 1))
        frame[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(frame)))
    _check_frames(FrameDecoder().feed(bytes(frame[:cut])))


@given(st.lists(st.integers(1, 80), min_size=1, max_size=20))
@_SETTINGS
def test_stream_split_anywhere_reassembles_the_same_frames(cuts):
    """Serial/TCP deliver arbitrary chunks: the decoder must reassemble exactly the frames sent."""
    mav = _vehicle()
    stream = b"".join(_attitude(mav, 0.01 * k, 0, 0, 0, 0, 0) for k in range(10))
    dec = FrameDecoder()
    got, pos = [], 0
    for c in cuts:
        got += dec.feed(stream[pos : pos + c])
        pos += c
    got += dec.feed(stream[pos:])
    assert [round(f.telemetry.roll_rad, 5) for f in got] == [round(0.01 * k, 5) for k in range(10)]


def test_bulk_hostile_frames_never_raise_and_rejections_are_counted():
    """The hostile corpus (FUZZ_N datagrams; 100,000 for the full run) through one long-lived decoder."""
    dec = FrameDecoder(datagrams=True)  # as the adapter decodes UDP
    accepted = Counter()
    for _cat, data in hostile_frames(FUZZ_N, seed=11):
        frames = dec.feed(data)
        _check_frames(frames)
        for f in frames:
            if f.telemetry is not None:
                accepted[type(f.telemetry).__name__] += 1
    c = dec.counters
    assert c["bad_data"] > FUZZ_N // 10  # CRC, length, truncation and garbage were rejected and counted
    assert c["nonfinite"] > FUZZ_N // 40  # NaN/inf telemetry fields were rejected and counted
    print(f"decoder over {FUZZ_N} hostile datagrams: counters={c} accepted={dict(accepted)}")


def test_decode_frame_for_replay_handles_every_hostile_category():
    for cat in CATEGORIES:
        for _, data in hostile_frames(60, seed=12, categories=(cat,)):
            f = decode_frame(data)
            if f is not None:
                _check_frames([f])


def _leftover_attack_datagrams() -> list[bytes]:
    mav = _vehicle()
    text = bytes(mav.statustext_encode(6, b"x" * 50).pack(mav))
    return [b"\xfd", b"\xfd\xff\x00", text[:20], struct.pack("<BBB", 0xFD, 250, 0) + bytes(5)]


@pytest.mark.parametrize("attack", _leftover_attack_datagrams(), ids=["fd", "fd_len255", "truncated", "len250"])
def test_one_hostile_datagram_does_not_swallow_the_next_genuine_datagrams(attack):
    """Regression (found by this fuzzing): a 1-byte datagram 0xFD used to swallow the next ~6 ATTITUDEs."""
    mav = _vehicle()
    dec = FrameDecoder(datagrams=True)
    dec.feed(attack)
    got = []
    for k in range(5):
        got += dec.feed(_attitude(mav, 0.01 * k, 0, 0, 0, 0, 0))
    assert len(got) == 5


def test_the_adapter_decodes_udp_per_datagram():
    from vtol_companion.airframe import load_airframe

    link = open_link("udpin:127.0.0.1:0")
    try:
        adapter = MavlinkAdapter(link, load_airframe("f450"), AdapterConfig())
        assert adapter.decoder.datagrams
    finally:
        link.close()
