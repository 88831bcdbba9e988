"""Every way a run ends hands the rotors back to the autopilot: vtol-companion against vtol-sitl over UDP.

The bundled SITL behaves like PX4 here (no command timeout, output functions fixed while armed, its own
autopilot on the Motor outputs n+1..2n); the run ends by its duration, a Ctrl-C, a failsafe whose hold
expired (link cut through tools/lossy_proxy.py longer than the hold) and a control core that keeps raising.
Each must leave a finished log whose ``/handback`` says the autopilot took over, the vehicle held its
altitude within 1 m while in Hold, and landed and disarmed.
"""

from __future__ import annotations

import math
import os
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from test_hardening_harness import controller, lossy_proxy, sitl, wait_for_line

from vtol_companion.recorder import open_log
from vtol_companion.runtime.outcome import EXIT_FAILSAFE

pytestmark = [pytest.mark.realtime, pytest.mark.e2e]

ALTITUDE_M = 2.0  # (the landing at 0.7 m/s is most of a test's time)
HOLD_S = 5.0  # the issue: PX4 holds within 1 m for 5 s; the duration-end test holds that long
SHORT_HOLD_S = 2.0  # the other exit paths: the same Hold, checked for 2 s


def _url(port: int) -> str:
    return f"udpout:127.0.0.1:{port}"


def _config(tmp_path: Path, hold_s: float = SHORT_HOLD_S, **extra: str) -> str:
    path = tmp_path / "handback.toml"
    text = f"[handback]\nhold_s = {hold_s}\n[failsafe]\nhold_s = 0.5\n"
    for table, body in extra.items():
        text += f"[{table}]\n{body}\n"
    path.write_text(text)
    return str(path)


def _handback(log_path: Path) -> tuple[dict[str, dict], np.ndarray, np.ndarray]:
    """The /handback events by name, and (log ns, altitude m) of every LOCAL_POSITION_NED."""
    log = open_log(log_path)
    assert not log.truncated, "the log was finished"
    events: dict[str, dict] = {}
    t_pos, alt = [], []
    for topic, log_ns, _, payload in log.messages(["/handback", "/mavlink/1/1/LOCAL_POSITION_NED"]):
        if topic == "/handback":
            events.setdefault(payload["event"], payload | {"log_ns": log_ns})
        else:
            t_pos.append(log_ns)
            alt.append(-payload["message"]["z"])
    return events, np.array(t_pos), np.array(alt)


def _check(log_path: Path, reason_word: str, hold_s: float = SHORT_HOLD_S) -> dict[str, float]:
    ev, t_pos, alt = _handback(log_path)
    assert {"stop", "mode_acked", "first_relay", "outputs_follow", "in_control", "disarmed", "end"} <= set(ev), ev
    end = ev["end"]
    assert reason_word in end["reason"], end["reason"]
    assert end["result"] == "landed and disarmed", end
    stop_ns = end["stop_ns"]
    in_hold = (t_pos >= stop_ns) & (t_pos <= stop_ns + hold_s * 1e9)
    alt_stop = alt[max(np.searchsorted(t_pos, stop_ns) - 1, 0)]  # the watchdog's log starts after the stop
    assert in_hold.sum() > 10 and np.max(np.abs(alt[in_hold] - alt_stop)) < 1.0, (alt_stop, alt[in_hold])
    assert alt[-1] < 0.05, "landed"
    return {k: end[k] for k in ("mode_acked_ms", "in_control_ms", "heartbeat_mode_ms", "disarmed_ms")}


@pytest.mark.timeout(120)
def test_duration_end_in_the_air_hands_back_holds_then_lands(tmp_path):
    log = tmp_path / "duration.mcap"
    args = ("--duration", "2", "--config", _config(tmp_path, hold_s=HOLD_S))
    with (
        sitl(initial="hover", altitude=ALTITUDE_M) as plant,
        controller(_url(plant.port), log, *args, handback=True) as c,
    ):
        assert c.wait(90) == 0, c.stderr
    t = _check(log, "duration", hold_s=HOLD_S)
    print(f"\nduration: {t}")
    assert "hand-back: autopilot in control" in c.stderr


