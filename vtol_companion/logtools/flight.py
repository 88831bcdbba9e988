"""A flight log as numpy arrays: the controller topics per tick on one time axis.

The time axis is each record's ``publish_time`` (the tick instant) in seconds after the first tick, so the
state, reference, command and solve of one tick line up exactly. Field names are those of
:mod:`vtol_companion.topics`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vtol_companion.airframe import Airframe, load_airframe, parse_airframe
from vtol_companion.errors import ConfigError, LogError
from vtol_companion.recorder import STATUS_TOPIC, LogReader
from vtol_companion.topics import TOPIC_COMMAND, TOPIC_LOOP, TOPIC_MODE, TOPIC_REFERENCE, TOPIC_SOLVE, TOPIC_STATE

CTRL_TOPICS = (TOPIC_STATE, TOPIC_REFERENCE, TOPIC_COMMAND, TOPIC_SOLVE, TOPIC_MODE, TOPIC_LOOP, STATUS_TOPIC)
AXES = ("roll", "pitch", "yaw")
RATE_FIELDS = {"roll": "p_radps", "pitch": "q_radps", "yaw": "r_radps"}
REF_FIELDS = {"roll": "roll_rate_radps", "pitch": "pitch_rate_radps", "yaw": "yaw_rate_radps"}



def beside_log(log_path: Path, suffix: str) -> Path:
    """The default output next to a log: ``flight.mcap`` (or ``flight.mcap.part``) -> ``flight<suffix>``."""
    return log_path.with_name(log_path.name.removesuffix(".part").removesuffix(".mcap") + suffix)

@dataclass
class Table:
    """One topic as columns: times (ns) plus one list per field (values as recorded, None for null)."""

    topic: str
    log_time_ns: np.ndarray
    publish_time_ns: np.ndarray
    rows: list[dict]

    def __len__(self) -> int:
        return len(self.rows)

    def has(self, name: str) -> bool:
        return any(name in r for r in self.rows)

    def number(self, name: str) -> np.ndarray:
        """A numeric column (NaN where missing or null)."""
        out = np.full(len(self.rows), np.nan)
        for i, r in enumerate(self.rows):
            v = r.get(name)
            if isinstance(v, bool):
                out[i] = float(v)
            elif isinstance(v, int | float):
                out[i] = v
        return out

    def vector(self, name: str) -> np.ndarray:
        """A list-valued column as a 2-D array (rows x width of the widest entry), NaN-padded."""
        width = max((len(r.get(name) or ()) for r in self.rows), default=0)
        out = np.full((len(self.rows), width), np.nan)
        for i, r in enumerate(self.rows):
            v = r.get(name) or ()
            for j, x in enumerate(v):
                if isinstance(x, int | float):
                    out[i, j] = x
        return out

    def text(self, name: str) -> list[str]:
        return ["" if r.get(name) is None else str(r.get(name)) for r in self.rows]


def _empty(topic: str) -> Table:
    return Table(topic, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), [])


@dataclass
class Flight:
    """Controller topics of one log, with ``t_s`` helpers relative to the first tick."""

    log: LogReader
    tables: dict[str, Table]
    t0_ns: int
    airframe: Airframe | None
    airframe_note: str = ""
    notes: list[str] = field(default_factory=list)

    def table(self, topic: str) -> Table:
        return self.tables.get(topic) or _empty(topic)

    def t_s(self, topic: str) -> np.ndarray:
        return (self.table(topic).publish_time_ns - self.t0_ns) / 1e9  # division: exact for grid ticks

    @property
    def attitude_max_rad(self) -> float:
        return self.airframe.attitude_max_rad if self.airframe else math.radians(35.0)

    @property
    def end_ns(self) -> int:
        ends = [int(t.publish_time_ns[-1]) for t in self.tables.values() if len(t)]
        return max(ends) if ends else self.t0_ns


def airframe_from_log(log: LogReader) -> tuple[Airframe | None, str]:
    """The airframe the flight used: the ``airframe.toml`` attachment, else the name in the metadata."""
    for name, data in log.attachments.items():
        if name.endswith(".toml") and "airframe" in name:
            try:
                return parse_airframe(data.decode("utf-8"), origin=f"{log.path}:{name}"), f"attachment {name}"
            except (ConfigError, UnicodeDecodeError):
                continue  # e.g. a JSON dump of an airframe that had no file: try the metadata
    meta = log.metadata.get("airframe", {})
    for key in ("toml", "text"):
        if meta.get(key):
            try:
                return parse_airframe(meta[key], origin=f"{log.path}:metadata airframe.{key}"), "metadata airframe"
            except ConfigError:
                break
    names = [meta.get("name"), meta.get("path"), *(r.get("airframe") for r in log.metadata.values())]
    for value in names:
        if value:
            try:
                return load_airframe(value), f"metadata airframe {value!r}"
            except ConfigError:
                continue
    return None, "no airframe in the log (attitude limit assumed 35 deg)"


def load_flight(log: LogReader, topics: tuple[str, ...] = CTRL_TOPICS) -> Flight:
    """Read the controller topics of a log into tables (one streaming pass)."""
    rows: dict[str, list[dict]] = {t: [] for t in topics}
    times: dict[str, tuple[list[int], list[int]]] = {t: ([], []) for t in topics}
    for topic, log_ns, pub_ns, payload in log.messages(topics):
        if not isinstance(payload, dict):
            continue
        rows[topic].append(payload)
        times[topic][0].append(log_ns)
        times[topic][1].append(pub_ns)
    tables = {
        t: Table(t, np.asarray(times[t][0], dtype=np.int64), np.asarray(times[t][1], dtype=np.int64), rows[t])
        for t in topics
        if rows[t]
    }
    starts = [int(tables[t].publish_time_ns[0]) for t in (TOPIC_STATE, TOPIC_REFERENCE, TOPIC_COMMAND)
              if t in tables]
    if not starts:
        starts = [int(t.publish_time_ns.min()) for t in tables.values() if len(t)]
    t0 = min(starts) if starts else 0
    airframe, note = airframe_from_log(log)
    return Flight(log=log, tables=tables, t0_ns=t0, airframe=airframe, airframe_note=note)


def require_controller_topics(flight: Flight, command: str) -> None:
    if TOPIC_STATE not in flight.tables and TOPIC_COMMAND not in flight.tables:
        raise LogError(f"{flight.log.path}: no {TOPIC_STATE} or {TOPIC_COMMAND} messages; "
                       f"'{command}' needs a log recorded by vtol-companion")


def percentiles(values: Any, qs: tuple[float, ...] = (50, 99)) -> dict[str, float | None]:
    arr = np.asarray(values, dtype=float)
    arr = arr[np.isfinite(arr)]
    if arr.size == 0:
        return {f"p{int(q)}": None for q in qs} | {"max": None, "mean": None, "n": 0}
    out: dict[str, float | None] = {f"p{int(q)}": float(np.percentile(arr, q)) for q in qs}
    out["max"] = float(arr.max())
    out["mean"] = float(arr.mean())
    out["n"] = int(arr.size)
    return out
