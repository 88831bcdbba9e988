"""Take-off from the ground and landing under the companion's control, end to end over UDP against the bundled
SITL (real time): spool-up, climb to the take-off altitude, the reference with its times from the end of the
climb, descent, touchdown, idle, disarm on the ground; the log records every phase."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import start_sitl

from vtol_companion.recorder import METADATA_NAME
from vtol_companion.recorder.reader import LogReader
from vtol_companion.runtime.config import loads_config, with_overrides
from vtol_companion.runtime.session import open_session
from vtol_companion.topics import TOPIC_COMMAND, TOPIC_LINK_COMMAND, TOPIC_REFERENCE, TOPIC_STATE

pytestmark = [pytest.mark.realtime, pytest.mark.e2e, pytest.mark.timeout(120)]

CONFIG = """
[run]
airframe = "px4-sih-quadx"
reference = "roll_rate=0.5@0.3,roll_rate=0@0.8"
duration_s = 1.2
[takeoff]
altitude_m = 1.5
land = true
spool_up_s = 0.5
climb_rate_mps = 1.5
settle_s = 0.5
descent_rate_mps = 1.0
"""


def _fly(config: str, port: int, log, events: list[str], **overrides):
    """One run of ``config`` against the SITL on ``port`` in this process (the session always closed)."""
    cfg = with_overrides(loads_config(config), link__connect=f"udpout:127.0.0.1:{port}", recorder__path=str(log),
                         **overrides)  # fmt: skip
    session = open_session(cfg, on_event=events.append)
    try:
        return session, session.run()
    finally:
        session.close()


def test_takeoff_reference_landing_and_disarm_on_the_ground(tmp_path):
    log = tmp_path / "tl.mcap"
    events: list[str] = []
    with start_sitl(airframe="px4-sih-quadx", initial="ground") as (port, _proc):
        session, result = _fly(CONFIG, port, log, events)
    assert result.stopped_by == "landed", events
    assert "landed and disarmed" in events

    rows = {TOPIC_REFERENCE: [], TOPIC_STATE: [], TOPIC_COMMAND: []}
    disarms, t_landed = [], None
    for topic, log_ns, _pt, payload in LogReader(log).messages([*rows, TOPIC_LINK_COMMAND]):
        if topic == TOPIC_LINK_COMMAND:
            if payload["command"] == 400:  # MAV_CMD_COMPONENT_ARM_DISARM
                disarms.append((log_ns, payload["result"]))
            continue
        rows[topic].append(payload)
        if topic == TOPIC_REFERENCE and payload["phase"] == "landed" and t_landed is None:
            t_landed = log_ns
    phases = [r["phase"] for r in rows[TOPIC_REFERENCE]]
    order = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert order == ["spool_up", "climb", "fly", "descend", "landed"]
    alt = np.array([np.nan if s["altitude_m"] is None else s["altitude_m"] for s in rows[TOPIC_STATE]])
    fly = np.array([p == "fly" for p in phases])
    assert abs(np.nanmedian(alt[fly]) - 1.5) < 0.3  # held at the take-off altitude during the reference
    assert np.nanmax(alt) < 2.2 and alt[-1] < 0.2  # no overshoot to speak of; on the ground at the end
    # the reference's times count from the end of the climb: the roll-rate step comes 0.3 s into 'fly'
    t_fly = next(r["t_s"] for r in rows[TOPIC_REFERENCE] if r["phase"] == "fly")
    t_step = next(r["t_s"] for r in rows[TOPIC_REFERENCE] if r["roll_rate_radps"] == 0.5)
    assert t_step - t_fly == pytest.approx(0.3, abs=0.005)
    landed = [c for c, r in zip(rows[TOPIC_COMMAND], rows[TOPIC_REFERENCE], strict=True) if r["phase"] == "landed"]
    assert landed and all(max(c["motor_cmd_norm"]) == 0.0 for c in landed)  # idle on the ground
    assert t_landed is not None and [r for t, r in disarms if t >= t_landed][:1] == [0]  # disarm ACCEPTED
    # the vehicle flew its airframe file's own [controller] tuning, and the log says so (every field)
    flown = loads_config(LogReader(log).metadata[METADATA_NAME]["config_toml"]).controller
    assert flown.q_rotor_slew == session.cfg.controller.q_rotor_slew == 1000.0
    assert flown.gyro_noise_std_radps == 0.3
    from vtol_companion.logtools.replay import replay_log
    from vtol_companion.recorder.reader import open_log

    # and a replay flies the same commands again, the descent included (the loop began it: replay does too)
    assert replay_log(open_log(log))["max_abs_diff"] == 0.0


def test_a_landing_on_an_altitude_estimate_that_drifts_high_still_ends_on_the_ground(tmp_path):
    # PX4 SITL's EKF2 read 0.8-1.3 m with the vehicle on the ground; the SITL's --altitude-drift reproduces such an
    # estimate (0.15 m/s high). Touchdown cannot come from the estimated height then, but from PX4's own rule:
    # held up by the ground with a low collective. The SITL accepts the disarm only on the ground (its truth).
    log = tmp_path / "drift.mcap"
    events: list[str] = []
    # 3 s of the reference: the low collective counts after 2 s of level flight (the hover it is judged against)
    config = CONFIG.replace("duration_s = 1.2", "duration_s = 3.0")
    with start_sitl(airframe="px4-sih-quadx", initial="ground", altitude_drift=0.15) as (port, _proc):
        _session, result = _fly(config, port, log, events)
    assert result.stopped_by == "landed", events
    assert "landed and disarmed" in events  # accepted: the SITL refuses a disarm in the air
    t_descend = t_landed = alt_ground = alt_landed = None
    for _topic, log_ns, _pt, p in LogReader(log).messages([TOPIC_REFERENCE, TOPIC_STATE]):
        if "phase" in p:
            phase = p["phase"]
            if phase == "descend" and t_descend is None:
                t_descend = log_ns
            elif phase == "landed" and t_landed is None:
                t_landed = log_ns
        elif p.get("altitude_m") is not None:
            alt_ground = p["altitude_m"] if alt_ground is None else alt_ground
            if t_landed is not None and alt_landed is None:
                alt_landed = p["altitude_m"]
    assert t_descend is not None and t_landed is not None and alt_landed is not None
    # the estimate still read well above the take-off's ground when the run called it landed
    print(f"\nestimate {alt_landed - alt_ground:.2f} m above the take-off ground at touchdown, "
          f"{(t_landed - t_descend) / 1e9:.1f} s after the descent began")
    assert alt_landed - alt_ground > 0.5
    assert (t_landed - t_descend) / 1e9 < 6.0  # 1.5 m at 1 m/s, then the touchdown: not a landing timeout


def _set_output_function(port: int, output: int, function: int) -> None:
    """PARAM_SET PWM_MAIN_FUNC<output> on the SITL (as a ground station would), waiting for its PARAM_VALUE."""
    import os
    import struct

    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
        name = f"PWM_MAIN_FUNC{output}"
        value = struct.unpack("<f", struct.pack("<i", function))[0]  # INT32 byte-encoded in the float field
        for _ in range(20):
            conn.mav.param_set_send(1, 1, name.encode(), value, 6)  # MAV_PARAM_TYPE_INT32
            msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if msg is not None and msg.param_id == name:
                assert struct.unpack("<i", struct.pack("<f", msg.param_value))[0] == function
                return
        raise AssertionError(f"no PARAM_VALUE for {name}")
    finally:
        conn.close()


def test_a_rotor_output_the_commands_do_not_reach_keeps_the_vehicle_on_the_ground_and_disarms(tmp_path):
    # PX4 SITL now and then leaves a PWM_MAIN_FUNCn change unapplied: that output keeps PX4's own Motor function
    # and the companion's commands never reach that rotor. Output 1 left as Motor 1 here: ACTUATOR_OUTPUT_STATUS
    # shows it, the take-off gate keeps the vehicle on the ground, and the run disarms there (nothing to hand back:
    # it never flew). The autopilot's idle output equals the spool-up's first commands, so a match then is no proof
    log = tmp_path / "blocked.mcap"
    events: list[str] = []
    config = CONFIG.replace('airframe = "px4-sih-quadx"', 'airframe = "px4-sih-quadx"\ncontroller = "lqr"')
    with start_sitl(airframe="px4-sih-quadx", initial="ground") as (port, _proc):
        _set_output_function(port, 1, 101)
        t0 = time.monotonic()
        _session, result = _fly(config, port, log, events, link__output="px4")
        wall_s = time.monotonic() - t0
    assert result.stopped_by == "outputs_not_following", events[-12:]
    assert "disarmed" in events and not any("hand-back" in e for e in events if "watchdog" not in e), events
    phases = {p["phase"] for _t, _l, _p, p in LogReader(log).messages([TOPIC_REFERENCE])}
    assert phases <= {"spool_up", "climb"}, phases
    alt = [s["altitude_m"] for _t, _l, _p, s in LogReader(log).messages([TOPIC_STATE]) if s["altitude_m"] is not None]
    assert max(alt) - alt[0] < 0.1  # never left the ground
    assert wall_s < 30.0, wall_s  # no relay of a hand-back that cannot take over (60 s)
    # the last motor command on the wire is idle (the climb's first command, full thrust, is not sent: PX4 would
    # hold it on the outputs that follow until the disarm, or for ever with link.arm = false)
    from vtol_companion.mavlink.codec import decode_frame

    sent = [decode_frame(bytes(b)) for _t, _l, _p, b in LogReader(log).messages(["/mavlink/tx"])]
    actuators = [f for f in sent if f is not None and f.msg_name == "COMMAND_LONG" and f.fields["command"] == 187]
    last = actuators[-1].fields
    assert max(last["param1"], last["param2"], last["param3"], last["param4"]) <= 0.0, last


def test_a_rotor_output_the_commands_do_not_reach_in_the_air_hands_back_and_the_autopilot_lands(tmp_path):
    # the same output left on Motor 1, the vehicle already flying (held at 5 m when the run starts, no take-off):
    # ACTUATOR_OUTPUT_STATUS shows rotor 1 not following, so the autopilot's own mixer must fly all four. The
    # hand-back relays its Motor outputs; the rotor outputs never equal the relay (output 1 is PX4's own value,
    # without the airframe's output mapping), so Land comes unconfirmed after the hold, and the autopilot lands
    from vtol_companion.recorder import open_log

    log = tmp_path / "lost.mcap"
    events: list[str] = []
    config = """
[run]
airframe = "px4-sih-quadx"
controller = "lqr"
duration_s = 20
[link]
output = "px4"
[handback]
hold_s = 1.0
"""
    with start_sitl(airframe="px4-sih-quadx", initial="hover", altitude=5.0) as (port, _proc):
        _set_output_function(port, 1, 101)
        _session, result = _fly(config, port, log, events)
    assert result.stopped_by == "outputs_not_following", events[-12:]
    assert result.stats.ticks < 2.5 * 250  # found within the follow timeout (1 s) of the first commands, not at 20 s
    handback = {p["event"]: p for _t, _l, _p, p in open_log(log).messages(["/handback"])}
    assert {"mode_acked", "land_unconfirmed", "land_commanded", "disarmed", "end"} <= set(handback), set(handback)
    assert handback["end"]["result"].startswith("landed and disarmed"), handback["end"]
