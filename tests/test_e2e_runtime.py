"""End to end over UDP loopback: `vtol-companion run` as a subprocess against the real `vtol-sitl` subprocess.

Logs are read back with the ``mcap`` package's own reader (and the project's streaming reader for the
SIGKILL case), so these tests check what a user would find in the file.
"""

from __future__ import annotations

import itertools
import json
import os
import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(120)]

RATE = 250.0
HIL_ACTUATOR_CONTROLS = 93
ENTRY = "import sys; from vtol_companion.cli import main; sys.exit(main())"


def companion(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", ENTRY, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )


def wait_for_line(proc: subprocess.Popen, words: str, timeout_s: float = 40.0) -> list[str]:
    """Read the companion's stderr until a line contains ``words``; return the lines read."""
    lines: list[str] = []
    buf = b""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stderr], [], [], 0.2)
        if r:
            chunk = os.read(proc.stderr.fileno(), 65536)
            if not chunk:
                break
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                lines.append(line.decode(errors="replace"))
                if words in lines[-1]:
                    return lines
        elif proc.poll() is not None:
            break
    raise AssertionError(f"no line with {words!r} from the companion (rc {proc.poll()}): {lines[-10:]}")


def finish(proc: subprocess.Popen, timeout_s: float = 60.0) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"companion did not exit: {err.decode()[-2000:]}") from None
    return proc.returncode, out.decode(), err.decode()


