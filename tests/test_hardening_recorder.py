"""Recorder faults during a real flight (vtol-companion run against vtol-sitl).

- disk full: the log goes to a 256 KiB tmpfs (mounted here; we are root in CI) that fills after ~2 s;
- storage failure: the log goes to a loop-mounted ext4 that is shut down mid-flight (EXT4_IOC_SHUTDOWN:
  every later write fails with EIO, as when an SD card dies);
- unwritable path at start: refused before arming with one clear line (bad input, exit 2).

In the first two the loop must keep flying (every tick's command reaches the plant, no command timeout),
the recorder must say so, stop cleanly and keep what it wrote (a readable, truncated ``.part``). Both run with
each recorder writer (``[recorder] writer``): "process" (the default; the disk error happens in the writer
process and must reach the loop through the parent's stats()) and "thread".
Without permission to mount, the mount-based tests skip with the reason (the recorder's own tests cover a
failing file object in-process).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import shutil
import struct
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_hardening_harness import controller, read_flight, sitl, wait_for_line

from vtol_companion.runtime.outcome import EXIT_FAILSAFE, EXIT_RECORDER_FAILED

pytestmark = [pytest.mark.realtime, pytest.mark.e2e, pytest.mark.slow]

DURATION_S = 5.0
RATE_HZ = 250.0
FAIL_AT_S = 2.0  # storage failure this long after control started
EXT4_IOC_SHUTDOWN = 0x8004587D  # _IOR('X', 125, __u32)
EXT4_GOING_FLAGS_DEFAULT = 0  # sync what was written, then refuse every further write (EIO)


def _run(cmd: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=30)


@contextlib.contextmanager
def tmpfs(path: Path, size: str):
    path.mkdir(parents=True, exist_ok=True)
    r = _run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)])
    if r.returncode != 0:
        pytest.skip(
            f"cannot mount a tmpfs here ({r.stderr.strip() or r.returncode}); see the recorder's own failing-file tests"
        )
    try:
        yield path
    finally:
        _run(["umount", "-l", str(path)])


@contextlib.contextmanager
def loop_ext4(path: Path, size_mb: int = 16):
    if not (shutil.which("mkfs.ext4") and shutil.which("losetup")):
        pytest.skip("mkfs.ext4/losetup not available for a loop-mounted file system")
    image = path.with_suffix(".img")
    with open(image, "wb") as fh:
        fh.truncate(size_mb << 20)
    r = _run(["mkfs.ext4", "-q", "-F", str(image)])
    if r.returncode != 0:
        pytest.skip(f"mkfs.ext4 failed: {r.stderr.strip()}")
    path.mkdir(parents=True, exist_ok=True)
    r = _run(["mount", "-o", "loop", str(image), str(path)])
    if r.returncode != 0:
        image.unlink(missing_ok=True)
        pytest.skip(f"cannot loop-mount an ext4 image here ({r.stderr.strip() or r.returncode})")

    def remount() -> None:
        """After a shutdown the mounted file system refuses reads too: mount it afresh to read what survived."""
        _run(["umount", str(path)])
        r = _run(["mount", "-o", "loop", str(image), str(path)])
        assert r.returncode == 0, r.stderr

    try:
        yield path, remount
    finally:
        _run(["umount", "-l", str(path)])  # also frees the auto-created loop device
        image.unlink(missing_ok=True)


def _shutdown_fs(mount_point: Path) -> None:
    fd = os.open(mount_point, os.O_RDONLY)  # the ioctl needs a descriptor on the file system
    try:
        fcntl.ioctl(fd, EXT4_IOC_SHUTDOWN, struct.pack("I", EXT4_GOING_FLAGS_DEFAULT))
    finally:
        os.close(fd)


def _fly(log: Path, during=None, writer: str = "process") -> dict:
    timer = None
    cfg = log.parent.parent / f"recorder-{writer}.toml"  # outside the (small, failing) log file system
    cfg.write_text(f'[recorder]\nwriter = "{writer}"\n')
    args = ["--duration", str(DURATION_S), "--rate", str(RATE_HZ), "--config", str(cfg)]
    with (
        sitl(initial="hover", altitude=20, command_timeout=0.5) as plant,
        controller(f"udpout:127.0.0.1:{plant.port}", log, *args) as ctl,
    ):
        try:
            if during is not None:
                assert wait_for_line(ctl.stderr_path, "control started", 60), ctl.stderr_path.read_text()
                timer = threading.Timer(FAIL_AT_S, during)
                timer.start()
            t0 = time.monotonic()
            rc = ctl.wait(timeout_s=90)
            wall_s = time.monotonic() - t0
        finally:
            if timer is not None:
                timer.cancel()
                timer.join()
    m = re.search(r"(\d+) ticks, (\d+) motor commands", ctl.stdout)
    return {
        "rc": rc,
        "stdout": ctl.stdout,
        "stderr": ctl.stderr,
        "plant": plant.stats(),
        "wall_s": wall_s,
        "ticks": int(m.group(1)) if m else 0,
        "commands": int(m.group(2)) if m else 0,
    }


def _kept(log: Path) -> tuple[Path, object]:
    part = log.with_name(log.name + ".part")
    kept = part if part.exists() else log
    assert kept.exists(), list(log.parent.iterdir())
    return kept, read_flight(kept)


def disk_full_flight(base: Path, writer: str) -> dict:
    with tmpfs(base / "mnt", "256k") as mnt:
        log = mnt / "flight.mcap"
        r = _fly(log, writer=writer)
        kept, flight = _kept(log)
        r.update(kept=kept, flight=flight, size=kept.stat().st_size)
    print(
        f"\ndisk full ({writer} writer): {r['ticks']} ticks flown, log kept {r['size']} B with {len(flight.t_s)} "
        f"ticks (t = {flight.t_s[0]:.2f}..{flight.t_s[-1]:.2f} s), truncated={flight.truncated}"
    )
    return r


def storage_failure_flight(base: Path, writer: str) -> dict:
    with loop_ext4(base / "mnt") as (mnt, remount):
        log = mnt / "flight.mcap"
        r = _fly(log, during=lambda: _shutdown_fs(mnt), writer=writer)
        remount()
        kept, flight = _kept(log)
        r.update(kept=kept, flight=flight, size=kept.stat().st_size)
    print(
        f"\nstorage failure ({writer} writer, EIO from ~{FAIL_AT_S} s): {r['ticks']} ticks flown, log kept "
        f"{r['size']} B with {len(flight.t_s)} ticks (t up to {flight.t_s[-1]:.2f} s), truncated={flight.truncated}"
    )
    return r


@pytest.fixture(scope="module")
def _flights():
    return {}  # (fault, writer) -> result: each flight is flown once per module


@pytest.fixture(
    params=[
        ("disk_full", "process"),
        ("storage_failure", "process"),
        ("disk_full", "thread"),
        ("storage_failure", "thread"),
    ],
    ids=lambda p: f"{p[0]}-{p[1]}",
)
def faulted(request, _flights, tmp_path_factory):
    key = request.param
    if key not in _flights:
        fly = disk_full_flight if key[0] == "disk_full" else storage_failure_flight
        _flights[key] = fly(tmp_path_factory.mktemp(f"{key[0]}-{key[1]}"), key[1])
    return _flights[key]


def test_the_loop_keeps_flying(faulted):
    r = faulted
    # flew to the end; the exit code tells the loss (or the failsafe, which ranks first, if a stall caused one)
    failsafe = "vtol-companion run: mode failsafe" in r["stderr"] or "vtol-companion run: mode idle" in r["stderr"]
    assert r["rc"] == (EXIT_FAILSAFE if failsafe else EXIT_RECORDER_FAILED), r["stderr"][-3000:]
    expected = DURATION_S * RATE_HZ
    assert r["ticks"] > 0.8 * expected, r["stdout"]  # (a loaded 2-core machine skips some ticks; counted)
    assert r["commands"] == r["ticks"]
    assert r["plant"]["motor_commands"] >= r["commands"] - 5  # they reached the plant
    assert r["plant"]["command_timeouts"] == 0, "the plant never went without commands"


def test_the_recorder_stops_cleanly_and_keeps_what_it_wrote(faulted):
    r = faulted
    f = r["flight"]
    assert f.truncated  # cut back to the last complete record, read by streaming
    assert len(f.t_s) > 100 and f.t_s[0] == 0.0  # the start of the flight is there, in order
    assert np.all(np.diff(f.t_s) > 0)
    assert f.t_s[-1] < DURATION_S - 0.5  # and it stopped at the failure, not at the end
    assert r["wall_s"] < DURATION_S + 30  # the failed disk did not hang the shutdown


def test_the_recorder_failure_is_reported(faulted):
    """Regression (found here): the runtime used to fly on silently when the recorder failed."""
    text = (faulted["stdout"] + faulted["stderr"]).lower()
    assert "recorder" in text and ("enospc" in text or "eio" in text or "failed" in text), text[-2000:]


def test_an_unwritable_log_path_is_refused_before_arming(tmp_path):
    """Bad input at start (the user's --record path cannot be created): one clear line, exit 2, no arming.
    Regression (found here): it was a traceback and exit 1."""
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the log directory should be")
    log = blocker / "flight.mcap"
    r = _fly(log)
    assert r["rc"] == 2, {k: r[k] for k in ("rc", "stdout", "stderr")}
    lines = [ln for ln in r["stderr"].splitlines() if "error" in ln]
    assert len(lines) == 1 and str(blocker) in lines[0], r["stderr"]
    assert r["plant"]["commands_long"] == 0 and r["plant"]["motor_commands"] == 0  # never armed, never flew
