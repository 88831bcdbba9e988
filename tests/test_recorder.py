"""Flight recorder: round trips through real MCAP files, crash and shutdown behaviour, overflow, disk errors.

Both writers are exercised: ``writer="process"`` (the default: a writer process fed over a pipe) and
``writer="thread"`` (the engine it runs, in-process). Fault injection through an ``opener`` (an unpicklable
test object) runs against the thread writer; the process writer meets real file systems (tmpfs) and a killed,
stopped or vanished writer process.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from proc_helpers import gone

from vtol_companion.errors import ConfigError, LogError
from vtol_companion.recorder import (
    STATUS_TOPIC,
    FlightRecorder,
    ProcessFlightRecorder,
    ThreadFlightRecorder,
    open_log,
    open_recorder,
)

T0 = 1_700_000_000_000_000_000
WRITERS = ["process", "thread"]


def _fill(rec: FlightRecorder, n: int = 50) -> None:
    for i in range(n):
        t = T0 + i * 4_000_000
        rec.raw("rx", bytes([0xFD, 9, 0, 0, i % 256, 1, 1, 30, 0, 0]), t)
        rec.raw("tx", bytearray([0xFD, 1, 2, 3]), t + 1000, publish_time_ns=t)
        rec.decoded(
            1,
            1,
            "ATTITUDE",
            {"mavpackettype": "ATTITUDE", "time_boot_ms": i, "roll": 0.01 * i, "rollspeed": -0.5},
            seq=i % 256,
            log_time_ns=t,
        )
        rec.record(
            "/ctrl/state",
            {
                "p_radps": 0.1 * i,
                "rotor_omega_radps": np.full(4, 600.0),
                "tick": i,
                "ok": True,
                "mode": "mpc",
                "nested": {"a": 1.5},
            },
            t,
            publish_time_ns=t - 5,
        )
        rec.record(
            "/ctrl/solve", {"cost": float("nan"), "iterations": np.int64(7), "solve_time_s": np.float32(1e-4)}, t
        )


@pytest.mark.parametrize("writer", WRITERS)
def test_round_trip_all_topic_kinds_metadata_and_attachments(tmp_path: Path, writer: str) -> None:
    path = tmp_path / "flight.mcap"
    rec = open_recorder(
        path,
        metadata={"config": {"controller": "mpc", "rate_hz": "250"}, "run": {"seed": "7"}},
        attachments={"config.toml": b"[loop]\nrate_hz = 250\n", "airframe.toml": "mass_kg = 1.5"},
        writer=writer,
    )
    assert isinstance(rec, ProcessFlightRecorder if writer == "process" else ThreadFlightRecorder)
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
        assert set(topics) == {
            "/mavlink/rx",
            "/mavlink/tx",
            "/mavlink/1/1/ATTITUDE",
            "/ctrl/state",
            "/ctrl/solve",
            STATUS_TOPIC,
        }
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
    assert att[2][3] == {
        "header": {"system_id": 1, "component_id": 1, "sequence": 2},
        "message": {"type": "ATTITUDE", "time_boot_ms": 2, "roll": 0.02, "rollspeed": -0.5},
    }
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


def _library_stream(path: Path, topics: set[str] | None) -> tuple[list[tuple], bool]:
    """(topic, log time, publish time, sequence, data) of each message in file order by the mcap library's own
    StreamReader (it splits every chunk record by record), and whether it read to the end without an error."""
    channels, out = {}, []
    with open(path, "rb") as f:
        try:
            for r in StreamReader(f, validate_crcs=True).records:
                if isinstance(r, Channel):
                    channels[r.id] = r.topic
                elif isinstance(r, Message) and (topics is None or channels[r.channel_id] in topics):
                    out.append((channels[r.channel_id], r.log_time, r.publish_time, r.sequence, bytes(r.data)))
        except (McapError, struct.error, ValueError):
            return out, False
    return out, True


def test_json_payloads_write_every_non_finite_float_as_null_and_keep_strings_as_they_are() -> None:
    from vtol_companion.recorder.schema import encode_json

    payload = {
        "cost": float("nan"),
        "nested": {"rows": [[1.0, float("inf")], (-float("inf"), np.float64("nan"))], "a": np.array([np.nan, 2.0])},
        "note": 'NaN, Infinity and -Infinity in a "string" \\ stay',
        "finite": [0.5, np.float32(0.25), 3],
    }
    assert json.loads(encode_json(payload)) == {
        "cost": None,
        "nested": {"rows": [[1.0, None], [None, None]], "a": [None, 2.0]},
        "note": 'NaN, Infinity and -Infinity in a "string" \\ stay',
        "finite": [0.5, 0.25, 3],
    }
    assert encode_json({"x": 1.5, "s": "plain"}) == b'{"x":1.5,"s":"plain"}'


def test_json_payloads_read_back_as_the_stdlib_encoder_writes_them() -> None:
    # orjson (the fast path) and the stdlib encoder: the same values for every kind of value a payload holds;
    # what orjson refuses (an integer beyond 64 bits, a non-string key) takes the stdlib path whole
    from vtol_companion.recorder import schema

    assert schema._orjson_dumps is not None, "orjson is a dependency: the fast path must be on"
    rng = np.random.default_rng(3)
    cases = [
        {"x": float(v), "tiny": float(v) * 1e-9, "huge": float(v) * 1e20} for v in rng.normal(size=50)
    ] + [
        {"f32": np.float32(0.1), "arr32": np.array([0.1, np.nan], dtype=np.float32), "f64": np.float64(2.5e-5)},
        {"b": b"\x01\x02", "set": {3, 1}, "t": (1, float("-inf")), "npbool": np.bool_(True), "i16": np.int16(-3)},
        {"nested": [{"a": [1.0, None, "NaN"]}], "mat": np.arange(6.0).reshape(2, 3), "empty": {}},
        {"big": 2**70, "x": 1e-5},
        {1: 2, "x": float("nan")},
    ]
    for payload in cases:
        assert json.loads(schema.encode_json(payload)) == json.loads(schema._encode_stdlib(payload)), payload
    with pytest.raises(TypeError):
        schema.encode_json({"obj": object()})


def test_reader_splits_chunks_as_the_mcap_library_does_finished_and_cut(tmp_path: Path) -> None:
    # LogReader splits chunks itself (a message is built only for a wanted topic) and skips the message
    # indexes: the same messages, in the same order, as the library's record-by-record stream
    path = tmp_path / "flight.mcap"
    rec = open_recorder(path, writer="thread", chunk_size=4096)
    rec.start()
    _fill(rec, n=400)
    rec.close()
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap.part"
    cut.write_bytes(data[: len(data) * 3 // 5])
    for f, finished in ((path, True), (cut, False)):
        for topics in (None, {"/mavlink/rx", "/ctrl/state"}):
            ref, complete = _library_stream(f, topics)
            ours = [(c.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data))
                    for c, m in open_log(f).raw_messages(topics)]  # fmt: skip
            assert complete is finished and len(ref) > 100
            assert ours == ref


@pytest.mark.parametrize("writer", WRITERS)
def test_periodic_flush_writes_status_and_closes_chunks(tmp_path: Path, writer: str) -> None:
    rec = open_recorder(tmp_path / "f.mcap", flush_interval_ns=20_000_000, writer=writer)
    rec.start()
    try:
        rec.record("/ctrl/loop", {"tick": 0}, T0)
        # The process writer ships its local batch on a later call, after ~20 ms, at stats() (the loop calls it
        # every second) or at close(): an idle producer's last item waits for one of those.
        rec.stats()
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


def _close_and_check_drops_are_logged(rec) -> dict:
    """Close; every enqueued /ctrl/command is in the finished log and its last /recorder/status counts the
    drops. Returns that status payload."""
    out = rec.close()
    s = rec.stats()
    assert s["written"] == s["enqueued"] and not s["failed"]
    log = open_log(out)
    assert not log.truncated
    assert sum(1 for _ in log.messages("/ctrl/command")) == s["enqueued"]
    final = [p for *_x, p in log.messages(STATUS_TOPIC)][-1]
    assert final["dropped"] == s["dropped"] > 0
    return final


def test_queue_overflow_counts_drops_and_never_blocks(tmp_path: Path) -> None:
    holder: dict = {}

    def opener(p: Path):
        holder["f"] = _GatedFile(p)
        return holder["f"]

    rec = open_recorder(tmp_path / "o.mcap", queue_size=100, chunk_size=1024, opener=opener, writer="thread")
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
    final = _close_and_check_drops_are_logged(rec)
    assert final["high_water"] == 100


_CHILD = r"""
import signal, sys, time
from vtol_companion.recorder import open_recorder
rec = open_recorder(sys.argv[1], metadata={"run": {"who": "child"}}, writer=sys.argv[3])
rec.start()
print("writer_pid", getattr(getattr(rec, "_proc", None), "pid", 0), flush=True)
stop = []
if sys.argv[2] == "term":
    # As the CLI does: the handler only sets a flag; close() runs in the recording thread (never in a handler).
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
i = 0
while not stop:
    t = time.time_ns()
    rec.record("/ctrl/loop", {"i": i, "t": t}, t)
    rec.raw("rx", b"\xfd" + i.to_bytes(4, "little"), t)
    if i % 50 == 0:
        print(i, t, flush=True)
    i += 1
    time.sleep(0.002)
