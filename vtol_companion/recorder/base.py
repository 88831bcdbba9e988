"""The flight recorder's API, shared by its two writers: what the control loop calls, and the validation.

Every call from the loop (:meth:`FlightRecorder.raw`, :meth:`~FlightRecorder.decoded`,
:meth:`~FlightRecorder.record`) only appends to a bounded buffer and never blocks; what does not fit is
dropped and counted. The writers (``writer.py``: a thread; ``writer_process.py``: a process, the default)
serialise, compress and write; docs/logs.md describes the file and how each writer finishes it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import IO, Self

from vtol_companion.errors import ConfigError

RAW_TOPICS = {"rx": "/mavlink/rx", "tx": "/mavlink/tx"}
RAW_ENCODING = "x-mavlink2"
STATUS_TOPIC = "/recorder/status"

# The kinds of queued item: (kind, key, payload, log_time_ns, publish_time_ns)
KIND_RAW = 0
KIND_JSON = 1
KIND_DECODED = 2

Opener = Callable[[Path], IO[bytes]]

WRITERS = ("process", "thread")


def check_writer(writer: object) -> str:
    if writer not in WRITERS:
        raise ConfigError(f"recorder writer={writer!r}: must be one of {', '.join(map(repr, WRITERS))}")
    return str(writer)


class FlightRecorder:
    """Record MAVLink frames, decoded messages and controller topics to one MCAP file.

    The base of the two writers: :func:`vtol_companion.recorder.open_recorder` builds one. Both take the
    arguments below and have the same methods and :meth:`stats` keys.

    Parameters
    ----------
    path
        Final file name (``flight.mcap``); data goes to ``flight.mcap.part`` until :meth:`close`.
    metadata
        ``{name: {key: value}}`` string maps written as MCAP metadata records at :meth:`start`
        (run config, airframe, software version, seed, ...).
    attachments
        ``{file_name: bytes}`` written as MCAP attachments at :meth:`start` (e.g. ``config.toml``).
    queue_size
        Bound of the in-memory queue; messages arriving while it is full are dropped and counted.
    flush_interval_ns
        How often the open chunk is closed and written (bounds the loss on SIGKILL) and the status written.
    chunk_size
        Uncompressed chunk size at which a chunk is closed even between flushes.
    fsync_interval_ns
        How often the file is fsynced (bounds the loss on power failure).
    clock_ns
        Clock for the recorder's own records (status, metadata time); default: Unix epoch anchored once and
        advanced by the monotonic clock.
    opener
        Opens the ``.part`` file for binary writing (tests inject failing files); default ``open(p, "wb")``.
    """

    WRITER = ""  # "thread" / "process": set by each subclass

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        metadata: dict[str, dict[str, str]] | None = None,
        attachments: dict[str, bytes] | None = None,
        queue_size: int = 65536,
        flush_interval_ns: int = 1_000_000_000,
        chunk_size: int = 256 * 1024,
        fsync_interval_ns: int = 5_000_000_000,
        clock_ns: Callable[[], int] | None = None,
        opener: Opener | None = None,
    ) -> None:
        # The one constructor of both writers: validate and keep the shared arguments (same ConfigError
        # messages), then let the subclass set itself up.
        self.path = Path(path)
        if self.path.name.endswith(".part"):
            raise ConfigError(f"recorder path {str(self.path)!r}: must not end in .part (added while writing)")
        self.part_path = self.path.with_name(self.path.name + ".part")
        for name, value, low in (
            ("queue_size", queue_size, 1),
            ("flush_interval_ns", flush_interval_ns, 1_000_000),
            ("chunk_size", chunk_size, 1024),
            ("fsync_interval_ns", fsync_interval_ns, 1_000_000),
        ):
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ConfigError(f"recorder {name}={value!r}: must be an integer >= {low}")
        self._metadata = self._check_metadata(metadata or {})
        self._attachments = self._check_attachments(attachments or {})
        self._queue_size = queue_size
        self._flush_interval_ns = flush_interval_ns
        self._fsync_interval_ns = fsync_interval_ns
        self._chunk_size = chunk_size
        self._setup(clock_ns, opener)

    def _setup(self, clock_ns: Callable[[], int] | None, opener: Opener | None) -> None:
        raise NotImplementedError  # each writer sets itself up

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        raise NotImplementedError

    def close(self, timeout_s: float = 60.0) -> Path | None:
        raise NotImplementedError

    # ------------------------------------------------------------------ producer side (non-blocking)
    def _put(self, item: tuple) -> None:
        raise NotImplementedError

    def _put_many(self, items: list[tuple]) -> None:
        for item in items:
            self._put(item)

    def record_tick(
        self,
        rx: list[tuple[bytes, int, int, str, dict, int]],
        rx_tx: list[bytes],
        tx: list[bytes],
        records: tuple[tuple[str, dict], ...],
        rx_log_ns: int,
        tx_log_ns: int,
        publish_ns: int,
    ) -> None:
        """One control tick's items in one call, in the order the single calls would put them: per received
        frame ``(raw, sysid, compid, msg_name, fields, seq)`` its :meth:`raw` and :meth:`decoded`, the frames
        sent while receiving (``rx_tx``), all at ``rx_log_ns``; then the frames sent after (``tx``) and the
        ``(topic, payload)`` records (published at ``publish_ns``) at ``tx_log_ns``. The loop records ~9
        items a tick: one call instead of two per item."""
        items: list[tuple] = []
        rx_topic, tx_topic = RAW_TOPICS["rx"], RAW_TOPICS["tx"]
        for raw, sysid, compid, msg_name, fields, seq in rx:
            items.append((KIND_RAW, rx_topic, bytes(raw), rx_log_ns, rx_log_ns))
            items.append((KIND_DECODED, (sysid, compid, msg_name, seq), fields, rx_log_ns, rx_log_ns))
        for buf in rx_tx:
            items.append((KIND_RAW, tx_topic, bytes(buf), rx_log_ns, rx_log_ns))
        for buf in tx:
            items.append((KIND_RAW, tx_topic, bytes(buf), tx_log_ns, tx_log_ns))
        for topic, payload in records:
            items.append((KIND_JSON, topic, payload, tx_log_ns, publish_ns))
        self._put_many(items)

    def raw(self, direction: str, frame: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Record one MAVLink frame exactly as on the wire; ``direction`` is ``"rx"`` or ``"tx"``."""
        topic = RAW_TOPICS.get(direction)
        if topic is None:
            raise ConfigError(f"recorder raw direction {direction!r}: expected 'rx' or 'tx'")
        # bytes() copies: pymavlink hands out bytearrays it may reuse.
        self._put((KIND_RAW, topic, bytes(frame), log_time_ns, publish_time_ns))

    def decoded(
        self,
        sysid: int,
        compid: int,
        msg_name: str,
        message: dict,
        seq: int,
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """Record one decoded MAVLink message on ``/mavlink/<sys>/<comp>/<MSG>`` ({header, message})."""
        self._put((KIND_DECODED, (sysid, compid, msg_name, seq), message, log_time_ns, publish_time_ns))

    def record(self, topic: str, payload: dict, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Record a JSON payload on any topic (schema derived from the topic's first payload).

        The payload is serialised later (by the writer thread, or pickled at the process writer's next
        shipment, within ~20 ms): do not mutate it after the call.
        """
        self._put((KIND_JSON, topic, payload, log_time_ns, publish_time_ns))

    # ------------------------------------------------------------------ validation
    @staticmethod
    def _check_metadata(metadata: dict) -> dict[str, dict[str, str]]:
        if not isinstance(metadata, dict):
            raise ConfigError(f"recorder metadata: expected a dict of dicts, got {type(metadata).__name__}")
        out: dict[str, dict[str, str]] = {}
        for name, record in metadata.items():
            if not isinstance(name, str) or not isinstance(record, dict):
                raise ConfigError(f"recorder metadata {name!r}: expected {{str: {{str: str}}}}")
            for key, value in record.items():
                if not isinstance(key, str) or not isinstance(value, str):
                    raise ConfigError(f"recorder metadata {name}.{key}={value!r}: keys and values must be strings")
            out[name] = dict(record)
        return out

    @staticmethod
    def _check_attachments(attachments: dict) -> dict[str, bytes]:
        if not isinstance(attachments, dict):
            raise ConfigError(f"recorder attachments: expected a dict, got {type(attachments).__name__}")
        out: dict[str, bytes] = {}
        for name, data in attachments.items():
            if not isinstance(name, str) or not name:
                raise ConfigError(f"recorder attachment name {name!r}: must be a non-empty string")
            if isinstance(data, str):
                data = data.encode("utf-8")
            if not isinstance(data, bytes | bytearray):
                raise ConfigError(f"recorder attachment {name!r}: expected bytes, got {type(data).__name__}")
            out[name] = bytes(data)
        return out
