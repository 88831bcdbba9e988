"""Process harness for the end-to-end hardening tests: SITL, lossy proxy, controller, flight-log reading.

Every process is started on ephemeral ports and always reaped (context managers with try/finally).
Other test_hardening_* modules import these helpers; the checks at the bottom guard the helpers themselves.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PROXY_ARGV = (sys.executable, "-m", "sitl_plant.lossy_proxy")  # (installed with the package)
BIN = Path(sys.executable).parent


def free_udp_port() -> int:
    """A port nobody is bound to right now (for a peer that must know it in advance)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def reap(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
    """Stop one process we started (by its handle), escalate to SIGKILL, always wait for it."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    return proc.returncode


@contextlib.contextmanager
def lossy_proxy(target_port: int, *args: str) -> Iterator[tuple[subprocess.Popen, int]]:
    """The lossy proxy in front of ``target_port``; yields (proc, client-side port)."""
    proc = subprocess.Popen(
        [*PROXY_ARGV, "--target", f"127.0.0.1:{target_port}", *args],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        if not line.startswith("lossy_proxy: listening on"):
            raise RuntimeError(f"lossy proxy did not start: {line!r}")
        yield proc, int(line.split()[3].rsplit(":", 1)[1])
    finally:
        reap(proc)
        if proc.stdout is not None:
            proc.stdout.close()


def proxy_stats(proc: subprocess.Popen) -> dict:
    """The JSON counters the proxy prints on exit (call after it was reaped)."""
    import json

    out = proc.stdout.read() if proc.stdout and not proc.stdout.closed else ""
    for line in reversed(out.splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return {}


@dataclass
class Controller:
    proc: subprocess.Popen
    log_path: Path
    stderr_path: Path
    stdout: str = ""
    stderr: str = ""

    def wait(self, timeout_s: float) -> int:
        try:
            out, _ = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            reap(self.proc)
            out, _ = self.proc.communicate()
        self.stdout = out or ""
        self.stderr = self.stderr_path.read_text(errors="replace")
        return self.proc.returncode


@contextlib.contextmanager
def controller(
    connect: str,
    log_path: Path,
    *args: str,
    env: dict | None = None,
    handback: bool = False,
    own_group: bool = False,
) -> Iterator[Controller]:
    """``vtol-companion run --connect URL --record LOG ARGS`` as a subprocess; always reaped. Without
    ``handback`` the run ends with a disarm request only (``--no-handback``: the tests of other things).
    ``own_group``: the controller leads its own process group, as in a terminal, so that
    ``os.killpg(pid, SIGINT)`` is a Ctrl-C (it reaches the controller and every child in its group)."""
    with tempfile.NamedTemporaryFile("w+", suffix=".stderr", delete=False) as err:
        err_path = Path(err.name)
    argv = [str(BIN / "vtol-companion"), "run", "--connect", connect, "--record", str(log_path), *args]
    if not handback:
        argv.append("--no-handback")
    full_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
    with open(err_path, "w") as err_fh:
        proc = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=err_fh, text=True, env=full_env, process_group=0 if own_group else None
        )
    c = Controller(proc, log_path, err_path)
    try:
        yield c
    finally:
        reap(proc)
        if not c.stderr:
            c.stderr = err_path.read_text(errors="replace")
        err_path.unlink(missing_ok=True)


@dataclass
class Sitl:
    proc: subprocess.Popen
    port: int
    stderr_path: Path
    ready_line: str = ""

    def stats(self) -> dict[str, float]:
        """The counters of the ``vtol-sitl: stopped: k=v ...`` line (after it exited; needs quiet=False)."""
        for line in reversed(self.stderr_path.read_text(errors="replace").splitlines()):
            if "stopped:" in line:
                pairs = (kv.split("=", 1) for kv in line.split("stopped:", 1)[1].split())
                return {k: float(v.rstrip("s")) for k, v in pairs}
        return {}


@contextlib.contextmanager
def sitl(ready_timeout_s: float = 30.0, **opts) -> Iterator[Sitl]:
    """Like conftest.start_sitl, but the stderr file (status lines, final counters) is kept for the test."""
    from conftest import READY_RE, sitl_command

    opts.setdefault("quiet", False)
    with tempfile.NamedTemporaryFile("w+", suffix=".sitl.stderr", delete=False) as err:
        err_path = Path(err.name)
    with open(err_path, "w") as err_fh:
        proc = subprocess.Popen(sitl_command(**opts), stdout=subprocess.PIPE, stderr=err_fh, text=True,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        line = proc.stdout.readline()
        m = READY_RE.match(line)
        if not m:
            raise RuntimeError(f"vtol-sitl did not start: {line!r} {err_path.read_text()[-2000:]}")
        yield Sitl(proc, int(m.group(2)), err_path, line)
    finally:
        reap(proc)
        proc.stdout.close()


def wait_for_line(path: Path, needle: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and needle in path.read_text(errors="replace"):
            return True
        time.sleep(0.05)
    return False


@dataclass
class Flight:
    """What a flight log says, as arrays over control ticks (t_s from the start of control)."""

    t_s: np.ndarray
    rates: np.ndarray  # (n, 3) p, q, r measured
    rate_refs: np.ndarray  # (n, 3)
    motor_cmd: np.ndarray  # (n, N) normalised commands sent
    modes: list[tuple[float, int, str, str]]  # (t_s, log_time_ns, mode, reason) at each switch
    tick_log_ns: np.ndarray  # publish time of each tick (its deadline on the log clock)
    tick_modes: list[str]
    attitude_age_ns: np.ndarray
    loop: list[dict] = field(default_factory=list)
    link_status: list[dict] = field(default_factory=list)
    recorder_status: list[dict] = field(default_factory=list)
    rx_attitude_log_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    truncated: bool = False
    topics: dict = field(default_factory=dict)


def read_flight(path: Path) -> Flight:
    from vtol_companion.recorder import open_log

    log = open_log(path)
    st, ref, cmd, modes, loop, link, rstat, att = {}, {}, {}, [], [], [], [], []
    tick_ns: dict[int, int] = {}
    for topic, log_ns, pub_ns, payload in log.messages():
        if topic == "/ctrl/state":
            st[payload["tick"]] = payload
            tick_ns[payload["tick"]] = pub_ns
        elif topic == "/ctrl/reference":
            ref[payload["tick"]] = payload
        elif topic == "/ctrl/command":
            cmd[payload["tick"]] = payload
        elif topic == "/ctrl/mode":
            modes.append((payload["t_s"], log_ns, payload["mode"], payload["reason"]))
        elif topic == "/ctrl/loop":
            loop.append(payload)
        elif topic == "/link/status":
            link.append(payload)
        elif topic == "/recorder/status":
            rstat.append(payload)
        elif topic == "/mavlink/1/1/ATTITUDE":
            att.append(log_ns)
    ticks = sorted(set(st) & set(ref) & set(cmd))
    return Flight(
        t_s=np.array([st[k]["t_s"] for k in ticks]),
        rates=np.array([[st[k]["p_radps"], st[k]["q_radps"], st[k]["r_radps"]] for k in ticks]).reshape(-1, 3),
        rate_refs=np.array(
            [[ref[k]["roll_rate_radps"], ref[k]["pitch_rate_radps"], ref[k]["yaw_rate_radps"]] for k in ticks]
        ).reshape(-1, 3),
        motor_cmd=np.array([cmd[k]["motor_cmd_norm"] for k in ticks], dtype=float),
        modes=modes,
        tick_log_ns=np.array([tick_ns[k] for k in ticks], dtype=np.int64),
        tick_modes=[cmd[k]["mode"] for k in ticks],
        attitude_age_ns=np.array([st[k]["attitude_age_ns"] for k in ticks], dtype=np.int64),
        loop=loop,
        link_status=link,
        recorder_status=rstat,
        rx_attitude_log_ns=np.array(att, dtype=np.int64),
        truncated=log.truncated,
        topics=log.summary()["topics"],
    )


# ------------------------------------------------------------------------------------------- helper checks


def test_free_port_is_bindable_and_reap_escalates():
    port = free_udp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))
    proc = subprocess.Popen([sys.executable, "-c", "import signal,time; signal.signal(15, signal.SIG_IGN); "
                             "print('up', flush=True); time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "up"
    t0 = time.monotonic()
    assert reap(proc, timeout_s=0.5) == -signal.SIGKILL  # ignored SIGTERM -> killed, and waited for
    assert time.monotonic() - t0 < 10
    proc.stdout.close()
