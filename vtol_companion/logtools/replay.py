"""`vtol-log replay`: the recorded rx frames, with their recorded tick instants and no sockets, through a fresh
:class:`~vtol_companion.runtime.core.ControlCore` built from the config in the log; the motor commands are
compared with the recorded ones.

Tick ``k`` gets exactly the frames ``[total_{k-1}, total_k)`` of ``/mavlink/rx`` (``rx_frames_total`` of
``/ctrl/loop``), decoded by the same codec as live, so the same controller and config give the same
commands. The one input not in the frames is the wall clock that ended a live OSQP solve at its time limit:
replay reruns such a solve with ``max_iter`` = the recorded iteration count + 1 (the live iterate, bit for
bit) and re-imposes a live failure through :class:`~vtol_companion.control.faults.FaultyMpc`. The other is
the start of a landing (``run --land``: the loop begins it at the duration's end or a stop), begun again at
the tick where ``/ctrl/reference`` first reads ``descend``. With another
``--controller`` or ``--config`` the replay is a one-step counterfactual written to a new MCAP.
docs/logs.md has the details.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from vtol_companion.errors import ConfigError, LogError
from vtol_companion.logtools.flight import beside_log
from vtol_companion.recorder import (
    AIRFRAME_ATTACHMENT,
    CONFIG_ATTACHMENT,
    METADATA_NAME,
    RAW_TOPICS,
    STATUS_TOPIC,
    LogReader,
    open_recorder,
)
from vtol_companion.runtime.phases import PHASE_DESCEND
from vtol_companion.topics import TOPIC_COMMAND, TOPIC_LOOP, TOPIC_REFERENCE

# Statuses a live solve can only have got from the clock when no solve time is recorded (older logs).
CLOCK_STATUSES = ("time_limit",)


@dataclass(frozen=True)
class LiveSolve:
    """A live MPC solve that OSQP's time limit ended (so its outcome depended on the machine's speed)."""

    status: str
    iterations: int | None  # as OSQP reported it; None in logs that did not record it


class RecordedOutcomes:
    """Fault injector for the replayed MPC (through FaultyMpc): reproduces the live MPC solves the clock ended.

    ``live`` maps a core tick to a :class:`LiveSolve`. OSQP 1.x reports ``iter = n`` for a solve its time
    limit stopped in iteration ``n + 1`` (measured: that iterate equals the ``max_iter = n + 1`` one bit for
    bit, whatever the status, ``time_limit``, ``solved_inaccurate`` or ``solved``). So the replayed solve
    runs with ``max_iter = n + 1``: same iterate, same solution, same internal warm start for the next tick.
    The two exits check convergence differently, so when the live status was not ``solved`` the replayed
    one is forced to fail too (the injector's ``time_limit`` fault): the supervisor makes the live decision.
    Without the count (older logs) the failure is re-imposed and the warm start dropped afterwards, which
    reproduces the decision but not the solver's internal iterate.
    """

    def __init__(self, live: dict[int, LiveSolve], mpc: Any) -> None:
        self.live = live
        self.mpc = mpc
        # an MPC controller (None for an LQR-only core, or a stand-in without an iteration limit in tests)
        self.limits = mpc if hasattr(mpc, "set_iteration_limit") else None
        self.core_tick = -1
        self._restore_max_iter = False
        self._reset_due = False
        self.injected: dict[str, int] = {}
        self.iteration_limited = 0

    def draw(self) -> str | None:
        if self._restore_max_iter and self.limits is not None:
            self.limits.set_iteration_limit(None)
        self._restore_max_iter = False
        if self._reset_due and self.mpc is not None:
            self.mpc.reset()  # live, a failed solve leaves no warm start for the next tick
        self._reset_due = False
        solve = self.live.get(self.core_tick)
        if solve is None:
            return None
        if solve.iterations is not None and self.limits is not None:
            self.limits.set_iteration_limit(int(solve.iterations) + 1)
            self._restore_max_iter = True
            self.iteration_limited += 1
        else:
            self._reset_due = solve.status != "solved"
        if solve.status != "solved":
            self.injected["time_limit"] = self.injected.get("time_limit", 0) + 1
            return "time_limit"
        return None


def clock_ended_solves(recorded: dict[int, dict], time_limit_s: float | None) -> dict[int, LiveSolve]:
    """The live MPC solves the time limit ended: reported solve time at or over the limit (or, in logs
    without the MPC's own outcome, a ``mpc:time_limit`` fallback reason)."""
    out: dict[int, LiveSolve] = {}
    for tick, c in recorded.items():
        status = c.get("mpc_status")
        if status is None:
            reason = str(c.get("reason", ""))
            if reason.startswith("mpc:") and reason[4:] in CLOCK_STATUSES:
                out[tick] = LiveSolve(reason[4:], None)
            continue
        t = c.get("mpc_solve_time_s")
        iterations = c.get("mpc_iterations")
        ended_by_clock = status == "time_limit" or (
            time_limit_s is not None and isinstance(t, int | float) and iterations is not None and t >= time_limit_s)
        if ended_by_clock:
            out[tick] = LiveSolve(str(status), None if iterations is None else int(iterations))
    return out


def _config_from_log(log: LogReader):
    from vtol_companion.runtime.config import loads_config

    meta = log.metadata.get(METADATA_NAME, {})
    if meta.get("config_toml"):
        return loads_config(meta["config_toml"], f"{log.path}: metadata {METADATA_NAME}.config_toml")
    if CONFIG_ATTACHMENT in log.attachments:
        return loads_config(log.attachments[CONFIG_ATTACHMENT].decode("utf-8", "replace"),
                            f"{log.path}: attachment {CONFIG_ATTACHMENT}")
    raise LogError(f"{log.path}: no run config in the log (metadata {METADATA_NAME!r} or attachment "
                   f"{CONFIG_ATTACHMENT!r}); replay needs a log recorded by vtol-companion run/demo")


def _airframe(log: LogReader, cfg) -> Any:
    from vtol_companion.airframe import load_airframe, parse_airframe

    data = log.attachments.get(AIRFRAME_ATTACHMENT)
    if data:
        try:
            return parse_airframe(data.decode("utf-8"), origin=f"{log.path}:{AIRFRAME_ATTACHMENT}")
        except (ConfigError, UnicodeDecodeError):
            pass  # e.g. a JSON dump of an airframe without a file: fall back to the name
    return load_airframe(cfg.run.airframe)


def _read_inputs(log: LogReader) -> tuple[list[bytes], list[tuple[int, int, int]], dict[int, dict], int | None]:
    """(rx frames in order, [(tick, tick_ns, rx_frames_total)], {tick: recorded /ctrl/command}, the tick at which
    the run's landing began or None)."""
    rx: list[bytes] = []
    loop: list[tuple[int, int, int]] = []
    commands: dict[int, dict] = {}
    dropped = 0
    landing_tick: int | None = None
    topics = (RAW_TOPICS["rx"], TOPIC_LOOP, TOPIC_COMMAND, STATUS_TOPIC, TOPIC_REFERENCE)
    for topic, _log_ns, pub_ns, payload in log.messages(topics):
        if topic == TOPIC_REFERENCE:
            if landing_tick is None and payload.get("phase") == PHASE_DESCEND:
                landing_tick = int(payload["tick"])
        elif topic == RAW_TOPICS["rx"]:
            rx.append(payload)
        elif topic == TOPIC_LOOP:
            if "rx_frames_total" not in payload or "tick" not in payload:
                raise LogError(f"{log.path}: {TOPIC_LOOP} lacks tick/rx_frames_total; cannot replay")
            loop.append((int(payload["tick"]), int(payload.get("tick_ns", pub_ns)), int(payload["rx_frames_total"])))
        elif topic == TOPIC_COMMAND:
            commands[int(payload["tick"])] = payload
        else:
            dropped = max(dropped, int(payload.get("dropped") or 0))
    if not loop:
        raise LogError(f"{log.path}: no {TOPIC_LOOP} messages; replay needs a log recorded by vtol-companion")
    if dropped:
        raise LogError(f"{log.path}: the recorder dropped {dropped} messages (queue overflow); the recorded "
                       f"inputs are incomplete, so a replay would not be faithful")
    return rx, loop, commands, landing_tick


def _recorded_estimate(log: LogReader, controller: Any) -> Any:
    """``controller`` with ``estimator_kernel = "auto"`` and ``mpc_kernel = "auto"`` resolved as the flight's were:
    the compiled estimate and MPC tick agree with numpy's to ~1e-13, not bit for bit, so a replay runs the ones
    that flew (the log's metadata says which; a log from before a compiled one existed: numpy's). The compiled
    one where this machine has it, else numpy's."""
    meta = log.metadata.get(METADATA_NAME, {})
    for key in ("estimator_kernel", "mpc_kernel"):  # (the metadata keys are the config's)
        if getattr(controller, key) == "auto":
            flown = meta.get(key, "numpy")
            controller = replace(controller, **{key: "auto" if flown == "c" else "numpy"})
    return controller


def _control_key(cfg) -> tuple:
    """What of a run config shapes the commands (the link and recorder sections otherwise do not)."""
    return (cfg.run.controller, cfg.run.reference, cfg.run.airframe, cfg.loop.rate_hz, cfg.controller,
            cfg.failsafe, cfg.altitude_hold, cfg.link.sysid)


def replay_log(log: LogReader, controller: str | None = None, config_path: str | None = None,
               output: Path | None = None) -> dict[str, Any]:
    """Replay a log; returns the comparison (and writes ``output`` when given or when counterfactual)."""
    from vtol_companion.airframe import load_airframe
    from vtol_companion.control.factory import build_controllers
    from vtol_companion.control.faults import FaultyMpc
    from vtol_companion.mavlink.codec import decode_frame
    from vtol_companion.runtime.config import load_config, with_overrides
    from vtol_companion.runtime.session import build_core

    recorded_cfg = _config_from_log(log)
    cfg = load_config(config_path) if config_path else recorded_cfg
    if controller:
        cfg = with_overrides(cfg, run__controller=controller)
    if cfg.loop.rate_hz != recorded_cfg.loop.rate_hz:
        raise ConfigError(f"--config {config_path}: loop.rate_hz = {cfg.loop.rate_hz} but the log was recorded at "
                          f"{recorded_cfg.loop.rate_hz} Hz; replay feeds the recorded ticks, so the rate must match")
    # the recorded vehicle (the log's own airframe file), or the one a --config names instead
    recorded_airframe = _airframe(log, recorded_cfg)
    same_airframe = cfg.run.airframe == recorded_cfg.run.airframe
    airframe = recorded_airframe if same_airframe else load_airframe(cfg.run.airframe)
    # a log embeds every [controller] field, so this changes only a --config's controller: the airframe's
    # [controller] tuning under that file's own fields, as a run on that airframe would fly
    cfg = cfg.on_airframe(airframe)
    recorded_cfg = recorded_cfg.on_airframe(recorded_airframe)  # a log older than a field: its default
    same = cfg == recorded_cfg
    same_control = _control_key(cfg) == _control_key(recorded_cfg)

    rx, loop, recorded, landing_tick = _read_inputs(log)
    supervisor = build_controllers(airframe, cfg.loop.rate_hz, _recorded_estimate(log, cfg.controller),
                                   primary=cfg.run.controller)
    mpc = getattr(supervisor, "mpc", None)
    live = clock_ended_solves(recorded, getattr(mpc, "time_limit_s", None)) if same_control else {}
    if mpc is not None:
        mpc.set_time_limit(None)  # the wall clock is not an input of a replay (see the module doc)
    outcomes = RecordedOutcomes(live, mpc)
    if mpc is not None:
        supervisor.mpc = FaultyMpc(mpc, outcomes)
    core = build_core(cfg, airframe, controller=supervisor)

    ticks: list[int] = []
    diffs: list[float] = []
    mode_mismatch: list[int] = []
    replayed_rows: list[tuple[int, int, Any]] = []
    missing_frames = 0
    prev_total = 0
    for tick, tick_ns, total in loop:
        if total < prev_total or total > len(rx):
            missing_frames = max(missing_frames, total - len(rx))
            if total > len(rx):
                break  # truncated log: the frames of the last ticks did not reach the file
        frames = []
        for raw in rx[prev_total:total]:
            frame = decode_frame(raw)
            if frame is not None:
                frames.append(frame)
        prev_total = total
        outcomes.core_tick = core.tick_index + 1
        if landing_tick is not None and tick >= landing_tick and not core.phases.landing:
            core.phases.begin_landing()  # the run's loop began its landing (duration end, a stop) before this tick
        out = core.tick(tick_ns, frames)
        if out.tick != tick:
            raise LogError(f"{log.path}: tick numbering mismatch at recorded tick {tick} (replayed {out.tick}); "
                           f"the log has gaps")
        replayed_rows.append((tick, tick_ns, out))
        rec = recorded.get(tick)
        if rec is None:
            continue
        a = np.asarray(rec.get("motor_cmd_norm") or [], dtype=float)
        b = np.asarray(out.motor_cmd_norm, dtype=float)
        d = float(np.max(np.abs(a - b))) if a.shape == b.shape and a.size else float("inf")
        ticks.append(tick)
        diffs.append(d)
        if rec.get("mode") != out.mode:
            mode_mismatch.append(tick)

    d = np.asarray(diffs)
    differing = [t for t, x in zip(ticks, diffs, strict=True) if x > 0]
    after_timeout = [t for t in differing if any(t - j in live for j in range(1, 12))]
    result: dict[str, Any] = {
        "file": str(log.path),
        "truncated": log.truncated,
        "controller": cfg.run.controller,
        "recorded_controller": recorded_cfg.run.controller,
        "config": "recorded" if same else (config_path or "recorded with overrides"),
        "same_control": same_control,
        "ticks_replayed": len(replayed_rows),
        "ticks_compared": len(ticks),
        "rx_frames": len(rx),
        "max_abs_diff": float(d.max()) if d.size else None,
        "rms_diff": float(np.sqrt(np.mean(d**2))) if d.size else None,
        "ticks_differing": len(differing),
        "first_differing_tick": differing[0] if differing else None,
        "differing_after_live_time_limit": len(after_timeout),
        "live_clock_dependent_outcomes": len(live),
        "reproduced_by_iteration_count": outcomes.iteration_limited,
        "live_time_limits_reimposed": outcomes.injected.get("time_limit", 0),
        "mode_mismatches": len(mode_mismatch),
        "identical": bool(d.size) and float(d.max()) == 0.0 and not mode_mismatch,
        "output": None,
    }
    if output is not None or not same_control:
        out_path = output or beside_log(log.path, f"-replay-{cfg.run.controller}.mcap")
        result["output"] = str(_write_replay(log, out_path, cfg, replayed_rows, recorded, result))
    return result


def _write_replay(log: LogReader, path: Path, cfg, rows, recorded: dict[int, dict], result: dict) -> Path:
    """The replayed controller topics under /replay/..., the recorded commands, and a per-tick difference."""
    meta = {
        "vtol_companion.replay": {
            "source": str(log.path),
            "controller": cfg.run.controller,
            "recorded_controller": str(result["recorded_controller"]),
            "config_toml": cfg.to_toml(),
            "max_abs_diff": repr(result["max_abs_diff"]),
        }
    }
    if METADATA_NAME in log.metadata:
        meta[METADATA_NAME] = dict(log.metadata[METADATA_NAME])
    rec = open_recorder(path, metadata=meta, attachments=dict(log.attachments))
    rec.start()
    try:
        for tick, tick_ns, out in rows:
            for topic, payload in out.records:
                rec.record("/replay" + topic, payload, tick_ns, tick_ns)
            recorded_cmd = recorded.get(tick)
            if recorded_cmd is not None:
                rec.record(TOPIC_COMMAND, recorded_cmd, tick_ns, tick_ns)
                a = np.asarray(recorded_cmd.get("motor_cmd_norm") or [], dtype=float)
                b = np.asarray(out.motor_cmd_norm, dtype=float)
                if a.shape == b.shape:
                    rec.record("/replay/diff", {"tick": tick, "motor_cmd_norm_diff": (b - a).tolist(),
                                                "max_abs_diff": float(np.max(np.abs(b - a))) if a.size else 0.0,
                                                "recorded_mode": str(recorded_cmd.get("mode", "")),
                                                "replayed_mode": out.mode}, tick_ns, tick_ns)
    finally:
        final = rec.close()
    if final is None or rec.stats()["failed"]:
        raise LogError(f"cannot write replay output {path}: {rec.stats()['error']}")
    return final


def format_replay(r: dict[str, Any]) -> str:
    lines = [f"replayed {r['ticks_replayed']} ticks ({r['rx_frames']} rx frames) of {r['file']}"
             + (" (TRUNCATED log: up to the cut)" if r["truncated"] else "")]
    lines.append(f"controller {r['controller']} (recorded: {r['recorded_controller']}), config {r['config']}")
    if r["max_abs_diff"] is None:
        lines.append("no recorded commands to compare")
    else:
        verdict = "IDENTICAL" if r["identical"] else ("differs" if not r["same_control"] else "NOT identical")
        lines.append(f"commands vs recorded: {verdict}; max |diff| {r['max_abs_diff']:.3g} (motor command c, 0..1), "
                     f"rms {r['rms_diff']:.3g}, {r['ticks_differing']}/{r['ticks_compared']} ticks differ, "
                     f"{r['mode_mismatches']} mode mismatches")
        if r["same_control"] and r["ticks_differing"]:
            lines.append(f"  first differing tick {r['first_differing_tick']}; "
                         f"{r['differing_after_live_time_limit']} of the differing ticks follow a live clock-dependent "
                         f"MPC outcome")
    if r["live_clock_dependent_outcomes"]:
        lines.append(f"live MPC solves ended by the time limit: {r['live_clock_dependent_outcomes']} "
                     f"({r['reproduced_by_iteration_count']} rerun to the live iterate, "
                     f"{r['live_time_limits_reimposed']} failures re-imposed)")
    if r["output"]:
        lines.append(f"wrote {r['output']}")
    return "\n".join(lines)


__all__ = ["RecordedOutcomes", "format_replay", "replay_log"]
