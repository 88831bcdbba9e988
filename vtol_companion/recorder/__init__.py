"""MCAP flight recorder (a writer process, or thread, fed without blocking the caller) and the matching reader.

Layout of a log: docs/logs.md. The controller's topic names and payloads: :mod:`vtol_companion.topics`.
"""

from vtol_companion.recorder.reader import LogReader, TopicInfo, open_log
from vtol_companion.recorder.writer import (
    RAW_ENCODING,
    RAW_TOPICS,
    STATUS_TOPIC,
    WRITERS,
    FlightRecorder,
    ThreadFlightRecorder,
)
from vtol_companion.recorder.writer_process import ProcessFlightRecorder

# What a run embeds in its log (vtol_companion.runtime.session writes them, log replay reads them).
METADATA_NAME = "vtol_companion.run"  # MCAP metadata record: version, config (TOML), airframe, controller...
CONFIG_ATTACHMENT = "config.toml"
AIRFRAME_ATTACHMENT = "airframe.toml"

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
]