@pytest.mark.timeout(120)
def test_ctrl_c_hands_back(tmp_path):
    """Ctrl-C in the terminal: SIGINT to the controller's whole process group (its recorder's writer process is
    in it and must finish the log; the watchdog has a session of its own). SIGTERM, systemd's stop, takes the
    same path and is flown against PX4 in tests/test_px4_handback.py."""
    log = tmp_path / "ctrl_c.mcap"
    args = ("--config", _config(tmp_path))
    with (
        sitl(initial="hover", altitude=ALTITUDE_M) as plant,
        controller(_url(plant.port), log, *args, handback=True, own_group=True) as c,
    ):
        assert wait_for_line(c.stderr_path, "control started", 60)
        time.sleep(1.5)
        os.killpg(c.proc.pid, signal.SIGINT)
        assert c.wait(90) == 0, c.stderr
    print(f"\nCtrl-C: {_check(log, 'SIGINT')}")


@pytest.mark.timeout(150)
def test_the_failsafe_ends_in_a_hand_back_never_idle_in_the_air(tmp_path):
    """Link cut longer than the failsafe hold: the hold's level hover stays on the rotors (no idle), the
    hand-back's mode command is retried until the link returns, then the autopilot holds and lands it."""
    log = tmp_path / "failsafe.mcap"
    with (
        sitl(initial="hover", altitude=ALTITUDE_M) as plant,
        lossy_proxy(plant.port, "--seed", "3") as (proxy, port),
        controller(_url(port), log, "--config", _config(tmp_path), handback=True) as c,
    ):
        assert wait_for_line(c.stderr_path, "control started", 60)
        time.sleep(1.0)
        proxy.send_signal(signal.SIGUSR1)  # cut
        assert wait_for_line(c.stderr_path, "hand-back (failsafe", 10)
        time.sleep(0.5)
        proxy.send_signal(signal.SIGUSR1)  # back
        assert c.wait(90) == EXIT_FAILSAFE, c.stderr  # the run says the failsafe flew
    ev, _, alt = _handback(log)
    assert ev["end"]["result"] == "landed and disarmed", ev["end"]
    assert "failsafe" in ev["end"]["reason"]
    cmds = [p for topic, _, _, p in open_log(log).messages(["/ctrl/command"])]
    assert cmds and all(p["mode"] != "idle" for p in cmds), "no idle command went out in the air"
    assert alt.min() > ALTITUDE_M - 1.5 or alt[np.argmin(alt):].max() < 0.05, "no fall before the landing"


@pytest.mark.timeout(150)
def test_sigkill_the_watchdog_hands_back(tmp_path):
    """The controller is SIGKILLed mid-flight: its watchdog process notices (the tick pipe's EOF), hands back
    over the inherited socket and leaves its own finished log beside the flight log (which the writer
    process finishes)."""
    log = tmp_path / "sigkill.mcap"
    args = ("--config", _config(tmp_path))
    wd_pid = None
    try:
        with (
            sitl(initial="hover", altitude=ALTITUDE_M) as plant,
            controller(_url(plant.port), log, *args, handback=True) as c,
        ):
            assert wait_for_line(c.stderr_path, "control started", 60)
            m = re.search(r"hand-back watchdog: pid (\d+)", c.stderr_path.read_text())
            assert m, c.stderr_path.read_text()
            wd_pid = int(m.group(1))
            time.sleep(1.5)
            c.proc.send_signal(signal.SIGKILL)
            c.wait(10)
            deadline = time.monotonic() + 60
            while Path(f"/proc/{wd_pid}").exists() and time.monotonic() < deadline:
                time.sleep(0.2)
            stderr = c.stderr_path.read_text(errors="replace")
            assert not Path(f"/proc/{wd_pid}").exists(), "the watchdog finished its hand-back and exited"
    finally:
        if wd_pid is not None and Path(f"/proc/{wd_pid}").exists():
            os.kill(wd_pid, signal.SIGKILL)
    assert not open_log(log).truncated  # the writer process finished the flight log
    assert log.with_suffix(".watchdog.mcap").exists(), stderr[-3000:]
    t = _check(log.with_suffix(".watchdog.mcap"), "controller died")
    print(f"\nSIGKILL (watchdog): {t}")


