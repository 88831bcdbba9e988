"""The run configuration: one TOML file (``vtol_companion/configs/default.toml`` documents every field).

Tables: ``[run]`` (airframe, controller, reference, duration), ``[link]``, ``[loop]``, ``[failsafe]``,
``[altitude_hold]``, ``[takeoff]``, ``[recorder]`` and ``[controller]`` (handed to
:meth:`vtol_companion.control.config.ControllerConfig.from_dict`). Each table is a frozen dataclass checked
once here; a missing field takes its default, an unknown or ill-typed field is a :class:`ConfigError` that
names ``table.field`` and the value. CLI options override single fields through :func:`with_overrides`.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vtol_companion.control.config import ControllerConfig, layered_controller_config
from vtol_companion.errors import ConfigError

if TYPE_CHECKING:
    from vtol_companion.airframe import Airframe

CONTROLLERS = ("mpc", "lqr")
CONTROLLER_FIELDS = tuple(sorted(f.name for f in fields(ControllerConfig)))
PROFILES = ("hil", "px4", "px4-legacy")
RECORDER_WRITERS = ("process", "thread")  # vtol_companion.recorder.WRITERS (not imported: config stays light)


def _coerce(table: str, key: str, value: Any, default: Any) -> Any:
    where = f"{table}.{key}"
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}: must be a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported value {value!r}")  # pragma: no cover - every field is typed


def _table(cls: type, table: str, d: Any) -> Any:
    if d is None:
        return cls()
    if not isinstance(d, dict):
        raise ConfigError(f"{table}: must be a table, got {d!r}")
    known = {f.name: f for f in fields(cls)}
    for key in d:
        if key not in known:
            raise ConfigError(f"{table}.{key}: is not a known field (known: {', '.join(known)})")
    return cls(**{k: _coerce(table, k, v, known[k].default) for k, v in d.items()})


def _require(cond: bool, table: str, name: str, value: Any, why: str) -> None:
    if not cond:
        raise ConfigError(f"{table}.{name}: {why}, got {value!r}")


@dataclass(frozen=True)
class RunSection:
    airframe: str = "f450"  # built-in name or path of an airframe TOML file
    controller: str = "mpc"  # "mpc" (with LQR fallback) or "lqr" (LQR only)
    reference: str = ""  # reference spec NAME=VALUE@T,... (runtime/reference.py; empty: hover)
    duration_s: float = 0.0  # seconds of control; 0 = until SIGINT/SIGTERM
    excite: str = ""  # identification excitation instead of the reference: "all" or axes "roll,pitch,yaw"
    excite_seed: int = 0  # seed of the excitation's phases

    def __post_init__(self) -> None:
        _require(self.controller in CONTROLLERS, "run", "controller", self.controller, "must be mpc or lqr")
        axes = [a.strip() for a in self.excite.split(",") if a.strip()]
        _require(all(a in ("all", "roll", "pitch", "yaw") for a in axes), "run", "excite", self.excite,
                 "must be 'all' or a comma-separated subset of roll, pitch, yaw")
        _require(not (axes and self.reference.strip()), "run", "excite", self.excite,
                 "and run.reference exclude each other (the excitation is the reference)")
        _require(self.duration_s >= 0, "run", "duration_s", self.duration_s, "must be >= 0")
        _require(bool(self.airframe), "run", "airframe", self.airframe, "must not be empty")


@dataclass(frozen=True)
class LinkSection:
    connect: str = ""  # connection string: udpin:/udpout:/tcp:HOST:PORT or /dev/DEVICE,BAUD
    sysid: int = 0  # the vehicle's MAVLink system id; 0 = learn it from the autopilot's HEARTBEAT
    output: str = "hil"  # output profile: hil | px4 | px4-legacy
    arm: bool = True  # arm before control and disarm after; false = someone else arms (bench, RC)
    connect_timeout_s: float = 10.0  # wait this long for the autopilot's HEARTBEAT and first ATTITUDE
    command_timeout_s: float = 0.5  # COMMAND_ACK wait per attempt
    command_retries: int = 3  # attempts per COMMAND_LONG before giving up
    local_position_rate_hz: float = 50.0  # LOCAL_POSITION_NED request (altitude hold); 0 = do not request
    truth_rate_hz: float = 0.0  # HIL_STATE_QUATERNION request: a simulator's ground truth, for the log; 0 = none
    signing_key: str = ""  # MAVLink 2 signing key file (docs/signing.md); empty = no signing
    disable_streams: str = "ATTITUDE_QUATERNION"  # comma-separated streams to switch off (unused, cost CPU/link)
    rate_check_window_s: float = 2.0  # window of the ATTITUDE rate check
    rate_min_fraction: float = 0.9  # re-request ATTITUDE when the measured rate stays below this fraction

    def __post_init__(self) -> None:
        _require(self.output in PROFILES, "link", "output", self.output, f"must be one of {', '.join(PROFILES)}")
        _require(0 <= self.sysid <= 255, "link", "sysid", self.sysid, "must be in 0..255")
        _require(self.connect_timeout_s > 0, "link", "connect_timeout_s", self.connect_timeout_s, "must be > 0")
        _require(self.command_timeout_s > 0, "link", "command_timeout_s", self.command_timeout_s, "must be > 0")
        _require(self.command_retries >= 1, "link", "command_retries", self.command_retries, "must be >= 1")
        _require(
            self.local_position_rate_hz >= 0,
            "link",
            "local_position_rate_hz",
            self.local_position_rate_hz,
            "must be >= 0",
        )
        _require(self.truth_rate_hz >= 0, "link", "truth_rate_hz", self.truth_rate_hz, "must be >= 0")
        _require(self.rate_check_window_s > 0, "link", "rate_check_window_s", self.rate_check_window_s, "must be > 0")
        _require(
            0 < self.rate_min_fraction <= 1, "link", "rate_min_fraction", self.rate_min_fraction, "must be in (0, 1]"
        )


@dataclass(frozen=True)
class LoopSection:
    rate_hz: float = 250.0  # control rate; ATTITUDE is requested at this rate
    spin_margin_s: float = 0.0003  # sleep until this long before each deadline, then spin (sleep overshoot)
    max_late_ticks: int = 2  # when the loop falls this many periods behind, skip to the next deadline
    timer_slack_ns: int = 1  # the loop thread's Linux timer slack during run() (default 50 us); 0: leave it
    realtime_priority: int = 0  # SCHED_FIFO priority of the loop thread during run() (1-99); 0: normal

    def __post_init__(self) -> None:
        _require(10.0 <= self.rate_hz <= 2000.0, "loop", "rate_hz", self.rate_hz, "must be in [10, 2000]")
        _require(
            0 <= self.timer_slack_ns <= 50_000_000, "loop", "timer_slack_ns", self.timer_slack_ns, "must be in [0, 5e7]"
        )
        _require(
            0 <= self.realtime_priority <= 99, "loop", "realtime_priority", self.realtime_priority, "must be in [0, 99]"
        )
        _require(
            0 <= self.spin_margin_s < 1.0 / self.rate_hz,
            "loop",
            "spin_margin_s",
            self.spin_margin_s,
            "must be in [0, period)",
        )
        _require(self.max_late_ticks >= 1, "loop", "max_late_ticks", self.max_late_ticks, "must be >= 1")


@dataclass(frozen=True)
class FailsafeSection:
    telemetry_timeout_s: float = 0.1  # no ATTITUDE for longer than this -> failsafe
    hold_s: float = 2.0  # first hold a level hover command this long (telemetry may come back)...
    disarm: bool = True  # ...then command idle and, if true, request disarm
    # The vehicle's measured roll or pitch beyond this for attitude_limit_s: the controller has lost it, and the
    # run hands the motors back to the autopilot (only with a hand-back: without one nobody else would fly it).
    # 60 deg is PX4's failure detector threshold (FD_FAIL_R, FD_FAIL_P); 0 turns the check off.
    attitude_limit_deg: float = 60.0
    attitude_limit_s: float = 0.1

    def __post_init__(self) -> None:
        _require(
            self.telemetry_timeout_s > 0, "failsafe", "telemetry_timeout_s", self.telemetry_timeout_s, "must be > 0"
        )
        _require(self.hold_s >= 0, "failsafe", "hold_s", self.hold_s, "must be >= 0")
        _require(
            0 <= self.attitude_limit_deg < 180,
            "failsafe", "attitude_limit_deg", self.attitude_limit_deg, "must be in [0, 180) (0: off)",
        )
        _require(self.attitude_limit_s >= 0, "failsafe", "attitude_limit_s", self.attitude_limit_s, "must be >= 0")


HANDBACK_MODES = ("hold", "land")


@dataclass(frozen=True)
class HandbackSection:
    enabled: bool = True  # end every run that armed by handing the motors to the autopilot (hil and px4)
    mode: str = "hold"  # the autopilot's mode first: "hold" (then Land after hold_s) or "land"
    hold_s: float = 5.0  # in hold this long, then Land (the autopilot lands and disarms)
    relay_s: float = 60.0  # longest hand-back: relaying the autopilot's Motor outputs onto the rotors
    mirror_first_output: int = 0  # 1-based output carrying Motor 1 (PWM_MAIN_FUNCi = 101); 0: n_rotors + 1
    follow_tolerance_us: float = 25.0  # rotor outputs within this of the Motor outputs: the autopilot drives
    watchdog: bool = True  # a process of its own hands back when the controller dies (runtime/watchdog.py)
    watchdog_hang_s: float = 2.0  # no control tick this long: the controller is hung, killed, handed back

    def __post_init__(self) -> None:
        _require(self.mode in HANDBACK_MODES, "handback", "mode", self.mode, "must be hold or land")
        _require(self.hold_s >= 0, "handback", "hold_s", self.hold_s, "must be >= 0")
        _require(self.relay_s > 0, "handback", "relay_s", self.relay_s, "must be > 0")
        _require(
            0 <= self.mirror_first_output <= 16,
            "handback",
            "mirror_first_output",
            self.mirror_first_output,
            "must be in 0..16",
        )
        tol = self.follow_tolerance_us
        _require(tol > 0, "handback", "follow_tolerance_us", tol, "must be > 0")


@dataclass(frozen=True)
class AltitudeHoldSection:
    enabled: bool = True  # hold the altitude at which control started while the thrust reference is 1 (hover)
    natural_frequency_radps: float = 1.0  # of the altitude PD loop (well below the rotor lag's 1/tau ~ 9 rad/s)
    damping: float = 1.0  # damping ratio of that loop
    max_correction: float = 0.3  # clamp on the thrust correction, fraction of hover thrust
    tilt_compensation: bool = True  # divide the collective by cos(roll) cos(pitch) (clamped at the tilt limit)
    position_timeout_s: float = 0.5  # LOCAL_POSITION_NED older than this is not used

    def __post_init__(self) -> None:
        t = "altitude_hold"
        _require(self.natural_frequency_radps > 0, t, "natural_frequency_radps", self.natural_frequency_radps, "> 0")
        _require(self.damping > 0, t, "damping", self.damping, "must be > 0")
        _require(0 <= self.max_correction <= 1, t, "max_correction", self.max_correction, "must be in [0, 1]")
        _require(self.position_timeout_s > 0, t, "position_timeout_s", self.position_timeout_s, "must be > 0")


@dataclass(frozen=True)
class TakeoffSection:
    """Take-off from the ground and landing under the companion's control (runtime/phases.py)."""

    altitude_m: float = 0.0  # climb to this height above the start before the reference; 0 = no take-off
    land: bool = False  # end the run by descending to the ground and disarming there
    spool_up_s: float = 1.0  # on the ground: collective ramp from 0 to spool_thrust
    spool_thrust: float = 0.9  # fraction of hover thrust at the end of the spool-up
    climb_rate_mps: float = 1.0  # altitude setpoint ramp up
    settle_s: float = 1.0  # hold at the take-off altitude this long before the reference starts
    descent_rate_mps: float = 0.5  # altitude setpoint ramp down
    touchdown_speed_mps: float = 0.15  # touchdown: slower than this,
    touchdown_lag_m: float = 0.3  # this far above the descending setpoint (the ground holds it up),
    touchdown_height_m: float = 0.3  # this close to the ground (the take-off's, else the local origin's)
    touchdown_s: float = 0.5  # for this long
    landing_timeout_s: float = 60.0  # a descent that has not touched down after this ends the run

    def __post_init__(self) -> None:
        t = "takeoff"
        _require(0 <= self.altitude_m <= 100, t, "altitude_m", self.altitude_m, "must be in [0, 100]")
        _require(self.spool_up_s >= 0, t, "spool_up_s", self.spool_up_s, "must be >= 0")
        _require(0 <= self.spool_thrust <= 1, t, "spool_thrust", self.spool_thrust, "must be in [0, 1]")
        for name in ("climb_rate_mps", "descent_rate_mps", "touchdown_speed_mps", "touchdown_s"):
            _require(getattr(self, name) > 0, t, name, getattr(self, name), "must be > 0")
        for name in ("settle_s", "touchdown_lag_m", "touchdown_height_m"):
            _require(getattr(self, name) >= 0, t, name, getattr(self, name), "must be >= 0")
        _require(self.landing_timeout_s > 0, t, "landing_timeout_s", self.landing_timeout_s, "must be > 0")


