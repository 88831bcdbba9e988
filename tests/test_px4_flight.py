"""The companion flies PX4's own firmware (SITL with SIH) through the px4 profile: px4-setup, take-off from the
ground, the three Table-1 rate steps, landing and disarm on the ground; the log says the outputs followed,
ATTITUDE came at the requested rate, and every exchange is in the MCAP."""

from __future__ import annotations

import pytest

from vtol_companion.cli import main
from vtol_companion.mavlink.codec import decode_frame
from vtol_companion.recorder import LogReader
from vtol_companion.runtime.config import loads_config, with_overrides
from vtol_companion.runtime.demo import DEMO_REFERENCE
from vtol_companion.runtime.session import open_session
from vtol_companion.topics import TOPIC_COMMAND, TOPIC_LINK_STATUS, TOPIC_REFERENCE, TOPIC_STATE

pytestmark = [pytest.mark.realtime, pytest.mark.px4_sitl, pytest.mark.timeout(330)]  # up to MAX_ATTEMPTS PX4 flights

RATE_HZ = 125.0
# Half SIH's 250 Hz loop: PX4 updates the attitude at 250 Hz, so 125 Hz is every other sample (a rate that
# is not 250/n aliases: 200 Hz asked gives ~125 Hz), and the companion's loop keeps its deadlines on a loaded
# 2-core machine, where at 250 Hz it missed up to half of them and PX4's failure detector ended a flight.
# At 250 Hz PX4 SITL delivers 190-234 of the 250 asked depending on the load (tools/px4_compare.py, docs).
ATTITUDE_MIN_FRACTION = 0.85
# The LQR: this test checks the path (setup, mapping, take-off, landing, log), not the tuning; the MPC on PX4
# SITL, on a loaded machine, hits its solver time limit and falls back often enough to flip the vehicle now
# and then (tools/px4_compare.py measures both).
CONFIG = f"""
[run]
airframe = "px4-sih-quadx"
controller = "lqr"
reference = "{DEMO_REFERENCE}"
duration_s = 6.5
[link]
output = "px4"
[loop]
rate_hz = {RATE_HZ}
[takeoff]
altitude_m = 1.5
land = true
"""

MAX_ATTEMPTS = 3


