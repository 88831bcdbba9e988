"""Hostile MAVLink datagram generator (used by the fuzz tests and the 100k live run) and its own checks.

``hostile_frames(n, seed)`` yields ``(category, datagram)`` pairs, deterministic for a seed. Categories:

- ``nan_field`` / ``out_of_range``: well-formed frames (valid CRC) whose float fields hold NaN, ±inf,
  ±3e38 or physically absurd values: the parser accepts them, so the application must reject them.
- ``bad_crc``, ``truncated``, ``wrong_length``, ``unknown_id``, ``garbage``, ``mavlink1``, ``bad_signature``,
  ``empty``, ``oversized``, ``concatenated`` (several frames, some broken, in one datagram).
- ``foreign_sender``: well-formed commands/telemetry from a sysid/compid nobody configured.
- ``wrong_target``: well-formed commands addressed to another system.
- ``random_valid``: random payload bytes under a real message id with a correct CRC (any field value).

The module is named ``test_*`` only so that it sits among the files the hardening engineer owns; other test
modules import it (``from test_fuzz_frames import hostile_frames``).
"""

from __future__ import annotations

import math
import os
import random
import struct
from collections import Counter
from collections.abc import Iterator

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2

BAD_FLOATS = (float("nan"), float("inf"), float("-inf"), 3.0e38, -3.0e38, 1.0e9, -1.0e9)
CATEGORIES = (
    "nan_field",
    "out_of_range",
    "bad_crc",
    "truncated",
    "wrong_length",
    "unknown_id",
    "garbage",
    "mavlink1",
    "bad_signature",
    "empty",
    "oversized",
    "concatenated",
    "foreign_sender",
    "wrong_target",
    "random_valid",
)
_KNOWN_IDS = sorted(mavlink2.mavlink_map)
_UNKNOWN_IDS = [i for i in range(0, 2**16, 97) if i not in mavlink2.mavlink_map]


def _bad(rng: random.Random) -> float:
    return rng.choice(BAD_FLOATS)


def _floats(rng: random.Random, n: int, bad_count: int = 1) -> list[float]:
    vals = [rng.uniform(-1.0, 1.0) for _ in range(n)]
    for i in rng.sample(range(n), k=min(n, bad_count)):
        vals[i] = _bad(rng)
    return vals


def _field_attack(mav: mavlink2.MAVLink, rng: random.Random, target_system: int) -> mavlink2.MAVLink_message:
    """A well-formed message carrying at least one non-finite or absurd value the receiver must not use."""
    kind = rng.randrange(11)
    ts, tc = target_system, rng.choice((0, 1))
    if kind == 0:
        v = _floats(rng, 6, rng.randint(1, 6))
        return mavlink2.MAVLink_attitude_message(rng.randrange(2**32), *v)
    if kind == 1:
        q = _floats(rng, 4, rng.randint(0, 4))
        if all(abs(x) < 2 for x in q):
            q = [rng.uniform(2, 10)] * 4  # finite but far from unit norm
        return mavlink2.MAVLink_attitude_quaternion_message(rng.randrange(2**32), *q, *_floats(rng, 3, 0))
    if kind == 2:
        return mavlink2.MAVLink_local_position_ned_message(rng.randrange(2**32), *_floats(rng, 6, rng.randint(1, 6)))
    if kind == 3:
        controls = [rng.uniform(0, 1) for _ in range(16)]
        for i in rng.sample(range(4), k=rng.randint(1, 4)):
            controls[i] = rng.choice((*BAD_FLOATS, -5.0, 5.0, -0.5, 1.5))
        return mavlink2.MAVLink_hil_actuator_controls_message(rng.randrange(2**63), controls, rng.randrange(256), 0)
    if kind == 4:  # arm/disarm with a nonsense param1
        return mavlink2.MAVLink_command_long_message(ts, tc, 400, 0, rng.choice((*BAD_FLOATS, 2.0, -1.0, 0.5)),
                                                     *_floats(rng, 6, 0))
    if kind == 5:  # DO_SET_ACTUATOR with out-of-range / NaN actuator values
        p = [rng.uniform(-1, 1) for _ in range(6)]
        for i in rng.sample(range(4), k=rng.randint(1, 4)):
            p[i] = rng.choice((*BAD_FLOATS, -7.0, 7.0))
        return mavlink2.MAVLink_command_long_message(ts, tc, 187, 0, *p, rng.choice((0.0, float("nan"), 99.0)))
    if kind == 6:  # SET_MESSAGE_INTERVAL asking for absurd intervals (a flood or a stop)
        msg_id = rng.choice((30, 31, 32, 411, rng.randrange(2**24), -1.0, float("nan")))
        interval = rng.choice((*BAD_FLOATS, 1.0, 0.0, -1.0, -5.0, 2.0**31))
        return mavlink2.MAVLink_command_long_message(ts, tc, 511, 0, float(msg_id), interval, *_floats(rng, 5, 0))
    if kind == 7:
        controls = _floats(rng, 8, rng.randint(1, 8))
        return mavlink2.MAVLink_set_actuator_control_target_message(rng.randrange(2**63), rng.randrange(256), ts, tc,
                                                                    controls)
    if kind == 8:
        return mavlink2.MAVLink_timesync_message(rng.choice((0, -1, 2**62, -(2**62))), rng.randrange(-(2**63), 2**63))
    if kind == 9:  # somebody trying to install a signing key
        return mavlink2.MAVLink_setup_signing_message(ts, tc, bytes(rng.randrange(256) for _ in range(32)),
                                                      rng.randrange(2**64))
    return mavlink2.MAVLink_actuator_output_status_message(rng.randrange(2**63), rng.randrange(2**32),
                                                           _floats(rng, 32, rng.randint(1, 8)))


