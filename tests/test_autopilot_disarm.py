"""The autopilot disarms while the companion flies (a pilot's or a ground station's disarm, its own failsafe):
control stops once a second HEARTBEAT (asked for at once) confirms it, and no command of ours goes out after
that, so the pilot's later re-arm never meets our motor commands; where PX4 latches the outputs (px4 profile: an
Actuator-Set output keeps its last value across a disarm) one idle command goes out instead. vtol-companion
against vtol-sitl over UDP; the pilot is a second ground station."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from test_hardening_harness import controller, sitl, wait_for_line

from sitl_plant.probe import ProbeClient
from sitl_plant.wire import mavlink
from vtol_companion.mavlink.codec import decode_frame
from vtol_companion.recorder.reader import LogReader
from vtol_companion.runtime.landing import FORCE_DISARM_MAGIC
from vtol_companion.runtime.outcome import EXIT_AUTOPILOT_DISARMED
from vtol_companion.telemetry import MAV_MODE_FLAG_SAFETY_ARMED

pytestmark = [pytest.mark.realtime, pytest.mark.e2e]

DO_SET_ACTUATOR = 187
REQUEST_MESSAGE = 512


@pytest.mark.timeout(90)
@pytest.mark.parametrize("profile", ["hil", "px4"])
def test_a_pilot_disarming_in_the_air_ends_control_and_nothing_but_idle_is_sent_after(tmp_path: Path, profile):
    log = tmp_path / "kill.mcap"
    args = ("--duration", "30", "--output", profile)
    with sitl(initial="hover", altitude=2.0) as plant:
        pilot = ProbeClient("127.0.0.1", plant.port)
        try:
            with controller(f"udpout:127.0.0.1:{plant.port}", log, *args, handback=True) as c:
                assert wait_for_line(c.stderr_path, "control started", 60), c.stderr_path.read_text()
                time.sleep(1.0)
                pilot.heartbeat()
                # in the air the SITL, like PX4, refuses a plain disarm: the forced one, as a kill from a GCS
                pilot.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_DISARM_MAGIC)
                t_kill = time.monotonic()
                rc = c.wait(30)
                wall_s = time.monotonic() - t_kill
            rearmed = None
            if profile == "px4" and rc == EXIT_AUTOPILOT_DISARMED:
                # the pilot re-arms (on the ground by now): PX4, and the SITL, give the Actuator-Set outputs the
                # last DO_SET_ACTUATOR value again, which must be our idle command, not the flight's
                pilot.arm(True)
                deadline = time.monotonic() + 5.0
                while rearmed is None and time.monotonic() < deadline:
                    m = pilot.wait_for("ACTUATOR_OUTPUT_STATUS", 1.0)
                    if m is not None and min(m.actuator[:4]) >= 1000:  # (900 us: still disarmed)
                        rearmed = list(m.actuator[:4])
        finally:
            pilot.close()
    assert rc == EXIT_AUTOPILOT_DISARMED, c.stderr
    assert "the autopilot disarmed the vehicle (HEARTBEAT, confirmed): control stopped" in c.stderr, c.stderr
    assert "hand-back (" not in c.stderr, c.stderr  # nothing to hand back
    assert wall_s < 5.0, wall_s  # the next HEARTBEAT (1 Hz) and the one asked for end it, not the 30 s duration

    reader = LogReader(log)
    beats = [(t, p["message"]["base_mode"]) for _tp, t, _p, p in reader.messages(["/mavlink/1/1/HEARTBEAT"])]
    first_armed = next(i for i, (_t, mode) in enumerate(beats) if mode & MAV_MODE_FLAG_SAFETY_ARMED)
    disarmed = [t for t, mode in beats[first_armed:] if not mode & MAV_MODE_FLAG_SAFETY_ARMED]
    assert len(disarmed) >= 2, beats  # the first, and the fresh one that confirmed it
    seen_ns, confirmed_ns = disarmed[0], disarmed[1]
    sent = [(t, f) for _tp, t, _p, b in reader.messages(["/mavlink/tx"]) if (f := decode_frame(bytes(b)))]
    motor_name = "HIL_ACTUATOR_CONTROLS" if profile == "hil" else "COMMAND_LONG"

    def motor(f):
        return f.msg_name == motor_name and (profile == "hil" or f.fields["command"] == DO_SET_ACTUATOR)

    assert sum(motor(f) for t, f in sent if t < seen_ns) > 200, "flown before the kill"
    asked = [t for t, f in sent if f.msg_name == "COMMAND_LONG" and f.fields["command"] == REQUEST_MESSAGE]
    assert any(seen_ns <= t <= confirmed_ns for t in asked), "a fresh HEARTBEAT was asked for"
    after = [f for t, f in sent if t > confirmed_ns]
    if profile == "hil":
        assert not [f.msg_name for f in after if f.msg_name in ("HIL_ACTUATOR_CONTROLS", "COMMAND_LONG")], after
    else:  # one DO_SET_ACTUATOR, idle (PX4 would give the latched value again at a re-arm), and nothing else
        commands = [f.fields for f in after if f.msg_name == "COMMAND_LONG"]
        assert len(commands) == 1 and commands[0]["command"] == DO_SET_ACTUATOR, commands
        assert max(commands[0][f"param{i}"] for i in range(1, 5)) <= 0.0, commands[0]
        assert rearmed == [1000.0] * 4, rearmed  # the re-arm met idle (1000 us), not the last flight command
