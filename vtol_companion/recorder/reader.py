"""Read flight logs, finished or cut short by a crash.

Every log is read by streaming (``mcap.stream_reader.StreamReader``) in file order, which is the order the
recorder wrote it (per topic: the order of the calls). That one path reads a finished file and a truncated
one alike, so the tools behave the same on both:

* **finished**: the stream reaches the Footer and the closing magic.
* **truncated** (a crashed process, a ``.part`` file): the stream ends early or in a partial record; what
  came before is returned and :attr:`LogReader.truncated` is True.
* **corrupt**: a file that *does* end in a valid footer but cannot be streamed to it, or a file that does
  not start with the MCAP magic, raises :class:`LogError` with one line naming the file.
"""

from __future__ import annotations

import itertools
import json
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, get_chunk_data_stream

from vtol_companion.errors import LogError

MCAP_MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
_FOOTER_RECORD_LEN = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, crc

try:  # zstd errors inside a cut-off chunk
    from zstandard import ZstdError as _ZstdError
except ImportError:  # pragma: no cover - zstandard is a hard dependency
    _ZstdError = McapError

_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time; then the data


class _StreamReader(StreamReader):
    """mcap's stream without the message indexes: they are read field by field (a third of the time of reading
    a flight) and never used, since every read here streams in file order."""

    def _read_record(self, opcode: int, length: int):
        if opcode == Opcode.MESSAGE_INDEX:
            if len(self._stream.read(length)) < length:  # (no bytes at all: EndOfFile from the stream)
                raise struct.error("the file ends inside a message index")
            return None
        return super()._read_record(opcode, length)


def _chunk_data(chunk: Chunk) -> bytes:
    """A chunk's records, decompressed and checked against its CRC (as the mcap library's own split does)."""
    stream, length = get_chunk_data_stream(chunk, validate_crc=True)
    return stream.read(length)


# What a stream that ends in the middle of a record can raise: EndOfFile (McapError), a short read that
# struct cannot unpack, a chunk whose compressed bytes stop early, a CRC mismatch (ValueError).
_STREAM_ERRORS = (McapError, struct.error, _ZstdError, ValueError, UnicodeDecodeError, MemoryError, KeyError)


