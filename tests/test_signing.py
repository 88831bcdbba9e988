"""Signing keys and the MAVLink 2 signature check in vtol_companion.security.

Frames are produced by pymavlink itself (the same code the MAVLink faces use to sign), so these tests
check interoperability, not just our own round trip.
"""

from __future__ import annotations

import hashlib
import os
import subprocess

import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2

from vtol_companion.errors import ConfigError, VtolError
from vtol_companion.security import (
    PX4_UNSIGNED_ALLOWED_MSG_IDS,
    REPLAY_WINDOW_10US,
    AllowList,
    SignatureVerifier,
    SigningKey,
    install_signing,
    key_from_passphrase,
    load_signing_key,
    signing_stats,
    signing_timestamp_10us,
    unsigned_filter,
    write_key_file,
)

KEY = bytes(range(1, 33))
T0 = 400_000_000_000  # a signing timestamp (10 µs units) well after the 2015 epoch


def _signer(key: bytes = KEY, *, link_id: int = 1, timestamp: int = T0, sysid: int = 255, compid: int = 190):
    m = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.signing.secret_key = key
    m.signing.sign_outgoing = True
    m.signing.link_id = link_id
    m.signing.timestamp = timestamp
    return m


def _arm_frame(m) -> bytes:
    return bytes(m.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(m))


def _verifier(now: int = T0) -> SignatureVerifier:
    return SignatureVerifier(SigningKey(KEY), now_10us=lambda: now)


# ------------------------------------------------------------------------------------------------ key files


def _private(path, data: bytes):
    path.write_bytes(data)
    path.chmod(0o600)
    return path


def test_raw_key_file_loads_and_fingerprint_matches_sha256sum(tmp_path):
    p = _private(tmp_path / "k.bin", KEY)
    key = load_signing_key(p)
    assert key.secret == KEY
    out = subprocess.run(["sha256sum", str(p)], capture_output=True, text=True, check=True).stdout
    assert key.fingerprint == out.split()[0] == hashlib.sha256(KEY).hexdigest()


def test_px4_sd_card_key_file_loads(tmp_path):
    # PX4 v1.17+ /mavlink/mavlink-signing-key.bin: 32-byte key then a uint64 little-endian timestamp.
    p = _private(tmp_path / "mavlink-signing-key.bin", KEY + (123456789).to_bytes(8, "little"))
    key = load_signing_key(p)
    assert key.secret == KEY and key.fingerprint == hashlib.sha256(KEY).hexdigest()


def test_hex_key_file_with_newline_loads(tmp_path):
    p = _private(tmp_path / "k.hex", KEY.hex().encode() + b"\n")
    assert load_signing_key(p).secret == KEY


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        (b"short", "found 5 bytes"),
        (KEY + b"x", "found 33 bytes"),
        (b"z" * 64, "not hexadecimal"),
        (bytes(32), "all zeros"),
        (b"", "found 0 bytes"),
    ],
)
def test_bad_key_contents_name_the_file_and_problem(tmp_path, data, needle):
    p = _private(tmp_path / "bad.key", data)
    with pytest.raises(ConfigError) as exc:
        load_signing_key(p)
    assert str(p) in str(exc.value) and needle in str(exc.value)


def test_missing_directory_and_huge_key_files_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_signing_key(tmp_path / "nope.key")
    with pytest.raises(ConfigError, match="not a regular file"):
        load_signing_key(tmp_path)
    with pytest.raises(ConfigError, match="far too large"):
        load_signing_key(_private(tmp_path / "big.key", b"0" * 100_000))
    with pytest.raises(ConfigError, match="no file"):
        load_signing_key("")


