"""The flight recorder's default writer (``writer="process"``): the loop side of a writer process.

``raw``/``decoded``/``record`` append to a local list (no lock, no syscall); every ``SHIP_ITEMS`` items or
``SHIP_INTERVAL_NS`` the list is shipped to the writer process (:mod:`~vtol_companion.recorder.writer_child`)
as one screened pickle in one write on a non-blocking pipe. What the pipe does not take waits in a pending
buffer sent first next time; while that buffer is full, new batches are dropped and counted. The caller never
blocks on the pipe (``close()`` waits, with its timeout). Why a process: when only the controller dies (a
crash, SIGKILL, the OOM killer), the writer process gets EOF and still finishes the log, and no recorder work
runs under the control loop's GIL. docs/logs.md lists what :meth:`ProcessFlightRecorder.stats` counts.
"""

from __future__ import annotations

import collections
import contextlib
import fcntl
import io
import os
import pickle
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from vtol_companion.errors import ConfigError, LogError
from vtol_companion.recorder.base import FlightRecorder, Opener
from vtol_companion.recorder.pipe import (
    MSG_BATCH,
    MSG_FINISH,
    MSG_INIT,
    POLL_SLICE_NS,
    FrameReader,
    ScreeningPickler,
    batch_frame,
    pack_frame,
    write_all,
)

SHIP_ITEMS = 64  # items per shipment: one pickle + one write amortised over ~6-8 ticks' records at 500 Hz
SHIP_INTERVAL_NS = 20_000_000  # ... or this long after the previous shipment (bounds the child's lag)
PIPE_SIZE_BYTES = 1 << 20  # F_SETPIPE_SZ request (Linux; the default 64 KiB is ~80 ms of a 500 Hz flight)
START_TIMEOUT_NS = 60_000_000_000  # interpreter + mcap + numpy import on a loaded 2-core machine: ~0.2-1 s
_KILL_WAIT_S = 10.0  # after SIGKILL: a process stuck in the kernel dies when its call returns

_F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)

# The child's bootstrap. SIGINT/SIGTERM/SIGHUP are ignored before anything is imported (SIGHUP: a dropped SSH
# session hits the foreground process group; the writer process can still finish the log then). -I (isolated):
# no cwd, no PYTHONPATH or user site on sys.path; the package root is put there explicitly, so the child imports
# the same vtol_companion as the parent and nothing else of the parent's (its __main__ is never re-run).
_BOOT = (
    "import signal, sys\n"
    "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
    "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
    "signal.signal(signal.SIGHUP, signal.SIG_IGN)\n"
    "sys.path.insert(0, sys.argv[1])\n"
    "from vtol_companion.recorder.writer_child import child_main\n"
    "sys.exit(child_main(int(sys.argv[2]), int(sys.argv[3])))\n"
)
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])


def _signal_text(returncode: int) -> str:
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exit code {returncode}"