@dataclass(frozen=True)
class RecorderSection:
    enabled: bool = True
    path: str = ""  # explicit file (FILE.mcap); empty = DIRECTORY/flight-YYYYmmdd-HHMMSS.mcap
    directory: str = "logs"  # where per-flight logs go when path is empty
    keep: int = 20  # rotation: keep the newest N flight logs in directory (0 = keep all)
    queue_size: int = 65536  # recorder queue; overflow drops are counted in the log
    flush_interval_s: float = 1.0  # close the open chunk this often: a SIGKILL loses at most about this much
    writer: str = "process"  # "process": JSON/MCAP work in a writer process (off the loop's GIL); "thread"

    def __post_init__(self) -> None:
        _require(self.writer in RECORDER_WRITERS, "recorder", "writer", self.writer, "must be process or thread")
        _require(self.keep >= 0, "recorder", "keep", self.keep, "must be >= 0")
        _require(self.queue_size >= 64, "recorder", "queue_size", self.queue_size, "must be >= 64")
        _require(self.flush_interval_s > 0, "recorder", "flush_interval_s", self.flush_interval_s, "must be > 0")


_SECTIONS = {
    "run": RunSection,
    "link": LinkSection,
    "loop": LoopSection,
    "failsafe": FailsafeSection,
    "handback": HandbackSection,
    "altitude_hold": AltitudeHoldSection,
    "takeoff": TakeoffSection,
    "recorder": RecorderSection,
}


