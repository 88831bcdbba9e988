"""Flight recorder: round trips through real MCAP files, crash and shutdown behaviour, overflow, disk errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from vtol_companion.errors import ConfigError, LogError
from vtol_companion.recorder import STATUS_TOPIC, FlightRecorder, open_log

T0 = 1_700_000_000_000_000_000


def _fill(rec: FlightRecorder, n: int = 50) -> None:
    for i in range(n):
        t = T0 + i * 4_000_000
        rec.raw("rx", bytes([0xFD, 9, 0, 0, i % 256, 1, 1, 30, 0, 0]), t)
        rec.raw("tx", bytearray([0xFD, 1, 2, 3]), t + 1000, publish_time_ns=t)
        rec.decoded(1, 1, "ATTITUDE", {"mavpackettype": "ATTITUDE", "time_boot_ms": i, "roll": 0.01 * i,
                                       "rollspeed": -0.5}, seq=i % 256, log_time_ns=t)
        rec.record("/ctrl/state", {"p_radps": 0.1 * i, "rotor_omega_radps": np.full(4, 600.0), "tick": i,
                                   "ok": True, "mode": "mpc", "nested": {"a": 1.5}}, t, publish_time_ns=t - 5)
        rec.record("/ctrl/solve", {"cost": float("nan"), "iterations": np.int64(7), "solve_time_s": np.float32(1e-4)},
                   t)


def test_round_trip_all_topic_kinds_metadata_and_attachments(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    rec = FlightRecorder(path, metadata={"config": {"controller": "mpc", "rate_hz": "250"}, "run": {"seed": "7"}},
                         attachments={"config.toml": b"[loop]\nrate_hz = 250\n", "airframe.toml": "mass_kg = 1.5"})
    rec.start()
    assert rec.part_path.exists() and rec.part_path.name == "flight.mcap.part"
    _fill(rec)
    out = rec.close()
    assert out == path and path.exists() and not rec.part_path.exists()
    assert rec.close() == path  # idempotent
    stats = rec.stats()
    assert stats["enqueued"] == stats["written"] == 250 and stats["dropped"] == 0 and not stats["failed"]

    # 1) The mcap library's seeking reader: the file is finished and indexed.
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 251  # + final /recorder/status
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"/mavlink/rx", "/mavlink/tx", "/mavlink/1/1/ATTITUDE", "/ctrl/state",
                               "/ctrl/solve", STATUS_TOPIC}
        assert topics["/mavlink/rx"].message_encoding == "x-mavlink2"
        assert topics["/ctrl/state"].message_encoding == "json"
        schema = json.loads(summary.schemas[topics["/ctrl/state"].schema_id].data)
        assert schema["type"] == "object"
        props = schema["properties"]
        assert props["tick"] == {"type": "integer"} and props["ok"] == {"type": "boolean"}
        assert props["mode"] == {"type": "string"} and props["rotor_omega_radps"]["type"] == "array"
        assert props["nested"]["type"] == "object"
        seqs: dict[str, list[int]] = {}
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            seqs.setdefault(channel.topic, []).append(message.sequence)
        assert seqs["/mavlink/rx"] == list(range(50)) and seqs["/ctrl/solve"] == list(range(50))
        assert {m.name for m in reader.iter_metadata()} == {"recorder", "config", "run"}
        atts = {a.name: a for a in reader.iter_attachments()}
        assert atts["config.toml"].media_type == "application/toml"
        assert atts["airframe.toml"].data == b"mass_kg = 1.5"

    # 2) Our reader agrees.
    log = open_log(path)
    assert not log.truncated
    assert log.metadata["config"] == {"controller": "mpc", "rate_hz": "250"} and log.metadata["run"]["seed"] == "7"
    assert log.attachments["config.toml"] == b"[loop]\nrate_hz = 250\n"
    rx = list(log.messages("/mavlink/rx"))
    assert len(rx) == 50 and rx[3][3] == bytes([0xFD, 9, 0, 0, 3, 1, 1, 30, 0, 0])
    assert rx[3][1] == rx[3][2] == T0 + 3 * 4_000_000  # publish_time falls back to log_time
    tx = list(log.messages(["/mavlink/tx"]))
    assert tx[0][1] == T0 + 1000 and tx[0][2] == T0 and tx[0][3] == bytes([0xFD, 1, 2, 3])
    att = list(log.messages("/mavlink/1/1/ATTITUDE"))
    assert att[2][3] == {"header": {"system_id": 1, "component_id": 1, "sequence": 2},
                         "message": {"type": "ATTITUDE", "time_boot_ms": 2, "roll": 0.02, "rollspeed": -0.5}}
    state = list(log.messages("/ctrl/state"))[10]
    assert state[2] == T0 + 10 * 4_000_000 - 5
    assert state[3]["rotor_omega_radps"] == [600.0] * 4 and state[3]["nested"] == {"a": 1.5}
    solve = next(log.messages("/ctrl/solve"))[3]
    assert solve["cost"] is None and solve["iterations"] == 7  # NaN is written as JSON null
    status = [p for _t, _l, _p, p in log.messages(STATUS_TOPIC)]
    assert status[-1]["final"] is True and status[-1]["dropped"] == 0 and status[-1]["enqueued"] == 250
    s = log.summary()
    assert s["topics"]["/ctrl/state"]["count"] == 50 and not s["truncated"]
    assert s["topics"]["/ctrl/state"]["rate_hz"] == pytest.approx(250.0)


def test_periodic_flush_writes_status_and_closes_chunks(tmp_path: Path) -> None:
    rec = FlightRecorder(tmp_path / "f.mcap", flush_interval_ns=20_000_000)
    rec.start()
    try:
        rec.record("/ctrl/loop", {"tick": 0}, T0)
        deadline = time.monotonic() + 10
        # Wait (bounded) for two flushes; each writes a /recorder/status and closes the chunk.
        while time.monotonic() < deadline:
            statuses = [p for _t, _l, _p, p in open_log(rec.part_path).messages(STATUS_TOPIC)]
            if len(statuses) >= 2:
                break
            time.sleep(0.02)
        assert len(statuses) >= 2 and statuses[0]["final"] is False and statuses[-1]["written"] == 1
        assert open_log(rec.part_path).truncated  # not finished yet: read by streaming
    finally:
        rec.close()


class _GatedFile:
    """A real file whose writes block while the gate is closed (a stalled disk)."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "wb")  # noqa: SIM115 - closed by close()
        self.gate = threading.Event()
        self.gate.set()
        self.blocked = threading.Event()

    def write(self, data: bytes) -> int:
        if not self.gate.is_set():
            self.blocked.set()
            self.gate.wait(30)
        return self._f.write(data)

    def __getattr__(self, name: str):
        return getattr(self._f, name)