def reap(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.communicate()


def read_log(path: Path) -> dict[str, list[tuple[int, int, bytes]]]:
    """topic -> [(log_time, publish_time, data)] with the mcap package's seeking reader."""
    out: dict[str, list[tuple[int, int, bytes]]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # finished and indexed
        for _schema, channel, msg in reader.iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((msg.log_time, msg.publish_time, msg.data))
    return out


def payloads(log, topic):
    return [json.loads(d) for _, _, d in log.get(topic, [])]


def msgid(frame: bytes) -> int:
    assert frame[0] == 0xFD  # MAVLink 2
    return frame[7] | frame[8] << 8 | frame[9] << 16


def test_rate_step_over_udp_loopback(sitl_process, tmp_path):
    path = tmp_path / "flight.mcap"
    with sitl_process(initial="hover", altitude=10) as (port, _sitl):
        proc = companion(
            [
                "run",
                "--connect",
                f"udpout:127.0.0.1:{port}",
                "--reference",
                "roll_rate=0.5@1.0,roll_rate=0@1.5",
                "--duration",
                "2.5",
                "--rate",
                str(RATE),
                "--record",
                str(path),
            ]
        )
        try:
            rc, out, err = finish(proc)
        finally:
            reap(proc)
    assert rc == 0, err[-3000:]
    assert "stopped by duration" in out
    log = read_log(path)
    loops = payloads(log, "/ctrl/loop")
    t_first, t_last = log["/ctrl/loop"][0][0], log["/ctrl/loop"][-1][0]
    window_s = (t_last - t_first) / 1e9
    assert window_s > 2.3

    # ATTITUDE arrived at >= 95 % of the requested (= loop) rate over the control window. On this shared
    # 2-core machine whole-VM stalls of tens of ms happen (a bare sleep loop misses too); the SITL then
    # resynchronises its streams and our loop skips ticks alike. So the bound is 95 % of the rate the loop
    # itself achieved (= the requested rate on a quiet machine), and on top of it: no frame lost between
    # the SITL and the companion (MAVLink sequence numbers) and the requested interval honoured (4 ms).
    att = [json.loads(d)["message"] for lt, _, d in log["/mavlink/1/1/ATTITUDE"] if t_first <= lt <= t_last]
    att_rate = len(att) / window_s
    loop_rate = len(loops) / window_s
    assert att_rate >= 0.95 * min(RATE, loop_rate), f"ATTITUDE {att_rate:.1f} Hz, loop {loop_rate:.1f} Hz"
    assert np.median(np.diff([a["time_boot_ms"] for a in att])) == 1000 / RATE
    vehicle_seq = []
    for _, _, d in log["/mavlink/rx"]:
        if d[5:7] == bytes([1, 1]):  # sysid 1, compid 1
            vehicle_seq.append(d[4])
    lost = sum((b - a) % 256 - 1 for a, b in itertools.pairwise(vehicle_seq))
    assert lost == 0, f"{lost} frames from the SITL never reached the companion"

    # exactly one motor command per tick: one HIL_ACTUATOR_CONTROLS per /ctrl/loop, stamped with its tick
    hil = [d for _, _, d in log["/mavlink/tx"] if msgid(d) == HIL_ACTUATOR_CONTROLS]
    stamps = [struct.unpack_from("<Q", d, 10)[0] for d in hil]  # time_usec, first payload field
    assert sorted(stamps) == sorted(lp["tick_ns"] // 1000 for lp in loops)
    assert len(set(stamps)) == len(stamps) == len(loops)

    # the roll rate settles on the reference and returns to zero
    states = payloads(log, "/ctrl/state")
    t = np.array([s["t_s"] for s in states])
    p = np.array([s["p_radps"] for s in states])
    hold = (t >= 1.3) & (t < 1.5)
    after = (t >= 2.2) & (t < 2.5)
    assert hold.sum() > 20 and after.sum() > 20
    assert np.abs(p[hold] - 0.5).max() < 0.05, p[hold]
    assert np.abs(p[after]).max() < 0.05, p[after]
    modes = payloads(log, "/ctrl/mode")
    assert modes[0]["mode"] in ("mpc", "lqr")
    assert not [m for m in modes if m["mode"] in ("failsafe", "idle")]


def test_stale_telemetry_failsafe_and_resume(sitl_process, tmp_path):
    path = tmp_path / "stale.mcap"
    with sitl_process(initial="hover", altitude=10) as (port, sitl):
        proc = companion(
            [
                "run",
                "--connect",
                f"udpout:127.0.0.1:{port}",
                "--controller",
                "lqr",
                "--duration",
                "3.5",
                "--record",
                str(path),
            ]
        )
        try:
            wait_for_line(proc, "control started")
            time.sleep(1.0)
            stop_unix = time.time_ns()
            os.kill(sitl.pid, signal.SIGSTOP)
            try:
                time.sleep(0.5)
            finally:
                os.kill(sitl.pid, signal.SIGCONT)
            rc, _out, err = finish(proc)
        finally:
            reap(proc)
    assert rc == 0, err[-3000:]
    log = read_log(path)
    modes = [(pt, m) for (_lt, pt, _d), m in zip(log["/ctrl/mode"], payloads(log, "/ctrl/mode"), strict=True)]
    fs = [(pt, m) for pt, m in modes if m["mode"] == "failsafe" and pt >= stop_unix]
    assert fs, modes
    fs_time, fs_mode = fs[0]
    assert fs_mode["reason"].startswith("telemetry_stale: no ATTITUDE for")
    last_att = max(lt for lt, _, _ in log["/mavlink/1/1/ATTITUDE"] if lt <= fs_time)
    # within one timeout (100 ms) of the last ATTITUDE, to the tick (4 ms) and its wake-up slack
    assert 100e6 < fs_time - last_att <= 100e6 + 2 * 4e6 + 1e6, (fs_time - last_att) / 1e6
    assert fs_time - stop_unix < 0.5e9
    resumed = [m for pt, m in modes if pt > fs_time and m["reason"] == "telemetry_resumed"]
    assert resumed and resumed[0]["mode"] == "lqr"
    assert not [m for pt, m in modes if m["mode"] == "idle"]  # 0.5 s < hold_s: never idled
    states = payloads(log, "/ctrl/state")
    assert states[-1]["valid"] and states[-1]["attitude_age_ns"] < 20e6


def test_sigkill_leaves_a_log_readable_to_about_the_last_second(sitl_process, tmp_path):
    from vtol_companion.recorder import open_log

    path = tmp_path / "killed.mcap"
    with sitl_process(initial="hover", altitude=10) as (port, _sitl):
        proc = companion(["run", "--connect", f"udpout:127.0.0.1:{port}", "--duration", "30", "--record", str(path)])
        try:
            wait_for_line(proc, "control started")
            time.sleep(2.5)
            kill_unix = time.time_ns()
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
        finally:
            reap(proc)
    part = Path(str(path) + ".part")
    assert part.exists() and not path.exists()
    log = open_log(part)
    assert log.truncated
    times = [lt for _topic, lt, _pt, _p in log.messages(["/ctrl/loop"])]
    assert len(times) > 200
    assert kill_unix - times[-1] < 1.6e9, f"last tick {(kill_unix - times[-1]) / 1e9:.2f} s before the kill"


def test_sigterm_finishes_an_indexed_log(sitl_process, tmp_path):
    path = tmp_path / "term.mcap"
    with sitl_process(initial="hover", altitude=10) as (port, _sitl):
        proc = companion(["run", "--connect", f"udpout:127.0.0.1:{port}", "--duration", "30", "--record", str(path)])
        try:
            wait_for_line(proc, "control started")
            time.sleep(1.0)
            proc.send_signal(signal.SIGTERM)
            rc, out, err = finish(proc, timeout_s=30)
        finally:
            reap(proc)
    assert rc == 0, err[-3000:]
    assert "stopped by signal SIGTERM" in out
    assert path.exists() and not Path(str(path) + ".part").exists()
    log = read_log(path)  # asserts the summary (index) is there
    assert len(log["/ctrl/loop"]) > 100
    cmds = payloads(log, "/link/command")
    assert any("ARM_DISARM" in c["text"] for c in cmds[1:])  # the disarm attempt and its answer are logged
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert "config_toml" in meta["vtol_companion.run"]


# ---- one clear line, exit code 2 ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--connect", "htp://nowhere"], "unknown connection string"),
        (["--connect", "udpout:127.0.0.1"], "expected udpout:HOST:PORT"),
        (["--connect", "/dev/ttyDOESNOTEXIST,921600"], "serial device /dev/ttyDOESNOTEXIST does not exist"),
        (["--connect", "udpout:127.0.0.1:9", "--reference", "roll_rat=1@1"], "unknown name 'roll_rat'"),
    ],
)
def test_bad_input_one_line_exit_2(capsys, args, words):
    from vtol_companion.cli import main

    assert main(["run", "--no-record", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vtol-companion run: error:") and words in err[0], err


def test_bad_config_field_one_line_exit_2(capsys, tmp_path):
    from vtol_companion.cli import main

    cfg = tmp_path / "bad.toml"
    cfg.write_text("[loop]\nrate_hz = 250\nratehz = 500\n")
    assert main(["run", "--connect", "udpout:127.0.0.1:9", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "loop.ratehz: is not a known field" in err[0], err
