"""vtol-sitl as a subprocess on 127.0.0.1, driven by a pymavlink client: what an autopilot must show."""

from __future__ import annotations

import itertools
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from vtol_companion.airframe import load_airframe
from vtol_companion.motor_output import px4_pwm_us

pytestmark = [pytest.mark.realtime, pytest.mark.e2e]

HOVER_C = 408.85059229 / 580.0  # f450 hover speed / omega_max


def _connect(port: int):
    conn = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{port}", source_system=255, source_component=mav.MAV_COMP_ID_MISSIONPLANNER
    )
    conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    return conn


def _wait(conn, mtype, timeout=5.0, cond=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = conn.recv_match(type=mtype, blocking=True, timeout=max(0.01, deadline - time.monotonic()))
        if m is not None and (cond is None or cond(m)):
            return m
    raise AssertionError(f"no {mtype} within {timeout} s" + (f" matching {cond.__doc__}" if cond else ""))


def _command(conn, command, *params, timeout=5.0):
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(1, 1, command, 0, *p)

    def is_ack(m):
        return m.command == command

    is_ack.__doc__ = f"command={command} params={params}"
    return _wait(conn, "COMMAND_ACK", timeout, cond=is_ack)


def test_heartbeat_comes_from_a_px4_quadrotor_autopilot(sitl_process):
    with sitl_process() as (port, _):
        conn = _connect(port)
        hb = _wait(conn, "HEARTBEAT")
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
        assert hb.type == mav.MAV_TYPE_QUADROTOR
        assert hb.autopilot == mav.MAV_AUTOPILOT_PX4
        assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == mav.MAV_STATE_STANDBY
        assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 framing
        st = _wait(conn, "SYS_STATUS")
        assert st.get_srcComponent() == 1


def test_attitude_arrives_at_95_percent_of_a_requested_250_hz(sitl_process):
    # The machine is shared: another process can stall ours for ~100 ms now and then. So the rate is
    # measured in six 0.5 s windows and the median window must reach 95 % (a SITL that cannot keep
    # 250 Hz fails every window; one unlucky stall cannot fail the test).
    with sitl_process() as (port, _):
        conn = _connect(port)
        _wait(conn, "HEARTBEAT")
        ack = _command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 4000)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        _wait(conn, "ATTITUDE")
        counts = []
        for _ in range(6):
            t_end = time.monotonic() + 0.5
            n = 0
            while time.monotonic() < t_end:
                if conn.recv_match(type="ATTITUDE", blocking=True, timeout=0.05) is not None:
                    n += 1
            counts.append(n)
        median = sorted(counts)[len(counts) // 2]
        assert median >= 0.95 * 250 * 0.5, f"ATTITUDE per 0.5 s window: {counts}"


def test_every_command_long_is_acknowledged(sitl_process):
    with sitl_process() as (port, _):
        conn = _connect(port)
        _wait(conn, "HEARTBEAT")
        cases = [
            ((mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 2000), mav.MAV_RESULT_ACCEPTED),
            ((mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 2000), mav.MAV_RESULT_DENIED),  # not a stream
            ((mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_MESSAGE_INTERVAL, 30), mav.MAV_RESULT_ACCEPTED),
            ((mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION), mav.MAV_RESULT_ACCEPTED),
            ((mav.MAV_CMD_DO_SET_ACTUATOR, 0.2, 0.2, 0.2, 0.2, 0, 0, 0), mav.MAV_RESULT_ACCEPTED),  # disarmed, as PX4
            ((mav.MAV_CMD_COMPONENT_ARM_DISARM, 1), mav.MAV_RESULT_ACCEPTED),
            ((mav.MAV_CMD_DO_SET_ACTUATOR, -1, -1, -1, -1, 0, 0, 0), mav.MAV_RESULT_ACCEPTED),
            ((mav.MAV_CMD_COMPONENT_ARM_DISARM, 0), mav.MAV_RESULT_ACCEPTED),  # on the ground
            ((mav.MAV_CMD_COMPONENT_ARM_DISARM, 7), mav.MAV_RESULT_DENIED),
            ((31000, 1, 2, 3), mav.MAV_RESULT_UNSUPPORTED),  # a command no autopilot knows
            ((mav.MAV_CMD_DO_REPOSITION,), mav.MAV_RESULT_UNSUPPORTED),
        ]
        for (command, *params), expected in cases:
            ack = _command(conn, command, *params)
            assert ack.result == expected, f"command {command} {params}: {ack}"
            assert (ack.target_system, ack.target_component) == (255, mav.MAV_COMP_ID_MISSIONPLANNER)
        # the replies themselves (recv_match dropped them above while it waited for the ACKs)
        conn.mav.command_long_send(
            1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_MESSAGE_INTERVAL, 30, 0, 0, 0, 0, 0
        )
        mi = _wait(conn, "MESSAGE_INTERVAL", cond=lambda m: m.message_id == 30)
        assert mi.interval_us == 2000
        conn.mav.command_long_send(
            1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0
        )
        av = _wait(conn, "AUTOPILOT_VERSION")
        assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2


def _pwm_us(c: float) -> float:
    """What PX4 would report for rotor command c on the default airframe: the PWM of its mapped value."""
    return float(px4_pwm_us(load_airframe("f450").output.values(np.array([c])))[0])


def test_arming_shows_in_the_heartbeat_and_motors_follow_commands(sitl_process):
    with sitl_process(initial="hover") as (port, _):
        conn = _connect(port)
        _wait(conn, "HEARTBEAT")
        assert _command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
        hb = _wait(conn, "HEARTBEAT", timeout=3)
        assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == mav.MAV_STATE_ACTIVE
        for _ in range(20):
            conn.mav.hil_actuator_controls_send(0, [0.6, 0.6, 0.6, 0.6] + [0.0] * 12, 0, 0)
            time.sleep(0.01)
        want = _pwm_us(0.6)
        aos = _wait(conn, "ACTUATOR_OUTPUT_STATUS", cond=lambda m: abs(m.actuator[0] - want) < 1e-2)
        assert aos.active == 8  # outputs 1-4 Actuator Set (the rotors), 5-8 Motor 1-4 (the plant's autopilot)
        assert aos.actuator[:4] == pytest.approx([want] * 4, abs=1e-2)
        # disarming in the air is refused unless forced, with PX4's result and words
        assert _command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == mav.MAV_RESULT_TEMPORARILY_REJECTED
        assert "Disarming denied: not landed" in _wait(conn, "STATUSTEXT", timeout=3).text
        assert _command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196).result == mav.MAV_RESULT_ACCEPTED
        _wait(conn, "HEARTBEAT", timeout=3, cond=lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def test_commands_while_disarmed_are_ignored(sitl_process):
    with sitl_process() as (port, _):
        conn = _connect(port)
        _wait(conn, "HEARTBEAT")
        for _ in range(30):
            conn.mav.hil_actuator_controls_send(0, [1.0] * 4 + [0.0] * 12, 0, 0)
            time.sleep(0.005)
        aos = _wait(conn, "ACTUATOR_OUTPUT_STATUS")
        assert aos.actuator[:4] == pytest.approx([900.0] * 4)  # disarmed PWM
        pos = _wait(conn, "LOCAL_POSITION_NED")
        assert pos.z == 0.0 and pos.vz == 0.0  # still resting on the ground
        st = _wait(conn, "SYS_STATUS", timeout=3, cond=lambda m: m.errors_count1 > 0)
        assert st.errors_count1 >= 1  # ignored-while-disarmed counter


def test_command_timeout_idles_the_motors_and_says_why(sitl_process):
    with sitl_process(initial="hover", command_timeout=0.3) as (port, _):
        conn = _connect(port)
        _wait(conn, "HEARTBEAT")
        assert _command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
        for _ in range(20):
            conn.mav.hil_actuator_controls_send(0, [HOVER_C] * 4 + [0.0] * 12, 0, 0)
            time.sleep(0.01)
        _wait(conn, "ACTUATOR_OUTPUT_STATUS", cond=lambda m: m.actuator[0] > 1500)
        # stop sending: within the timeout plus slack a STATUSTEXT explains, and the outputs sit at idle
        text = _wait(conn, "STATUSTEXT", timeout=3, cond=lambda m: "timeout" in m.text)
        assert text.severity == mav.MAV_SEVERITY_WARNING
        aos = _wait(conn, "ACTUATOR_OUTPUT_STATUS", cond=lambda m: m.actuator[0] == 1000.0)
        assert aos.actuator[:4] == pytest.approx([1000.0] * 4)
        # commands again: the motors follow and the SITL says so
        conn.mav.hil_actuator_controls_send(0, [HOVER_C] * 4 + [0.0] * 12, 0, 0)
        _wait(conn, "STATUSTEXT", timeout=3, cond=lambda m: "resumed" in m.text)


def test_px4_and_px4_legacy_profiles_drive_the_motors(sitl_process):
    with sitl_process(initial="hover", command_timeout=5) as (port, _):
        conn = _connect(port)
        _wait(conn, "HEARTBEAT")
        _command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        ack = _command(conn, mav.MAV_CMD_DO_SET_ACTUATOR, 0.0, 0.5, -0.5, 1.0, float("nan"), float("nan"), 0)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        aos = _wait(conn, "ACTUATOR_OUTPUT_STATUS", cond=lambda m: m.actuator[1] != m.actuator[0])
        assert aos.actuator[:4] == pytest.approx([1500.0, 1750.0, 1250.0, 2000.0])  # PX4: 1500 + 500 v
        # group 0: normalised [roll, pitch, yaw, thrust]; pure thrust t -> every rotor c = sqrt(t)
        conn.mav.set_actuator_control_target_send(0, 0, 1, 1, [0.0, 0.0, 0.0, 0.49] + [0.0] * 4)
        want = _pwm_us(0.7)
        aos = _wait(conn, "ACTUATOR_OUTPUT_STATUS", cond=lambda m: abs(m.actuator[0] - want) < 1e-2)
        assert aos.actuator[:4] == pytest.approx([want] * 4, abs=1e-2)


def test_every_client_gets_telemetry_and_timesync_is_answered(sitl_process):
    with sitl_process() as (port, _):
        a = _connect(port)
        assert _wait(a, "ATTITUDE").get_srcComponent() == 1
        a.mav.timesync_send(0, 123456789)
        ts = _wait(a, "TIMESYNC", cond=lambda m: m.ts1 == 123456789)
        assert ts.tc1 > 0
        b = _connect(port)  # a second client (a ground station watching): both get the stream
        assert _wait(b, "ATTITUDE").get_srcComponent() == 1
        assert _wait(a, "ATTITUDE").get_srcComponent() == 1


def test_garbage_and_bad_crc_are_dropped_and_counted(sitl_process):
    with sitl_process() as (port, proc):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            good = mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav.MAVLink(None, 255, 190))
            bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
            for payload in (b"", b"\xfd", b"hello", bytes(range(256)), bad_crc, b"\xfd\xff\x00" * 50, good[:7]):
                sock.sendto(payload, ("127.0.0.1", port))
        finally:
            sock.close()
        conn = _connect(port)
        st = _wait(conn, "SYS_STATUS", timeout=3, cond=lambda m: m.errors_comm > 0)
        assert st.errors_comm >= 5
        assert proc.poll() is None


