"""Shared fixtures. ``sitl_process`` starts ``vtol-sitl`` on an ephemeral UDP port and always reaps it.

Use either the fixture (``def test_x(sitl_process): with sitl_process(lockstep=True) as (port, proc): ...``)
or import the context manager directly (``from conftest import start_sitl``). Options are the CLI's long
options with underscores: ``initial="hover"``, ``lockstep=True``, ``command_timeout=0.5``, ``seed=3``;
True adds a bare flag, False/None leaves it out. The SITL listens on ``udpin:127.0.0.1:0`` and the real
port is read from its ready line.
"""

from __future__ import annotations

import contextlib
import os
import re
import select
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator

import pytest

READY_RE = re.compile(r"^vtol-sitl: listening on udpin:([^:]+):(\d+) seed=(\d+)")


def sitl_command(**opts) -> list[str]:
    """The argv that starts the SITL with these options (``python -m sitl_plant``, the same code as vtol-sitl)."""
    argv = [sys.executable, "-m", "sitl_plant", "--listen", "udpin:127.0.0.1:0"]
    if "quiet" not in opts:
        opts["quiet"] = True
    for key, value in opts.items():
        flag = "--" + key.replace("_", "-")
        if value is True:
            argv.append(flag)
        elif value is False or value is None:
            continue
        else:
            argv += [flag, str(value)]
    return argv


@contextlib.contextmanager
def start_sitl(ready_timeout_s: float = 20.0, **opts) -> Iterator[tuple[int, subprocess.Popen]]:
    """Start ``vtol-sitl`` as a subprocess; yield (port, proc); always terminate and reap it."""
    with tempfile.TemporaryFile(mode="w+b") as err:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = subprocess.Popen(sitl_command(**opts), stdout=subprocess.PIPE, stderr=err, env=env)
        try:
            yield _wait_ready(proc, err, ready_timeout_s), proc
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=5)
            if proc.stdout is not None:
                proc.stdout.close()


def _wait_ready(proc: subprocess.Popen, err, timeout_s: float) -> int:
    """Read the ready line; return the bound port (RuntimeError with the stderr tail if it never comes)."""
    deadline = time.monotonic() + timeout_s
    line = b""
    while not line.endswith(b"\n"):
        left = deadline - time.monotonic()
        if left <= 0 or proc.poll() is not None:
            break
        r, _, _ = select.select([proc.stdout], [], [], left)
        if r:
            chunk = os.read(proc.stdout.fileno(), 4096)
            if not chunk:
                break
            line += chunk
    m = READY_RE.match(line.decode(errors="replace"))
    if not m:
        err.seek(0)
        raise RuntimeError(
            f"vtol-sitl did not become ready (stdout {line!r}, rc {proc.poll()}): "
            f"{err.read().decode(errors='replace')[-2000:]}"
        )
    return int(m.group(2))


@pytest.fixture
def sitl_process():
    """The :func:`start_sitl` context manager (each ``with`` block gets its own reaped subprocess)."""
    return start_sitl
