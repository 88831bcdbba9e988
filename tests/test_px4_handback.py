"""The hand-back against PX4's own firmware (SITL with SIH), one PX4 for both flights: a take-off under our
control, then (1) the end of --duration and (2) a SIGKILL of the controller. Each must end with PX4 in Hold,
its mixer's Motor outputs relayed onto the rotors (ACTUATOR_OUTPUT_STATUS says so), then Land and PX4's
disarm, in a finished log with /handback. The altitude PX4 loses after the hand-back is printed, not asserted:
it depends on PX4's own state (docs/safety.md section 0 has the figures)."""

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

pytestmark = [pytest.mark.px4_sitl, pytest.mark.timeout(300)]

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


def test_px4_hands_back_after_the_duration_and_after_a_sigkill(px4_sitl, tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text(CONFIG)
    with px4_sitl() as px4:
        setup = ["px4-setup", "--connect", px4.connect_url, "--sitl", "--no-rc", "--airframe", "px4-sih-quadx"]
        assert main([*setup, "--apply", "--record", str(tmp_path / "setup.toml")]) == 0
        argv = [sys.executable, "-c", "import sys; from vtol_companion.cli import main; sys.exit(main())", "run",
                "--connect", px4.connect_url, "--config", str(cfg)]  # fmt: skip
        # (1) the end of the duration
        log1 = tmp_path / "duration.mcap"
        r = subprocess.run([*argv, "--duration", "3", "--record", str(log1)], capture_output=True, text=True,
                           timeout=200)  # fmt: skip
        assert "hand-back: autopilot in control" in r.stderr, r.stderr[-3000:]
        _check(log1, px4.sysid, "PX4, duration end", r.stderr)
        # (2) SIGKILL: the watchdog hands back
        log2 = tmp_path / "sigkill.mcap"
        err = tmp_path / "sigkill.stderr"
        with open(err, "w") as fh:
            proc = subprocess.Popen([*argv, "--record", str(log2)], stderr=fh, text=True)
        wd_pid = None
        try:
            deadline = time.monotonic() + 90
            while "control started" not in err.read_text() and time.monotonic() < deadline:
                time.sleep(0.1)
            m = re.search(r"hand-back watchdog: pid (\d+)", err.read_text())
            assert m, err.read_text()
            wd_pid = int(m.group(1))
            time.sleep(6.0)  # the take-off to 2 m, then flying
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
