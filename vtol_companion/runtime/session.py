"""Wiring: a RunConfig -> airframe, controllers, core, link, adapter, recorder and loop (and back down).

``vtol-companion run``, ``demo`` and the loop benchmark all go through :func:`open_session`; log replay
rebuilds the identical core with :func:`build_core` from the config embedded in the log
(:data:`METADATA_NAME` metadata, ``config.toml`` attachment).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vtol_companion import __version__
from vtol_companion.airframe import Airframe, load_airframe
from vtol_companion.errors import ConfigError, LogError
from vtol_companion.recorder import AIRFRAME_ATTACHMENT, CONFIG_ATTACHMENT, METADATA_NAME
from vtol_companion.runtime.config import RunConfig
from vtol_companion.runtime.core import ControlCore
from vtol_companion.runtime.handback import PROFILES as HANDBACK_PROFILES
from vtol_companion.runtime.loop import ControlLoop
from vtol_companion.runtime.loop_types import LoopSettings, RunResult
from vtol_companion.runtime.phases import FlightPhases
from vtol_companion.runtime.reference import ReferenceSchedule

LOG_PREFIX = "flight-"
# The flush interval (1 s) closes the flight recorder's chunks, not their size: at 500 Hz 256 KiB chunks
# closed ~4 times a second, and the MCAP writer keeps one ~1.5 KB chunk index per chunk in memory until the
# summary is written at close (0.36 MiB/min of RSS growth in tools/soak.py). 4 MiB holds > 1 s of a flight.
RECORDER_CHUNK_SIZE = 4 << 20


def build_core(cfg: RunConfig, airframe: Airframe | None = None, controller: Any = None,
               log: Callable[[str], None] | None = None) -> ControlCore:
    """The pure control core exactly as a run with ``cfg`` builds it (replay calls this too); ``log`` hears why
    the estimate is numpy's where ``estimator_kernel = "auto"`` could not use the compiled one."""
    from vtol_companion.control.factory import build_controllers  # sympy at start-up only

    airframe = airframe or load_airframe(cfg.run.airframe)
    rate_hz = cfg.loop.rate_hz
    if controller is None:
        controller = build_controllers(airframe, rate_hz, cfg.controller, primary=cfg.run.controller, log=log)
    return ControlCore(
        airframe,
        rate_hz,
        controller,
        _schedule(cfg, airframe),
        failsafe=cfg.failsafe,
        altitude_hold=cfg.altitude_hold,
        vehicle_sysid=cfg.link.sysid,
        controller_name=cfg.run.controller,
        phases=FlightPhases(cfg.takeoff),
        hand_back_on_expiry=cfg.handback.enabled and cfg.link.output in HANDBACK_PROFILES,
    )


def _schedule(cfg: RunConfig, airframe: Airframe) -> Any:
    """The reference of a run: the spec, or the identification excitation designed from the airframe file."""
    if not cfg.run.excite:
        return ReferenceSchedule.from_spec(cfg.run.reference)
    from vtol_companion.identification.excitation import ExcitationSchedule, design_excitation, parse_axes

    design = design_excitation(airframe, cfg.loop.rate_hz, parse_axes(cfg.run.excite),
                               duration_s=cfg.run.duration_s, seed=cfg.run.excite_seed)
    return ExcitationSchedule(design)


def log_path_for(cfg: RunConfig, now_s: float | None = None) -> Path:
    if cfg.recorder.path:
        return Path(cfg.recorder.path)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(time.time() if now_s is None else now_s))
    return Path(cfg.recorder.directory) / f"{LOG_PREFIX}{stamp}.mcap"


def rotate_logs(directory: Path, keep: int) -> list[Path]:
    """Delete all but the newest ``keep`` flight logs (``flight-*.mcap``) in ``directory``; returns deleted."""
    if keep <= 0 or not directory.is_dir():
        return []
    logs = sorted(directory.glob(f"{LOG_PREFIX}*.mcap"), key=lambda p: (p.stat().st_mtime, p.name))
    doomed = logs[:-keep] if len(logs) > keep else []
    for p in doomed:
        p.unlink(missing_ok=True)
    return doomed


def run_metadata(cfg: RunConfig, airframe: Airframe) -> dict[str, dict[str, str]]:
    return {
        METADATA_NAME: {
            "version": __version__,
            "config_toml": cfg.to_toml(),
            "airframe": airframe.name,
            "controller": cfg.run.controller,
            "rate_hz": repr(cfg.loop.rate_hz),
            "reference": cfg.run.reference,
            "output": cfg.link.output,
            "connect": cfg.link.connect,
        }
    }


def _airframe_bytes(airframe: Airframe) -> bytes:
    if airframe.path:
        try:
            return Path(airframe.path).read_bytes()
        except OSError:
            pass
    import json

    return json.dumps(airframe.to_dict(), indent=2).encode()


def _extra_streams(cfg: RunConfig) -> dict[str, float]:
    from vtol_companion.mavlink.codec import message_id

    streams: dict[str, float] = {}
    if cfg.link.local_position_rate_hz > 0:
        streams["LOCAL_POSITION_NED"] = cfg.link.local_position_rate_hz
    if cfg.link.truth_rate_hz > 0:
        streams["HIL_STATE_QUATERNION"] = cfg.link.truth_rate_hz
    for name in (n.strip() for n in cfg.link.disable_streams.split(",")):
        if name:
            try:
                message_id(name)
            except ConfigError:
                raise ConfigError(f"link.disable_streams: {name!r} is not a MAVLink message") from None
            if name == "ATTITUDE":
                raise ConfigError("link.disable_streams: ATTITUDE is what the controller flies on")
            streams[name] = 0.0
    return streams


