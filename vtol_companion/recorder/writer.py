"""The writer-thread engine of the flight recorder (``writer="thread"``; also what the writer process runs).

The loop's calls append to a deque (no lock, no wait). A writer thread pops in small batches (so it never
holds the GIL for long while the loop wants to run), JSON-encodes and adds each message, closes the open
chunk about every ``flush_interval_ns`` (a SIGKILL loses at most that much) and fsyncs every
``fsync_interval_ns``. The file is written as ``NAME.mcap.part`` and renamed after ``finish()``, so a file
without ``.part`` is always finished and indexed. A disk error never reaches the loop: the recorder marks
itself failed, keeps the error text in :meth:`~ThreadFlightRecorder.stats`, cuts the file back to its last
complete record and the caller keeps flying. ``/recorder/status`` is written every flush and at close.
"""

from __future__ import annotations

import collections
import errno
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from vtol_companion import __version__
from vtol_companion.errors import LogError
from vtol_companion.recorder.base import KIND_JSON, KIND_RAW, RAW_ENCODING, STATUS_TOPIC, FlightRecorder, Opener
from vtol_companion.recorder.mcap_fast import message_appender
from vtol_companion.recorder.schema import encode_json, schema_bytes

PROFILE = ""  # no well-known MCAP profile fits MAVLink + JSON; Foxglove reads json channels without one
LIBRARY = f"vtol-companion/{__version__}"

_BATCH = 16  # items per GIL-holding burst of the writer thread (~0.1-0.2 ms: bounds how long the loop can
# wait for the GIL after waking; ~50k items/s throughput, 10x a 500 Hz loop's load)
_BACKLOG = 4096  # queue depth above which the writer works in larger bursts
_BATCH_BACKLOG = 256
_POLL_S = 0.005  # writer wake-up period when idle
_UINT32 = 1 << 32


def _media_type(name: str) -> str:
    suffix = name.rsplit(".", 1)[-1].lower() if "." in name else ""
    return {
        "toml": "application/toml",
        "json": "application/json",
        "txt": "text/plain",
        "yaml": "application/yaml",
        "yml": "application/yaml",
    }.get(suffix, "application/octet-stream")


def _default_clock() -> Callable[[], int]:
    # Unix epoch anchored once and advanced by the monotonic clock (docs/conventions.md: Time).
    anchor = time.time_ns() - time.monotonic_ns()
    return lambda: anchor + time.monotonic_ns()


