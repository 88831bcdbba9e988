"""MCAP flight recorder (writer thread fed by a bounded, non-blocking queue) and the matching reader.

Layout of a log: DESIGN.md §5 and docs/logs.md.
"""

from vtol_companion.recorder.reader import LogReader, TopicInfo, open_log
from vtol_companion.recorder.writer import RAW_ENCODING, RAW_TOPICS, STATUS_TOPIC, FlightRecorder

# Controller topics (DESIGN.md §5); the runtime writes them with FlightRecorder.record().
TOPIC_STATE = "/ctrl/state"
TOPIC_REFERENCE = "/ctrl/reference"
TOPIC_COMMAND = "/ctrl/command"
TOPIC_SOLVE = "/ctrl/solve"
TOPIC_MODE = "/ctrl/mode"
TOPIC_LOOP = "/ctrl/loop"

__all__ = [
    "RAW_ENCODING",
    "RAW_TOPICS",
    "STATUS_TOPIC",
    "TOPIC_COMMAND",
    "TOPIC_LOOP",
    "TOPIC_MODE",
    "TOPIC_REFERENCE",
    "TOPIC_SOLVE",
    "TOPIC_STATE",
    "FlightRecorder",
    "LogReader",
    "TopicInfo",
    "open_log",
]