class ProcessFlightRecorder(FlightRecorder):
    """The ``writer="process"`` recorder; arguments and methods as :class:`FlightRecorder`.

    ``clock_ns`` and ``opener`` go to the writer process and must be picklable (module-level functions);
    anything else is a :class:`ConfigError` that says to use ``writer="thread"``.
    """

    WRITER = "process"

    def _setup(self, clock_ns: Callable[[], int] | None, opener: Opener | None) -> None:
        for name, value in (("clock_ns", clock_ns), ("opener", opener)):
            if value is None:
                continue
            try:
                pickle.dumps(value)
            except Exception as exc:  # pickling raises many types (PicklingError, TypeError, ...)
                raise ConfigError(
                    f"recorder {name}={value!r}: cannot be sent to the writer process ({type(exc).__name__}); "
                    "use writer='thread' for an unpicklable one"
                ) from None
        self._engine_args = {
            "path": str(self.path),
            "metadata": self._metadata,
            "attachments": self._attachments,
            "queue_size": self._queue_size,
            "flush_interval_ns": self._flush_interval_ns,
            "chunk_size": self._chunk_size,
            "fsync_interval_ns": self._fsync_interval_ns,
            "clock_ns": clock_ns,
            "opener": opener,
        }
        # Producer side (the control loop's thread only).
        self._batch: list[tuple] = []
        self._ship_due_ns = 0
        self._pending: collections.deque = collections.deque()  # [memoryview, items] not yet taken by the pipe
        self._pending_items = 0
        self._enqueued = 0
        self._dropped = 0
        self._high_water = 0
        self._errors = 0  # parent-side: items that could not be pickled
        self._error: str | None = None  # parent-side: writer process gone, unpicklable payload
        self._failed = False
        self._accepting = False
        self._closed = False
        self._result: Path | None = None
        # Writer process.
        self._proc: subprocess.Popen | None = None
        self._data_fd = -1
        self._reports: FrameReader | None = None
        self._report: dict[str, Any] = {}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the writer process, which opens ``NAME.mcap.part`` and writes header, metadata, attachments.

        Raises :class:`LogError` naming the path when it cannot be created or written (the writer process's
        own error, same text as the thread writer's) or when the writer process cannot be started.
        """
        if self._proc is not None or self._closed:
            raise LogError(f"recorder {self.path}: start() called twice")
        r_data, w_data = os.pipe()
        r_stat, w_stat = os.pipe()
        try:
            with contextlib.suppress(OSError):  # the default size works, with more partial writes under load
                fcntl.fcntl(w_data, _F_SETPIPE_SZ, PIPE_SIZE_BYTES)
            env = dict(os.environ)
            # numpy comes with the schema code; its BLAS pool is of no use to the writer.
            env.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
            # A fresh interpreter ("spawn"), not fork: the parent has numpy/OpenBLAS threads, the OSQP solver and
            # the MAVLink socket; a forked child would inherit the socket, a copy of the whole address space and
            # any lock another thread held at fork time. multiprocessing's spawn would re-run the parent's
            # __main__ (the CLI, a bench script: the whole control stack) in the child; an explicit
            # `python -I -c BOOT` imports only the recorder package.
            self._proc = subprocess.Popen(
                [sys.executable, "-I", "-c", _BOOT, _PACKAGE_ROOT, str(r_data), str(w_stat)],
                pass_fds=(r_data, w_stat),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                env=env,
            )
        except OSError as exc:
            for fd in (r_data, w_data, r_stat, w_stat):
                os.close(fd)
            raise LogError(f"cannot start the flight recorder's writer process for {self.part_path}: {exc}") from exc
        os.close(r_data)
        os.close(w_stat)
        os.set_blocking(w_data, False)
        os.set_blocking(r_stat, False)
        self._data_fd = w_data
        self._reports = FrameReader(r_stat, read_size=1 << 16)  # reports are < PIPE_BUF each
        deadline_ns = time.monotonic_ns() + START_TIMEOUT_NS
        first: dict[str, Any] | None = None
        try:
            if write_all(w_data, pack_frame((MSG_INIT, self._engine_args)), deadline_ns):
                while first is None and not self._reports.eof and time.monotonic_ns() < deadline_ns:
                    got = self._reports.read(min(POLL_SLICE_NS, max(deadline_ns - time.monotonic_ns(), 0)))
                    first = got[0] if got else None
        except BrokenPipeError:
            first = None
        if first is None or "start_error" in first:
            self._stop_child(kill=first is None)
            code = self._proc.returncode
            self._proc = None  # as the thread writer: a failed start() leaves nothing to close
            if first is not None:
                raise LogError(first["start_error"])
            why = f"({_signal_text(code)})" if code is not None else f"(no answer within {START_TIMEOUT_NS // 10**9} s)"
            raise LogError(f"cannot start the flight recorder's writer process for {self.part_path} {why}")
        self._report = first
        self._accepting = True
        self._ship_due_ns = time.monotonic_ns() + SHIP_INTERVAL_NS

    def close(self, timeout_s: float = 60.0) -> Path | None:
        """Ship the rest, tell the writer process to finish, wait for it (``timeout_s``), reap it; idempotent.

        Returns the finished file's path, the ``.part`` path when the recorder failed and could not finish
        (the data written so far is kept), or ``None`` if it was never started.

        Not from a signal handler: a handler that interrupts a shipment between a partial pipe write and the
        bookkeeping of its remainder would make close() send the finish message after half a frame. Set a
        flag in the handler and close from the recording thread.
        """
        if self._closed:
            return self._result
        self._closed = True
        if self._proc is None:
            return None
        deadline_ns = time.monotonic_ns() + round(timeout_s * 1e9)
        final: dict[str, Any] | None = None
        try:
            if self._accepting:
                self._ship()
            self._accepting = False
            try:
                sent = True
                while sent and self._pending:
                    view, n = self._pending.popleft()
                    sent = write_all(self._data_fd, view, deadline_ns)
                    self._pending_items -= n
                sent = sent and write_all(self._data_fd, pack_frame((MSG_FINISH, self._dropped)), deadline_ns)
            except OSError:
                sent = False  # the writer process is gone; what it wrote is on disk
            os.close(self._data_fd)  # EOF: the child finishes even if the message did not get through
            self._data_fd = -1
            final = self._await_final(deadline_ns)
        finally:
            killed = self._stop_child(kill=final is None, wait_ns=max(deadline_ns - time.monotonic_ns(), 0))
        if final is not None:
            self._result = Path(final["result"]) if final.get("result") else None
        else:
            if killed:
                self._note_error(f"writer process for {self.part_path} did not finish within {timeout_s} s (killed)")
            elif not self._failed:
                self._note_child_gone()
            self._result = self.part_path if self.part_path.exists() else None
        return self._result

    # ------------------------------------------------------------------ producer side (non-blocking)
    def _put(self, item: tuple) -> None:
        if not self._accepting:
            self._dropped += 1
            return
        batch = self._batch
        batch.append(item)
        if len(batch) >= SHIP_ITEMS or time.monotonic_ns() >= self._ship_due_ns:
            self._ship()

    def _put_many(self, items: list[tuple]) -> None:
        """As one :meth:`_put` per item, with the shipment check once (a shipment may carry a few more than
        ``SHIP_ITEMS``)."""
        if not self._accepting:
            self._dropped += len(items)
            return
        batch = self._batch
        batch.extend(items)
        if len(batch) >= SHIP_ITEMS or time.monotonic_ns() >= self._ship_due_ns:
            self._ship()

    def _ship(self) -> None:
        items = self._batch
        self._batch = []
        self._ship_due_ns = time.monotonic_ns() + SHIP_INTERVAL_NS
        pipe_clear = self._send_pending()
        if not items:
            return
        # The pipe is still full (or the writer process is gone): keep at most queue_size items waiting.
        if not pipe_clear and (not self._accepting or self._pending_items + len(items) > self._queue_size):
            self._dropped += len(items)
            return
        try:
            frame = batch_frame((MSG_BATCH, self._dropped, items))
        except Exception:  # an unpicklable payload is the caller's bug: keep the others
            frame = self._frame_picklable(items)
            if frame is None:
                return
        n = len(items)
        self._enqueued += n
        if not self._pending:
            try:
                k = os.write(self._data_fd, frame)
            except BlockingIOError:
                k = 0
            except OSError:
                # Lost with the writer process: dropped, not enqueued.
                self._enqueued -= n
                self._dropped += n
                self._note_child_gone()
                return
            if k == len(frame):
                return
            frame = memoryview(frame)[k:]
        self._pending.append((memoryview(frame), n))
        self._pending_items += n
        if self._pending_items > self._high_water:
            self._high_water = self._pending_items

    def _frame_picklable(self, items: list[tuple]) -> bytes | None:
        good = []
        for item in items:
            try:
                ScreeningPickler(io.BytesIO(), protocol=pickle.HIGHEST_PROTOCOL).dump(item)
            except Exception as exc:
                self._errors += 1
                if self._error is None:
                    self._error = f"unserialisable payload on {item[1]}: {type(exc).__name__}: {exc}"
                continue
            good.append(item)
        if not good:
            return None
        items[:] = good
        return batch_frame((MSG_BATCH, self._dropped, good))

    def _send_pending(self) -> bool:
        """Write what the pipe takes of the pending buffer without blocking; True when it is empty."""
        pending = self._pending
        while pending:
            view, n = pending[0]
            try:
                k = os.write(self._data_fd, view)
            except BlockingIOError:
                return False
            except OSError:
                self._note_child_gone()
                return False
            if k < len(view):
                pending[0] = (view[k:], n)
                return False
            pending.popleft()
            self._pending_items -= n
        return True

    # ------------------------------------------------------------------ writer process
    def _read_reports(self, timeout_ns: int | None = 0) -> None:
        if self._reports is None:
            return
        try:
            got = self._reports.read(timeout_ns)
        except OSError:
            return
        for report in got:
            self._report = report

    def _await_final(self, deadline_ns: int) -> dict[str, Any] | None:
        while True:
            if self._report.get("final"):
                return self._report
            remaining_ns = deadline_ns - time.monotonic_ns()
            if remaining_ns <= 0 or self._reports is None or self._reports.eof:
                return None
            self._read_reports(min(remaining_ns, 5 * POLL_SLICE_NS))

    def _stop_child(self, kill: bool, wait_ns: int = 5_000_000_000) -> bool:
        """Reap the writer process, SIGKILLing it at once when ``kill`` or after ``wait_ns``; True if killed."""
        proc = self._proc
        if self._data_fd >= 0:
            os.close(self._data_fd)
            self._data_fd = -1
        killed = False
        if proc is not None and proc.poll() is None:
            if not kill:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(wait_ns / 1e9)
            if proc.poll() is None:
                killed = True
                proc.kill()
                # A process stuck in the kernel (a hung disk) dies when the call returns; the OS reaps it then.
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(_KILL_WAIT_S)
        if self._reports is not None:
            self._read_reports()
            os.close(self._reports.fd)
            self._reports = None
        return killed

    def _note_error(self, text: str) -> None:
        self._failed = True
        if self._error is None:
            self._error = text

    def _note_child_gone(self) -> None:
        """The writer process died or closed its pipe: say so once, drop from here on, keep flying."""
        self._accepting = False
        if self._pending_items:
            self._dropped += self._pending_items
            self._enqueued -= self._pending_items
            self._pending.clear()
            self._pending_items = 0
        self._dropped += len(self._batch)
        self._batch = []
        proc = self._proc
        code = proc.poll() if proc is not None else None
        how = _signal_text(code) if code is not None else "its pipe closed"
        self._note_error(f"flight recorder writer process for {self.part_path} ended unexpectedly ({how})")

    @property
    def writer_pid(self) -> int | None:
        """The writer process's pid while it runs (None before start and after close), e.g. to read its CPU."""
        proc = self._proc
        return proc.pid if proc is not None and proc.returncode is None else None

    def stats(self) -> dict[str, Any]:
        """Counters: enqueued, written, dropped, high_water, queue_depth, bytes, errors, failed, error.

        Ships the local batch and reads the writer process's reports first (see the module docstring).
        """
        if self._accepting:
            if self._batch:
                self._ship()
            elif self._pending:
                self._send_pending()
        # Also after the writer process is gone (a shipment met EPIPE): its final report says why it ended.
        self._read_reports()
        if self._accepting and self._proc is not None and self._proc.poll() is not None:
            self._read_reports()
            # Gone while we still send: after a crash it finished the log (its final report says why).
            self._note_child_gone()
        r = self._report
        child_error = r.get("error")
        return {
            "enqueued": self._enqueued,
            "written": r.get("written", 0),
            "dropped": self._dropped + r.get("dropped_own", 0),
            "high_water": max(self._high_water, r.get("high_water", 0)),
            "queue_depth": len(self._batch) + self._pending_items + r.get("queue_depth", 0),
            "queue_size": self._queue_size,
            "bytes": r.get("bytes", 0),
            "errors": self._errors + r.get("errors", 0),
            "undecodable_batches": r.get("undecodable_batches", 0),
            "failed": self._failed or bool(r.get("failed", False)),
            "error": child_error or self._error,
            "flush_supported": r.get("flush_supported", True),
        }