rec.close()
"""


def _wait_gone(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if gone(pid):
            return True
        time.sleep(0.02)
    return gone(pid)


def _run_child(
    path: Path, mode: str, sig: int, run_s: float = 2.5, writer: str = "process", group: bool = False
) -> tuple[int, int, int]:
    """Run the child recorder for run_s, send sig (to its whole process group when group); return (last
    progress index, kill time ns, writer process pid or 0). The writer process, a grandchild, is waited for."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path), mode, writer],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=group,
    )
    writer_pid = 0
    try:
        last = -1
        start = time.monotonic()
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.startswith("writer_pid"):
                writer_pid = int(line.split()[1])
                continue
            last = int(line.split()[0])
            if time.monotonic() - start > run_s and last >= 200:
                break
        kill_ns = time.time_ns()
        if group:
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        proc.wait(timeout=30)
        # An orphaned writer process finishes the log by itself (EOF on its pipe): bounded wait, then make sure.
        assert writer_pid == 0 or _wait_gone(writer_pid, 60), "the writer process did not end after its parent"
        return last, kill_ns, writer_pid
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        if writer_pid and not gone(writer_pid):
            os.kill(writer_pid, signal.SIGKILL)
        if proc.stdout is not None:
            proc.stdout.close()


def _assert_prefix_up_to(log, kill_ns: int, last: int, slack_ns: int) -> list[dict]:
    loop = [p for *_x, p in log.messages("/ctrl/loop")]
    assert [p["i"] for p in loop] == list(range(len(loop)))  # a prefix, nothing missing inside
    assert len(loop) >= 1 and loop[-1]["i"] <= last + 50
    assert loop[-1]["t"] >= kill_ns - slack_ns, f"last record {(kill_ns - loop[-1]['t']) / 1e9:.2f} s before kill"
    assert sum(1 for _ in log.messages("/mavlink/rx")) >= len(loop) - 1
    return loop


