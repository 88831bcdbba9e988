"""What identification reads from a flight log: commands per tick, rate and attitude samples, vertical motion.

* **commands**: ``/ctrl/command`` ``motor_cmd_norm`` (c in [0, 1], rotor-speed set point over omega_max) at
  the instant the command left (its ``log_time``), held until the next one (what the vehicle was told);
  :func:`_lockstep_times` gives the alternative timing of a vehicle in lockstep with the commands (a
  lockstep simulator advances one period per command, whenever it comes);
* **rates and attitude**: the vehicle's decoded ``ATTITUDE`` frames at their vehicle instant
  (``time_boot_ms``) put on the host clock by :func:`vehicle_clock_offset`. The loop drains frames only at
  its ticks, so the drain instant (``log_time``) would add up to a tick of jitter;
* **vertical motion**: ``LOCAL_POSITION_NED`` ``vz`` on the same clock.

Only the span in which the controller flew (modes ``mpc``/``lqr``) is used. Times are seconds from the first
controlled tick.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vtol_companion.airframe import Airframe
from vtol_companion.errors import LogError
from vtol_companion.recorder import AIRFRAME_ATTACHMENT, METADATA_NAME, LogReader
from vtol_companion.topics import TOPIC_COMMAND, TOPIC_REFERENCE

FLYING_MODES = ("mpc", "lqr")
FLY_PHASE = "fly"


@dataclass(frozen=True)
class FlightData:
    """Arrays for identification. ``cmd_*`` on the tick grid, ``att_*`` per ATTITUDE, ``pos_*`` per position."""

    source: str
    airframe: Airframe  # the starting file (what the flight used, unless given otherwise)
    rate_hz: float
    cmd_t_s: np.ndarray  # (K,)
    cmd_norm: np.ndarray  # (K, N)
    att_t_s: np.ndarray  # (J,)
    rates_radps: np.ndarray  # (J, 3) p, q, r body FRD
    angles_rad: np.ndarray  # (J, 3) roll, pitch, yaw
    pos_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (M,)
    vz_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (M,) NED, down positive
    airframe_toml: str = ""  # the starting file's text, when known (the writer copies its sources)
    telemetry_age_s: float = 0.0  # mean age of an ATTITUDE sample when the loop drained it (beyond the fastest)
    # the same flight timed as a vehicle in lockstep with the commands would be: (cmd_t_s, att_t_s, pos_t_s)
    lockstep: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def duration_s(self) -> float:
        if self.att_t_s.size < 2:
            return 0.0
        return float(self.att_t_s[-1] - self.att_t_s[0])


def vehicle_clock_offset(drain_ns: np.ndarray, boot_ms: np.ndarray, block_s: float = 1.0,
                         quantile: float = 2.0, step_ns: float = 2e6) -> tuple[np.ndarray, np.ndarray]:
    """(host time of each sample's vehicle instant, sample usable): ``boot + offset``.

    ``drain - boot`` is the vehicle-to-host offset plus each sample's transport delay and its wait for the
    loop's next drain (0 to one tick, bimodal when the vehicle's telemetry is phase-locked to the loop). The
    offset is constant between clock steps (a simulator re-synchronising after a stall moves it): the flight
    is cut into segments where the per-second median of ``drain - boot`` jumps by more than ``step_ns``, and
    each segment's offset is a low quantile of it, the fastest samples' floor. A constant offset keeps the
    samples' spacing exact whatever their individual waits; the floor makes the identified delay the pure
    round trip (the wait is reported apart). A sample below its segment's floor by more than 1 ms was timed
    across a step: it is not used."""
    boot_ns = boot_ms.astype(np.float64) * 1e6
    lag = drain_ns.astype(np.float64) - boot_ns
    block = np.floor((boot_ns - boot_ns[0]) / (block_s * 1e9)).astype(int)
    blocks = np.unique(block)
    med = np.array([np.median(lag[block == b]) for b in blocks])
    seg_of_block = np.concatenate([[0], np.cumsum(np.abs(np.diff(med)) > step_ns)])
    seg = seg_of_block[np.searchsorted(blocks, block)]
    offset = np.empty_like(lag)
    for k in np.unique(seg):
        sel = seg == k
        offset[sel] = np.percentile(lag[sel], quantile)
    ok = lag - offset >= -1e6
    return boot_ns + offset, ok


VEHICLE_MESSAGES = ("ATTITUDE", "LOCAL_POSITION_NED")


def _read(log: LogReader) -> dict[str, list[tuple[int, int, dict]]]:
    """One streaming pass: the commands and every autopilot's (component 1) ATTITUDE / LOCAL_POSITION_NED."""
    wanted = {TOPIC_COMMAND, TOPIC_REFERENCE} | {f"/mavlink/{s}/1/{m}" for s in range(256) for m in VEHICLE_MESSAGES}
    out: dict[str, list[tuple[int, int, dict]]] = {}
    for topic, log_ns, pub_ns, payload in log.messages(wanted):
        if isinstance(payload, dict):
            out.setdefault(topic, []).append((log_ns, pub_ns, payload))
    return out


