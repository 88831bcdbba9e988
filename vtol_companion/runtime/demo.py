"""The demo: fly the three 0.5 rad/s rate steps against a fresh bundled SITL per controller, over UDP.

For each controller (MPC, then LQR) a new ``vtol-sitl`` subprocess is started on an ephemeral loopback port
(held level at 10 m until armed, so both controllers start from the same state) in lockstep with the loop:
the plant advances one control period per motor command, so a stall of this shared machine freezes plant
and controller alike instead of letting the plant fly on a stale command (which in real-time mode made
results depend on the machine's load, not on the controllers). The companion connects,
arms, flies :data:`DEMO_REFERENCE`, records one MCAP per controller, disarms, and the SITL is stopped and
reaped (always: ``try/finally``, also on Ctrl-C / SIGTERM). Then a metrics table is printed and a
Figure-4-like PNG written.

After each 0.5 s rate step (the paper's Table-1 hold) the tilt it left is levelled by an attitude target
(``roll=0`` / ``pitch=0``) and released again, so each step starts from a level vehicle.
"""

from __future__ import annotations

import contextlib
import os
import re
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from vtol_companion.errors import LinkError
from vtol_companion.runtime.config import RunConfig, load_config

STEP_RADPS = 0.5
HOLD_S = 0.5
# (axis, rate reference name, attitude name or None, step time s)
DEMO_STEPS = (("roll", "roll_rate", "roll", 1.0), ("pitch", "pitch_rate", "pitch", 3.0), ("yaw", "yaw_rate", None, 5.0))
DEMO_DURATION_S = 6.5
LOCKSTEP_MAX_LATE_TICKS = 1_000_000
# vtol-sitl's ready line, its only stdout line (docs/sitl.md): groups host, port, seed
READY_RE = re.compile(r"^vtol-sitl: listening on udpin:([^:\s]+):(\d+) seed=(\d+)")


def demo_reference() -> str:
    parts = []
    for _axis, rate_name, att_name, t in DEMO_STEPS:
        parts += [f"{rate_name}={STEP_RADPS}@{t}", f"{rate_name}=0@{t + HOLD_S}"]
        if att_name:
            parts += [f"{att_name}=0@{t + 2 * HOLD_S}", f"{att_name}=none@{t + 4 * HOLD_S - 0.1}"]
    return ",".join(parts)


DEMO_REFERENCE = demo_reference()


def sitl_argv(seed: int, lockstep_period_s: float | None = None) -> list[str]:
    """vtol-sitl held level at 10 m until armed; in lockstep when a period is given."""
    argv = [sys.executable, "-m", "sitl_plant", "--listen", "udpin:127.0.0.1:0", "--initial", "hover"]
    argv += ["--altitude", "10", "--seed", str(seed), "--quiet"]
    if lockstep_period_s is not None:
        argv += ["--lockstep", "--lockstep-period", repr(lockstep_period_s)]
    return argv


@contextlib.contextmanager
def sitl_subprocess(argv: list[str], ready_timeout_s: float = 30.0) -> Iterator[tuple[int, subprocess.Popen]]:
    """Start the SITL, wait for its ready line, yield (port, process); always stop and reap it.

    The one place that spawns ``vtol-sitl`` and parses its ready line: the demo, the benchmarks and the
    tests' ``start_sitl`` fixture all come through here. A SITL that exits or stays silent for
    ``ready_timeout_s`` is a :class:`LinkError` carrying the last line of its stderr.
    """
    err = tempfile.TemporaryFile()  # noqa: SIM115 - closed in the finally below, after the process is reaped
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + ready_timeout_s
        line = b""
        while b"\n" not in line and proc.poll() is None and time.monotonic() < deadline:
            r, _, _ = select.select([proc.stdout], [], [], max(0.0, deadline - time.monotonic()))
            if r:
                chunk = os.read(proc.stdout.fileno(), 4096)
                if not chunk:
                    break
                line += chunk
        m = READY_RE.match(line.decode(errors="replace"))
        if not m:
            err.seek(0)
            tail = err.read().decode(errors="replace").strip().splitlines()[-1:] or ["no output"]
            raise LinkError(f"vtol-sitl did not start (exit {proc.poll()}): {tail[0]}")
        yield int(m.group(2)), proc
    finally:
        _reap(proc)
        err.close()