@dataclass
class Session:
    cfg: RunConfig
    airframe: Airframe
    core: ControlCore
    adapter: Any
    loop: ControlLoop
    recorder: Any
    log_path: Path | None
    watchdog: Any = None

    def run(self) -> RunResult:
        return self.loop.run()

    def close(self) -> Path | None:
        """Close link and recorder (idempotent); rotate the log directory. Returns the finished log."""
        final = None
        if self.watchdog is not None:
            self.watchdog.close()  # released by the loop when its run ended cleanly; else it takes over
        with contextlib.suppress(OSError):
            self.adapter.close()
        if self.recorder is not None:
            final = self.recorder.close()
            if not self.cfg.recorder.path:
                rotate_logs(Path(self.cfg.recorder.directory), self.cfg.recorder.keep)
            self.recorder = None
        return final


def open_session(
    cfg: RunConfig,
    *,
    on_event: Callable[[str], None] | None = None,
    on_status: Callable[[dict], None] | None = None,
    keep_ticks: bool = False,
    controller: Any = None,
) -> Session:
    """Build everything for one run; raises ConfigError/LinkError/LogError with one clear line."""
    from vtol_companion.mavlink.adapter import AdapterConfig, MavlinkAdapter
    from vtol_companion.mavlink.links import UdpLink, open_link, parse_connection

    if not cfg.link.connect:
        raise ConfigError("link.connect: no connection given (use --connect URL)")
    parse_connection(cfg.link.connect)  # a bad URL fails before the (slower) controller build
    signing_key = None
    if cfg.link.signing_key:
        from vtol_companion.security import load_signing_key

        signing_key = load_signing_key(cfg.link.signing_key)  # ConfigError naming the file and the problem
    airframe = load_airframe(cfg.run.airframe)
    cfg = cfg.on_airframe(airframe)  # the airframe file's [controller] tuning under the config's own fields
    core = build_core(cfg, airframe, controller, log=on_event)
    link = open_link(cfg.link.connect)
    try:
        adapter_cfg = AdapterConfig(
            sysid=cfg.link.sysid,
            profile=cfg.link.output,
            rate_hz=cfg.loop.rate_hz,
            command_timeout_ns=round(cfg.link.command_timeout_s * 1e9),
            command_retries=cfg.link.command_retries,
            rate_check_window_ns=round(cfg.link.rate_check_window_s * 1e9),
            rate_min_fraction=cfg.link.rate_min_fraction,
            extra_streams_hz=_extra_streams(cfg),
            signing_key=signing_key,
        )
        adapter = MavlinkAdapter(link, airframe, adapter_cfg)
        recorder = None
        log_path = None
        if cfg.recorder.enabled:
            from vtol_companion.recorder import open_recorder

            log_path = log_path_for(cfg)
            try:
                log_path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise LogError(
                    f"recorder: cannot create the log directory {log_path.parent} ({exc.strerror or exc})"
                ) from None
            metadata = run_metadata(cfg, airframe)
            # which estimate ran ("c" or "numpy": the two agree to ~1e-13, not bit for bit): replay uses the same
            metadata[METADATA_NAME]["estimator_kernel"] = getattr(core.controller, "estimator_kernel", "numpy")
            metadata[METADATA_NAME]["mpc_kernel"] = getattr(core.controller, "mpc_kernel", "numpy")
            if signing_key is not None:  # the fingerprint only: the key never goes into a log
                metadata[METADATA_NAME]["signing_key_fingerprint_sha256"] = signing_key.fingerprint
            recorder = open_recorder(
                log_path,
                metadata=metadata,
                attachments={CONFIG_ATTACHMENT: cfg.to_toml().encode(), AIRFRAME_ATTACHMENT: _airframe_bytes(airframe)},
                queue_size=cfg.recorder.queue_size,
                flush_interval_ns=round(cfg.recorder.flush_interval_s * 1e9),
                chunk_size=RECORDER_CHUNK_SIZE,
                writer=cfg.recorder.writer,
            )
            recorder.start()
    except BaseException:
        link.close()
        raise
    settings = LoopSettings(
        rate_hz=cfg.loop.rate_hz,
        spin_margin_ns=round(cfg.loop.spin_margin_s * 1e9),
        max_late_ticks=cfg.loop.max_late_ticks,
        timer_slack_ns=cfg.loop.timer_slack_ns,
        realtime_priority=cfg.loop.realtime_priority,
        duration_ns=round(cfg.run.duration_s * 1e9),
        arm=cfg.link.arm,
        connect_timeout_ns=round(cfg.link.connect_timeout_s * 1e9),
        core_error_hold_ns=round(cfg.failsafe.hold_s * 1e9),
        handback=cfg.handback if cfg.handback.enabled and cfg.link.output in HANDBACK_PROFILES else None,
    )
    loop = ControlLoop(
        core, adapter, settings, recorder=recorder, keep_ticks=keep_ticks, on_event=on_event, on_status=on_status
    )
    watchdog = None
    if settings.handback is not None and cfg.handback.watchdog and isinstance(link, UdpLink):
        from vtol_companion.runtime.watchdog import Watchdog, watchdog_settings

        try:
            watchdog = Watchdog(link, watchdog_settings(cfg, airframe, log_path, cfg.link.sysid))
            (on_event or (lambda _m: None))(f"hand-back watchdog: pid {watchdog.pid}")
        except OSError as exc:  # the run goes on; only a death of the controller is then not covered
            (on_event or (lambda _m: None))(f"warning: hand-back watchdog not started ({exc})")
    loop.watchdog = watchdog
    return Session(cfg, airframe, core, adapter, loop, recorder, log_path, watchdog)