def _describe(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.errno is not None:
        name = errno.errorcode.get(exc.errno, str(exc.errno))
        return f"{name}: {exc.strerror or exc}"
    return f"{type(exc).__name__}: {exc}"


class ThreadFlightRecorder(FlightRecorder):
    """The writer-thread engine; arguments as :class:`~vtol_companion.recorder.base.FlightRecorder`."""

    WRITER = "thread"

    def _setup(self, clock_ns: Callable[[], int] | None, opener: Opener | None) -> None:
        self._clock = clock_ns or _default_clock()
        self._opener: Opener = opener or (lambda p: open(p, "wb"))  # noqa: SIM115 - closed by the writer thread

        self._queue: collections.deque = collections.deque()
        self._enqueued = 0
        self._dropped = 0
        self._dropped_upstream = 0  # inside the writer process: what the producer side dropped (its pipe)
        # Inside the writer process, set by its main thread: batches that did not unpickle (their items are
        # lost; counted in errors too) and the text of the first such error or of a crash of that process.
        self._undecodable_batches = 0
        self._upstream_error: str | None = None
        self._high_water = 0
        self._batch = _BATCH  # items per burst; the writer process raises it (no control loop shares its GIL)
        # Written by the writer thread only.
        self._written = 0
        self._errors = 0
        self._bytes = 0
        self._good_offset = 0  # end of the last complete record known to be in the file (after a flush)
        self._error: str | None = None
        self._failed = False
        self._flush_supported = hasattr(Writer, "flush")
        self._finished_ok = False
        self._last_log_time_ns: int | None = None

        self._stream: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._add_message: Callable[[int, int, bytes, int, int], None] | None = None  # (mcap_fast.py)
        self._thread: threading.Thread | None = None
        self._inline = False  # start(threaded=False): the caller's thread writes (the writer process)
        self._next_flush_ns = 0
        self._next_fsync_ns = 0
        self._stop = threading.Event()
        self._accepting = False
        self._closed = False
        self._result: Path | None = None
        self._channels: dict[str, int] = {}
        self._sequences: dict[int, int] = {}
        self._raw_schema_id = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self, threaded: bool = True) -> None:
        """Open ``NAME.mcap.part``, write header, metadata and attachments, start the writer thread.

        ``threaded=False`` (the writer process) starts no thread: the caller writes with :meth:`write_inline`
        and :meth:`service`, on its own thread. Raises :class:`LogError` naming the path when it cannot be
        created or written.
        """
        if self._thread is not None or self._inline or self._closed:
            raise LogError(f"recorder {self.path}: start() called twice")
        try:
            self.part_path.parent.mkdir(parents=True, exist_ok=True)
            self._stream = self._opener(self.part_path)
            self._writer = Writer(self._stream, chunk_size=self._chunk_size, compression=CompressionType.ZSTD)
            self._writer.start(profile=PROFILE, library=LIBRARY)
            now = self._clock()
            recorder_meta = {
                "software_version": __version__,
                "library": LIBRARY,
                "started_unix_ns": str(now),
                "queue_size": str(self._queue_size),
                "flush_interval_ns": str(self._flush_interval_ns),
                "chunk_size": str(self._chunk_size),
            }
            self._writer.add_metadata("recorder", recorder_meta)
            for name, record in self._metadata.items():
                self._writer.add_metadata(name, record)
            for name, data in self._attachments.items():
                self._writer.add_attachment(
                    create_time=now, log_time=now, name=name, media_type=_media_type(name), data=data
                )
            self._stream.flush()
            self._bytes = self._good_offset = self._stream.tell()
            self._add_message = message_appender(self._writer) or self._writer.add_message
        except OSError as exc:
            self._close_stream_quietly()
            raise LogError(f"cannot write flight log {self.part_path}: {_describe(exc)}") from exc
        self._accepting = True
        now = time.monotonic_ns()
        self._next_flush_ns = now + self._flush_interval_ns
        self._next_fsync_ns = now + self._fsync_interval_ns
        if not threaded:
            self._inline = True
            return
        self._thread = threading.Thread(target=self._run, name="flight-recorder", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 60.0) -> Path | None:
        """Drain the queue, ``finish()``, fsync, rename ``.part`` to the final name; idempotent.

        Returns the finished file's path, the ``.part`` path when the recorder failed and could not finish
        (the data written so far is kept), or ``None`` if it was never started. Not from a signal handler:
        call it from the thread that records (a handler sets a flag the loop checks).
        """
        if self._closed:
            return self._result
        self._closed = True
        self._accepting = False
        if self._inline:
            self._finish()
            return self._rename()
        if self._thread is None:
            return None
        self._stop.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            # The disk is hung; leave the thread (daemon) and report what exists.
            self._error = self._error or f"writer thread did not finish within {timeout_s} s"
            self._failed = True
            self._result = self.part_path if self.part_path.exists() else None
            return self._result
        return self._rename()

    def _rename(self) -> Path | None:
        """After the finish: ``.part`` -> the final name (or the ``.part`` path of a failed log)."""
        if self._finished_ok:
            try:
                os.replace(self.part_path, self.path)
                self._fsync_dir(self.path.parent)
                self._result = self.path
            except OSError as exc:
                self._error = self._error or f"rename {self.part_path} -> {self.path}: {_describe(exc)}"
                self._failed = True
                self._result = self.part_path if self.part_path.exists() else None
        else:
            self._result = self.part_path if self.part_path.exists() else None
        return self._result

    # ------------------------------------------------------------------ producer side (non-blocking)
    def _put(self, item: tuple) -> None:
        # No lock: deque.append/len are atomic under the GIL and only producers write these counters (exact
        # with one producer thread, the control loop; approximate if several threads record concurrently).
        q = self._queue
        if not self._accepting or len(q) >= self._queue_size:
            self._dropped += 1
            return
        q.append(item)
        self._enqueued += 1
        depth = len(q)
        if depth > self._high_water:
            self._high_water = depth

    def stats(self) -> dict[str, Any]:
        """Counters: enqueued, written, dropped, high_water, queue_depth, bytes, errors, undecodable_batches
        (process writer only: shipments the writer process could not unpickle), failed, error."""
        enqueued, dropped, high_water = self._enqueued, self._dropped + self._dropped_upstream, self._high_water
        return {
            "enqueued": enqueued,
            "written": self._written,
            "dropped": dropped,
            "high_water": high_water,
            "queue_depth": len(self._queue),
            "queue_size": self._queue_size,
            "bytes": self._bytes,
            "errors": self._errors + self._undecodable_batches,
            "undecodable_batches": self._undecodable_batches,
            "failed": self._failed,
            "error": self._error or self._upstream_error,
            "flush_supported": self._flush_supported,
        }

    # ------------------------------------------------------------------ writer thread
    def write_inline(self, items: list[tuple]) -> None:
        """Write ``items`` now, on the caller's thread (after ``start(threaded=False)``), counted as the queue
        would count them (without a queue: ``queue_depth`` and ``high_water`` stay 0), then :meth:`service`."""
        if not self._accepting:
            self._dropped += len(items)
            return
        self._enqueued += len(items)
        if not self._failed:
            write = self._write_item
            for item in items:
                write(item)
        self.service()

    def service(self) -> None:
        """The periodic work that is due: ``/recorder/status`` and a chunk flush every ``flush_interval_ns``, an
        fsync every ``fsync_interval_ns``."""
        now = time.monotonic_ns()
        if not self._failed and now >= self._next_flush_ns:
            self._write_status(final=False)
            self._flush()
            self._next_flush_ns = now + self._flush_interval_ns
        if not self._failed and now >= self._next_fsync_ns:
            self._fsync()
            self._next_fsync_ns = now + self._fsync_interval_ns

    def _run(self) -> None:
        try:
            while True:
                stopping = self._stop.is_set()
                more = self._write_batch()
                self.service()
                if stopping and not more:
                    break
                if self._failed and stopping:
                    break
                # Yield the GIL between bursts; sleep longer when idle.
                self._stop.wait(0.0002 if more else _POLL_S)
        finally:
            self._finish()

    def _write_batch(self) -> bool:
        """Write up to _BATCH queued items; return True when more are waiting."""
        q = self._queue
        # Small bursts normally; when a backlog builds up, catch up faster (dropping is worse than jitter).
        batch = self._batch if len(q) < _BACKLOG else max(self._batch, _BATCH_BACKLOG)
        for _ in range(batch):
            try:
                item = q.popleft()
            except IndexError:
                return False
            if self._failed:
                continue  # the file is gone; the loss is visible as enqueued - written
            self._write_item(item)
        return bool(q)

    def _write_item(self, item: tuple, count: bool = True) -> None:
        kind, key, payload, log_time_ns, publish_time_ns = item
        try:
            if kind == KIND_RAW:
                channel_id = self._channel(key, RAW_ENCODING, None)
                data = payload
            elif kind == KIND_JSON:
                channel_id = self._channel(key, "json", payload)
                data = encode_json(payload)
            else:
                sysid, compid, msg_name, seq = key
                fields = payload  # (the codec's field dicts carry no mavpackettype; a caller's dict may)
                if "mavpackettype" in payload:
                    fields = {k: v for k, v in payload.items() if k != "mavpackettype"}
                body = {
                    "header": {"system_id": int(sysid), "component_id": int(compid), "sequence": int(seq)},
                    "message": {"type": msg_name, **fields},
                }
                channel_id = self._channel(f"/mavlink/{int(sysid)}/{int(compid)}/{msg_name}", "json", body)
                data = encode_json(body)
        except (TypeError, ValueError, AttributeError) as exc:
            # A payload we cannot serialise is the caller's bug, not a disk failure: count it, keep recording.
            self._errors += 1
            if self._error is None:
                self._error = f"unserialisable payload on {key}: {exc}"
            return
        seq_no = self._sequences[channel_id]
        self._sequences[channel_id] = (seq_no + 1) % _UINT32
        publish = log_time_ns if publish_time_ns is None else publish_time_ns
        try:
            self._add_message(channel_id, int(log_time_ns), data, int(publish), seq_no)
        except OSError as exc:
            self._fail(exc)
            return
        if count:
            self._written += 1
            if self._last_log_time_ns is None or log_time_ns > self._last_log_time_ns:
                self._last_log_time_ns = int(log_time_ns)

    def _channel(self, topic: str, encoding: str, first_payload: dict | None) -> int:
        channel_id = self._channels.get(topic)
        if channel_id is not None:
            return channel_id
        if encoding == RAW_ENCODING:
            schema_id = 0  # opaque bytes: no schema (MCAP allows schema 0 for self-describing encodings)
        else:
            schema_id = self._writer.register_schema(
                name=topic.strip("/").replace("/", ".") or "root",
                encoding="jsonschema",
                data=schema_bytes(first_payload, topic),
            )
        channel_id = self._writer.register_channel(topic=topic, message_encoding=encoding, schema_id=schema_id)
        self._channels[topic] = channel_id
        self._sequences[channel_id] = 0
        return channel_id

    def _status_payload(self, final: bool) -> dict:
        s = self.stats()
        return {
            "enqueued": s["enqueued"],
            "written": s["written"],
            "dropped": s["dropped"],
            "high_water": s["high_water"],
            "queue_depth": s["queue_depth"],
            "bytes": s["bytes"],
            "errors": s["errors"],
            "undecodable_batches": s["undecodable_batches"],
            "error": s["error"] or "",
            "final": final,
        }

    def _write_status(self, final: bool) -> None:
        # Stamp the status with the newest log time written so far, so it sits on the caller's time axis
        # (whatever epoch the caller uses); before any message, the recorder's own clock.
        now = self._last_log_time_ns if self._last_log_time_ns is not None else self._clock()
        # Status is written directly (not queued) so it is present even when the queue is full.
        self._write_item((KIND_JSON, STATUS_TOPIC, self._status_payload(final), now, now), count=False)

    def _flush(self) -> None:
        try:
            if self._flush_supported:
                self._writer.flush()
            else:
                self._stream.flush()  # older mcap: chunks close at chunk_size only
            self._bytes = self._good_offset = self._stream.tell()
        except OSError as exc:
            self._fail(exc)

    def _fsync(self) -> None:
        try:
            self._stream.flush()
            os.fsync(self._stream.fileno())
        except OSError as exc:  # includes io.UnsupportedOperation (a stream without a file descriptor)
            if exc.errno is not None:
                self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        if not self._failed:
            self._failed = True
            self._error = f"disk error writing {self.part_path}: {_describe(exc)}"
        self._errors += 1

    def _finish(self) -> None:
        if self._writer is None:
            return
        if not self._failed:
            self._write_status(final=True)
            try:
                self._writer.finish()
                self._fsync()
                self._bytes = self._stream.tell()
                self._finished_ok = not self._failed
            except OSError as exc:
                self._fail(exc)
        self._close_stream_quietly()
        if self._failed:
            self._cut_back()

    def _cut_back(self) -> None:
        """After a disk error, cut the file back to the last complete, flushed record.

        ``finish()`` is not attempted after a failed write: the write may have left a partial record, and a
        summary written after it would index data that never reached the disk (a corrupt file). Cut back,
        the ``.part`` file is a clean truncated MCAP that the streaming reader reads to its end.
        """
        try:
            fd = os.open(self.part_path, os.O_WRONLY)
        except OSError:
            return
        try:
            if os.fstat(fd).st_size > self._good_offset:
                os.ftruncate(fd, self._good_offset)
            os.fsync(fd)
        except OSError:
            pass
        finally:
            os.close(fd)

    def _close_stream_quietly(self) -> None:
        if self._stream is not None:
            try:
                self._stream.close()
            except OSError as exc:
                if not self._failed:
                    self._fail(exc)
            self._stream = None

    @staticmethod
    def _fsync_dir(directory: Path) -> None:
        try:
            fd = os.open(directory, os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(fd)
        except OSError:
            pass
        finally:
            os.close(fd)