@pytest.mark.realtime
def test_sigkill_of_the_controller_alone_the_writer_process_finishes_the_log(tmp_path: Path) -> None:
    """With the process writer, a SIGKILLed controller no longer costs the log: the writer process sees EOF on
    its pipe, writes what it received, finishes, fsyncs and renames. Lost: only the controller's last unshipped
    batch (< 64 items, ~20 ms)."""
    path = tmp_path / "killed.mcap"
    last, kill_ns, writer_pid = _run_child(path, "kill", signal.SIGKILL)
    assert writer_pid > 0
    assert path.exists() and not path.with_name("killed.mcap.part").exists()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()  # finished and indexed
        assert summary is not None and summary.chunk_indexes
    log = open_log(path)
    assert not log.truncated and log.metadata["run"] == {"who": "child"}
    # Everything up to the last shipment (<= ~20 ms before the kill; 0.5 s of slack for a loaded machine).
    _assert_prefix_up_to(log, kill_ns, last, 500_000_000)
    final = [p for *_x, p in log.messages(STATUS_TOPIC)][-1]
    assert final["final"] is True and final["written"] == final["enqueued"] and final["dropped"] == 0


@pytest.mark.realtime
@pytest.mark.parametrize(("writer", "group"), [("thread", False), ("process", True)], ids=["thread", "process-group"])
def test_sigkill_leaves_a_part_file_readable_up_to_about_a_second_before(
    tmp_path: Path, writer: str, group: bool
) -> None:
    """The thread writer killed with its process, or the process writer killed together with its controller
    (SIGKILL to the process group): the .part file is readable up to about one flush interval before."""
    path = tmp_path / "killed.mcap"
    last, kill_ns, writer_pid = _run_child(path, "kill", signal.SIGKILL, writer=writer, group=group)
    assert (writer_pid > 0) == (writer == "process")
    part = path.with_name("killed.mcap.part")
    assert not path.exists() and part.exists()
    with open(part, "rb") as f, pytest.raises(Exception):  # noqa: B017 - the seeking reader cannot open it
        make_reader(f).get_summary()
    log = open_log(part)
    assert log.truncated
    assert log.metadata["run"] == {"who": "child"}
    # Flushes every 1 s: what was recorded more than ~1 s before the kill is on disk. 1 s of slack for a
    # loaded 2-core machine (the writer may be scheduled late).
    _assert_prefix_up_to(log, kill_ns, last, 2_000_000_000)