def test_px4_takeoff_table1_steps_landing_and_disarm(px4_sitl, tmp_path):
    # PX4 SITL now and then leaves one run-time PWM_MAIN_FUNCn change unapplied (its own mixer keeps that output;
    # cause not found in PX4). The take-off gate then refuses to leave the ground (stopped_by
    # "outputs_not_following"): that refusal is the safety behaviour, not the flight under test, so such an attempt
    # is flown again on a fresh PX4 (at most MAX_ATTEMPTS; every other outcome is judged as it is).
    for attempt in range(1, MAX_ATTEMPTS + 1):
        log = tmp_path / f"px4-{attempt}.mcap"
        events: list[str] = []
        with px4_sitl() as px4:
            setup = ["px4-setup", "--connect", px4.connect_url, "--sitl", "--no-rc", "--airframe", "px4-sih-quadx"]
            assert main([*setup, "--apply", "--record", str(tmp_path / f"setup-{attempt}.toml")]) == 0
            px4.stream("HIL_STATE_QUATERNION", RATE_HZ)  # SIH's true state, for the log (docs/deploy.md)
            cfg = with_overrides(loads_config(CONFIG), link__connect=px4.connect_url, recorder__path=str(log))
            session = open_session(cfg, on_event=events.append)
            try:
                result = session.run()
            finally:
                session.close()
            px4_log = px4.log_text()
        if result.stopped_by != "outputs_not_following":
            break
        print(f"\nattempt {attempt}: PX4 left an output function unapplied; the take-off gate kept it on the ground")
    # e.g. PX4's failure detector (tilt beyond FD_FAIL_R/P) disarming in flight; not its preflight warnings once
    # disarmed (SIH's ground holds the vehicle up but not level: one that touched down rolling may tip over)
    failsafe = [line for line in px4_log.splitlines() if "failsafe" in line.lower()]
    assert not failsafe, failsafe
    assert result.stopped_by == "landed", events[-10:]
    assert "landed and disarmed" in events and "Disarmed by external command" in px4_log
    # the disarm waited for PX4's land detector (EXTENDED_SYS_STATE on the ground) or was the forced one: no
    # refused plain disarm, each a critical "Disarming denied: not landed" on the pilot's ground station
    assert "Disarming denied" not in px4_log, [line for line in px4_log.splitlines() if "Disarming" in line]

    topics = [TOPIC_REFERENCE, TOPIC_STATE, TOPIC_COMMAND, TOPIC_LINK_STATUS, "/mavlink/rx", "/mavlink/tx"]
    rows: dict[str, list] = {t: [] for t in topics}
    decoded_rx = 0
    reader = LogReader(log)
    for topic, log_ns, _pub, payload in reader.messages():
        if topic in rows:
            rows[topic].append((log_ns, payload))
        elif topic.startswith("/mavlink/") and isinstance(payload, dict):
            decoded_rx += 1
    phases = [p["phase"] for _t, p in rows[TOPIC_REFERENCE]]
    order = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert order == ["spool_up", "climb", "fly", "descend", "landed"]
    fly_t = [t for (t, p) in rows[TOPIC_REFERENCE] if p["phase"] == "fly"]
    t_fly0, t_fly1 = fly_t[0], fly_t[-1]
    # took off ~1.5 m and ended on the ground, by SIH's true altitude (HIL_STATE_QUATERNION, mm): PX4's estimate
    # drifted 0.5 m over one flight here, so "ended down" read on it failed a flight that had landed
    truth = [
        (t, f.fields["alt"] / 1000.0)
        for t, b in rows["/mavlink/rx"]
        if (f := decode_frame(bytes(b))) is not None and f.msg_name == "HIL_STATE_QUATERNION"
    ]
    assert truth, "no HIL_STATE_QUATERNION recorded"
    t_climb0 = next(t for (t, p) in rows[TOPIC_REFERENCE] if p["phase"] == "climb")
    ground = truth[0][1]
    alt_up = max(a for t, a in truth if t_climb0 <= t <= t_fly1)
    # (the altitude hold flies PX4's estimate to 1.5 m: 1.12 m true seen in one flight, as its baro drifts)
    assert alt_up - ground > 0.8 and truth[-1][1] - ground < 0.15, (ground, alt_up, truth[-1][1])

    # the log says the outputs followed the commands (ACTUATOR_OUTPUT_STATUS against the mapped values)
    status_fly = [s for t, s in rows[TOPIC_LINK_STATUS] if t_fly0 <= t <= t_fly1]
    assert status_fly and all(s["outputs_following"] == "yes" for s in status_fly)

    # every exchange is in the MCAP: each frame raw, each received one decoded too, one DO_SET_ACTUATOR a tick
    rx = [decode_frame(bytes(b)) for _t, b in rows["/mavlink/rx"]]
    tx = [decode_frame(bytes(b)) for _t, b in rows["/mavlink/tx"]]
    assert all(f is not None for f in rx + tx) and decoded_rx == len(rx)
    do_set = [f for f in tx if f.msg_name == "COMMAND_LONG" and f.fields["command"] == 187]
    assert len(do_set) == len(rows[TOPIC_COMMAND])
    sent_cmds = {f.fields["command"] for f in tx if f.msg_name == "COMMAND_LONG"}
    assert {400, 511, 187} <= sent_cmds  # arm/disarm, stream requests, actuators
    assert any(f.msg_name == "COMMAND_ACK" and f.fields["command"] == 400 for f in rx)

    # ATTITUDE at the requested rate (see ATTITUDE_MIN_FRACTION) while flying
    rx_times = [t for t, _b in rows["/mavlink/rx"]]
    att = [t for t, f in zip(rx_times, rx, strict=True) if f.msg_name == "ATTITUDE" and t_fly0 <= t <= t_fly1]
    rate = (len(att) - 1) / ((att[-1] - att[0]) / 1e9)
    assert rate >= ATTITUDE_MIN_FRACTION * RATE_HZ, f"ATTITUDE at {rate:.0f} Hz of {RATE_HZ:g}"
    # the simulator's truth was recorded beside it
    assert any(f.msg_name == "HIL_STATE_QUATERNION" for f in rx)
