"""A faster ``Writer.add_message`` for the ``mcap`` library's chunked writer, writing the same bytes.

The library's ``add_message`` builds a ``Message`` dataclass and writes it field by field (five
``struct.pack`` calls and a seek back to patch the record length); at ~10 messages a tick that is most of
the writer process's per-message work. :func:`message_appender` returns a function with ``add_message``'s
arguments that makes exactly the library's updates (file statistics, the open chunk's time range and
message index, the record bytes in the chunk buffer, the chunk closing at ``chunk_size``) with one pack and
two writes, and whose message indexes write themselves in one pack too. The file is byte for byte the one
the library writes (tests/test_recorder_mcap_fast.py). It reads the writer's private state, so it checks
that state's shape first and returns ``None`` for a writer it does not know (then the caller uses
``add_message`` itself).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from io import BytesIO
from typing import Any

from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer

# opcode, record length, then the Message record's fields: channel id, sequence, log time, publish time
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED = _MESSAGE_HEAD.size - 9  # the record's length counts everything after opcode and length
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, entries' byte length


class _PackedIndex(MessageIndex):
    """A ``MessageIndex`` whose ``write`` packs the record in one call (the library's bytes)."""

    def write(self, stream: Any) -> None:
        n = len(self.records)
        flat = [v for entry in self.records for v in entry]
        stream.write(_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + 16 * n, self.channel_id, 16 * n))
        stream.write(struct.pack(f"<{2 * n}Q", *flat))


def message_appender(writer: Writer) -> Callable[[int, int, bytes, int, int], None] | None:
    """``add(channel_id, log_time, data, publish_time, sequence)`` for a started chunked ``writer``, or None
    when its internals are not the ones this was written against (any other mcap version's layout)."""
    stats = getattr(writer, "_Writer__statistics", None)
    chunk = getattr(writer, "_Writer__chunk_builder", None)
    chunk_size = getattr(writer, "_Writer__chunk_size", None)
    finalize = getattr(writer, "_Writer__finalize_chunk", None)
    rb = getattr(chunk, "record_writer", None)
    if (
        stats is None
        or chunk is None
        or not isinstance(chunk_size, int)
        or finalize is None
        or not isinstance(getattr(rb, "_buffer", None), BytesIO)
        or not all(
            hasattr(stats, a)
            for a in ("message_count", "message_start_time", "message_end_time", "channel_message_counts")
        )
        or not all(
            hasattr(chunk, a) for a in ("num_messages", "message_start_time", "message_end_time", "message_indices")
        )
    ):
        return None
    counts = stats.channel_message_counts
    indices = chunk.message_indices
    pack = _MESSAGE_HEAD.pack
    opcode = int(Opcode.MESSAGE)

    def add(channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        # Writer.add_message: the file's statistics
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        counts[channel_id] += 1
        stats.message_count += 1
        # ChunkBuilder.add_message: the chunk's time range and message index, then the record
        if chunk.num_messages == 0 or log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        buf = rb._buffer  # (a new BytesIO after every chunk)
        index = indices.get(channel_id)
        if index is None:
            index = indices[channel_id] = _PackedIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, buf.tell()))
        chunk.num_messages += 1
        buf.write(pack(opcode, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time, publish_time))
        buf.write(data)
        if buf.tell() > chunk_size:  # Writer.__maybe_finalize_chunk
            finalize()

    return add