@pytest.mark.realtime
@pytest.mark.parametrize("writer", WRITERS)
def test_sigterm_close_gives_a_finished_indexed_file(tmp_path: Path, writer: str) -> None:
    path = tmp_path / "term.mcap"
    last, _, _ = _run_child(path, "term", signal.SIGTERM, run_s=1.0, writer=writer)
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


@pytest.mark.realtime
def test_process_writer_ignores_sigint_sigterm_sighup_and_yields_the_cpu(tmp_path: Path) -> None:
    """Ctrl-C, systemd's stop and a dropped SSH session (SIGHUP) reach the whole process group; the parent
    decides when the log ends (and if it dies, the writer process still finishes the log)."""
    rec = open_recorder(tmp_path / "s.mcap")
    rec.start()
    try:
        pid = rec._proc.pid
        # And it yields the CPU to the control loop: SCHED_BATCH (never preempts on wake-up), nice 10.
        assert os.sched_getscheduler(pid) == os.SCHED_BATCH
        assert os.getpriority(os.PRIO_PROCESS, pid) == os.getpriority(os.PRIO_PROCESS, 0) + 10 or (
            os.getpriority(os.PRIO_PROCESS, pid) == 19
        )
        rec.record("/ctrl/loop", {"i": 0}, T0)
        os.kill(pid, signal.SIGINT)
        os.kill(pid, signal.SIGTERM)
        os.kill(pid, signal.SIGHUP)
        time.sleep(0.3)
        rec.record("/ctrl/loop", {"i": 1}, T0 + 1)
        s = rec.stats()
        assert rec._proc.poll() is None and not s["failed"] and s["error"] is None
    finally:
        out = rec.close()
    assert out == tmp_path / "s.mcap" and rec._proc.poll() == 0
    assert [p["i"] for *_x, p in open_log(out).messages("/ctrl/loop")] == [0, 1]