def _reap(proc: subprocess.Popen) -> None:
    """Stop a helper process (SIGTERM, then SIGKILL after 5 s), wait for it and close its stdout pipe."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    if proc.stdout is not None:
        proc.stdout.close()


# the project's lossy proxy (installed with the package), run as its own process
PROXY_ARGV = (sys.executable, "-m", "sitl_plant.lossy_proxy")


@contextlib.contextmanager
def lossy_proxy(
    target_port: int, seed: int, delay_s: float = 0.0, jitter_s: float = 0.0, loss: float = 0.0
) -> Iterator[int]:
    """The lossy proxy (``sitl_plant/lossy_proxy.py``) in front of ``target_port`` with these impairments each
    way; yields its client-side port; always stopped and reaped."""
    argv = [*PROXY_ARGV, "--target", f"127.0.0.1:{target_port}", "--seed", str(seed)]
    argv += ["--delay-ms", f"{delay_s * 1e3:g}", "--jitter-ms", f"{jitter_s * 1e3:g}", "--loss", f"{loss:g}"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        if not line.startswith("lossy_proxy: listening on"):
            raise LinkError(f"lossy proxy did not start: {line!r}")
        yield int(line.split()[3].rsplit(":", 1)[1])
    finally:
        _reap(proc)


@dataclass
class Flight:
    controller: str
    t_s: np.ndarray
    rates: np.ndarray  # (n, 3) measured p, q, r
    refs: np.ndarray  # (n, 3) references
    angles: np.ndarray  # (n, 2) roll, pitch
    modes: dict[str, int]
    summary: dict[str, Any]
    log_path: Path | None


# The SITL answers a disarm in the air as PX4 does, TEMPORARILY_REJECTED ("Disarming denied: not landed");
# DENIED is what it answered before and what other autopilots may say.
_DISARM_DENIED = tuple(
    f"MAV_CMD_COMPONENT_ARM_DISARM: MAV_RESULT_{r}" for r in ("TEMPORARILY_REJECTED", "DENIED")
)


def _demo_event(controller: str, msg: str, on_event: Callable[[str], None]) -> None:
    """The loop's events with the controller's name. The demo ends in the air, where the SITL (like PX4)
    refuses a disarm; that is the expected end of a demo flight, said once and not as an error."""
    if msg in _DISARM_DENIED:
        return  # the outcome line; the loop says it again as 'disarm: ...' just below
    if msg.startswith("disarm: ") and msg[len("disarm: ") :] in _DISARM_DENIED:
        msg = "flight done; the SITL refuses a disarm in the air (as PX4 does) and is stopped instead"
    on_event(f"{controller}: {msg}")


def fly(
    cfg: RunConfig,
    controller: str,
    seed: int,
    on_event: Callable[[str], None],
    stop_flag: list,
    realtime: bool = False,
    link_delay_ms: float = 0.0,
) -> Flight:
    """One flight against a fresh vtol-sitl: in lockstep, or in real time (``realtime``), then optionally
    through the project's lossy proxy with ``link_delay_ms`` each way."""
    from vtol_companion.runtime.session import open_session

    with contextlib.ExitStack() as stack:
        lock = None if realtime else 1.0 / cfg.loop.rate_hz
        port, _proc = stack.enter_context(sitl_subprocess(sitl_argv(seed, lock)))
        if link_delay_ms:
            port = stack.enter_context(lossy_proxy(port, seed, delay_s=link_delay_ms / 1e3))
        c = replace(
            cfg,
            run=replace(cfg.run, controller=controller),
            link=replace(cfg.link, connect=f"udpout:127.0.0.1:{port}"),
            handback=replace(cfg.handback, enabled=False),  # the SITL is thrown away after each flight
        )
        session = open_session(c, on_event=lambda m: _demo_event(controller, m, on_event), keep_ticks=True)
        stop_flag.append(session.loop)
        try:
            result = session.run()
        finally:
            stop_flag.remove(session.loop)
            log = session.close()
    ticks = [t for t in result.ticks if t.state is not None]
    t0 = result.ticks[0].tick_ns if result.ticks else 0
    t_s = np.array([(t.tick_ns - t0) / 1e9 for t in ticks])
    rates = np.array([[t.state.p_radps, t.state.q_radps, t.state.r_radps] for t in ticks]).reshape(-1, 3)
    refs = np.array(
        [[t.reference.roll_rate_radps, t.reference.pitch_rate_radps, t.reference.yaw_rate_radps] for t in ticks]
    ).reshape(-1, 3)
    angles = np.array([[t.state.roll_rad, t.state.pitch_rad] for t in ticks]).reshape(-1, 2)
    return Flight(controller, t_s, rates, refs, angles, result.stats.modes, result.stats.summary(), log)


def step_metrics(flight: Flight) -> list[dict[str, Any]]:
    """Per axis: :func:`vtol_companion.metrics.step_metrics` on the 0.5 s hold after each step."""
    from vtol_companion import metrics

    rows = []
    half_tick = 0.5 * float(np.median(np.diff(flight.t_s))) if len(flight.t_s) > 1 else 0.0
    for i, (axis, _rate, _att, t_step) in enumerate(DEMO_STEPS):
        m = metrics.step_metrics(
            flight.t_s, flight.rates[:, i], STEP_RADPS, t_step, r_initial=0.0, t_end_s=t_step + HOLD_S - half_tick
        )
        rows.append({"controller": flight.controller, "axis": axis, **m.to_dict()})
    return rows


