"""MCAP flight recorder (a writer process, or thread, fed without blocking the caller) and the matching reader.

:func:`open_recorder` builds a recorder; :func:`open_log` reads a log. Layout of a log: docs/logs.md. The
controller's topic names and payloads: :mod:`vtol_companion.topics`.
"""

from typing import Any

from vtol_companion.recorder.base import RAW_ENCODING, RAW_TOPICS, STATUS_TOPIC, WRITERS, FlightRecorder, check_writer
from vtol_companion.recorder.reader import LogReader, TopicInfo, open_log
from vtol_companion.recorder.writer import ThreadFlightRecorder
from vtol_companion.recorder.writer_process import ProcessFlightRecorder

# What a run embeds in its log (vtol_companion.runtime.session writes them, log replay reads them).
METADATA_NAME = "vtol_companion.run"  # MCAP metadata record: version, config (TOML), airframe, controller...
CONFIG_ATTACHMENT = "config.toml"
AIRFRAME_ATTACHMENT = "airframe.toml"


def open_recorder(path: Any, *, writer: str = "process", **kwargs: Any) -> FlightRecorder:
    """A flight recorder for ``path`` (not started): ``writer="process"`` (the default: a writer process,
    which still finishes the log when the controller dies) or ``"thread"`` (a writer thread in this process;
    needed for an ``opener`` or ``clock_ns`` that cannot be pickled). Other arguments: :class:`FlightRecorder`.
    """
    cls = ThreadFlightRecorder if check_writer(writer) == "thread" else ProcessFlightRecorder
    return cls(path, **kwargs)


__all__ = [
    "AIRFRAME_ATTACHMENT",
    "CONFIG_ATTACHMENT",
    "METADATA_NAME",
    "RAW_ENCODING",
    "RAW_TOPICS",
    "STATUS_TOPIC",
    "WRITERS",
    "FlightRecorder",
    "LogReader",
    "ProcessFlightRecorder",
    "ThreadFlightRecorder",
    "TopicInfo",
    "open_log",
    "open_recorder",
]
