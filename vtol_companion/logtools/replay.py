"""`vtol-log replay`: feed the recorded rx frames, with their recorded tick instants and without sockets,
through a fresh :class:`~vtol_companion.runtime.core.ControlCore` built from the config in the log, and
compare the motor commands with the recorded ones.

Per tick ``k`` the loop recorded ``/ctrl/loop`` with the tick instant (``publish_time``) and
``rx_frames_total`` (rx frames handed to the core so far, in ``/mavlink/rx`` order), so tick ``k`` gets
exactly frames ``[total_{k-1}, total_k)``, decoded by the adapter's pure decoder as the live loop decoded
them. Everything the core does depends only on these inputs, so the same controller and config give the
same commands.

One input is not in the frames: the wall clock. OSQP's time limit makes a live solve's outcome depend on how
fast the machine was (``time_limit``, or ``solved_inaccurate`` when the cut-off iterate is nearly
converged). Replay removes the time limit and reproduces each such live solve from the log instead:
``/ctrl/command`` records the MPC's status and iteration count every tick (also when the LQR flew), and
the replayed solve runs with ``max_iter`` = that count, which stops OSQP on the same iterate (ADMM is
deterministic); a ``time_limit`` status is re-imposed through the supervisor's fault-injection hook. Status,
fallback, solution and the solver's warm start then all match the live run.

With another controller (``--controller``) or config (``--config``) the replay is a one-step
counterfactual: the other controller sees the recorded states (which came from the plant flying the
recorded commands) and its commands are written to a new MCAP beside the recorded ones.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vtol_companion.errors import ConfigError, LogError
from vtol_companion.recorder import (
    STATUS_TOPIC,
    TOPIC_COMMAND,
    TOPIC_LOOP,
    FlightRecorder,
    LogReader,
)

# Written by vtol_companion.runtime.session (kept as literals so `--help` stays import-light).
METADATA_NAME = "vtol_companion.run"
CONFIG_ATTACHMENT = "config.toml"
AIRFRAME_ATTACHMENT = "airframe.toml"


# MPC outcomes that depend on the wall clock (OSQP's time limit); max_iter is deterministic but reproducing
# it the same way is harmless.
CLOCK_DEPENDENT = ("time_limit", "solved_inaccurate", "max_iter")


class RecordedOutcomes:
    """Fault-injector stand-in for the supervisor: replays the live MPC outcomes that depended on the clock.

    ``live`` maps a core tick to ``(mpc_status, mpc_iterations)``. With the iteration count (recorded in
    ``/ctrl/command`` as ``mpc_iterations``) that solve is run with ``max_iter`` = that count, which stops
    OSQP on the very iterate the live time-out stopped on (ADMM is deterministic), so the status, the
    solution and the solver's internal warm start all match; a live ``time_limit`` status is re-imposed on
    top (the injector's "time_limit" fault). Without the count (older logs) the outcome is re-imposed and the
    warm start dropped afterwards, which matches the live decision but not the solver's internal iterate.
    """

    def __init__(self, live: dict[int, tuple[str, int | None]], mpc: Any) -> None:
        self.live = live
        self.mpc = mpc
        self.solver = getattr(mpc, "_solver", None)
        self.max_iter = int(mpc.config.osqp_max_iter) if mpc is not None and hasattr(mpc, "config") else None
        self.core_tick = -1
        self._restore_max_iter = False
        self._reset_due = False
        self.injected: dict[str, int] = {}
        self.iteration_limited = 0

    def draw(self) -> str | None:
        if self._restore_max_iter and self.solver is not None:
            self.solver.update_settings(max_iter=self.max_iter)
        self._restore_max_iter = False
        if self._reset_due and self.mpc is not None:
            self.mpc.reset()  # live, a timed-out solve leaves no warm start for the next tick
        self._reset_due = False
        entry = self.live.get(self.core_tick)
        if entry is None:
            return None
        status, iterations = entry
        if iterations is not None and iterations > 0 and self.solver is not None:
            self.solver.update_settings(max_iter=int(iterations))
            self._restore_max_iter = True
            self.iteration_limited += 1
        else:
            self._reset_due = True
        if status == "time_limit":
            self.injected["time_limit"] = self.injected.get("time_limit", 0) + 1
            return "time_limit"
        return None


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


def _read_inputs(log: LogReader) -> tuple[list[bytes], list[tuple[int, int, int]], dict[int, dict]]:
    """(rx frames in order, [(tick, tick_ns, rx_frames_total)], {tick: recorded /ctrl/command})."""
    rx: list[bytes] = []
    loop: list[tuple[int, int, int]] = []
    commands: dict[int, dict] = {}
    dropped = 0
    for topic, _log_ns, pub_ns, payload in log.messages(("/mavlink/rx", TOPIC_LOOP, TOPIC_COMMAND, STATUS_TOPIC)):
        if topic == "/mavlink/rx":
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
    return rx, loop, commands


def replay_log(log: LogReader, controller: str | None = None, config_path: str | None = None,
               output: Path | None = None) -> dict[str, Any]:
    """Replay a log; returns the comparison (and writes ``output`` when given or when counterfactual)."""
    from vtol_companion.control.factory import build_controllers
    from vtol_companion.mavlink_adapter import decode_frame
    from vtol_companion.runtime.config import load_config, with_overrides
    from vtol_companion.runtime.session import build_core

    recorded_cfg = _config_from_log(log)
    cfg = load_config(config_path) if config_path else recorded_cfg
    if controller:
        cfg = with_overrides(cfg, run__controller=controller)
    same = cfg == recorded_cfg
    # Only what shapes the commands matters for "same": the link/recorder sections do not.
    same_control = (cfg.run.controller, cfg.run.reference, cfg.run.airframe, cfg.loop.rate_hz, cfg.controller,
                    cfg.failsafe, cfg.altitude_hold, cfg.link.sysid) == (
        recorded_cfg.run.controller, recorded_cfg.run.reference, recorded_cfg.run.airframe,
        recorded_cfg.loop.rate_hz, recorded_cfg.controller, recorded_cfg.failsafe, recorded_cfg.altitude_hold,
        recorded_cfg.link.sysid)
    airframe = _airframe(log, recorded_cfg) if cfg.run.airframe == recorded_cfg.run.airframe else None

    rx, loop, recorded = _read_inputs(log)
    live: dict[int, tuple[str, int | None]] = {}
    if same_control:
        for t, c in recorded.items():
            status = c.get("mpc_status")
            if status is None and str(c.get("reason", "")).startswith("mpc:"):
                status = str(c["reason"])[4:]  # older logs: only the fallback reason carries the MPC status
                c = {**c, "mpc_iterations": None}
            if status in CLOCK_DEPENDENT:
                live[t] = (status, c.get("mpc_iterations"))

    supervisor = build_controllers(airframe or _airframe(log, cfg), cfg.loop.rate_hz, cfg.controller,
                                   primary=cfg.run.controller)
    mpc = getattr(supervisor, "mpc", None)
    solver = getattr(mpc, "_solver", None)
    if solver is not None:
        solver.update_settings(time_limit=1e10)  # the wall clock is not an input of a replay (see module doc)
    outcomes = RecordedOutcomes(live, mpc)
    if mpc is not None:
        supervisor.injector = outcomes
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
        out_path = output or log.path.with_name(log.path.name.removesuffix(".part").removesuffix(".mcap")
                                                + f"-replay-{cfg.run.controller}.mcap")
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
    rec = FlightRecorder(path, metadata=meta, attachments=dict(log.attachments))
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
        lines.append(f"live MPC outcomes that depended on the clock: {r['live_clock_dependent_outcomes']} "
                     f"({r['reproduced_by_iteration_count']} reproduced at the recorded iteration count, "
                     f"{r['live_time_limits_reimposed']} time-outs re-imposed)")
    if r["output"]:
        lines.append(f"wrote {r['output']}")
    return "\n".join(lines)


__all__ = ["RecordedOutcomes", "format_replay", "replay_log"]
