"""The flight recorder's writer process: the thread engine fed from a pipe, finishing the log whatever happens.

It ignores SIGINT, SIGTERM and SIGHUP (the parent decides when the log ends), writes every batch it receives
with the thread engine on its own main thread (``start(threaded=False)``: no writer thread), and on the
finish message or at EOF (the parent died) finishes, fsyncs and renames ``.part`` -> final. It reports the
engine's stats over a second pipe about every 0.1 s, at once when the engine fails, and at the end. It
imports only the recorder, mcap, orjson and numpy.
"""

from __future__ import annotations

import contextlib
import os
import time
import traceback
from typing import Any

from vtol_companion.errors import ConfigError, LogError
from vtol_companion.recorder.pipe import MSG_BATCH, MSG_FINISH, MSG_INIT, FrameReader, pack_frame, write_all
from vtol_companion.recorder.writer import ThreadFlightRecorder

REPORT_INTERVAL_NS = 100_000_000  # child -> parent stats
_FINAL_REPORT_TIMEOUT_NS = 30_000_000_000  # the child's blocking report writes (start, final)
WRITER_NICE = 10  # the writer process's nice increment (see _lower_priority)


def _report(engine: ThreadFlightRecorder, **extra: Any) -> dict[str, Any]:
    s = engine.stats()
    s["dropped_own"] = engine._dropped  # the parent adds its own drops itself
    s.update(extra)
    return s


def _send_report(fd: int, report: dict[str, Any], blocking: bool) -> None:
    # Reports are < PIPE_BUF, so a non-blocking write is all or nothing: a parent that does not read (it calls
    # stats() rarely) only makes the child skip reports, never stall.
    try:
        if blocking:
            write_all(fd, pack_frame(report), time.monotonic_ns() + _FINAL_REPORT_TIMEOUT_NS)
        else:
            os.write(fd, pack_frame(report))
    except OSError:
        pass  # the parent is gone or not reading; the log itself has /recorder/status


def _lower_priority() -> None:
    """Keep the writer process from taking the CPU from the control loop.

    SCHED_BATCH: a waking batch task never preempts the running one, so a shipment's pipe write does not make
    this process preempt the loop thread on its CPU. nice 10: the loop (and the plant in SITL) win when the
    CPUs are contended; the writer's queue holds ``queue_size`` items before anything is dropped.
    """
    with contextlib.suppress(AttributeError, OSError):  # not Linux, or a sandbox that refuses
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    with contextlib.suppress(AttributeError, OSError):
        os.nice(WRITER_NICE)


def child_main(data_fd: int, status_fd: int) -> int:
    """The writer process: run the thread engine on what arrives on ``data_fd``; report on ``status_fd``.

    Whatever goes wrong after the engine started (a frame that does not unpickle is skipped and counted; any
    other exception ends the loop), the ``finally`` finishes and renames the log and sends the final report.
    """
    os.set_blocking(status_fd, False)
    _lower_priority()
    reader = FrameReader(data_fd)
    init: list[Any] = []
    while not init and not reader.eof:
        init = reader.read(None)
    if not init or not isinstance(init[0], tuple) or init[0][0] != MSG_INIT:
        return 1
    msgs = init[1:]
    try:
        engine = ThreadFlightRecorder(**init[0][1])
        engine.start(threaded=False)  # this thread writes (a second one only cost GIL hand-offs and wake-ups)
    except (ConfigError, LogError) as exc:
        _send_report(status_fd, {"start_error": str(exc)}, blocking=True)
        return 2
    _send_report(status_fd, _report(engine, started=True), blocking=True)
    finished = False
    crash: str | None = None
    try:
        finished = _child_loop(engine, reader, msgs, status_fd)
    except BaseException as exc:  # anything, even a KeyboardInterrupt: finish the log first
        crash = f"writer process error: {type(exc).__name__}: {exc}"
        engine._upstream_error = engine._upstream_error or crash
        traceback.print_exc()
    finally:
        result = engine.close()
        report = _report(engine, final=True, result=str(result) if result else None, eof=not finished)
        if crash is not None:
            report["failed"] = True
            report["error"] = report["error"] or crash
        _send_report(status_fd, report, True)
    return 0 if crash is None else 3


def _child_loop(engine: ThreadFlightRecorder, reader: FrameReader, msgs: list[Any], status_fd: int) -> bool:
    """Write what arrives until the finish message (True) or EOF (False).

    Each batch is written as it is read, on this thread: while a write is slow (a stalled disk) nothing more is
    read, the pipe fills and the controller holds up to ``queue_size`` items, then drops and counts them."""
    mono = time.monotonic_ns
    next_report_ns = mono() + REPORT_INTERVAL_NS
    was_failed = False
    seen_undecodable = 0
    while True:
        if reader.undecodable != seen_undecodable:  # before the messages: a finish message ends the loop
            seen_undecodable = reader.undecodable
            engine._undecodable_batches = seen_undecodable
            if engine._upstream_error is None:
                engine._upstream_error = (
                    f"undecodable batch from the controller, its items lost ({reader.undecodable_error})"
                )
        for msg in msgs:
            kind = msg[0]
            if kind == MSG_BATCH:
                engine._dropped_upstream = msg[1]
                engine.write_inline(msg[2])
            elif kind == MSG_FINISH:
                engine._dropped_upstream = msg[1]
                return True
        if not msgs:
            engine.service()  # a quiet pipe: the flush and the fsync are still due on time
        if reader.eof:
            return False
        now = mono()
        failed = engine.stats()["failed"]
        if now >= next_report_ns or failed != was_failed:
            _send_report(status_fd, _report(engine), blocking=False)
            next_report_ns = now + REPORT_INTERVAL_NS
            was_failed = failed
        msgs = reader.read(REPORT_INTERVAL_NS // 2)