def test_process_writer_stalled_pipe_drops_and_counts_never_blocks(tmp_path: Path) -> None:
    """A stopped writer process (SIGSTOP: a starved or hung writer): the pipe fills, the parent's pending buffer
    fills to queue_size items, further batches are dropped and counted, no call blocks; after SIGCONT everything
    accepted is written and the log's final status carries the parent's drop count."""
    rec = open_recorder(tmp_path / "st.mcap", queue_size=2000)
    rec.start()
    pid = rec._proc.pid
    os.kill(pid, signal.SIGSTOP)
    n = 0
    try:
        t0 = time.monotonic()
        worst_s = 0.0
        while rec.stats()["dropped"] == 0 or n < 20_000:
            t = time.perf_counter()
            for _ in range(100):
                rec.record("/ctrl/command", {"i": n, "pad": "x" * 200}, T0 + n)
                n += 1
            worst_s = max(worst_s, time.perf_counter() - t)
            assert time.monotonic() - t0 < 60 and n < 2_000_000
        s = rec.stats()
        assert s["high_water"] == pytest.approx(2000, abs=64) and s["dropped"] > 0
        assert s["enqueued"] + s["dropped"] == n and not s["failed"]
        # 100 calls incl. shipments; a blocking write would hang here for good. 2 s, not tighter: this VM's
        # hypervisor stalls reach 40 ms, and a loaded CI runner more.
        assert worst_s < 2.0
    finally:
        os.kill(pid, signal.SIGCONT)
    _close_and_check_drops_are_logged(rec)


def test_process_writer_that_dies_is_reported_and_the_caller_flies_on(tmp_path: Path) -> None:
    rec = open_recorder(tmp_path / "d.mcap", flush_interval_ns=10_000_000)
    rec.start()
    for i in range(100):
        rec.record("/ctrl/loop", {"i": i}, T0 + i)
    deadline = time.monotonic() + 30
    # Wait (bounded) until all 100 are readable from the .part (written, then flushed within ~10 ms; the nice-10
    # SCHED_BATCH writer may lag on a loaded machine), then kill.
    while len(list(open_log(rec.part_path).messages("/ctrl/loop"))) < 100:
        assert time.monotonic() < deadline, rec.stats()
        rec.stats()
        time.sleep(0.01)
    os.kill(rec._proc.pid, signal.SIGKILL)
    rec._proc.wait(10)
    for i in range(100, 1000):  # every call returns; nothing raises
        rec.record("/ctrl/loop", {"i": i}, T0 + i)
    s = rec.stats()
    assert s["failed"] and "writer process" in s["error"] and "SIGKILL" in s["error"]
    # Only the 100 shipped before the kill count as enqueued: the batch whose write met EPIPE is dropped.
    assert s["enqueued"] == 100 and s["dropped"] == 900
    out = rec.close()
    assert out == rec.part_path and out.exists()
    log = open_log(out)
    assert log.truncated
    assert [p["i"] for *_x, p in log.messages("/ctrl/loop")] == list(range(100))


def test_the_writer_process_imports_only_the_recorder() -> None:
    """Its entry point must not pull in the control stack (sympy, OSQP, scipy, pymavlink, the runtime)."""
    from vtol_companion.recorder import writer_process

    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import vtol_companion.recorder.writer_child; "
        "print(' '.join(sorted(sys.modules)))"
    )
    out = subprocess.run(
        [sys.executable, "-I", "-c", code, writer_process._PACKAGE_ROOT],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout.split()
    ours = {m for m in out if m.startswith("vtol_companion")}
    assert ours <= {"vtol_companion", "vtol_companion.errors"} | {
        m for m in ours if m.startswith("vtol_companion.recorder")
    }, ours
    assert "vtol_companion.topics" not in ours  # imports control.types
    for heavy in ("sympy", "osqp", "scipy", "pymavlink", "multiprocessing"):
        assert heavy not in out, heavy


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
    rec = open_recorder(
        tmp_path / "full.mcap",
        flush_interval_ns=10_000_000,
        chunk_size=4096,
        opener=lambda p: _FullDisk(p, 64 * 1024),
        writer="thread",
    )
    rec.start()
    _record_until_failed(rec, np.random.default_rng(1))
    _assert_failed_but_readable(rec)


@pytest.fixture
def tiny_tmpfs(tmp_path: Path):
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=128k", "tmpfs", str(mnt)], capture_output=True, timeout=30
    )
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.decode(errors='replace').strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=30)


