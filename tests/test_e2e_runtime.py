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
from proc_helpers import gone, run_exit_code_for

from vtol_companion.runtime.outcome import EXIT_FAILSAFE

pytestmark = [pytest.mark.realtime, pytest.mark.e2e, pytest.mark.timeout(120)]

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


def fly_step(sitl_process, tmp_path: Path, lockstep: bool) -> tuple[dict, list[dict]]:
    """Arm, hover, roll-rate step 0.5 rad/s at 1.0 s back to 0 at 1.5 s; returns (log, /ctrl/loop)."""
    path = tmp_path / f"flight-{'lockstep' if lockstep else 'realtime'}.mcap"
    extra: list[str] = []
    sitl_opts: dict = {"initial": "hover", "altitude": 10}
    if lockstep:
        # lockstep: the plant advances one period per command, so the loop must not skip ticks
        cfg = tmp_path / "lockstep.toml"
        cfg.write_text("[loop]\nmax_late_ticks = 1000000\n")
        extra = ["--config", str(cfg)]
        sitl_opts.update(lockstep=True, lockstep_period=1 / RATE)
    with sitl_process(**sitl_opts) as (port, _sitl):
        proc = companion(
            ["run", "--connect", f"udpout:127.0.0.1:{port}", "--reference", "roll_rate=0.5@1.0,roll_rate=0@1.5",
             "--duration", "2.5", "--rate", str(RATE), "--record", str(path), "--no-handback", *extra]
        )  # fmt: skip
        try:
            rc, out, err = finish(proc)
        finally:
            reap(proc)
    assert rc == run_exit_code_for(path), err[-3000:]
    assert "stopped by duration" in out
    # start-up says what it waits for; then one status line a second
    assert "waiting for a HEARTBEAT from an autopilot" in err and "waiting for ATTITUDE from sysid 1" in err, err
    status = [line for line in err.splitlines() if line.startswith("vtol-companion run: mode ")]
    assert status and " | ATTITUDE " in status[-1] and " | outputs following " in status[-1], err
    log = read_log(path)
    return log, payloads(log, "/ctrl/loop")