def _valid_command(rng: random.Random, target_system: int) -> mavlink2.MAVLink_message:
    choice = rng.randrange(4)
    if choice == 0:
        return mavlink2.MAVLink_command_long_message(target_system, 1, 400, 0, 1.0, 0, 0, 0, 0, 0, 0)
    if choice == 1:
        return mavlink2.MAVLink_hil_actuator_controls_message(0, [rng.uniform(0, 1)] * 4 + [0.0] * 12, 0, 0)
    if choice == 2:
        return mavlink2.MAVLink_attitude_message(rng.randrange(2**32), *(rng.uniform(-0.5, 0.5) for _ in range(6)))
    return mavlink2.MAVLink_command_long_message(target_system, 1, 187, 0, 1.0, 1.0, 1.0, 1.0, 0, 0, 0)


def _pack(msg: mavlink2.MAVLink_message, sysid: int, compid: int, seq: int) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq % 256
    try:
        return bytes(msg.pack(mav))
    except (struct.error, OverflowError):
        # pymavlink refuses to pack some absurd integers; send the bytes of a benign frame instead
        return bytes(mavlink2.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3).pack(mav))


def _random_valid(rng: random.Random, sysid: int, compid: int, seq: int) -> bytes:
    """Random payload bytes under a real message id, framed with the correct CRC (so parsers accept it)."""
    msg_id = rng.choice(_KNOWN_IDS)
    cls = mavlink2.mavlink_map[msg_id]
    payload = bytes(rng.randrange(256) for _ in range(cls.unpacker.size))
    payload = payload.rstrip(b"\x00") or b"\x00"  # MAVLink 2 truncates trailing zeros
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq % 256, sysid, compid,
                         msg_id & 0xFFFF, msg_id >> 16)
    crc = mavlink2.x25crc(header[1:] + payload)
    crc.accumulate(struct.pack("B", cls.crc_extra))
    return header + payload + struct.pack("<H", crc.crc)


def hostile_frames(
    n: int,
    seed: int,
    *,
    target_system: int = 1,
    trusted: tuple[int, int] = (255, 190),
    foreign: tuple[int, int] = (66, 66),
    categories: tuple[str, ...] = CATEGORIES,
) -> Iterator[tuple[str, bytes]]:
    """``n`` hostile datagrams from a seeded generator. ``trusted`` is the sender the receiver obeys (used
    for the field attacks, so that only the value can make them wrong); ``foreign`` is a sender it must not."""
    rng = random.Random(seed)
    mav = mavlink2.MAVLink(None, srcSystem=trusted[0], srcComponent=trusted[1])
    for i in range(n):
        cat = categories[i % len(categories)] if i < len(categories) else rng.choice(categories)
        yield cat, _make(cat, rng, mav, i, target_system, trusted, foreign)