def _vehicle_rows(topics: dict[str, list], msg: str, fields: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(drain ns, field values) of ``msg`` from the autopilot that sent the most of it."""
    names = [t for t in topics if t.endswith(f"/1/{msg}")]
    if not names:
        return np.zeros(0, dtype=np.int64), np.zeros((0, len(fields)))
    times, rows = [], []
    for log_ns, _, payload in topics[max(names, key=lambda t: len(topics[t]))]:
        m = payload.get("message", payload)
        vals = [m.get(f) for f in fields] if isinstance(m, dict) else [None]
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
            times.append(log_ns)
            rows.append(vals)
    return np.asarray(times, dtype=np.int64), np.asarray(rows, dtype=float).reshape(-1, len(fields))


def _lockstep_times(cmd_ns: np.ndarray, flying: np.ndarray, att_drain_ns: np.ndarray, att_boot_ms: np.ndarray,
                    att_keep: np.ndarray, pos_boot_ms: np.ndarray, pos_keep: np.ndarray):
    """The flight's times if the vehicle is a simulator in lockstep with the commands: each command received
    advances its clock by one period P, whenever it arrives, so command k acts over [b0 + k P, b0 + (k+1) P)
    of vehicle time and a sample's instant is its ``time_boot_ms``. P is the samples' boot-time step; b0
    follows from how many commands had been sent before each sample was drained. Seconds from the first
    controlled command, like the rest of :class:`FlightData`; None when the samples do not step evenly."""
    steps = np.diff(np.unique(att_boot_ms))
    if steps.size < 10:
        return None
    period_s = float(np.median(steps)) / 1e3
    if period_s <= 0:
        return None
    boot_s = att_boot_ms / 1e3
    n_before = np.searchsorted(cmd_ns, att_drain_ns, side="left")
    b0 = float(np.median(boot_s - n_before * period_s))
    cmd_t = b0 + period_s * np.arange(len(cmd_ns))
    t0 = cmd_t[np.argmax(flying)]
    return cmd_t - t0, boot_s[att_keep] - t0, pos_boot_ms[pos_keep] / 1e3 - t0


def _airframe_text(log: LogReader, airframe: Airframe | None) -> str:
    """The TOML text of the starting file: the given file's, else the log's attachment (if it is TOML)."""
    if airframe is not None:
        try:
            return Path(airframe.path).read_text(encoding="utf-8") if airframe.path else ""
        except OSError:
            return ""
    data = log.attachments.get(AIRFRAME_ATTACHMENT, b"")
    try:
        text = data.decode("utf-8")
        tomllib.loads(text)
    except (UnicodeDecodeError, tomllib.TOMLDecodeError):
        return ""
    return text


def load_flight_data(log: LogReader, airframe: Airframe | None = None) -> FlightData:
    """Extract :class:`FlightData` from a log; LogError when the log lacks what identification needs.

    ``airframe``: the starting file; default the one the flight used (the log's attachment)."""
    from vtol_companion.logtools.flight import airframe_from_log

    text = _airframe_text(log, airframe)
    if airframe is None:
        airframe, note = airframe_from_log(log)
        if airframe is None:
            raise LogError(f"{log.path}: {note}; give the starting airframe with --airframe")
    meta = log.metadata.get(METADATA_NAME, {})
    topics = _read(log)
    # with take-off and landing (runtime/phases.py) only the "fly" phase: on the ground, or touching it, the
    # vertical equation has a force it does not know
    phases = {p.get("tick"): p.get("phase") for _, _, p in topics.get(TOPIC_REFERENCE, []) if "phase" in p}
    cmd_ns, cmds, modes = [], [], []
    for sent_ns, _, payload in topics.get(TOPIC_COMMAND, []):
        c = payload.get("motor_cmd_norm")
        if isinstance(c, list) and len(c) == airframe.n_rotors and all(isinstance(x, int | float) for x in c):
            cmd_ns.append(sent_ns)
            cmds.append(c)
            airborne = not phases or phases.get(payload.get("tick")) == FLY_PHASE
            modes.append(payload.get("mode", "") if airborne else "")
    if not cmd_ns:
        raise LogError(f"{log.path}: no {TOPIC_COMMAND} messages with {airframe.n_rotors} motor commands; "
                       "identification needs a log recorded by vtol-companion run")
    cmd_ns_a = np.asarray(cmd_ns, dtype=np.int64)
    flying = np.isin(np.asarray(modes), FLYING_MODES)
    if not flying.any():
        raise LogError(f"{log.path}: the controller never flew (no {'/'.join(FLYING_MODES)} ticks)")
    t0_ns = int(cmd_ns_a[flying][0])
    t1_ns = int(cmd_ns_a[flying][-1])
    rate_hz = float(meta.get("rate_hz") or 0.0)
    if not rate_hz > 0:
        rate_hz = 1e9 / float(np.median(np.diff(cmd_ns_a))) if len(cmd_ns_a) > 1 else 250.0

    fields = ("time_boot_ms", "rollspeed", "pitchspeed", "yawspeed", "roll", "pitch", "yaw")
    att_ns, att = _vehicle_rows(topics, "ATTITUDE", fields)
    if att_ns.size < 2:
        raise LogError(f"{log.path}: {att_ns.size} ATTITUDE frames from the autopilot in the log")
    order = np.argsort(att[:, 0], kind="stable")  # vehicle-time order (a drain can hold two)
    att_ns, att = att_ns[order], att[order]
    att_t, timed = vehicle_clock_offset(att_ns, att[:, 0])
    keep = (att_t >= t0_ns) & (att_t <= t1_ns) & timed
    age_s = float(np.mean(att_ns[keep] - att_t[keep])) / 1e9 if keep.any() else 0.0
    pos_t = np.zeros(0)
    vz = np.zeros(0)
    pos_ns, pos = _vehicle_rows(topics, "LOCAL_POSITION_NED", ("time_boot_ms", "vz"))
    if pos_ns.size:
        pt = np.interp(pos[:, 0] * 1e6, att[:, 0] * 1e6, att_t)  # the ATTITUDE stream's clock offset
        o = np.argsort(pt, kind="stable")
        pt, pos = pt[o], pos[o]
        pk = (pt >= t0_ns) & (pt <= t1_ns)
        pos_t, vz = (pt[pk] - t0_ns) / 1e9, pos[pk, 1]
    lockstep = _lockstep_times(cmd_ns_a, flying, att_ns, att[:, 0], keep,
                               pos[:, 0] if pos_ns.size else np.zeros(0), pk if pos_ns.size else np.zeros(0, bool))
    return FlightData(
        source=str(log.path),
        airframe=airframe,
        rate_hz=rate_hz,
        cmd_t_s=(cmd_ns_a - t0_ns) / 1e9,
        lockstep=lockstep,
        cmd_norm=np.asarray(cmds, dtype=float),
        att_t_s=(att_t[keep] - t0_ns) / 1e9,
        rates_radps=att[keep][:, 1:4],
        angles_rad=att[keep][:, 4:7],
        pos_t_s=pos_t,
        vz_mps=vz,
        airframe_toml=text,
        telemetry_age_s=age_s,
    )
