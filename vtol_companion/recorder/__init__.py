"""MCAP flight recorder (a writer process, or thread, fed without blocking the caller) and the matching reader.

Layout of a log: DESIGN.md §5 and docs/logs.md.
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

# Controller topics (DESIGN.md §5); the runtime writes them with FlightRecorder.record().
TOPIC_STATE = "/ctrl/state"
TOPIC_REFERENCE = "/ctrl/reference"
TOPIC_COMMAND = "/ctrl/command"
TOPIC_SOLVE = "/ctrl/solve"
TOPIC_MODE = "/ctrl/mode"
TOPIC_LOOP = "/ctrl/loop"
# Link topics; the runtime loop writes them.
TOPIC_LINK_STATUS = "/link/status"
TOPIC_LINK_COMMAND = "/link/command"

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
    "TOPIC_COMMAND",
    "TOPIC_LINK_COMMAND",
    "TOPIC_LINK_STATUS",
    "TOPIC_LOOP",
    "TOPIC_MODE",
    "TOPIC_REFERENCE",
    "TOPIC_SOLVE",
    "TOPIC_STATE",
    "WRITERS",
    "FlightRecorder",
    "LogReader",
    "ProcessFlightRecorder",
    "ThreadFlightRecorder",
    "TopicInfo",
    "open_log",
]