def _make(cat, rng, mav, i, target_system, trusted, foreign) -> bytes:
    sysid, compid = trusted
    if cat == "nan_field":
        msg = _field_attack(mav, rng, target_system)
        return _pack(msg, sysid, compid, i)
    if cat == "out_of_range":
        # same attack messages, but from a sender that looks like the autopilot itself (spoofed telemetry)
        return _pack(_field_attack(mav, rng, target_system), 1, 1, i)
    if cat == "bad_crc":
        f = bytearray(_pack(_valid_command(rng, target_system), sysid, compid, i))
        f[-1 - rng.randrange(2)] ^= 1 + rng.randrange(255)
        return bytes(f)
    if cat == "truncated":
        f = _pack(_field_attack(mav, rng, target_system), sysid, compid, i)
        return f[: rng.randrange(1, len(f))]
    if cat == "wrong_length":
        f = bytearray(_pack(_valid_command(rng, target_system), sysid, compid, i))
        f[1] = (f[1] + rng.choice((-3, -1, 1, 2, 50, 200))) % 256
        return bytes(f)
    if cat == "unknown_id":
        msg_id = rng.choice(_UNKNOWN_IDS)
        payload = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60)))
        header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, i % 256, sysid, compid, msg_id & 0xFFFF,
                             msg_id >> 16)
        return header + payload + bytes(rng.randrange(256) for _ in range(2))
    if cat == "garbage":
        n = rng.choice((1, 2, 9, 12, 40, 280, 1500))
        data = bytearray(rng.randrange(256) for _ in range(n))
        if rng.random() < 0.5:
            data[0] = 0xFD  # looks like the start of a frame
        return bytes(data)
    if cat == "mavlink1":
        m1 = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        return bytes(_valid_command(rng, target_system).pack(m1, force_mavlink1=True))
    if cat == "bad_signature":
        f = bytearray(_pack(_valid_command(rng, target_system), sysid, compid, i))
        f[2] |= 0x01  # claims to be signed
        f += bytes([rng.randrange(256)]) + rng.randrange(2**48).to_bytes(6, "little") + rng.randbytes(6)
        return bytes(f)
    if cat == "empty":
        return b""
    if cat == "oversized":
        return bytes([0xFD]) + rng.randbytes(rng.choice((2000, 9000, 60000)))
    if cat == "concatenated":
        parts = [
            _make(rng.choice(("nan_field", "bad_crc", "truncated", "garbage", "random_valid")), rng, mav, i + k,
                  target_system, trusted, foreign)
            for k in range(rng.randint(2, 6))
        ]
        return b"".join(parts)[:60000]
    if cat == "foreign_sender":
        return _pack(_valid_command(rng, target_system), foreign[0], foreign[1], i)
    if cat == "wrong_target":
        other = rng.choice([s for s in (0, 2, 7, 42, 255) if s != target_system] or [0])
        msg = mavlink2.MAVLink_command_long_message(other, 1, rng.choice((400, 187, 511)), 0, 1.0, 1.0, 1.0, 1.0,
                                                    0, 0, 0)
        return _pack(msg, sysid, compid, i)
    if cat == "random_valid":
        return _random_valid(rng, sysid, compid, i)
    raise ValueError(f"unknown category {cat!r}")


# ----------------------------------------------------------------------------------------- generator checks


def _parse_all(data: bytes) -> tuple[list, int]:
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True  # bad frames become MAVLink_bad_data instead of exceptions
    msgs = []
    errors = 0
    try:
        out = parser.parse_buffer(data) or []
    except Exception:
        errors += 1
        out = []
    for m in out:
        if m.get_type() == "BAD_DATA":
            errors += 1
        else:
            msgs.append(m)
    return msgs, errors


def test_generator_is_deterministic_and_covers_every_category():
    a = list(hostile_frames(500, seed=3))
    b = list(hostile_frames(500, seed=3))
    assert a == b
    assert a != list(hostile_frames(500, seed=4))
    counts = Counter(cat for cat, _ in a)
    assert set(counts) == set(CATEGORIES)
    assert min(counts.values()) >= 10


def test_field_attacks_are_well_formed_and_carry_invalid_values():
    nonfinite = 0
    for cat, data in hostile_frames(400, seed=5, categories=("nan_field",)):
        msgs, errors = _parse_all(data)
        assert errors == 0 and len(msgs) == 1, (cat, data.hex())
        fields = msgs[0].to_dict()
        values = []
        for v in fields.values():
            values.extend(v if isinstance(v, list) else [v])
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            nonfinite += 1
    assert nonfinite > 200  # most carry NaN/inf; the rest absurd finite values


def test_bad_crc_and_wrong_length_frames_are_rejected_by_the_parser():
    for cat in ("bad_crc", "wrong_length"):
        for _, data in hostile_frames(200, seed=6, categories=(cat,)):
            msgs, _ = _parse_all(data)
            assert not msgs, (cat, data.hex())


def test_foreign_and_wrong_target_frames_are_valid_so_only_identity_can_reject_them():
    for _, data in hostile_frames(100, seed=7, categories=("foreign_sender",)):
        msgs, errors = _parse_all(data)
        assert errors == 0 and msgs[0].get_srcSystem() == 66
    for _, data in hostile_frames(100, seed=7, categories=("wrong_target",)):
        msgs, errors = _parse_all(data)
        assert errors == 0 and msgs[0].target_system != 1


def test_random_valid_frames_pass_the_crc():
    ok = sum(1 for _, d in hostile_frames(300, seed=8, categories=("random_valid",)) if _parse_all(d)[0])
    assert ok > 250  # a few decode to messages pymavlink itself refuses (e.g. bad string fields)