def test_queue_overflow_counts_drops_and_never_blocks(tmp_path: Path) -> None:
    holder: dict = {}

    def opener(p: Path):
        holder["f"] = _GatedFile(p)
        return holder["f"]

    rec = FlightRecorder(tmp_path / "o.mcap", queue_size=100, chunk_size=1024, opener=opener)
    rec.start()
    gated = holder["f"]
    gated.gate.clear()
    try:
        # Feed until the writer thread is stuck in a write (chunk of 1 KiB fills quickly).
        i = 0
        while not gated.blocked.wait(0.001):
            rec.record("/ctrl/command", {"i": i, "pad": "x" * 100}, T0 + i)
            i += 1
            assert i < 100_000
        depth = rec.stats()["queue_depth"]
        # With the disk stalled, 1000 more calls all return (a blocking put would hang this test) and the
        # ones that do not fit are counted as dropped.
        for j in range(1000):
            rec.record("/ctrl/command", {"i": i + j, "pad": "x" * 100}, T0 + i + j)
        s = rec.stats()
        assert s["queue_depth"] == 100 and s["high_water"] == 100
        assert s["dropped"] == 1000 - (100 - depth)
        assert s["enqueued"] + s["dropped"] == i + 1000
    finally:
        gated.gate.set()
    out = rec.close()
    s = rec.stats()
    assert s["written"] == s["enqueued"] and not s["failed"]
    log = open_log(out)
    assert not log.truncated
    assert sum(1 for _ in log.messages("/ctrl/command")) == s["enqueued"]
    final = [p for *_x, p in log.messages(STATUS_TOPIC)][-1]
    assert final["dropped"] == s["dropped"] > 0 and final["high_water"] == 100


