"""The recorder's fast MCAP message path writes exactly the bytes of the mcap library's own add_message."""

from __future__ import annotations

import io
import random

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from vtol_companion.recorder.mcap_fast import message_appender

pytestmark = pytest.mark.timeout(60)


def _write(fast: bool, messages: list[tuple[int, int, bytes, int, int]], chunk_size: int) -> bytes:
    out = io.BytesIO()
    w = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD)
    w.start(profile="", library="test")
    w.add_metadata("m", {"a": "b"})
    schema = w.register_schema("s", "jsonschema", b"{}")
    channels = [w.register_channel(topic=f"/t{i}", message_encoding="json", schema_id=schema) for i in range(3)]
    add = message_appender(w) if fast else w.add_message
    assert add is not None, "the installed mcap's writer is not the one mcap_fast knows: the fast path is off"
    for k, (ch, log, data, pub, seq) in enumerate(messages):
        add(channels[ch], log, data, pub, seq)
        if k == len(messages) // 2:
            w.flush()  # the recorder closes chunks on its flush interval too
    w.finish()
    return out.getvalue()


def _messages(seed: int, n: int) -> list[tuple[int, int, bytes, int, int]]:
    rng = random.Random(seed)
    t = 1_700_000_000_000_000_000
    out = []
    for k in range(n):
        t += rng.randrange(0, 3_000_000)
        log = t - rng.randrange(0, 5_000_000) if rng.random() < 0.1 else t  # some out of order
        out.append((rng.randrange(3), log, bytes(rng.randrange(256) for _ in range(rng.randrange(0, 90))), log - 7, k))
    return out


@pytest.mark.parametrize("chunk_size", [512, 1 << 20])
def test_fast_path_writes_the_library_bytes(chunk_size: int) -> None:
    msgs = _messages(1, 2000)
    fast, stock = _write(True, msgs, chunk_size), _write(False, msgs, chunk_size)
    assert fast == stock
    # and the file reads back, every message in place
    reader = make_reader(io.BytesIO(fast))
    got = [(m.log_time, m.data, m.publish_time, m.sequence) for _, _, m in reader.iter_messages(log_time_order=False)]
    assert got == [(log, data, pub, seq) for _, log, data, pub, seq in msgs]
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(msgs)
    assert summary.statistics.message_start_time == min(m[1] for m in msgs)


def test_unknown_writer_gets_no_fast_path() -> None:
    class Other:
        pass

    assert message_appender(Other()) is None  # type: ignore[arg-type]
