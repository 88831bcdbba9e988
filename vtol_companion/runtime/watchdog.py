"""The hand-back watchdog: a process of its own that hands the motors back when the controller dies.

A SIGKILL, the OOM killer, a segfault or a hang of the controller leaves the autopilot on the last motor
command for ever (PX4 has no timeout on Actuator-Set outputs). The watchdog outlives it:

* :class:`Watchdog` (controller side) starts a fresh interpreter at session start, hands it a duplicate of
  the link's UDP socket (same local port: the autopilot's replies reach it) and the write end of a pipe, and
  writes a byte into that pipe as control ticks, at most every ``TICK_INTERVAL_NS`` (``b"t"``; ``b"a"`` when
  control starts, ``b"r"`` when the run ended cleanly with its own hand-back or disarm). Non-blocking; a full
  pipe drops the byte. (One byte per tick woke the watchdog process at the loop rate: ~37 us of its CPU per
  tick at 500 Hz, on the cores the loop runs on.)
* :func:`child_main` (watchdog side) imports everything it needs first (a take-over must not wait for
  imports), then waits on the pipe. It acts only while control is on: at EOF (the controller is gone: the
  kernel closes the pipe at once, whatever killed it) or when no tick came for ``hang_s`` (a hung controller:
  it is killed first, so that only one process ever commands the motors). It then runs the same hand-back as
  the controller would (:func:`vtol_companion.runtime.handback.run_handback`) over the inherited socket, and
  records it, with every frame it sent and received, in its own finished MCAP beside the flight log
  (``FLIGHT.watchdog.mcap``; the controller's writer process finishes the flight log itself).

The times in that log's ``/handback`` count from the last tick byte the watchdog saw (at most
``TICK_INTERVAL_NS`` before the controller's last tick); ``detect_ms`` is how long after that byte it
noticed. UDP links only (serial and TCP: not implemented).
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from vtol_companion.runtime.config import HandbackSection

_TICK, _ACTIVE, _RELEASE = b"t", b"a", b"r"
_BOOT = (
    "import sys\n"
    "sys.path.insert(0, sys.argv[1])\n"
    "from vtol_companion.runtime.watchdog import child_main\n"
    "sys.exit(child_main(sys.argv[2]))\n"
)
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])
READY_TIMEOUT_S = 60.0
TICK_INTERVAL_NS = 10_000_000  # the liveness byte's period (the hang timeout is seconds; EOF needs no tick)


class Watchdog:
    """The controller's side: spawn, tick, release. Every method is cheap and never raises."""

    def __init__(self, link: Any, settings: dict[str, Any]) -> None:
        sock_fd = link.fileno()
        r, self._w = os.pipe()
        ready_r, ready_w = os.pipe()
        os.set_blocking(self._w, False)
        settings = dict(settings, sock_fd=sock_fd, pipe_fd=r, ready_fd=ready_w, controller_pid=os.getpid())
        # start_new_session: a Ctrl-C (SIGINT to the terminal's foreground group) or a kill of the controller's
        # process group does not reach it (the controller decides the end). systemd signals every process of
        # the unit's cgroup, whatever its session: SIGTERM, ignored (child_main), then after TimeoutStopSec the
        # final SIGKILL, which ends the watchdog too, as a power loss would
        self.proc = subprocess.Popen(
            [sys.executable, "-I", "-c", _BOOT, _PACKAGE_ROOT, json.dumps(settings)],
            pass_fds=(sock_fd, r, ready_w),
            start_new_session=True,
        )
        os.close(r)
        os.close(ready_w)
        self._ready_r = ready_r
        self.ready = False
        # at most one tick byte per interval, and at least 20 per hang timeout whatever it is set to
        self._tick_interval_ns = min(TICK_INTERVAL_NS, round(settings["hang_s"] * 1e9 / 20))
        self._next_tick_ns = 0

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> bool:
        """True once the watchdog has imported everything and waits (it says so on its ready pipe)."""
        if not self.ready:
            rl, _, _ = select.select([self._ready_r], [], [], timeout_s)
            self.ready = bool(rl) and os.read(self._ready_r, 1) == b"1"
        return self.ready

    def _send(self, b: bytes) -> None:
        with contextlib.suppress(BlockingIOError, BrokenPipeError, OSError):
            os.write(self._w, b)

    def activate(self, vehicle_sysid: int) -> None:
        """Control starts: from now on the watchdog hands back when the ticks stop."""
        self._send(_ACTIVE + b"%03d" % vehicle_sysid)

    def tick(self, now_ns: int | None = None) -> None:
        """Control is alive. With ``now_ns`` (monotonic) the byte goes out only once per tick interval."""
        if now_ns is not None:
            if now_ns < self._next_tick_ns:
                return
            self._next_tick_ns = now_ns + self._tick_interval_ns
        self._send(_TICK)

    def release(self, timeout_s: float = 5.0) -> None:
        """The run ended on its own terms (its hand-back or disarm done): the watchdog exits without acting."""
        self._send(_RELEASE)
        self.close()
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=timeout_s)

    def close(self) -> None:
        """Close our ends without a release: a watchdog whose control is on takes over (EOF), else it exits.
        Not waited for: a take-over outlives this process."""
        for fd in (self._w, self._ready_r):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._w = self._ready_r = -1