PX4_MIN_SPOOL_UP_S = 0.5


@dataclass(frozen=True)
class RunConfig:
    run: RunSection = field(default_factory=RunSection)
    link: LinkSection = field(default_factory=LinkSection)
    loop: LoopSection = field(default_factory=LoopSection)
    failsafe: FailsafeSection = field(default_factory=FailsafeSection)
    handback: HandbackSection = field(default_factory=HandbackSection)
    altitude_hold: AltitudeHoldSection = field(default_factory=AltitudeHoldSection)
    takeoff: TakeoffSection = field(default_factory=TakeoffSection)
    recorder: RecorderSection = field(default_factory=RecorderSection)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    # the [controller] fields this config sets itself: on an airframe (:meth:`on_airframe`) they win over the
    # airframe file's own [controller] tuning, and every other field takes the airframe's value or the default.
    # Not compared: two configs are equal when they fly alike (to_toml writes every field, so a loaded log's
    # config sets them all). Set a controller with with_controller, not dataclasses.replace: a replaced
    # controller keeps the old field list, and an airframe's tuning would then win over the new values
    controller_given: tuple[str, ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        # the px4 take-off gate needs ACTUATOR_OUTPUT_STATUS to show the spool-up ramp's last commands (sent and
        # shown within 0.5 s of the climb): a shorter spool-up refuses every take-off
        t = self.takeoff
        if self.link.output == "px4" and t.altitude_m > 0 and t.spool_up_s < PX4_MIN_SPOOL_UP_S:
            raise ConfigError(
                f"takeoff.spool_up_s: must be >= {PX4_MIN_SPOOL_UP_S:g} s with link.output = \"px4\" (the take-off "
                f"gate checks ACTUATOR_OUTPUT_STATUS against the spool-up's commands), got {t.spool_up_s!r}"
            )

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunConfig:
        if not isinstance(d, dict):
            raise ConfigError(f"config: must be a table, got {d!r}")
        known = [*_SECTIONS, "controller"]
        for key in d:
            if key not in known:
                raise ConfigError(f"{key}: is not a known table (known: {', '.join(known)})")
        kwargs: dict[str, Any] = {name: _table(sec, name, d.get(name)) for name, sec in _SECTIONS.items()}
        kwargs["controller"] = ControllerConfig.from_dict(d.get("controller"))
        kwargs["controller_given"] = tuple(sorted(d.get("controller") or {}))
        return cls(**kwargs)

    def with_controller(self, controller: ControllerConfig) -> RunConfig:
        """This config flying exactly ``controller`` (every field set: an airframe's tuning no longer applies)."""
        return replace(self, controller=controller, controller_given=CONTROLLER_FIELDS)

    def on_airframe(self, airframe: Airframe) -> RunConfig:
        """This config with its controller resolved on ``airframe``: the defaults, then the airframe file's
        ``[controller]`` tuning, then this config's own ``[controller]`` fields. The result sets every field
        (a log embeds it, so a replay rebuilds that controller whatever the airframe file says later)."""
        own = self.controller.to_dict()
        table = {k: own[k] for k in self.controller_given}
        resolved = layered_controller_config(airframe.controller_tuning, airframe.path or airframe.name, table)
        return self.with_controller(resolved)

    def to_dict(self) -> dict[str, Any]:
        out = {name: asdict(getattr(self, name)) for name in _SECTIONS}
        out["controller"] = self.controller.to_dict()
        return out

    def to_toml(self) -> str:
        """The effective config as TOML (embedded in every log so replay needs nothing else)."""
        lines: list[str] = []
        for table, values in self.to_dict().items():
            lines.append(f"[{table}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in values.items())
            lines.append("")
        return "\n".join(lines)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"config: cannot write {v!r} as TOML")  # pragma: no cover


def loads_config(text: str, source: str = "config") -> RunConfig:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML ({exc})") from None
    return RunConfig.from_dict(data)


def preset_names() -> tuple[str, ...]:
    """The run configs built into the package (``vtol_companion/configs/NAME.toml``), by name."""
    return tuple(sorted(f.name[:-5] for f in resources.files("vtol_companion.configs").iterdir()
                        if f.name.endswith(".toml")))


def preset_text(name: str) -> str:
    return resources.files("vtol_companion.configs").joinpath(f"{name}.toml").read_text(encoding="utf-8")


def default_config_text() -> str:
    return preset_text("default")


def config_text(path: str | Path) -> tuple[str, str]:
    """(text, source name) of ``--config PATH``: a file, or a built-in preset by name (a file of that name
    wins). Raises ConfigError naming the path when it is neither."""
    p = Path(path)
    if not p.is_file() and str(path) in preset_names():
        return preset_text(str(path)), f"preset {path}"
    try:
        return p.read_text(encoding="utf-8"), str(p)
    except FileNotFoundError:
        raise ConfigError(f"--config {p}: file not found (built-in presets: {', '.join(preset_names())})") from None
    except OSError as exc:
        raise ConfigError(f"--config {p}: cannot read ({exc.strerror})") from None


def load_config(path: str | Path | None = None) -> RunConfig:
    """The embedded default (documented in default.toml), a built-in preset by name (``px4-sih``) or a file;
    a file or preset overrides only what it sets."""
    if path is None:
        return loads_config(default_config_text(), "default.toml")
    return loads_config(*config_text(path))


def with_overrides(cfg: RunConfig, **overrides: Any) -> RunConfig:
    """Override single fields: keys are ``table__field`` (e.g. ``loop__rate_hz=500``); None means 'not given'."""
    by_table: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        if value is None:
            continue
        table, _, name = key.partition("__")
        if table not in _SECTIONS or name not in {f.name for f in fields(_SECTIONS[table])}:
            raise ConfigError(f"override {key}: unknown field")
        by_table.setdefault(table, {})[name] = value
    out = cfg
    for table, values in by_table.items():
        sec = getattr(out, table)
        coerced = {k: _coerce(table, k, v, getattr(_SECTIONS[table](), k)) for k, v in values.items()}
        out = replace(out, **{table: replace(sec, **coerced)})
    return out
