"""The bundled SITL behaves like PX4 where a hand-back depends on it: no command timeout, output functions
that change only while disarmed, PX4's modes in HEARTBEAT, and an autopilot of its own on Motor outputs."""

from __future__ import annotations

import math
import os
import struct
import time

import numpy as np
import pytest

from sitl_plant.autopilot import MODE_HOLD, MODE_LAND, Autopilot
from sitl_plant.dynamics import Plant, PlantConfig, PlantState
from vtol_companion.airframe import load_airframe

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav
from test_sitl_udp import HOVER_C, _command, _connect, _wait

HOLD_CUSTOM_MODE = 4 << 16 | 3 << 24  # PX4 AUTO_LOITER
LAND_CUSTOM_MODE = 4 << 16 | 6 << 24  # PX4 AUTO_LAND


pytestmark = pytest.mark.realtime  # (make test runs these one at a time, after the rest)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("airframe", ["f450", "px4-sih-quadx"])
def test_autopilot_catches_a_tumbling_vehicle_holds_then_lands(airframe):
    af = load_airframe(airframe)
    plant = Plant(af, PlantConfig())
    plant.reset_hover(10.0)
    rotors = plant.state.rotor_omega_radps
    plant.set_state(
        PlantState.from_euler(
            position_ned_m=(0.0, 0.0, -10.0),
            velocity_ned_mps=(1.0, -0.5, 1.5),  # sinking at 1.5 m/s, drifting
            euler_zyx_rad=(0.3, -0.2, 0.5),
            omega_body_radps=(1.0, 0.5, -0.3),
            rotor_omega_radps=rotors,
        )
    )
    ap = Autopilot(af)
    ap.enter(MODE_HOLD, plant.state)
    alts, c = [], None
    for k in range(5000):  # 5 s, command renewed every 4 ms as the SITL does
        if k % 4 == 0:
            c = ap.command(plant.state)
        plant.advance(c, 1_000_000)
        alts.append(plant.state.altitude_m)
    s = plant.state
    assert min(alts) > 9.0 and max(alts) < 10.5, (min(alts), max(alts))
    assert abs(s.altitude_m - 10.0) < 0.1 and np.hypot(*s.position_ned_m[:2]) < 0.3
    roll, pitch, yaw = s.euler_zyx_rad
    assert abs(roll) < 0.02 and abs(pitch) < 0.02 and abs(yaw - 0.5) < 0.02  # level, heading kept
    ap.enter(MODE_LAND, plant.state)
    for k in range(30_000):
        if k % 4 == 0:
            c = ap.command(plant.state)
        plant.advance(c, 1_000_000)
        if plant.on_ground:
            break
    assert plant.on_ground
    assert 10.0 / 0.7 * 0.8 < k / 1000 < 10.0 / 0.7 * 1.5  # at about the land speed, not a drop


def _param(conn, name):
    conn.mav.param_request_read_send(1, 1, name.encode(), -1)
    m = _wait(conn, "PARAM_VALUE", timeout=10, cond=lambda m: m.param_id == name)
    return struct.unpack("<i", struct.pack("<f", m.param_value))[0] if m.param_type == 6 else m.param_value


def _param_set_int(conn, name, value):
    conn.mav.param_set_send(1, 1, name.encode(), struct.unpack("<f", struct.pack("<i", value))[0], 6)
    m = _wait(conn, "PARAM_VALUE", timeout=10, cond=lambda m: m.param_id == name)
    return struct.unpack("<i", struct.pack("<f", m.param_value))[0]


@pytest.mark.e2e
@pytest.mark.timeout(90)
def test_outputs_keep_their_value_functions_change_only_disarmed_and_the_autopilot_takes_motor_outputs(
    sitl_process,
):
    with sitl_process(initial="hover", altitude=2) as (port, _):  # 2 m: the landing at 0.7 m/s takes ~3 s
        conn = _connect(port)
        hb = _wait(conn, "HEARTBEAT")
        assert hb.custom_mode == HOLD_CUSTOM_MODE
        for stream in (mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):  # unread: off
            assert _command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, stream, -1).result == mav.MAV_RESULT_ACCEPTED
        assert [_param(conn, f"PWM_MAIN_FUNC{i}") for i in range(1, 9)] == [301, 302, 303, 304, 101, 102, 103, 104]
        assert _command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
        v = 2 * HOVER_C - 1
        assert _command(conn, mav.MAV_CMD_DO_SET_ACTUATOR, v, v, v, v, math.nan, math.nan, 0).result == 0
        # no command for 1.5 s: PX4 keeps Actuator-Set values for ever, and so does the SITL by default
        time.sleep(1.5)
        aos = _wait(conn, "ACTUATOR_OUTPUT_STATUS")
        assert aos.actuator[:4] == pytest.approx([1000 + 1000 * HOVER_C] * 4, abs=0.01)
        assert aos.active == 8 and all(1000 <= a <= 2000 for a in aos.actuator[4:8])  # the autopilot's outputs
        # armed: the new function is echoed but not taken (PX4's mixer ignores it until disarmed)
        assert _param_set_int(conn, "PWM_MAIN_FUNC1", 101) == 101
        time.sleep(0.3)
        aos = _wait(conn, "ACTUATOR_OUTPUT_STATUS")
        assert aos.actuator[0] == pytest.approx(1000 + 1000 * HOVER_C, abs=0.01)
        assert _param_set_int(conn, "PWM_MAIN_FUNC1", 301) == 301
        # Land: HEARTBEAT shows it; relaying the autopilot's Motor outputs 5-8 onto the rotors lands it
        assert _command(conn, mav.MAV_CMD_DO_SET_MODE, 1, 4, 6).result == mav.MAV_RESULT_ACCEPTED
        _wait(conn, "HEARTBEAT", timeout=3, cond=lambda m: m.custom_mode == LAND_CUSTOM_MODE)
        deadline = time.monotonic() + 60
        disarmed = False
        while time.monotonic() < deadline and not disarmed:
            for m in iter(lambda: conn.recv_match(blocking=True, timeout=0.05), None):
                if m.get_type() == "ACTUATOR_OUTPUT_STATUS" and m.actuator[4] >= 1000:
                    vals = [2 * (a - 1000) / 1000 - 1 for a in m.actuator[4:8]]
                    conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_ACTUATOR, 0, *vals, math.nan, math.nan, 0)
                elif m.get_type() == "HEARTBEAT" and not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED:
                    disarmed = True
                    break
        assert disarmed, "landed and disarmed by the land detector (COM_DISARM_LAND 2 s)"
        pos = _wait(conn, "LOCAL_POSITION_NED")
        assert pos.z == 0.0
        # disarmed: a function change is taken at once
        assert _param_set_int(conn, "PWM_MAIN_FUNC1", 0) == 0
        assert _command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
        aos = _wait(conn, "ACTUATOR_OUTPUT_STATUS", cond=lambda m: m.actuator[1] >= 1000)
        assert aos.actuator[0] == 0.0  # no function on output 1


@pytest.mark.e2e
@pytest.mark.timeout(60)
def test_the_command_timeout_is_still_an_option(sitl_process):
    with sitl_process(initial="hover", command_timeout=0.3) as (port, _):
        conn = _connect(port)
        _wait(conn, "HEARTBEAT")
        assert _command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
        conn.mav.hil_actuator_controls_send(0, [HOVER_C] * 4 + [0.0] * 12, 0, 0)
        assert "timeout" in _wait(conn, "STATUSTEXT", timeout=3, cond=lambda m: "timeout" in m.text).text
