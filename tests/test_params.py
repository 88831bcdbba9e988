"""Parameter access: INT32 byte-encoded as PX4 expects (fast and pymavlink paths identical), PARAM_VALUE
decoded per type, sets verified by their echo with bounded retries, the px4-setup record round trip."""

from __future__ import annotations

import struct

import pytest

from vtol_companion.errors import ConfigError, LinkError
from vtol_companion.mavlink.codec import PARAM_TYPES, FrameEncoder, decode_frame, param_value_bytes
from vtol_companion.mavlink.params import ParamProtocol, echo_matches
from vtol_companion.px4_setup import (
    ParamChange,
    SetupRecord,
    load_record,
    record_text,
    wanted_params,
    write_record,
)
from vtol_companion.telemetry import ParamValue

INT32, REAL32 = PARAM_TYPES["INT32"], PARAM_TYPES["REAL32"]
MS = 1_000_000


@pytest.mark.parametrize(("value", "ptype"), [(301, INT32), (-1, INT32), (4, INT32), (0.25, REAL32), (-1.0, REAL32)])
def test_param_set_is_byte_encoded_and_both_encoder_paths_agree(value, ptype):
    fast = FrameEncoder(1).param_set((2, 1), "PWM_MAIN_FUNC1", value, ptype)
    slow = FrameEncoder(1, fast_path=False).param_set((2, 1), "PWM_MAIN_FUNC1", value, ptype)
    assert fast == slow
    frame = decode_frame(fast)
    assert frame.msg_name == "PARAM_SET" and frame.fields["param_type"] == ptype
    raw4 = fast[10:14].ljust(4, b"\x00")  # the value field: the int's own bytes for INT32
    assert raw4 == (struct.pack("<i", value) if ptype == INT32 else struct.pack("<f", value))


def test_param_values_out_of_range_or_fractional_for_an_integer_type_are_refused():
    with pytest.raises(LinkError, match="needs an integer"):
        param_value_bytes(1.5, INT32)
    with pytest.raises(LinkError, match="out of range"):
        param_value_bytes(2**31, INT32)
    with pytest.raises(LinkError, match="1-16 ASCII"):
        FrameEncoder(1).param_set((2, 1), "A_NAME_LONGER_THAN_16", 1, INT32)


def test_param_value_decodes_integers_from_the_float_fields_bytes():
    from vtol_companion.mavlink.codec import mavlink2

    mav = mavlink2.MAVLink(None, 2, 1)
    for value in (301, -1, 0, 104):
        as_float = struct.unpack("<f", struct.pack("<i", value))[0]
        frame = decode_frame(bytes(mav.param_value_encode(b"PWM_MAIN_FUNC1", as_float, INT32, 888, 659).pack(mav)))
        assert frame.telemetry == ParamValue("PWM_MAIN_FUNC1", value, INT32, 659, 888)
    frame = decode_frame(bytes(mav.param_value_encode(b"COM_DISARM_LAND", 2.0, REAL32, 888, 1).pack(mav)))
    assert frame.telemetry.value == 2.0 and frame.telemetry.param_type == REAL32


def test_a_set_completes_only_on_a_matching_echo_and_retries_a_bounded_number_of_times():
    proto = ParamProtocol(timeout_ns=100 * MS, retries=3)
    resent = []
    proto.start("COM_RC_IN_MODE", 4.0, INT32, 0)
    proto.observe(ParamValue("COM_RC_IN_MODE", 1, INT32, 0, 1), 10 * MS)  # an old value: not the echo
    proto.observe(ParamValue("COM_RC_IN_MODE", 4, REAL32, 0, 1), 20 * MS)  # wrong type: not the echo
    assert proto.take_outcomes() == [] and "COM_RC_IN_MODE" in proto.pending
    proto.service(50 * MS, resent.append)
    assert resent == []  # not timed out yet
    proto.service(150 * MS, resent.append)
    assert len(resent) == 1 and proto.pending["COM_RC_IN_MODE"].attempts == 2
    proto.observe(ParamValue("COM_RC_IN_MODE", 4, INT32, 0, 1), 160 * MS)
    (done,) = proto.take_outcomes()
    assert done.ok and done.attempts == 2 and done.value == 4 and done.elapsed_ns == 160 * MS
    proto.start("NO_SUCH", 1.0, INT32, 0)
    for t in (100, 200, 300):
        proto.service(t * MS, resent.append)
    (failed,) = proto.take_outcomes()
    assert not failed.ok and failed.attempts == 3 and "no PARAM_VALUE after 3 attempts" in failed.describe()
    assert echo_matches(-1.0, REAL32, ParamValue("X", -1.0000001, REAL32, 0, 1))


def test_wanted_params_are_the_same_for_sitl_and_hardware():
    hw = {w.name: w.value for w in wanted_params(4, no_rc=False)}
    assert hw == {  # Motor 1..4 on the spare outputs 5..8 too (the hand-back's path to PX4's own mixer)
        "PWM_MAIN_FUNC1": 301, "PWM_MAIN_FUNC2": 302, "PWM_MAIN_FUNC3": 303, "PWM_MAIN_FUNC4": 304,
        "PWM_MAIN_FUNC5": 101, "PWM_MAIN_FUNC6": 102, "PWM_MAIN_FUNC7": 103, "PWM_MAIN_FUNC8": 104,
        "COM_DISARM_PRFLT": -1.0, "COM_DISARM_LAND": -1.0, "COM_PREARM_MODE": 0,
    }
    names = [w.name for w in wanted_params(4, no_rc=False)]
    assert names.index("PWM_MAIN_FUNC5") < names.index("PWM_MAIN_FUNC1")  # a Motor function first (see the code)
    no_rc = {w.name: w.value for w in wanted_params(4, no_rc=True)}
    assert no_rc == {**hw, "COM_RC_IN_MODE": 4}


def test_setup_record_round_trip_keeps_the_first_before(tmp_path):
    rec = SetupRecord(3, (ParamChange("PWM_MAIN_FUNC1", "INT32", 101, 301),), "udpin:127.0.0.1:1", 1.5)
    again = rec.merged(
        [ParamChange("PWM_MAIN_FUNC1", "INT32", 301, 302), ParamChange("COM_DISARM_LAND", "REAL32", 2.0, -1.0)]
    )
    path = tmp_path / "setup.toml"
    write_record(path, again)
    back = load_record(path)
    assert back == again
    assert back.restore_list() == [("PWM_MAIN_FUNC1", 101.0, "INT32"), ("COM_DISARM_LAND", 2.0, "REAL32")]
    assert "before = 101\nafter = 302" in record_text(back)
    path.write_text(record_text(back).replace('type = "REAL32"', 'type = "DOUBLE"'))
    with pytest.raises(ConfigError, match=r"param\[1\]: field 'type'"):
        load_record(path)
    with pytest.raises(ConfigError, match="file not found"):
        load_record(tmp_path / "missing.toml")