_CHILD = r"""
import signal, sys, time
from vtol_companion.recorder import FlightRecorder
rec = FlightRecorder(sys.argv[1], metadata={"run": {"who": "child"}})
rec.start()
if sys.argv[2] == "term":
    def on_term(*_):
        rec.close()
        sys.exit(0)
    signal.signal(signal.SIGTERM, on_term)
i = 0
while True:
    t = time.time_ns()
    rec.record("/ctrl/loop", {"i": i, "t": t}, t)
    rec.raw("rx", b"\xfd" + i.to_bytes(4, "little"), t)
    if i % 50 == 0:
        print(i, t, flush=True)
    i += 1
    time.sleep(0.002)
"""


def _run_child(path: Path, mode: str, sig: int, run_s: float = 2.5) -> tuple[int, int]:
    """Run the child recorder for run_s, send sig; return (last progress index, kill time ns)."""
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(path), mode], stdout=subprocess.PIPE, text=True)
    try:
        last = -1
        start = time.monotonic()
        assert proc.stdout is not None
        for line in proc.stdout:
            last = int(line.split()[0])
            if time.monotonic() - start > run_s and last >= 200:
                break
        kill_ns = time.time_ns()
        proc.send_signal(sig)
        proc.wait(timeout=30)
        return last, kill_ns
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        if proc.stdout is not None:
            proc.stdout.close()


def test_sigkill_leaves_a_part_file_readable_up_to_about_a_second_before(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    last, kill_ns = _run_child(path, "kill", signal.SIGKILL)
    part = path.with_name("killed.mcap.part")
    assert not path.exists() and part.exists()
    with open(part, "rb") as f, pytest.raises(Exception):  # noqa: B017 - the seeking reader cannot open it
        make_reader(f).get_summary()
    log = open_log(part)
    assert log.truncated
    assert log.metadata["run"] == {"who": "child"}
    loop = [p for *_x, p in log.messages("/ctrl/loop")]
    assert [p["i"] for p in loop] == list(range(len(loop)))  # a prefix, nothing missing inside
    # Flushes every 1 s: what was recorded more than ~1 s before the kill is on disk. 1 s of slack for a
    # loaded 2-core machine (the writer thread may be scheduled late).
    assert loop[-1]["t"] >= kill_ns - 2_000_000_000
    assert len(loop) >= 1 and loop[-1]["i"] <= last + 50
    assert sum(1 for _ in log.messages("/mavlink/rx")) >= len(loop) - 1


def test_sigterm_close_gives_a_finished_indexed_file(tmp_path: Path) -> None:
    path = tmp_path / "term.mcap"
    last, _ = _run_child(path, "term", signal.SIGTERM, run_s=1.0)
    assert path.exists() and not path.with_name("term.mcap.part").exists()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None and summary.chunk_indexes
    log = open_log(path)
    assert not log.truncated
    loop = [p["i"] for *_x, p in log.messages("/ctrl/loop")]
    assert loop == list(range(len(loop))) and loop[-1] >= last
    final = [p for *_x, p in log.messages(STATUS_TOPIC)][-1]
    assert final["final"] is True and final["dropped"] == 0


class _FullDisk:
    """A real file that raises ENOSPC once `capacity` bytes have been written (simulated full disk)."""

    def __init__(self, path: Path, capacity: int) -> None:
        self._f = open(path, "wb")  # noqa: SIM115 - closed by close()
        self.capacity = capacity

    def write(self, data: bytes) -> int:
        room = self.capacity - self._f.tell()
        if len(data) > room:
            self._f.write(bytes(data[: max(room, 0)]))  # a partial write, as a real full disk does
            self._f.flush()
            raise OSError(28, "No space left on device")
        return self._f.write(data)

    def __getattr__(self, name: str):
        return getattr(self._f, name)


def _assert_failed_but_readable(rec: FlightRecorder) -> None:
    s = rec.stats()
    assert s["failed"] and "ENOSPC" in s["error"]
    # Calls after the failure still return at once and raise nothing.
    for i in range(100):
        rec.record("/ctrl/state", {"i": i}, T0 + i)
    out = rec.close()
    assert out == rec.part_path and out.exists()  # kept, not renamed: it is not finished
    log = open_log(out)
    assert log.truncated
    states = [p["i"] for *_x, p in log.messages("/ctrl/state")]
    assert states == list(range(len(states))) and len(states) > 0


def _record_until_failed(rec: FlightRecorder, rng: np.random.Generator) -> None:
    deadline = time.monotonic() + 60
    i = 0
    while not rec.stats()["failed"]:
        # Incompressible payload so the disk fills quickly despite zstd.
        rec.record("/ctrl/state", {"i": i, "noise": rng.bytes(200).hex()}, T0 + i)
        i += 1
        if i % 200 == 0:
            time.sleep(0.01)
        assert time.monotonic() < deadline, "the recorder never noticed the full disk"


def test_enospc_simulated_marks_failed_keeps_what_was_written(tmp_path: Path) -> None:
    rec = FlightRecorder(tmp_path / "full.mcap", flush_interval_ns=10_000_000, chunk_size=4096,
                         opener=lambda p: _FullDisk(p, 64 * 1024))
    rec.start()
    _record_until_failed(rec, np.random.default_rng(1))
    _assert_failed_but_readable(rec)


@pytest.fixture
def tiny_tmpfs(tmp_path: Path):
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=128k", "tmpfs", str(mnt)], capture_output=True,
                         timeout=30)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.decode(errors='replace').strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=30)