def plot(flights: list[Flight], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharey=True)
    styles = {"mpc": ("tab:blue", "-"), "lqr": ("tab:red", "--")}
    for i, (axis, _r, _a, t_step) in enumerate(DEMO_STEPS):
        ax = axes[i]
        for fl in flights:
            sel = (fl.t_s >= t_step - 0.1) & (fl.t_s < t_step + HOLD_S + 0.4)
            color, ls = styles.get(fl.controller, ("k", "-"))
            ax.plot(fl.t_s[sel] - t_step, fl.rates[sel, i], color=color, ls=ls, label=fl.controller.upper())
        ref_fl = flights[0]
        sel = (ref_fl.t_s >= t_step - 0.1) & (ref_fl.t_s < t_step + HOLD_S + 0.4)
        ax.step(ref_fl.t_s[sel] - t_step, ref_fl.refs[sel, i], where="post", color="k", lw=1, label="reference")
        ax.set_title(f"{axis} rate step {STEP_RADPS} rad/s")
        ax.set_xlabel("time after step (s)")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("body rate (rad/s)")
    axes[0].legend(loc="lower right")
    fig.suptitle("vtol-companion demo: MPC vs LQR against the bundled SITL over UDP (cf. the paper's Fig. 4)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_table(rows: list[dict[str, Any]]) -> str:
    head = (
        f"{'controller':<10} {'axis':<6} {'settle 2% s':>11} {'settle 5% s':>11} {'rise s':>7} "
        f"{'overshoot':>9} {'ss err':>8}"
    )
    lines = [head, "-" * len(head)]

    def f(v: Any, fmt: str) -> str:
        return format(v, fmt) if isinstance(v, float) and np.isfinite(v) else "  n/a"

    for r in rows:
        lines.append(
            f"{r['controller']:<10} {r['axis']:<6} {f(r.get('settling_time_s'), '11.3f')} "
            f"{f(r.get('settling_time_5pct_s'), '11.3f')} {f(r.get('rise_time_s'), '7.3f')} "
            f"{f(r.get('overshoot'), '9.3f')} {f(r.get('steady_state_error'), '8.4f')}"
        )
    return "\n".join(lines)


def run_demo(
    out_dir: Path,
    rate_hz: float = 250.0,
    controllers: tuple[str, ...] = ("mpc", "lqr"),
    seed: int = 0,
    on_event: Callable[[str], None] | None = None,
    realtime: bool = False,
    link_delay_ms: float = 0.0,
) -> dict[str, Any]:
    """Fly the demo steps with each controller. Lockstep by default; ``realtime`` flies vtol-sitl in real time
    (the loop a companion flies), ``link_delay_ms`` adds the lossy proxy's delay each way (implies realtime)."""
    realtime = realtime or bool(link_delay_ms)
    tag = "" if not realtime else ("-realtime" if not link_delay_ms else f"-realtime-{link_delay_ms:g}ms")
    on_event = on_event or (lambda _m: None)
    out_dir.mkdir(parents=True, exist_ok=True)
    base = load_config()
    stop_targets: list = []
    interrupted: list[str] = []

    def on_signal(signum: int, _frame: Any) -> None:
        interrupted.append(signal.Signals(signum).name)
        for loop in list(stop_targets):
            loop.stop(f"signal {signal.Signals(signum).name}")

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    flights: list[Flight] = []
    try:
        for ctrl in controllers:
            if interrupted:
                break
            cfg = replace(
                base,
                run=replace(base.run, reference=DEMO_REFERENCE, duration_s=DEMO_DURATION_S),
                # lockstep: the plant advances one period per command, so a tick must never be skipped
                # (after a stall the loop catches up in a burst instead)
                loop=replace(base.loop, rate_hz=rate_hz, max_late_ticks=base.loop.max_late_ticks if realtime
                             else LOCKSTEP_MAX_LATE_TICKS),
                recorder=replace(base.recorder, path=str(out_dir / f"demo{tag}-{ctrl}.mcap")),
            )
            on_event(f"{ctrl}: starting a fresh vtol-sitl")
            flights.append(fly(cfg, ctrl, seed, on_event, stop_targets, realtime, link_delay_ms))
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if interrupted:
        raise KeyboardInterrupt(interrupted[0])
    png = plot(flights, out_dir / f"demo{tag}-rate-steps.png")
    rows = [r for fl in flights for r in step_metrics(fl)]
    return {
        "rows": rows,
        "png": str(png),
        "logs": {fl.controller: str(fl.log_path) for fl in flights},
        "loop": {fl.controller: fl.summary for fl in flights},
    }