def watchdog_settings(cfg: Any, airframe: Any, log_path: Path | None, vehicle_sysid: int) -> dict[str, Any]:
    return {
        "url": cfg.link.connect,
        "profile": cfg.link.output,
        "airframe": airframe.path or cfg.run.airframe,
        "sysid": vehicle_sysid,  # 0: the activate message says it
        "signing_key": cfg.link.signing_key,
        "rate_hz": cfg.loop.rate_hz,
        "handback": asdict(cfg.handback),
        "hang_s": cfg.handback.watchdog_hang_s,
        "log": str(log_path.with_suffix(".watchdog.mcap")) if log_path is not None else "",
    }


# ---- the watchdog process ----------------------------------------------------------------------------------


class _NoCore:
    """The watchdog's loop has no control core; it writes no /link/status (see child_main), so nothing reads
    more of it than this."""

    mode = "watchdog"
    counters: dict[str, int] = {}  # noqa: RUF012 - never written

    @staticmethod
    def link_timing() -> dict[str, int]:
        return {}


def child_main(settings_json: str) -> int:
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    st = json.loads(settings_json)
    # everything a take-over needs, imported now
    from vtol_companion.airframe import load_airframe
    from vtol_companion.mavlink.adapter import AdapterConfig, MavlinkAdapter
    from vtol_companion.mavlink.links import UdpLink
    from vtol_companion.recorder import open_recorder
    from vtol_companion.runtime.handback import run_handback
    from vtol_companion.runtime.loop import ControlLoop, LoopSettings

    airframe = load_airframe(st["airframe"])
    key = None
    if st["signing_key"]:
        from vtol_companion.security import load_signing_key

        key = load_signing_key(st["signing_key"])
    sock = socket.socket(fileno=st["sock_fd"])
    pipe = st["pipe_fd"]
    with contextlib.suppress(OSError):  # the controller may be gone already (killed while this imported)
        os.write(st["ready_fd"], b"1")
    os.close(st["ready_fd"])
    active = False
    last_tick_ns = time.monotonic_ns()
    hang_ns = round(st["hang_s"] * 1e9)
    why = ""
    while not why:
        timeout = hang_ns / 1e9 if active else None
        rl, _, _ = select.select([pipe], [], [], timeout)
        now = time.monotonic_ns()
        if not rl:
            why = f"watchdog: no control tick for {(now - last_tick_ns) / 1e6:.0f} ms (controller hung: killed)"
            _kill(st["controller_pid"])
            break
        data = os.read(pipe, 4096)
        if not data:
            if not active:
                return 0  # gone before or after control: nothing to hand back
            why = "watchdog: controller died"
            break
        if _RELEASE in data:
            return 0
        if _ACTIVE in data:
            active = True
            i = data.index(_ACTIVE)
            st["sysid"] = st["sysid"] or int(data[i + 1 : i + 4])
        last_tick_ns = now
    detected_ns = time.monotonic_ns()
    link = UdpLink.adopt(sock, st["url"])
    peer = _first_source(sock) if link.listen else None
    if peer is not None:
        link.set_peer(peer)
    adapter = MavlinkAdapter(
        link, airframe, AdapterConfig(sysid=st["sysid"], profile=st["profile"], rate_hz=st["rate_hz"], signing_key=key)
    )
    rec = None
    if st["log"]:
        rec = open_recorder(st["log"], writer="thread", metadata={"watchdog": {"reason": why}})
        rec.start()
    settings = LoopSettings(rate_hz=st["rate_hz"], handback=HandbackSection(**st["handback"]))
    loop = ControlLoop(_NoCore(), adapter, settings, recorder=rec, on_event=_say)  # type: ignore[arg-type]
    loop._next_status_ns = 1 << 62  # no /link/status: it describes a control core this process does not have
    loop.stop_detected_ms = (detected_ns - last_tick_ns) / 1e6
    try:
        run_handback(loop, f"{why}; noticed {loop.stop_detected_ms:.1f} ms after the last tick", last_tick_ns)
    finally:
        if rec is not None:
            rec.close()
        adapter.close()
    return 0


def _first_source(sock: socket.socket, timeout_s: float = 0.2) -> tuple[str, int] | None:
    """udpin: the autopilot's address, from the first datagram that arrives (it streams telemetry), which
    stays in the socket for the adapter (MSG_PEEK)."""
    rl, _, _ = select.select([sock], [], [], timeout_s)
    if not rl:
        return None
    _, addr = sock.recvfrom(65535, socket.MSG_PEEK)
    return addr[0], addr[1]


def _kill(pid: int) -> None:
    with contextlib.suppress(OSError):
        os.kill(pid, signal.SIGKILL)


def _say(msg: str) -> None:
    with contextlib.suppress(OSError):  # stderr may be a pipe whose reader died with the controller
        print(f"vtol-companion watchdog: {msg}", file=sys.stderr, flush=True)