def test_group_or_world_readable_key_is_refused_unless_allowed(tmp_path):
    p = tmp_path / "open.key"
    p.write_bytes(KEY)
    p.chmod(0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        load_signing_key(p)
    assert load_signing_key(p, require_private=False).secret == KEY


def test_config_error_is_a_vtol_error_so_the_cli_prints_one_line(tmp_path):
    with pytest.raises(VtolError):
        load_signing_key(tmp_path / "missing")


def test_key_text_forms_never_contain_the_secret(tmp_path):
    key = SigningKey(KEY, source="k.bin")
    texts = [repr(key), str(key), str(key.to_dict()), f"{key}", f"{key!r}"]
    for text in texts:
        assert KEY.hex() not in text and repr(KEY) not in text
        assert "sha256:" + key.fingerprint[:16] in text or key.fingerprint in text


def test_write_key_file_is_private_random_and_never_overwrites(tmp_path):
    p = tmp_path / "new.key"
    key = write_key_file(p)
    assert (p.stat().st_mode & 0o777) == 0o600
    assert load_signing_key(p) == key
    assert write_key_file(tmp_path / "other.key").secret != key.secret
    with pytest.raises(ConfigError, match="already exists"):
        write_key_file(p)


def test_passphrase_key_matches_mavproxy_derivation():
    # MAVProxy's `signing setup PASSPHRASE` uses sha256(passphrase) as the key.
    assert key_from_passphrase("correct horse").secret == hashlib.sha256(b"correct horse").digest()
    with pytest.raises(ConfigError):
        key_from_passphrase("")


def test_signing_timestamp_epoch_is_2015():
    assert signing_timestamp_10us(1_420_070_400) == 0
    assert signing_timestamp_10us(1_420_070_401.5) == 150_000


# ------------------------------------------------------------------------------------------ signature check


def test_verifier_accepts_a_pymavlink_signed_frame_and_rejects_its_replay():
    v = _verifier()
    f = _arm_frame(_signer())
    assert v.check(f) == "ok"
    assert v.check(f) == "replayed"
    assert v.counters["ok"] == 1 and v.counters["replayed"] == 1


def test_verifier_rejects_wrong_key_tampering_unsigned_and_garbage():
    v = _verifier()
    assert v.check(_arm_frame(_signer(key=bytes(range(2, 34))))) == "bad_signature"
    tampered = bytearray(_arm_frame(_signer()))
    tampered[14] ^= 0x01  # one payload bit: the CRC would catch it too, the signature must as well
    assert v.check(tampered) == "bad_signature"
    plain = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    assert v.check(bytes(plain.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(plain))) == "unsigned"
    assert v.check(b"") == "malformed"
    assert v.check(b"\xfe" + bytes(20)) == "malformed"  # MAVLink 1 cannot be signed
    truncated = _arm_frame(_signer())[:-3]
    assert v.check(truncated) == "malformed"


def test_new_stream_older_than_one_minute_is_stale_and_newer_is_accepted():
    v = _verifier(now=T0)
    old = _arm_frame(_signer(timestamp=T0 - REPLAY_WINDOW_10US - 1))
    assert v.check(old) == "stale"
    assert v.check(_arm_frame(_signer(timestamp=T0 - REPLAY_WINDOW_10US + 10))) == "ok"


def test_streams_are_separate_per_link_sysid_compid():
    v = _verifier()
    assert v.check(_arm_frame(_signer(link_id=1))) == "ok"
    # Same timestamp on another link id / component is a different stream, not a replay.
    assert v.check(_arm_frame(_signer(link_id=2))) == "ok"
    assert v.check(_arm_frame(_signer(link_id=1, compid=191))) == "ok"
    assert v.stream_count() == 3


def test_older_frame_on_a_known_stream_is_replayed():
    v = _verifier()
    m = _signer()
    first = _arm_frame(m)
    second = _arm_frame(m)  # pymavlink bumps the timestamp per frame
    assert v.check(second) == "ok"
    assert v.check(first) == "replayed"


def test_forged_far_future_frame_cannot_lock_out_the_real_sender():
    m = _signer()
    forged = bytearray(_arm_frame(m))
    forged[-12:-6] = (2**47).to_bytes(6, "little")  # far-future timestamp, signature not re-computed
    v = _verifier()
    assert v.check(forged) == "bad_signature"
    assert v.check(_arm_frame(m)) == "ok"
    assert v.local_timestamp_10us < T0 + 10  # nor did the forgery move the local clock


def test_stock_pymavlink_is_locked_out_by_one_forged_frame_and_the_verifier_fixes_it():
    """Documents why the MAVLink faces plug SignatureVerifier into pymavlink: pymavlink 2.4.x records a
    stream's timestamp before comparing the signature. If the first half fails, pymavlink fixed it."""
    m = _signer()
    forged = bytearray(_arm_frame(m))
    forged[-12:-6] = (2**47).to_bytes(6, "little")
    forged[-1] ^= 0xFF

    def receiver(with_verifier: bool):
        r = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        r.signing.secret_key = KEY
        r.signing.timestamp = T0
        if with_verifier:
            r.check_signature = _verifier().pymavlink_check
        return r

    stock = receiver(False)
    with pytest.raises(mavlink2.MAVError):
        stock.parse_buffer(bytes(forged))
    with pytest.raises(mavlink2.MAVError, match="Invalid signature"):
        stock.parse_buffer(_arm_frame(m))  # the genuine next command is refused: locked out

    fixed = receiver(True)
    with pytest.raises(mavlink2.MAVError):
        fixed.parse_buffer(bytes(forged))
    msgs = fixed.parse_buffer(_arm_frame(m))
    assert msgs and msgs[0].get_type() == "COMMAND_LONG" and msgs[0].command == 400


def test_unsigned_filter_accepts_only_px4_exceptions():
    accept = unsigned_filter(PX4_UNSIGNED_ALLOWED_MSG_IDS)
    ids = {
        "HEARTBEAT": mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
        "RADIO_STATUS": mavlink2.MAVLINK_MSG_ID_RADIO_STATUS,
        "ADSB_VEHICLE": mavlink2.MAVLINK_MSG_ID_ADSB_VEHICLE,
        "COLLISION": mavlink2.MAVLINK_MSG_ID_COLLISION,
    }
    assert set(ids.values()) == set(PX4_UNSIGNED_ALLOWED_MSG_IDS)
    assert all(accept(None, i) for i in ids.values())
    refused_names = ("COMMAND_LONG", "HIL_ACTUATOR_CONTROLS", "SET_ACTUATOR_CONTROL_TARGET", "ATTITUDE")
    for refused in (*refused_names, "SETUP_SIGNING"):
        assert not accept(None, getattr(mavlink2, f"MAVLINK_MSG_ID_{refused}"))


def test_unsigned_command_through_pymavlink_with_filter_is_refused():
    r = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    r.signing.secret_key = KEY
    r.signing.timestamp = T0
    r.signing.allow_unsigned_callback = unsigned_filter(PX4_UNSIGNED_ALLOWED_MSG_IDS)
    r.check_signature = _verifier().pymavlink_check
    plain = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    with pytest.raises(mavlink2.MAVError, match="Invalid signature"):
        r.parse_buffer(bytes(plain.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(plain)))
    hb = r.parse_buffer(bytes(plain.heartbeat_encode(6, 8, 0, 0, 0).pack(plain)))
    assert hb[0].get_type() == "HEARTBEAT"
    assert r.signing.reject_count == 1 and r.signing.unsigned_count == 1


def test_install_signing_round_trip_between_two_pymavlink_objects():
    key = SigningKey(KEY)
    plant = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    ctl = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    v_plant = install_signing(plant, key, allowed_unsigned_msg_ids=PX4_UNSIGNED_ALLOWED_MSG_IDS, now_10us=lambda: T0)
    v_ctl = install_signing(ctl, key, allowed_unsigned_msg_ids=(), link_id=1, now_10us=lambda: T0)
    att = bytes(plant.attitude_encode(1, 0.1, 0, 0, 0, 0, 0).pack(plant))
    assert att[2] & 0x01  # signed
    assert ctl.parse_buffer(att)[0].get_type() == "ATTITUDE"
    arm = bytes(ctl.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(ctl))
    assert plant.parse_buffer(arm)[0].command == 400
    with pytest.raises(mavlink2.MAVError):
        plant.parse_buffer(arm)  # the same frame again: a replay
    stranger = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)  # unsigned telemetry
    with pytest.raises(mavlink2.MAVError):
        ctl.parse_buffer(bytes(stranger.attitude_encode(1, 0.5, 0, 0, 0, 0, 0).pack(stranger)))
    with pytest.raises(mavlink2.MAVError):  # the controller takes nothing unsigned, not even HEARTBEAT
        ctl.parse_buffer(bytes(stranger.heartbeat_encode(2, 12, 0, 0, 3).pack(stranger)))
    assert signing_stats(plant, v_plant) == {"signed_ok": 1, "bad_signature": 0, "replayed": 1, "stale": 0,
                                             "rejected": 1, "unsigned_accepted": 0}
    assert signing_stats(ctl, v_ctl)["rejected"] == 2 and signing_stats(ctl, v_ctl)["signed_ok"] == 1
    with pytest.raises(ConfigError):
        install_signing(ctl, key, allowed_unsigned_msg_ids=(), link_id=300)


# ----------------------------------------------------------------------------------------------- allow list


def test_allow_list_parse_permits_and_wildcards():
    a = AllowList.parse("255:190, 1:191")
    assert a.permits(255, 190) and a.permits(1, 191)
    assert not a.permits(255, 191) and not a.permits(2, 191)
    w = AllowList.parse("255:*")
    assert w.permits(255, 0) and w.permits(255, 250) and not w.permits(254, 190)
    assert str(AllowList.parse("*:191,3:4")) == "*:191,3:4"


@pytest.mark.parametrize(
    ("spec", "needle"),
    [("", "empty"), ("255", "not SYSID:COMPID"), ("x:1", "sysid 'x'"), ("1:-2", "compid '-2'"), ("256:1", "sysid 256")],
)
def test_allow_list_errors_name_the_entry(spec, needle):
    with pytest.raises(ConfigError, match=needle):
        AllowList.parse(spec)
