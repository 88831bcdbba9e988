"""`vtol-log export FILE --format csv [-o DIR]`: one CSV per decoded (JSON) topic.

Columns: ``log_time_ns, publish_time_ns`` then every field, nested objects flattened with dots
(``message.rollspeed``) and arrays with an index (``motor_cmd_norm[0]``), in first-seen order. Null
(NaN when recorded) is an empty cell. Raw ``/mavlink/rx|tx`` frames are bytes, not fields: they are not
exported (their decoded twins are, on ``/mavlink/<sys>/<comp>/<MSG>``).
"""

from __future__ import annotations

import csv
import re
from pathlib import Path
from typing import Any

from vtol_companion.errors import LogError
from vtol_companion.recorder import LogReader

FORMATS = ("csv",)


def flatten(payload: Any, prefix: str = "", out: dict[str, Any] | None = None) -> dict[str, Any]:
    out = {} if out is None else out
    if isinstance(payload, dict):
        for k, v in payload.items():
            flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    elif isinstance(payload, list):
        for i, v in enumerate(payload):
            flatten(v, f"{prefix}[{i}]", out)
    else:
        out[prefix or "value"] = payload
    return out


def csv_name(topic: str) -> str:
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", topic.strip("/")) or "root"
    return f"{name}.csv"


def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)  # shortest round-trip repr: no precision lost
    return v


def export_csv(log: LogReader, out_dir: Path) -> dict[str, dict[str, Any]]:
    """Write the CSVs; return ``{topic: {"path", "rows", "columns"}}``."""
    # Two passes per file would double the decode time; instead buffer the flattened rows per topic.
    rows: dict[str, list[tuple[int, int, dict]]] = {}
    columns: dict[str, dict[str, None]] = {}
    for topic, log_ns, pub_ns, payload in log.messages():
        if not isinstance(payload, dict):
            continue
        flat = flatten(payload)
        rows.setdefault(topic, []).append((log_ns, pub_ns, flat))
        cols = columns.setdefault(topic, {})
        for k in flat:
            if k not in cols:
                cols[k] = None
    if not rows:
        raise LogError(f"{log.path}: no decoded (JSON) topics to export")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"cannot create output directory {out_dir}: {exc.strerror or exc}") from exc
    result: dict[str, dict[str, Any]] = {}
    used: set[str] = set()
    for topic in sorted(rows):
        name = csv_name(topic)
        while name in used:  # two topics that sanitise to the same name
            name = name[:-4] + "_.csv"
        used.add(name)
        path = out_dir / name
        cols = list(columns[topic])
        try:
            with open(path, "w", newline="", encoding="utf-8") as f:
                w = csv.writer(f)
                w.writerow(["log_time_ns", "publish_time_ns", *cols])
                for log_ns, pub_ns, flat in rows[topic]:
                    w.writerow([log_ns, pub_ns, *(_cell(flat.get(c)) for c in cols)])
        except OSError as exc:
            raise LogError(f"cannot write {path}: {exc.strerror or exc}") from exc
        result[topic] = {"path": str(path), "rows": len(rows[topic]), "columns": len(cols) + 2}
    return result