def assert_one_command_per_tick(log: dict, loops: list[dict]) -> None:
    """Exactly one HIL_ACTUATOR_CONTROLS per /ctrl/loop record, stamped with that tick's instant."""
    hil = [d for _, _, d in log["/mavlink/tx"] if msgid(d) == HIL_ACTUATOR_CONTROLS]
    stamps = [struct.unpack_from("<Q", d, 10)[0] for d in hil]  # time_usec, the first payload field
    assert sorted(stamps) == sorted(lp["tick_ns"] // 1000 for lp in loops)
    assert len(set(stamps)) == len(stamps) == len(loops)


def test_realtime_flight_attitude_rate_and_one_command_per_tick(sitl_process, tmp_path):
    log, loops = fly_step(sitl_process, tmp_path, lockstep=False)
    t_first, t_last = log["/ctrl/loop"][0][0], log["/ctrl/loop"][-1][0]
    window_s = (t_last - t_first) / 1e9
    assert window_s > 2.3
    # ATTITUDE arrived at >= 95 % of the requested (= loop) rate over the control window. On this shared
    # 2-core machine whole-VM stalls of tens of ms happen (a bare sleep loop misses too); the real-time SITL
    # then resynchronises its streams and our loop skips ticks alike. So the bound is 95 % of the rate the
    # loop itself achieved (= the requested rate on a quiet machine), and on top of it: no frame lost between
    # the SITL and the companion (MAVLink sequence numbers) and the requested 4 ms interval honoured.
    att = [json.loads(d)["message"] for lt, _, d in log["/mavlink/1/1/ATTITUDE"] if t_first <= lt <= t_last]
    att_rate = len(att) / window_s
    loop_rate = len(loops) / window_s
    assert att_rate >= 0.95 * min(RATE, loop_rate), f"ATTITUDE {att_rate:.1f} Hz, loop {loop_rate:.1f} Hz"
    assert np.median(np.diff([a["time_boot_ms"] for a in att])) == 1000 / RATE
    vehicle_seq = [d[4] for _, _, d in log["/mavlink/rx"] if d[5:7] == bytes([1, 1])]  # from sysid 1 compid 1
    lost = sum((b - a) % 256 - 1 for a, b in itertools.pairwise(vehicle_seq))
    assert lost == 0, f"{lost} frames from the SITL never reached the companion"
    assert_one_command_per_tick(log, loops)
    assert payloads(log, "/ctrl/mode")[0]["mode"] in ("mpc", "lqr")


def test_lockstep_flight_rate_settles_on_the_reference(sitl_process, tmp_path):
    """The same flight with the SITL in lockstep (plant time = control time, so a stall of this machine
    cannot let the plant fly on a stale command): the roll rate settles on 0.5 rad/s and back on 0."""
    log, loops = fly_step(sitl_process, tmp_path, lockstep=True)
    assert_one_command_per_tick(log, loops)
    att = log["/mavlink/1/1/ATTITUDE"]
    window = [lt for lt, _, _ in att if log["/ctrl/loop"][0][0] <= lt <= log["/ctrl/loop"][-1][0]]
    assert len(window) >= 0.95 * len(loops)  # one ATTITUDE per period of plant time, as requested
    states = payloads(log, "/ctrl/state")
    t = np.array([s["t_s"] for s in states])
    p = np.array([s["p_radps"] for s in states])
    hold = (t >= 1.3) & (t < 1.5)
    after = (t >= 2.2) & (t < 2.5)
    assert hold.sum() > 40 and after.sum() > 60
    assert np.abs(p[hold] - 0.5).max() < 0.05, p[hold]
    assert np.abs(p[after]).max() < 0.05, p[after]


@pytest.mark.parametrize(("profile", "msg_id"), [("px4", 76), ("px4-legacy", 139)])
def test_px4_output_profiles_fly_the_sitl(sitl_process, tmp_path, profile, msg_id):
    """COMMAND_LONG DO_SET_ACTUATOR (#76) and SET_ACTUATOR_CONTROL_TARGET (#139) instead of HIL_ACTUATOR_CONTROLS:
    the same step is flown (lockstep), one motor command per tick, and for px4 the outputs are seen to follow
    (ACTUATOR_OUTPUT_STATUS), since the ACK of DO_SET_ACTUATOR proves nothing."""
    path = tmp_path / f"{profile}.mcap"
    cfg = tmp_path / "lockstep.toml"
    cfg.write_text("[loop]\nmax_late_ticks = 1000000\n")
    with sitl_process(initial="hover", altitude=10, lockstep=True, lockstep_period=1 / RATE) as (port, _sitl):
        proc = companion(
            ["run", "--connect", f"udpout:127.0.0.1:{port}", "--output", profile, "--reference",
             "roll_rate=0.5@0.5,roll_rate=0@1.0", "--duration", "1.6", "--config", str(cfg), "--record", str(path),
             "--no-handback"]
        )  # fmt: skip
        try:
            rc, _out, err = finish(proc)
        finally:
            reap(proc)
    assert rc == run_exit_code_for(path), err[-3000:]
    log = read_log(path)
    loops = payloads(log, "/ctrl/loop")
    motor = [d for _, _, d in log["/mavlink/tx"] if msgid(d) == msg_id]
    if profile == "px4":  # COMMAND_LONG also carries the housekeeping commands: count DO_SET_ACTUATOR only
        motor = [d for d in motor if struct.unpack_from("<H", d, 10 + 28)[0] == 187]
    else:  # SET_ACTUATOR_CONTROL_TARGET carries the tick instant, like HIL_ACTUATOR_CONTROLS
        assert sorted(struct.unpack_from("<Q", d, 10)[0] for d in motor) == [lp["tick_ns"] // 1000 for lp in loops]
    assert len(motor) == len(loops) and not [d for _, _, d in log["/mavlink/tx"] if msgid(d) == 93]
    states = payloads(log, "/ctrl/state")
    t = np.array([s["t_s"] for s in states])
    p = np.array([s["p_radps"] for s in states])
    assert np.abs(p[(t >= 0.8) & (t < 1.0)] - 0.5).max() < 0.05
    if profile == "px4":
        assert payloads(log, "/link/status")[-1]["outputs_following"] == "yes"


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
                "--no-handback",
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
    assert rc == EXIT_FAILSAFE, err[-3000:]  # the failsafe flew: the run says so in its exit code
    assert f"exit {EXIT_FAILSAFE}: the failsafe" in err
    log = read_log(path)
    modes = [(pt, m) for (_lt, pt, _d), m in zip(log["/ctrl/mode"], payloads(log, "/ctrl/mode"), strict=True)]
    fs = [(pt, m) for pt, m in modes if m["mode"] == "failsafe" and pt >= stop_unix]
    assert fs, modes
    fs_time, fs_mode = fs[0]
    assert fs_mode["reason"].startswith("telemetry_stale: no ATTITUDE for")
    last_att = max(lt for lt, _, _ in log["/mavlink/1/1/ATTITUDE"] if lt <= fs_time)
    assert fs_time - last_att > 100e6
    # failsafe within one timeout: it is the first tick whose instant is more than 100 ms after the tick
    # that received the last ATTITUDE (if this loaded machine stalled the loop, no tick ran in between)
    period = 1e9 / RATE
    ticks = [pt for _lt, pt, _d in log["/ctrl/loop"]]
    between = [t for t in ticks if last_att + 100e6 + period < t < fs_time]
    assert not between, f"failsafe {(fs_time - last_att) / 1e6:.1f} ms after the last ATTITUDE"
    assert fs_time - stop_unix < 0.5e9
    resumed = [m for pt, m in modes if pt > fs_time and m["reason"] == "telemetry_resumed"]
    assert resumed and resumed[0]["mode"] == "lqr"
    assert not [m for pt, m in modes if m["mode"] == "idle"]  # 0.5 s < hold_s: never idled
    after = [
        st
        for (_lt, pt, _d), st in zip(log["/ctrl/state"], payloads(log, "/ctrl/state"), strict=True)
        if pt > fs_time + 0.6e9
    ]
    assert after and sum(st["valid"] for st in after) > 0.9 * len(after)  # control resumed on fresh telemetry


def _children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


@pytest.mark.parametrize("group", [False, True], ids=["controller", "process-group"])
def test_sigkill_leaves_a_log_readable_to_about_the_last_second(sitl_process, tmp_path, group):
    """SIGKILL of the controller alone: its recorder's writer process sees EOF, finishes and renames the log
    (complete up to the controller's last ~20 ms batch). SIGKILL of the whole process group (controller and
    writer process): the .part file is readable up to about one flush interval (1 s) before the kill."""
    from vtol_companion.recorder import open_log

    path = tmp_path / "killed.mcap"
    writers: list[int] = []
    with sitl_process(initial="hover", altitude=10) as (port, _sitl):
        proc = companion(["run", "--connect", f"udpout:127.0.0.1:{port}", "--duration", "30", "--record", str(path),
                          "--no-handback"])
        try:
            wait_for_line(proc, "control started")
            time.sleep(2.5)
            writers = _children(proc.pid)  # the recorder's writer process
            assert len(writers) == 1, writers
            kill_unix = time.time_ns()
            proc.send_signal(signal.SIGKILL)
            if group:  # as a SIGKILL to the process group would (this test's group is pytest's own)
                os.kill(writers[0], signal.SIGKILL)
            proc.wait(timeout=10)
            deadline = time.monotonic() + 60
            while not all(gone(w) for w in writers) and time.monotonic() < deadline:
                time.sleep(0.02)
            assert all(gone(w) for w in writers), "the orphaned writer process did not end"
        finally:
            reap(proc)
            for w in writers:
                if not gone(w):
                    os.kill(w, signal.SIGKILL)
    part = Path(str(path) + ".part")
    if group:
        assert part.exists() and not path.exists()
        log = open_log(part)
        assert log.truncated
    else:
        assert path.exists() and not part.exists()
        read_log(path)  # finished and indexed
        log = open_log(path)
        assert not log.truncated
    times = [lt for _topic, lt, _pt, _p in log.messages(["/ctrl/loop"])]
    assert len(times) > 200
    slack_ns = 1.6e9 if group else 0.6e9
    assert kill_unix - times[-1] < slack_ns, f"last tick {(kill_unix - times[-1]) / 1e9:.2f} s before the kill"


def test_sigterm_finishes_an_indexed_log(sitl_process, tmp_path):
    path = tmp_path / "term.mcap"
    with sitl_process(initial="hover", altitude=10) as (port, _sitl):
        proc = companion(["run", "--connect", f"udpout:127.0.0.1:{port}", "--duration", "30", "--record", str(path),
                          "--no-handback"])
        try:
            wait_for_line(proc, "control started")
            time.sleep(1.0)
            proc.send_signal(signal.SIGTERM)
            rc, out, err = finish(proc, timeout_s=30)
        finally:
            reap(proc)
    assert rc == run_exit_code_for(path), err[-3000:]
    assert "stopped by signal SIGTERM" in out
    assert path.exists() and not Path(str(path) + ".part").exists()
    log = read_log(path)  # asserts the summary (index) is there
    assert len(log["/ctrl/loop"]) > 100
    cmds = payloads(log, "/link/command")
    assert any("ARM_DISARM" in c["text"] for c in cmds[1:])  # the disarm attempt and its answer are logged
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert "config_toml" in meta["vtol_companion.run"]
    # which kernels flew: replay resolves "auto" to these (a log without them replays numpy); this test's own
    # process builds the same default controller, so it knows which they must be
    from vtol_companion.airframe import load_airframe
    from vtol_companion.control.factory import build_controllers
    from vtol_companion.runtime.config import load_config

    airframe = load_airframe(load_config().run.airframe)
    cfg = load_config().on_airframe(airframe)
    own = build_controllers(airframe, cfg.loop.rate_hz, cfg.controller, primary=cfg.run.controller)
    assert meta["vtol_companion.run"]["mpc_kernel"] == own.mpc_kernel
    assert meta["vtol_companion.run"]["estimator_kernel"] == own.estimator_kernel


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


def test_unwritable_record_path_one_line_exit_2(capsys, tmp_path):
    from vtol_companion.cli import main

    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    assert main(["run", "--connect", "udpout:127.0.0.1:9", "--record", str(blocker / "x.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot create the log directory" in err[0] and str(blocker) in err[0], err