class _Raising:
    """A controller that works, then raises every tick (a bug in the control path)."""

    def __init__(self, inner, after_ticks: int) -> None:
        self.inner, self.after, self.n = inner, after_ticks, 0

    def update(self, state, ref):
        self.n += 1
        if self.n > self.after:
            raise RuntimeError("injected core error")
        return self.inner.update(state, ref)


@pytest.mark.timeout(150)
def test_a_core_that_keeps_raising_hands_back(tmp_path):
    from vtol_companion.airframe import load_airframe
    from vtol_companion.control.factory import build_controllers
    from vtol_companion.runtime.config import load_config, with_overrides
    from vtol_companion.runtime.session import open_session

    log = tmp_path / "core_error.mcap"
    with sitl(initial="hover", altitude=ALTITUDE_M) as plant:
        cfg = with_overrides(
            load_config(_config(tmp_path)),
            link__connect=f"udpout:127.0.0.1:{plant.port}",
            recorder__path=str(log),
            run__controller="lqr",
        )
        inner = build_controllers(load_airframe(cfg.run.airframe), cfg.loop.rate_hz, cfg.controller, primary="lqr")
        events: list[str] = []
        session = open_session(cfg, controller=_Raising(inner, after_ticks=250), on_event=events.append)
        try:
            result = session.run()
        finally:
            session.close()
    assert result.stopped_by == "core_error"
    t = _check(log, "core_error")
    print(f"\ncore error: {t}")
    assert not math.isnan(t["in_control_ms"])


@pytest.mark.timeout(150)
def test_an_attitude_beyond_the_envelope_hands_back(tmp_path):
    """A roll torque the rotors cannot hold (the SITL's disturbance: 1.5 N m for 0.5 s, in hover at 10 m) takes the
    vehicle past failsafe.attitude_limit_deg (60 deg, PX4's failure detector threshold): the controller has lost
    it, so the run ends in the hand-back (exit 6, the reason in /handback), and the autopilot takes over."""
    log = tmp_path / "attitude.mcap"
    cfg = tmp_path / "attitude.toml"
    cfg.write_text(f"[handback]\nhold_s = {SHORT_HOLD_S}\nrelay_s = 4.0\n")  # the test ends once it is in control
    with (
        sitl(initial="hover", altitude=10.0, disturbance="torque_roll=1.5@6.0~0.5") as plant,
        controller(_url(plant.port), log, "--config", str(cfg), "--duration", "30", handback=True) as c,
    ):
        assert c.wait(120) == EXIT_FAILSAFE, c.stderr
    assert "failsafe: attitude beyond 60 deg for 0.1 s" in c.stderr, c.stderr
    ev, _, _ = _handback(log)
    assert "attitude beyond 60 deg" in ev["end"]["reason"], ev["end"]
    assert {"stop", "mode_acked", "in_control"} <= set(ev), ev
    # the controller flew until the measured roll had been beyond 60 deg for 0.1 s, not longer
    log_r = open_log(log)
    rolls = [(ns, p["roll_rad"]) for _, ns, _, p in log_r.messages(["/ctrl/state"]) if p.get("valid")]
    over = [ns for ns, r in rolls if abs(r) > math.radians(60.0)]
    assert over, "the roll went beyond 60 deg"
    assert ev["stop"]["log_ns"] - over[0] < 0.2e9, (ev["stop"]["log_ns"] - over[0]) / 1e9
