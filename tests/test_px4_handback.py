"""The hand-back against PX4's own firmware (SITL with SIH), one PX4 for all four flights: a take-off under
our control, then (1) the end of --duration, (2) a SIGTERM (systemd's stop), (3) a SIGKILL of the controller
and (4) a core that starts raising in flight. Each must end with PX4 in Hold, its mixer's Motor outputs
relayed onto the rotors (ACTUATOR_OUTPUT_STATUS says so), then Land and PX4's disarm, in a finished log with
/handback. The altitude PX4 loses after the hand-back is printed, not asserted: it depends on PX4's own state
(docs/safety.md section 0 has the figures)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vtol_companion.cli import main
from vtol_companion.recorder import open_log

pytestmark = [pytest.mark.realtime, pytest.mark.px4_sitl, pytest.mark.timeout(420)]  # up to MAX_ATTEMPTS PX4 instances

CONFIG = """
[run]
airframe = "px4-sih-quadx"
controller = "lqr"
[link]
output = "px4"
[takeoff]
altitude_m = 2.0
[handback]
hold_s = 5.0
"""
# the other three legs check the same hand-back with a 2 s Hold (the 5 s one, and the altitude PX4 keeps over
# it, are the duration end's)
CONFIG_SHORT_HOLD = CONFIG.replace("hold_s = 5.0", "hold_s = 2.0")

MAX_ATTEMPTS = 3


def _events(path: Path, sysid: int) -> tuple[dict[str, dict], np.ndarray, np.ndarray]:
    log = open_log(path)
    assert not log.truncated
    ev: dict[str, dict] = {}
    t, alt = [], []
    for topic, log_ns, _, p in log.messages(["/handback", f"/mavlink/{sysid}/1/LOCAL_POSITION_NED"]):
        if topic == "/handback":
            ev.setdefault(p["event"], p)
        else:
            t.append(log_ns)
            alt.append(-p["message"]["z"])
    return ev, np.array(t), np.array(alt)


def _check(path: Path, sysid: int, label: str, stderr: str) -> None:
    ev, t, alt = _events(path, sysid)
    assert {"mode_acked", "outputs_follow", "in_control", "end"} <= set(ev), stderr[-3000:]
    end = ev["end"]
    assert end["result"] == "landed and disarmed", end
    i = max(np.searchsorted(t, end["stop_ns"]) - 1, 0)
    hold = (t >= end["stop_ns"]) & (t <= end["stop_ns"] + 5e9)
    print(
        f"\n{label}: mode ACK {end['mode_acked_ms']:.1f} ms, in control {end['in_control_ms']:.1f} ms, "
        f"altitude {alt[i]:.2f} m at the stop, {alt[hold].min():.2f}..{alt[hold].max():.2f} m in the 5 s after"
    )


def test_px4_hands_back_after_the_duration_a_sigterm_a_sigkill_and_a_core_error(px4_sitl, tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text(CONFIG)
    cfg_short = tmp_path / "run-short-hold.toml"
    cfg_short.write_text(CONFIG_SHORT_HOLD)
    # PX4 SITL now and then leaves a run-time PWM_MAIN_FUNCn change unapplied; the take-off gate then keeps the
    # vehicle on the ground (the safety behaviour, not the hand-back under test): fly again on a fresh PX4
    for attempt in range(1, MAX_ATTEMPTS + 1):
        with px4_sitl() as px4:
            setup = ["px4-setup", "--connect", px4.connect_url, "--sitl", "--no-rc", "--airframe", "px4-sih-quadx"]
            assert main([*setup, "--apply", "--record", str(tmp_path / f"setup-{attempt}.toml")]) == 0
            argv = [sys.executable, "-c", "import sys; from vtol_companion.cli import main; sys.exit(main())", "run",
                    "--connect", px4.connect_url, "--config", str(cfg)]  # fmt: skip
            argv_short = [*argv[:-1], str(cfg_short)]
            # (1) the end of the duration
            log1 = tmp_path / f"duration-{attempt}.mcap"
            r = subprocess.run([*argv, "--duration", "3", "--record", str(log1)], capture_output=True, text=True,
                               timeout=200)  # fmt: skip
            if "stopped by outputs_not_following" in r.stdout and attempt < MAX_ATTEMPTS:
                print(f"\nattempt {attempt}: PX4 left an output function unapplied; the take-off gate held it down")
                continue
            assert "hand-back: autopilot in control" in r.stderr, r.stderr[-3000:]
            _check(log1, px4.sysid, "PX4, duration end", r.stderr)
            # (2) SIGTERM, as systemd stops the service: the controller itself hands back before it exits
            log_term = tmp_path / "sigterm.mcap"
            err_term = tmp_path / "sigterm.stderr"
            with open(err_term, "w") as fh:
                proc = subprocess.Popen([*argv_short, "--record", str(log_term)], stderr=fh, text=True)
            try:
                deadline = time.monotonic() + 90
                while "control started" not in err_term.read_text() and time.monotonic() < deadline:
                    time.sleep(0.1)
                assert "control started" in err_term.read_text(), err_term.read_text()[-3000:]
                time.sleep(5.0)  # the take-off to 2 m (flying from ~4.3 s), then flying
                proc.send_signal(signal.SIGTERM)
                proc.wait(timeout=120)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(timeout=10)
            assert "hand-back: autopilot in control" in err_term.read_text(), err_term.read_text()[-3000:]
            _check(log_term, px4.sysid, "PX4, SIGTERM", err_term.read_text())
            # (3) SIGKILL: the watchdog hands back
            log2 = tmp_path / "sigkill.mcap"
            err = tmp_path / "sigkill.stderr"
            with open(err, "w") as fh:
                proc = subprocess.Popen([*argv_short, "--record", str(log2)], stderr=fh, text=True)
            wd_pid = None
            try:
                deadline = time.monotonic() + 90
                while "control started" not in err.read_text() and time.monotonic() < deadline:
                    time.sleep(0.1)
                m = re.search(r"hand-back watchdog: pid (\d+)", err.read_text())
                assert m, err.read_text()
                wd_pid = int(m.group(1))
                time.sleep(5.0)  # the take-off to 2 m (flying from ~4.3 s), then flying
                proc.send_signal(signal.SIGKILL)
                proc.wait(timeout=10)
                deadline = time.monotonic() + 120
                while Path(f"/proc/{wd_pid}").exists() and time.monotonic() < deadline:
                    time.sleep(0.2)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(timeout=10)
                if wd_pid is not None and Path(f"/proc/{wd_pid}").exists():
                    os.kill(wd_pid, signal.SIGKILL)
            assert "watchdog: hand-back ended" in err.read_text(), err.read_text()[-3000:]
            _check(log2.with_suffix(".watchdog.mcap"), px4.sysid, "PX4, SIGKILL (watchdog)", err.read_text())
            # (4) a core error in flight, in process: a controller that starts raising after 6 s of control
            from test_handback import _Raising

            from vtol_companion.airframe import load_airframe
            from vtol_companion.control.factory import build_controllers
            from vtol_companion.runtime.config import load_config, with_overrides
            from vtol_companion.runtime.session import open_session

            log4 = tmp_path / "core_error.mcap"
            run_cfg = with_overrides(load_config(cfg_short), link__connect=px4.connect_url, recorder__path=str(log4))
            run_cfg = run_cfg.on_airframe(load_airframe(run_cfg.run.airframe))  # the tuning the CLI legs fly
            inner = build_controllers(load_airframe(run_cfg.run.airframe), run_cfg.loop.rate_hz, run_cfg.controller,
                                      primary="lqr")  # fmt: skip
            after = int(6.0 * run_cfg.loop.rate_hz)
            session = open_session(run_cfg, controller=_Raising(inner, after_ticks=after), on_event=lambda _e: None)
            try:
                result = session.run()
            finally:
                session.close()
            assert result.stopped_by == "core_error", result.stopped_by
            _check(log4, px4.sysid, "PX4, core error", "")
            # every leg's disarm waited for PX4's land detector (EXTENDED_SYS_STATE): no refused plain disarm, each
            # a critical "Disarming denied: not landed" on the pilot's ground station
            denied = [line for line in px4.log_text().splitlines() if "Disarming denied" in line]
            assert not denied, denied
            break