def test_enospc_on_a_real_full_filesystem(tiny_tmpfs: Path) -> None:
    rec = FlightRecorder(tiny_tmpfs / "full.mcap", flush_interval_ns=10_000_000, chunk_size=4096)
    rec.start()
    _record_until_failed(rec, np.random.default_rng(2))
    _assert_failed_but_readable(rec)


def test_unwritable_path_raises_log_error_naming_it(tmp_path: Path) -> None:
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("x")
    rec = FlightRecorder(blocker / "flight.mcap")
    with pytest.raises(LogError, match="not_a_dir"):
        rec.start()

    def denied(p: Path):
        raise PermissionError(13, "Permission denied", str(p))

    with pytest.raises(LogError, match=r"EACCES.*|denied") as info:
        FlightRecorder(tmp_path / "ro.mcap", opener=denied).start()
    assert "ro.mcap.part" in str(info.value)
    assert rec.close() is None  # never started: nothing to close, no exception


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"queue_size": 0}, "queue_size"),
        ({"flush_interval_ns": 1.5}, "flush_interval_ns"),
        ({"metadata": {"config": {"rate": 250}}}, "config.rate"),
        ({"attachments": {"x.toml": 3}}, "x.toml"),
    ],
)
def test_bad_arguments_name_the_field(tmp_path: Path, kwargs: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        FlightRecorder(tmp_path / "x.mcap", **kwargs)


def test_bad_direction_and_part_suffix(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"x\.mcap\.part"):
        FlightRecorder(tmp_path / "x.mcap.part")
    rec = FlightRecorder(tmp_path / "x.mcap")
    with pytest.raises(ConfigError, match="'up'"):
        rec.raw("up", b"\x00", T0)


def test_unserialisable_payload_is_counted_not_fatal(tmp_path: Path) -> None:
    rec = FlightRecorder(tmp_path / "u.mcap")
    rec.start()
    rec.record("/ctrl/state", {"ok": 1}, T0)
    rec.record("/ctrl/state", {"bad": object()}, T0 + 1)
    rec.record("/ctrl/state", {"ok": 2}, T0 + 2)
    out = rec.close()
    s = rec.stats()
    assert s["errors"] == 1 and not s["failed"] and "unserialisable" in s["error"]
    assert [p for *_x, p in open_log(out).messages("/ctrl/state")] == [{"ok": 1}, {"ok": 2}]