@pytest.mark.parametrize("writer", WRITERS)
def test_enospc_on_a_real_full_filesystem(tiny_tmpfs: Path, writer: str) -> None:
    """The process writer: the writer process hits ENOSPC, the parent's stats() says so, calls go on."""
    rec = open_recorder(tiny_tmpfs / "full.mcap", flush_interval_ns=10_000_000, chunk_size=4096, writer=writer)
    rec.start()
    _record_until_failed(rec, np.random.default_rng(2))
    _assert_failed_but_readable(rec)


@pytest.mark.parametrize("writer", WRITERS)
def test_unwritable_path_raises_log_error_naming_it(tmp_path: Path, writer: str) -> None:
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("x")
    rec = open_recorder(blocker / "flight.mcap", writer=writer)
    # The process writer: the writer process fails to open the file; the parent raises the same LogError.
    with pytest.raises(LogError, match=r"cannot write flight log .*not_a_dir/flight\.mcap\.part: E[A-Z]+: "):
        rec.start()
    assert rec.close() is None  # never started: nothing to close, no exception
    if writer == "process":
        assert rec._proc is None  # the writer process was reaped

    def denied(p: Path):
        raise PermissionError(13, "Permission denied", str(p))

    with pytest.raises(LogError, match=r"EACCES.*|denied") as info:
        open_recorder(tmp_path / "ro.mcap", opener=denied, writer="thread").start()
    assert "ro.mcap.part" in str(info.value)


def test_process_writer_refuses_what_it_cannot_send_and_bad_writer_names(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"recorder opener=.*cannot be sent to the writer process.*writer='thread'"):
        open_recorder(tmp_path / "x.mcap", opener=lambda p: open(p, "wb"))  # noqa: SIM115
    with pytest.raises(ConfigError, match=r"recorder writer='fork': must be one of 'process', 'thread'"):
        open_recorder(tmp_path / "x.mcap", writer="fork")
    from vtol_companion.runtime.config import RunConfig

    with pytest.raises(ConfigError, match=r"recorder\.writer: must be process or thread, got 'fork'"):
        RunConfig.from_dict({"recorder": {"writer": "fork"}})
    assert RunConfig().recorder.writer == "process"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"queue_size": 0}, "queue_size"),
        ({"flush_interval_ns": 1.5}, "flush_interval_ns"),
        ({"metadata": {"config": {"rate": 250}}}, "config.rate"),
        ({"attachments": {"x.toml": 3}}, "x.toml"),
    ],
)
@pytest.mark.parametrize("writer", WRITERS)
def test_bad_arguments_name_the_field(tmp_path: Path, kwargs: dict, match: str, writer: str) -> None:
    with pytest.raises(ConfigError, match=match):
        open_recorder(tmp_path / "x.mcap", writer=writer, **kwargs)


@pytest.mark.parametrize("writer", WRITERS)
def test_bad_direction_and_part_suffix(tmp_path: Path, writer: str) -> None:
    with pytest.raises(ConfigError, match=r"x\.mcap\.part"):
        open_recorder(tmp_path / "x.mcap.part", writer=writer)
    rec = open_recorder(tmp_path / "x.mcap", writer=writer)
    with pytest.raises(ConfigError, match="'up'"):
        rec.raw("up", b"\x00", T0)


@pytest.mark.parametrize("writer", WRITERS)
def test_unserialisable_payload_is_counted_not_fatal(tmp_path: Path, writer: str) -> None:
    rec = open_recorder(tmp_path / "u.mcap", writer=writer)
    rec.start()
    rec.record("/ctrl/state", {"ok": 1}, T0)
    rec.record("/ctrl/state", {"bad": object()}, T0 + 1)
    rec.record("/ctrl/state", {"ok": 2}, T0 + 2)
    if writer == "process":  # not even picklable: dropped in the parent, the rest of its batch goes on
        rec.record("/ctrl/state", {"bad": lambda: 0}, T0 + 3)
        rec.record("/ctrl/state", {"ok": 3}, T0 + 4)
    out = rec.close()
    s = rec.stats()
    assert s["errors"] == (1 if writer == "thread" else 2) and not s["failed"] and "unserialisable" in s["error"]
    oks = [{"ok": 1}, {"ok": 2}] + ([{"ok": 3}] if writer == "process" else [])
    assert [p for *_x, p in open_log(out).messages("/ctrl/state")] == oks