def _lockstep_run(sitl_process, seed, ticks=150):
    """Fly a simple closed loop (rate damping around hover) in lockstep; return the ATTITUDE sequence."""
    with sitl_process(lockstep=True, initial="hover", noise=0.2, gyro_noise=0.01, seed=seed) as (port, _):
        conn = _connect(port)
        assert _command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
        seq = []
        conn.mav.hil_actuator_controls_send(0, [HOVER_C] * 4 + [0.0] * 12, 0, 0)  # starts the clock
        while len(seq) < ticks:
            # exactly one ATTITUDE per command, stamped one period later (older ones were queued before)
            expected_ms = 4 * (len(seq) + 1)
            att = _wait(conn, "ATTITUDE", timeout=5, cond=lambda m, t=expected_ms: m.time_boot_ms == t)
            seq.append((att.time_boot_ms, att.roll, att.pitch, att.yaw, att.rollspeed, att.pitchspeed, att.yawspeed))
            k = 0.02
            c = [
                HOVER_C - k * att.pitchspeed,
                HOVER_C + k * att.rollspeed,
                HOVER_C + k * att.pitchspeed,
                HOVER_C - k * att.rollspeed,
            ]
            conn.mav.hil_actuator_controls_send(0, c + [0.0] * 12, 0, 0)
        return seq


