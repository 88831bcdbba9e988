"""`vtol-companion demo` end to end: it flies both controllers against fresh SITL subprocesses, writes the
logs, the table and the PNG, exits 0, and never leaves a subprocess behind (Ctrl-C included)."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(150)]

ENTRY = "import sys; from vtol_companion.cli import main; sys.exit(main())"


def children(pid: int) -> set[int]:
    out: set[int] = set()
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                out |= {int(c) for c in f.read().split()}
    except (FileNotFoundError, ProcessLookupError):
        pass
    return out


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1][0] != "Z"
    except FileNotFoundError:
        return False


def run_demo(args: list[str], stop_when: str | None = None, timeout_s: float = 120.0):
    """Run the demo; collect its child PIDs while it runs; optionally SIGINT it when ``stop_when`` shows."""
    proc = subprocess.Popen(
        [sys.executable, "-c", ENTRY, "demo", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg"),
    )
    seen: set[int] = set()
    err = b""
    out = b""
    deadline = time.monotonic() + timeout_s
    try:
        streams = [proc.stdout, proc.stderr]
        while streams and time.monotonic() < deadline:
            seen |= children(proc.pid)
            r, _, _ = select.select(streams, [], [], 0.1)
            for s in r:
                chunk = os.read(s.fileno(), 65536)
                if not chunk:
                    streams.remove(s)
                elif s is proc.stderr:
                    err += chunk
                    if stop_when and stop_when.encode() in err:
                        seen |= children(proc.pid)
                        proc.send_signal(signal.SIGINT)
                        stop_when = None
                else:
                    out += chunk
        rc = proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return rc, out.decode(), err.decode(), seen


def test_demo_flies_both_controllers_and_writes_everything(tmp_path):
    out_dir = tmp_path / "out"
    rc, out, err, kids = run_demo(["--out", str(out_dir), "--quiet"])
    assert rc == 0, err[-3000:]
    assert kids, "the demo started no SITL subprocess"
    assert not [k for k in kids if alive(k)], "a SITL subprocess outlived the demo"
    for ctrl in ("mpc", "lqr"):
        log = out_dir / f"demo-{ctrl}.mcap"
        with open(log, "rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics.message_count > 5000
        assert f"log ({ctrl}): {log}" in out
    png = out_dir / "demo-rate-steps.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = [
        line.split() for line in out.splitlines() if line.split()[:1] in (["mpc"], ["lqr"]) and len(line.split()) == 7
    ]
    assert sorted((r[0], r[1]) for r in rows) == sorted(
        (c, a) for c in ("mpc", "lqr") for a in ("roll", "pitch", "yaw")
    )
    for r in rows:
        settle_2pct = float(r[2])  # 'n/a' would fail here: every step must settle within its 0.5 s hold
        assert 0 < settle_2pct < 0.5


def test_demo_ctrl_c_stops_and_reaps_the_sitl(tmp_path):
    rc, _out, err, kids = run_demo(["--out", str(tmp_path / "out")], stop_when="mpc: control started")
    assert rc == 130, err[-3000:]
    assert "interrupted" in err
    assert kids and not [k for k in kids if alive(k)], "a SITL subprocess outlived the interrupted demo"
    assert not Path(tmp_path / "out" / "demo-lqr.mcap").exists()  # it stopped, it did not go on to the LQR