@dataclass
class TopicInfo:
    """Per-topic facts gathered while streaming."""

    topic: str
    message_encoding: str
    schema_name: str
    log_times_ns: list[int] = field(default_factory=list)

    def add(self, log_time_ns: int) -> None:
        self.log_times_ns.append(log_time_ns)

    @property
    def count(self) -> int:
        return len(self.log_times_ns)

    @property
    def duration_ns(self) -> int:
        return self.log_times_ns[-1] - self.log_times_ns[0] if self.log_times_ns else 0

    @property
    def rate_hz(self) -> float:
        if self.count < 2 or self.duration_ns <= 0:
            return 0.0
        return (self.count - 1) / (self.duration_ns * 1e-9)

    def to_dict(self) -> dict[str, Any]:
        times = self.log_times_ns
        intervals = sorted(b - a for a, b in itertools.pairwise(times))
        median = intervals[len(intervals) // 2] if intervals else 0
        max_gap, max_gap_at = 0, None
        for a, b in itertools.pairwise(times):
            if b - a > max_gap:
                max_gap, max_gap_at = b - a, a
        # A gap: an interval longer than three typical ones (a dropout, a stalled loop, a paused vehicle).
        gaps = sum(1 for x in intervals if median > 0 and x > 3 * median)
        return {
            "topic": self.topic,
            "encoding": self.message_encoding,
            "schema": self.schema_name,
            "count": self.count,
            "first_log_time_ns": times[0] if times else None,
            "last_log_time_ns": times[-1] if times else None,
            "duration_s": self.duration_ns * 1e-9,
            "rate_hz": self.rate_hz,
            "median_interval_s": median * 1e-9,
            "max_gap_s": max_gap * 1e-9,
            "max_gap_at_log_time_ns": max_gap_at,
            "gaps_over_3x_median": gaps,
        }


@dataclass
class _Scan:
    header: Header | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    attachment_media_types: dict[str, str] = field(default_factory=dict)
    footer_reached: bool = False
    stop_error: str | None = None


def _decode_payload(channel: Channel, data: bytes) -> dict | bytes:
    if channel.message_encoding == "json":
        try:
            return json.loads(data)
        except (ValueError, UnicodeDecodeError) as exc:
            raise LogError(f"message on {channel.topic} is not valid JSON: {exc}") from exc
    return bytes(data)


class LogReader:
    """A flight log opened for reading; see :func:`open_log`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._size = self._check_file(path)
        self._has_footer = self._ends_with_footer(path, self._size)
        scan = self._scan()
        self.header = scan.header
        self.metadata: dict[str, dict[str, str]] = scan.metadata
        self.attachments: dict[str, bytes] = scan.attachments
        self.attachment_media_types = scan.attachment_media_types
        #: True when the file has no valid end (crashed writer, .part file): read by streaming up to the cut.
        self.truncated: bool = not scan.footer_reached
        #: Why streaming stopped early (None for a finished file).
        self.truncation_reason: str | None = scan.stop_error
        self._summary: dict | None = None
        self._schema_names: dict[int, str] = {}
        self._topic_schema: dict[str, str] = {}

    # ----------------------------------------------------------------- opening checks
    @staticmethod
    def _check_file(path: Path) -> int:
        try:
            size = os.path.getsize(path)
            with open(path, "rb") as f:
                head = f.read(len(MCAP_MAGIC))
        except FileNotFoundError as exc:
            raise LogError(f"{path}: no such file") from exc
        except IsADirectoryError as exc:
            raise LogError(f"{path}: is a directory, not an MCAP file") from exc
        except OSError as exc:
            raise LogError(f"{path}: cannot read: {exc.strerror or exc}") from exc
        if size == 0:
            raise LogError(f"{path}: empty file, not an MCAP log")
        if head != MCAP_MAGIC[: len(head)] or len(head) < len(MCAP_MAGIC):
            if head == MCAP_MAGIC[: len(head)]:
                raise LogError(f"{path}: truncated before the end of the MCAP magic ({size} bytes)")
            raise LogError(f"{path}: not an MCAP file (bad magic bytes)")
        return size

    @staticmethod
    def _ends_with_footer(path: Path, size: int) -> bool:
        """True when the file claims to be finished: a footer record followed by the closing magic."""
        tail_len = _FOOTER_RECORD_LEN + len(MCAP_MAGIC)
        if size < len(MCAP_MAGIC) + tail_len:
            return False
        with open(path, "rb") as f:
            f.seek(size - tail_len)
            tail = f.read(tail_len)
        return tail[-len(MCAP_MAGIC):] == MCAP_MAGIC and tail[0] == 0x02  # Footer opcode

    def _stream(self, f, emit_chunks: bool) -> StreamReader:
        return _StreamReader(f, emit_chunks=emit_chunks, validate_crcs=True, record_size_limit=1 << 31)

    def _stopped(self, exc: BaseException, offset: int) -> str:
        """Handle a stream error: a cut-off tail of an unfinished file, or corruption of a finished one."""
        if isinstance(exc, EndOfFile):
            what = "the file ends (cut at or inside its last record)"
        elif isinstance(exc, struct.error):
            what = "the file ends inside a record"
        elif isinstance(exc, _ZstdError):
            what = f"a compressed chunk is cut off or damaged ({exc})"
        else:
            what = f"{type(exc).__name__}: {exc}".rstrip(": ")
        if self._has_footer:
            raise LogError(f"{self.path}: corrupt MCAP file (error at byte ~{offset}: {what})") from exc
        return what

    def _scan(self) -> _Scan:
        """One pass without decompressing chunks: header, metadata, attachments, and where the file ends."""
        scan = _Scan()
        with open(self.path, "rb") as f:
            try:
                for record in self._stream(f, emit_chunks=True).records:
                    if isinstance(record, Header):
                        scan.header = record
                    elif isinstance(record, Metadata):
                        scan.metadata[record.name] = dict(record.metadata)
                    elif isinstance(record, Attachment):
                        scan.attachments[record.name] = bytes(record.data)
                        scan.attachment_media_types[record.name] = record.media_type
                    elif isinstance(record, Footer):
                        scan.footer_reached = True
            except _STREAM_ERRORS as exc:
                scan.stop_error = self._stopped(exc, f.tell())
        return scan

    # ----------------------------------------------------------------- messages
    def messages(self, topics: Iterable[str] | str | None = None
                 ) -> Iterator[tuple[str, int, int, dict | bytes]]:
        """Yield ``(topic, log_time_ns, publish_time_ns, payload)`` in file order.

        ``payload`` is a dict for JSON channels and the raw bytes otherwise (``/mavlink/rx|tx``). On a
        truncated file iteration stops at the cut; on a corrupt finished file it raises :class:`LogError`.
        """
        for channel, message in self._iter_records(topics):
            yield (channel.topic, message.log_time, message.publish_time, _decode_payload(channel, message.data))

    def raw_messages(self, topics: Iterable[str] | str | None = None) -> Iterator[tuple[Channel, Message]]:
        """Yield the undecoded ``(Channel, Message)`` records in file order (for copying a log)."""
        yield from self._iter_records(topics)

    def _iter_records(self, topics: Iterable[str] | str | None) -> Iterator[tuple[Channel, Message]]:
        wanted = {topics} if isinstance(topics, str) else (set(topics) if topics is not None else None)
        channels: dict[int, Channel] = {}
        with open(self.path, "rb") as f:
            # chunks come whole (CRC-checked by the stream) and are split here: a message's header is read with
            # one struct call and only a wanted one becomes a Message (mcap's own split builds every record
            # field by field, which was most of the time of reading a flight for one or two topics)
            records = self._stream(f, emit_chunks=True).records
            while True:
                try:
                    record = next(records)
                    found = (self._chunk_messages(record, channels, wanted) if isinstance(record, Chunk)
                             else self._record(record, channels, wanted))  # fmt: skip
                except StopIteration:
                    return
                except LogError:  # a finished file's message on an unknown channel: said as such
                    raise
                except _STREAM_ERRORS as exc:
                    self._stopped(exc, f.tell())
                    return
                yield from found

    def _record(self, record, channels: dict[int, Channel], wanted: set[str] | None) -> list[tuple[Channel, Message]]:
        """A record outside a chunk (or a Schema/Channel inside one): registered, or the message if wanted."""
        if isinstance(record, Schema):
            self._schema_names[record.id] = record.name
        elif isinstance(record, Channel):
            channels[record.id] = record
            self._topic_schema[record.topic] = self._schema_names.get(record.schema_id, "")
        elif isinstance(record, Message):
            channel = self._channel_of(record.channel_id, channels)
            if channel is not None and (wanted is None or channel.topic in wanted):
                return [(channel, record)]
        return []

    def _channel_of(self, channel_id: int, channels: dict[int, Channel]) -> Channel | None:
        channel = channels.get(channel_id)
        if channel is None and self._has_footer:
            raise LogError(f"{self.path}: corrupt MCAP file (message on unknown channel {channel_id})")
        return channel

    def _chunk_messages(self, chunk: Chunk, channels: dict[int, Channel], wanted: set[str] | None
                        ) -> list[tuple[Channel, Message]]:  # fmt: skip
        """The wanted messages of one chunk, in order (its Schema and Channel records registered on the way)."""
        data = _chunk_data(chunk)
        out: list[tuple[Channel, Message]] = []
        pos, end = 0, len(data)
        while pos < end:
            opcode, length = _RECORD_HEAD.unpack_from(data, pos)
            pos += _RECORD_HEAD.size
            if pos + length > end:
                raise EndOfFile(f"a record inside a chunk runs past its end ({pos + length} > {end})")
            if opcode == Opcode.MESSAGE:
                channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, pos)
                channel = self._channel_of(channel_id, channels)
                if channel is not None and (wanted is None or channel.topic in wanted):
                    message = Message(channel_id=channel_id, log_time=log_time, publish_time=publish_time,
                                      sequence=sequence, data=data[pos + _MESSAGE_HEAD.size : pos + length])
                    out.append((channel, message))
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                stream = ReadDataStream(BytesIO(data[pos : pos + length]))
                self._record(Schema.read(stream) if opcode == Opcode.SCHEMA else Channel.read(stream), channels,
                             wanted)  # fmt: skip
            pos += length
        return out

    def schemas(self) -> dict[str, dict | None]:
        """JSON schema of each json topic (None for schema-less channels), from a streaming pass."""
        out: dict[str, dict | None] = {}
        schemas: dict[int, Schema] = {}
        with open(self.path, "rb") as f:
            try:
                for record in self._stream(f, emit_chunks=False).records:
                    if isinstance(record, Schema):
                        schemas[record.id] = record
                    elif isinstance(record, Channel) and record.topic not in out:
                        schema = schemas.get(record.schema_id)
                        out[record.topic] = (json.loads(schema.data) if schema is not None
                                             and schema.encoding == "jsonschema" else None)
            except _STREAM_ERRORS as exc:
                self._stopped(exc, f.tell())
        return out

    # ----------------------------------------------------------------- summary
    def summary(self) -> dict[str, Any]:
        """Topics (count, rate, largest gap), time span, metadata names, attachments, truncation."""
        if self._summary is not None:
            return self._summary
        topics: dict[str, TopicInfo] = {}
        start = end = None
        for channel, message in self._iter_records(None):
            info = topics.get(channel.topic)
            if info is None:
                info = topics[channel.topic] = TopicInfo(channel.topic, channel.message_encoding,
                                                         self._topic_schema.get(channel.topic, ""))
            info.add(message.log_time)
            start = message.log_time if start is None else min(start, message.log_time)
            end = message.log_time if end is None else max(end, message.log_time)
        self._summary = {
            "path": str(self.path),
            "size_bytes": self._size,
            "truncated": self.truncated,
            "truncation_reason": self.truncation_reason,
            "library": self.header.library if self.header else "",
            "start_log_time_ns": start,
            "end_log_time_ns": end,
            "duration_s": 0.0 if start is None else (end - start) * 1e-9,
            "message_count": sum(t.count for t in topics.values()),
            "topics": {name: info.to_dict() for name, info in sorted(topics.items())},
            "metadata": sorted(self.metadata),
            "attachments": {name: len(data) for name, data in sorted(self.attachments.items())},
        }
        return self._summary


def open_log(path: str | os.PathLike) -> LogReader:
    """Open a flight log (finished, or truncated by a crash). Raises :class:`LogError` for anything else."""
    return LogReader(Path(path))
