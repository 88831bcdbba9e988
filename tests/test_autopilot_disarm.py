"""The autopilot disarms while the companion flies (a pilot's kill switch, its own failsafe): control stops at
the HEARTBEAT that shows it, and no command of ours goes out after it, so the pilot's later re-arm never meets
our motor commands. vtol-companion against vtol-sitl over UDP; the pilot is a second ground station."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from test_hardening_harness import controller, sitl, wait_for_line

from sitl_plant.probe import ProbeClient
from sitl_plant.wire import mavlink
from vtol_companion.mavlink.codec import decode_frame
from vtol_companion.recorder.reader import LogReader
from vtol_companion.runtime.outcome import EXIT_AUTOPILOT_DISARMED
from vtol_companion.telemetry import MAV_MODE_FLAG_SAFETY_ARMED

pytestmark = [pytest.mark.realtime, pytest.mark.e2e]

FORCE_DISARM = 21196.0  # param2: disarm in the air (the SITL, like PX4, refuses a plain one there)


@pytest.mark.timeout(90)
def test_a_pilot_disarming_in_the_air_ends_control_at_once_and_nothing_is_sent_after(tmp_path: Path):
    log = tmp_path / "kill.mcap"
    with sitl(initial="hover", altitude=2.0) as plant:
        pilot = ProbeClient("127.0.0.1", plant.port)
        try:
            with controller(f"udpout:127.0.0.1:{plant.port}", log, "--duration", "30", handback=True) as c:
                assert wait_for_line(c.stderr_path, "control started", 60), c.stderr_path.read_text()
                time.sleep(1.0)
                pilot.heartbeat()
                pilot.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_DISARM)
                t_kill = time.monotonic()
                rc = c.wait(30)
                wall_s = time.monotonic() - t_kill
        finally:
            pilot.close()
    assert rc == EXIT_AUTOPILOT_DISARMED, c.stderr
    assert "the autopilot disarmed the vehicle (HEARTBEAT): control stopped" in c.stderr, c.stderr
    assert "hand-back" not in c.stderr.replace("hand-back watchdog", ""), c.stderr  # nothing to hand back
    assert wall_s < 5.0, wall_s  # the next HEARTBEAT (1 Hz) ends it, not the 30 s duration

    reader = LogReader(log)
    beats = [(t, p["message"]["base_mode"]) for _tp, t, _p, p in reader.messages(["/mavlink/1/1/HEARTBEAT"])]
    armed_seen = [i for i, (_t, mode) in enumerate(beats) if mode & MAV_MODE_FLAG_SAFETY_ARMED]
    assert armed_seen, beats
    disarm_ns = next(t for t, mode in beats[armed_seen[0] :] if not mode & MAV_MODE_FLAG_SAFETY_ARMED)
    sent = [(t, decode_frame(bytes(b))) for _tp, t, _p, b in reader.messages(["/mavlink/tx"])]
    motor = [t for t, f in sent if f is not None and f.msg_name == "HIL_ACTUATOR_CONTROLS"]
    assert len(motor) > 200 and motor[0] < disarm_ns, "flown before the kill"
    after = [f.msg_name for t, f in sent if t > disarm_ns and f is not None]
    assert "HIL_ACTUATOR_CONTROLS" not in after and "COMMAND_LONG" not in after, after  # no command, no disarm