class _OnlyInTheTests:
    """A class the writer process cannot import: its module (this test file) is not on the child's -I path."""

    def __init__(self, x: int) -> None:
        self.x = x


@pytest.mark.parametrize("where", ["test_module", "__main__"])
def test_a_payload_the_writer_process_cannot_rebuild_costs_one_item_not_the_log(
    tmp_path: Path, where: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A class from the caller's __main__ or from a module only on the caller's sys.path pickles in the
    controller but cannot be unpickled in the writer process. It must cost that one item (one counted error, as
    with the thread writer), not the writer process and with it the whole log."""
    if where == "__main__":
        cls = type("Foo", (), {"__module__": "__main__"})
        monkeypatch.setattr(sys.modules["__main__"], "Foo", cls, raising=False)
        bad = cls()
    else:
        bad = _OnlyInTheTests(1)
    rec = open_recorder(tmp_path / "m.mcap")
    rec.start()
    rec.record("/x", {"i": 0}, T0)
    rec.record("/x", {"i": 1, "foo": bad}, T0 + 1)
    rec.record("/x", {"i": 2}, T0 + 2)
    for i in range(3, 10):
        rec.record("/x", {"i": i}, T0 + i)
    out = rec.close(timeout_s=20)
    s = rec.stats()
    assert out == tmp_path / "m.mcap", s
    assert s["errors"] == 1 and not s["failed"] and s["written"] == 9, s
    assert "writer process" in s["error"] and ("Foo" in s["error"] or "_OnlyInTheTests" in s["error"])
    assert [p["i"] for *_x, p in open_log(out).messages("/x")] == [0, 2, 3, 4, 5, 6, 7, 8, 9]


def test_an_undecodable_frame_is_skipped_counted_and_the_framing_stays_in_sync(tmp_path: Path) -> None:
    """Whatever makes one frame fail to unpickle in the writer process (here: garbage after a valid length
    prefix), the writer process skips that frame, counts it, and goes on with the next ones."""
    import struct

    rec = open_recorder(tmp_path / "g.mcap")
    rec.start()
    rec.record("/x", {"i": 0}, T0)
    rec.stats()  # ships: the pipe is empty of partial frames, so the raw frame below starts on a boundary
    assert not rec._pending
    garbage = b"\x80\x05not a pickle at all"
    os.write(rec._data_fd, struct.pack("<I", len(garbage)) + garbage)
    rec.record("/x", {"i": 1}, T0 + 1)
    out = rec.close(timeout_s=20)
    s = rec.stats()
    assert out == tmp_path / "g.mcap", s
    assert s["undecodable_batches"] == 1 and s["errors"] == 1 and not s["failed"] and s["written"] == 2, s
    assert "undecodable" in s["error"]
    log = open_log(out)
    assert [p["i"] for *_x, p in log.messages("/x")] == [0, 1]
    final = [p for *_x, p in log.messages(STATUS_TOPIC)][-1]
    assert final["undecodable_batches"] == 1 and final["errors"] == 1


def test_any_exception_in_the_writer_process_still_finishes_and_renames_the_log(tmp_path: Path) -> None:
    """A well-formed frame the writer process does not expect (a bug on either side) raises in its main loop:
    the log written so far is still finished, indexed and renamed, and the parent hears why."""
    from vtol_companion.recorder.pipe import pack_frame

    rec = open_recorder(tmp_path / "e.mcap")
    rec.start()
    rec.record("/x", {"i": 0}, T0)
    rec.stats()
    assert not rec._pending
    os.write(rec._data_fd, pack_frame(42))  # not a (kind, ...) tuple: TypeError in child_main
    deadline = time.monotonic() + 20
    while rec._proc.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    rec.record("/x", {"i": 1}, T0 + 1)  # the caller flies on
    s = rec.stats()
    assert s["failed"] and "TypeError" in s["error"], s
    out = rec.close(timeout_s=20)
    assert out == tmp_path / "e.mcap"
    log = open_log(out)
    assert not log.truncated
    assert [p["i"] for *_x, p in log.messages("/x")] == [0]
    final = [p for *_x, p in log.messages(STATUS_TOPIC)][-1]
    assert final["final"] is True and "TypeError" in final["error"]


def test_a_queue_smaller_than_one_shipment_still_writes_everything(tmp_path: Path) -> None:
    """queue_size below SHIP_ITEMS (64): the writer process puts a batch's items as they fit instead of
    waiting for room for the whole batch (which never comes)."""
    rec = open_recorder(tmp_path / "q.mcap", queue_size=10)
    rec.start()
    for i in range(100):
        rec.record("/x", {"i": i}, T0 + i)
    t = time.monotonic()
    out = rec.close(timeout_s=10)
    took_s = time.monotonic() - t
    s = rec.stats()
    assert out == tmp_path / "q.mcap" and not s["failed"], s
    assert took_s < 8, took_s
    # 100 small items fit the pipe, so the parent drops nothing and the writer process, waiting for room item by
    # item, drops nothing either.
    assert s["enqueued"] == s["written"] == 100 and s["dropped"] == 0, s
    assert [p["i"] for *_x, p in open_log(out).messages("/x")] == list(range(100))


def test_builtin_subclasses_reach_the_writer_process_as_their_base_type(tmp_path: Path) -> None:
    """A str Enum or a namedtuple (JSON writes them as their base type) is sent as that base type, so the
    writer process never imports the module that defines it; both writers write the same JSON."""
    import collections
    import enum

    class Mode(enum.StrEnum):
        MPC = "mpc"

    class Level(enum.IntEnum):
        HIGH = 3

    Pair = collections.namedtuple("Pair", "a b")
    payload = {"mode": Mode.MPC, "level": Level.HIGH, "pair": Pair(1, 2.5), "arr": np.arange(3)}
    got = {}
    for writer in WRITERS:
        rec = open_recorder(tmp_path / f"{writer}.mcap", writer=writer)
        rec.start()
        rec.record("/x", payload, T0)
        out = rec.close()
        s = rec.stats()
        assert s["errors"] == 0 and s["written"] == 1, s
        got[writer] = [p for *_x, p in open_log(out).messages("/x")]
    assert got["process"] == got["thread"] == [{"mode": "mpc", "level": 3, "pair": [1, 2.5], "arr": [0, 1, 2]}]


def test_one_factory_and_one_constructor_for_both_writers(tmp_path: Path) -> None:
    assert type(open_recorder(tmp_path / "x.mcap")) is ProcessFlightRecorder
    assert type(open_recorder(tmp_path / "x.mcap", writer="thread")) is ThreadFlightRecorder
    for cls in (ProcessFlightRecorder, ThreadFlightRecorder):  # the writer is the factory's choice, not theirs
        with pytest.raises(TypeError):
            cls(tmp_path / "x.mcap", writer=cls.WRITER)  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        ThreadFlightRecorder(tmp_path / "x.mcap", queue=3)  # type: ignore[call-arg]
    with pytest.raises(ConfigError, match="queue_size"):
        ProcessFlightRecorder(tmp_path / "x.mcap", queue_size=0)
    assert isinstance(ThreadFlightRecorder(tmp_path / "x.mcap"), ThreadFlightRecorder)


def test_process_writer_pid_is_there_while_it_runs(tmp_path):
    """The loop bench reads the writer process's CPU through writer_pid (the controller's rusage misses it)."""
    rec = open_recorder(tmp_path / "p.mcap", writer="process")
    assert rec.writer_pid is None
    rec.start()
    try:
        pid = rec.writer_pid
        assert isinstance(pid, int) and os.path.exists(f"/proc/{pid}") == os.path.exists("/proc/self")
    finally:
        rec.close()
    assert rec.writer_pid is None