def test_lockstep_is_deterministic_and_advances_one_period_per_command(sitl_process):
    a = _lockstep_run(sitl_process, seed=11)
    b = _lockstep_run(sitl_process, seed=11)
    c = _lockstep_run(sitl_process, seed=12)
    assert a == b
    assert a != c
    times = [s[0] for s in a]
    assert all(t2 - t1 == 4 for t1, t2 in itertools.pairwise(times))
    assert max(abs(s[4]) for s in a) > 0  # the noise really acted


def test_cli_rejects_bad_arguments_with_one_line_and_exit_2():
    for bad in (
        ["--physics-rate", "-5"],
        ["--listen", "tcp:1.2.3.4:5"],
        ["--listen", "udpin:127.0.0.1:notaport"],
        ["--airframe", "no-such-frame"],
        ["--disturbance", "torque_rol=1@1"],
        ["--noise", "-1"],
        ["--initial", "upside-down"],
        ["--command-timeout", "-1"],
        ["--lockstep-spin", "-0.001"],
        ["--lockstep-spin", "1"],
        ["--altitude-drift", "5"],
        ["--frobnicate"],
    ):
        r = subprocess.run([sys.executable, "-m", "sitl_plant", *bad], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (bad, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("vtol-sitl: error:"), (bad, r.stderr)
        assert r.stdout == ""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signals_end_the_process_cleanly(sitl_process, sig):
    with sitl_process(lockstep=True) as (_, proc):
        proc.send_signal(sig)
        assert proc.wait(timeout=10) == 0


def test_udpout_pushes_telemetry_to_a_known_client_without_hearing_from_it(sitl_process):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    try:
        with sitl_process(listen=f"udpout:127.0.0.1:{sock.getsockname()[1]}") as _:
            parser = mav.MAVLink(None)
            parser.robust_parsing = True
            types = set()
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and not {"HEARTBEAT", "ATTITUDE"} <= types:
                data, _addr = sock.recvfrom(65535)
                types |= {m.get_type() for m in parser.parse_buffer(data) or []}
            assert {"HEARTBEAT", "ATTITUDE"} <= types
    finally:
        sock.close()


def test_highres_imu_on_request_reads_minus_g_on_the_stand(sitl_process):
    with sitl_process(initial="hover") as (port, _):
        conn = _connect(port)
        _wait(conn, "HEARTBEAT")
        ack = _command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HIGHRES_IMU, 20000)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        imu = _wait(conn, "HIGHRES_IMU")
        # held level with rotors at hover speed: the accelerometer reads -g along body z (FRD)
        assert (imu.xacc, imu.yacc) == pytest.approx((0.0, 0.0), abs=1e-9)
        assert imu.zacc == pytest.approx(-9.80665, rel=1e-6)
        assert imu.pressure_alt == pytest.approx(10.0)
