"""The flight recorder's writer process (``writer="process"``, the default).

Why a process, as measured (2-core Firecracker VM, nested virtualisation; docs/runtime.md):

* **A finished log when only the controller dies.** A SIGKILL or crash of the controller (or the OOM killer
  picking it, the bigger process) gives the writer process EOF on its pipe: it writes what it received,
  finishes, fsyncs and renames. With the thread writer the log stays ``.part`` up to the last flush (~1 s).
  This is the reason it is the default.
* **No recorder work under the control loop's GIL**, by construction (JSON encoding, MCAP, zstd).
* **Timing: no measured gain on that VM.** Five interleaved 500 Hz MPC runs per variant against the SITL:
  deadline misses 6.4 % (process) / 6.0 % (thread) / 5.6 % (no recorder), rx->tx p99 1.01 / 1.07 / 0.74 ms,
  all inside the run-to-run spread; the hypervisor's stalls dominate there. A quieter machine may show a
  difference; none is claimed here.
* The cost: a second interpreter (recorder + mcap + numpy; 500 Hz runs: RSS 31-32 MiB at start, 34-35 MiB
  after 5 s, 36.5 MiB after 20 s and levelling off, PSS ~10 MiB less; the controller ~74 MiB), ~0.5 us per call
  amortised on the loop side (a shipment: one pickle + one pipe write, p50 ~13 us hot, ~43 us after sleeps,
  on that VM), and its own failure modes, handled here: a payload the child cannot unpickle (screened in the
  parent, and skipped and counted in the child), a child that dies (reported, the loop flies on), a stalled
  child (the parent drops and counts).

Parent (:class:`ProcessFlightRecorder`, same API as :class:`~vtol_companion.recorder.writer.FlightRecorder`):

* ``raw``/``decoded``/``record`` append a tuple to a local list (no lock, no syscall). When the list holds
  ``SHIP_ITEMS`` items, or ``SHIP_INTERVAL_NS`` have passed since the last shipment (checked on append), and at
  :meth:`~ProcessFlightRecorder.stats` and :meth:`~ProcessFlightRecorder.close`, the list is shipped: one
  pickle (screened: only what the child can rebuild, see :class:`_ScreeningPickler`) and one ``os.write`` on
  a NON-BLOCKING pipe. What the pipe does not take waits in a pending buffer that is sent first next time;
  while that buffer holds ``queue_size`` items, new batches are dropped and counted. The parent's drop count
  travels with every batch, so the child's ``/recorder/status`` has it.
* The caller never blocks on the pipe (``close()`` waits, with its timeout).

Child (:func:`child_main`): a fresh interpreter that imports only ``vtol_companion.recorder.*``, mcap and
numpy (the schema code's dependency; one BLAS thread). It ignores SIGINT, SIGTERM and SIGHUP (Ctrl-C,
systemd's stop and a dropped SSH session reach the whole process group; the parent decides when the log
ends), runs the thread engine, feeds it every batch, and on the finish message or at EOF (the parent died,
e.g. SIGKILL) drains, ``finish()``es, fsyncs and renames ``.part`` -> final. It reports the engine's stats
over a second pipe about every 0.1 s (so at least every flush), at once when the engine fails, and at the
end. A frame it cannot unpickle is skipped and counted (``undecodable_batches``, also in ``errors``); any
other exception ends its loop, and the log is still finished and renamed, with a final report that says why.

Counters seen by the parent's :meth:`~ProcessFlightRecorder.stats`:

* ``enqueued``: items shipped (written to the pipe or waiting in the pending buffer); ``written``, ``bytes``,
  ``errors``, ``undecodable_batches``: the writer process's last report (``errors`` adds the items refused
  in the parent); ``dropped``: parent drops (pending buffer full, writer process gone) plus the writer
  process's own (after its engine failed);
* ``high_water``: the fullest either buffer got, in items: the parent's pending buffer (items shipped but not
  yet taken by the pipe) or the writer process's queue (items received, not yet written). Both are bounded
  by ``queue_size``; ``high_water == queue_size`` means messages were dropped.
* ``queue_depth``: items in the local list and the pending buffer plus the writer process's last reported
  queue depth (items in the pipe itself are not counted).
"""

from __future__ import annotations

import collections
import contextlib
import fcntl
import io
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from vtol_companion.errors import ConfigError, LogError
from vtol_companion.recorder.writer import (
    FlightRecorder,
    Opener,
    ThreadFlightRecorder,
)

SHIP_ITEMS = 64  # items per shipment: one pickle + one write amortised over ~6-8 ticks' records at 500 Hz
SHIP_INTERVAL_NS = 20_000_000  # ... or this long after the previous shipment (bounds the child's lag)
REPORT_INTERVAL_NS = 100_000_000  # child -> parent stats
PIPE_SIZE_BYTES = 1 << 20  # F_SETPIPE_SZ request (Linux; the default 64 KiB is ~80 ms of a 500 Hz flight)
CHILD_BATCH = 256  # the engine's items per burst inside the writer process (no control loop shares its GIL)
_BACKPRESSURE_POLL_NS = 2_000_000  # the child's wait for room in its engine's queue
_FINAL_REPORT_TIMEOUT_NS = 30_000_000_000  # the child's blocking report writes (start, final)
WRITER_NICE = 10  # the writer process's nice increment (see _lower_priority)
START_TIMEOUT_NS = 60_000_000_000  # interpreter + mcap + numpy import on a loaded 2-core machine: ~0.2-1 s
_POLL_SLICE_NS = 100_000_000  # longest single wait in the parent's bounded waits (start, close)
_KILL_WAIT_S = 10.0  # after SIGKILL: a process stuck in the kernel dies when its call returns

_MSG_INIT = 0
_MSG_BATCH = 1
_MSG_FINISH = 2
_HEADER = struct.Struct("<I")  # frame = little-endian u32 payload length + pickle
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
    "from vtol_companion.recorder.writer_process import child_main\n"
    "sys.exit(child_main(int(sys.argv[2]), int(sys.argv[3])))\n"
)
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])


def _frame(obj: object) -> bytes:
    payload = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return _HEADER.pack(len(payload)) + payload


# Modules whose objects the writer process can rebuild without importing anything of the caller's (it imports
# the recorder, mcap and numpy only, under -I).
_SAFE_MODULES = frozenset({"builtins", "numpy", "collections", "copyreg", "_codecs"})
_BUILTIN_BASES = (str, int, float, dict, list, tuple)
_SAFE_TYPES: set[type] = set()  # types from _SAFE_MODULES seen so far (not builtins: their callables vary)


class _ScreeningPickler(pickle.Pickler):
    """Pickles a batch only if the writer process can unpickle it: builtins, numpy, collections.

    Why: a class from the caller's ``__main__`` (a script, a bench) or from a module only on the caller's
    ``sys.path`` pickles here and fails to unpickle in the writer process; a class from the control stack
    would make the writer process import it (sympy, OSQP) mid-flight. Such a payload could not be JSON-encoded
    either (the thread writer counts it as one error), except subclasses of str/int/float/dict/list/tuple
    (a str Enum, a namedtuple), which JSON writes as their base type: they are sent as that base type. The
    rest raises here, so :meth:`ProcessFlightRecorder._frame_picklable` drops that item alone and counts it.
    ``reducer_override`` is not called for exact builtins (the bulk of a payload), so the cost is one Python
    call per numpy array or scalar.
    """

    def reducer_override(self, obj: Any) -> Any:
        cls = type(obj)
        if cls in _SAFE_TYPES:  # numpy arrays and scalars, after the first: one set lookup
            return NotImplemented
        if cls.__module__ == "builtins":
            if callable(obj):  # a class or function pickled by reference: its own module must be importable
                module = getattr(obj, "__module__", None)
                if module is not None and module.partition(".")[0] not in _SAFE_MODULES:
                    raise pickle.PicklingError(
                        f"{module}.{getattr(obj, '__qualname__', obj)!s} is not sent to the writer process "
                        "(it imports only the recorder, numpy and mcap)"
                    )
            return NotImplemented
        if cls.__module__.partition(".")[0] in _SAFE_MODULES:
            _SAFE_TYPES.add(cls)
            return NotImplemented
        for base in _BUILTIN_BASES:
            if isinstance(obj, base):
                return base, (base(obj) if base in (dict, list, tuple) else _exact(base, obj),)
        raise pickle.PicklingError(
            f"{cls.__module__}.{cls.__qualname__} objects are not sent to the writer process "
            "(it imports only the recorder, numpy and mcap; record plain values)"
        )


def _exact(base: type, obj: Any) -> Any:
    # The base type's own conversion, not the subclass's __str__/__int__ (an Enum's str() is "Mode.X").
    if base is str:
        return str.__str__(obj)
    if base is int:
        return int.__index__(obj)
    return float.__float__(obj)


def _batch_frame(obj: object) -> bytes:
    buf = io.BytesIO()
    buf.write(b"\0\0\0\0")
    _ScreeningPickler(buf, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
    view = buf.getbuffer()
    _HEADER.pack_into(view, 0, len(view) - _HEADER.size)
    del view
    return buf.getvalue()


class _FrameReader:
    """Length-prefixed pickles from a pipe (either side); ``read()`` returns what arrived, [] if nothing.

    A frame that does not unpickle is skipped (the length prefix keeps the framing in sync) and counted in
    ``undecodable``, with the first error's text in ``undecodable_error``.
    """

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.buf = bytearray()
        self.eof = False
        self.undecodable = 0
        self.undecodable_error: str | None = None
        self._poll = select.poll()  # poll, not select: no FD_SETSIZE (1024) limit on the fd number
        self._poll.register(fd, select.POLLIN)

    def read(self, timeout_ns: int | None) -> list[Any]:
        """Frames that arrived within ``timeout_ns`` (None: wait for data or EOF)."""
        if self.eof:
            return []
        if not self._poll.poll(None if timeout_ns is None else timeout_ns / 1e6):
            return []
        try:
            data = os.read(self.fd, 1 << 20)
        except BlockingIOError:
            return []
        if not data:
            self.eof = True
            return []
        self.buf += data
        out = []
        buf = self.buf
        pos = 0
        while len(buf) - pos >= _HEADER.size:
            (n,) = _HEADER.unpack_from(buf, pos)
            end = pos + _HEADER.size + n
            if len(buf) < end:
                break
            try:
                out.append(pickle.loads(memoryview(buf)[pos + _HEADER.size : end]))
            except Exception as exc:  # unpickling can raise anything (AttributeError, ImportError, ...)
                self.undecodable += 1
                if self.undecodable_error is None:
                    self.undecodable_error = f"{type(exc).__name__}: {exc}"
            pos = end
        del buf[:pos]
        return out


def _write_all(fd: int, data: bytes | memoryview, deadline_ns: int) -> bool:
    """Write everything to a (non-blocking) fd before the monotonic deadline; False on timeout."""
    view = memoryview(data)
    poller: select.poll | None = None
    while view:
        try:
            k = os.write(fd, view)
            view = view[k:]
            continue
        except BlockingIOError:
            pass
        remaining_ns = deadline_ns - time.monotonic_ns()
        if remaining_ns <= 0:
            return False
        if poller is None:
            poller = select.poll()
            poller.register(fd, select.POLLOUT)
        poller.poll(min(remaining_ns, _POLL_SLICE_NS) / 1e6)
    return True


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
        self._reports: _FrameReader | None = None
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
        self._reports = _FrameReader(r_stat)
        deadline_ns = time.monotonic_ns() + START_TIMEOUT_NS
        first: dict[str, Any] | None = None
        try:
            if _write_all(w_data, _frame((_MSG_INIT, self._engine_args)), deadline_ns):
                while first is None and not self._reports.eof and time.monotonic_ns() < deadline_ns:
                    got = self._reports.read(min(_POLL_SLICE_NS, max(deadline_ns - time.monotonic_ns(), 0)))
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
                    sent = _write_all(self._data_fd, view, deadline_ns)
                    self._pending_items -= n
                sent = sent and _write_all(self._data_fd, _frame((_MSG_FINISH, self._dropped)), deadline_ns)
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
            frame = _batch_frame((_MSG_BATCH, self._dropped, items))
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
                _ScreeningPickler(io.BytesIO(), protocol=pickle.HIGHEST_PROTOCOL).dump(item)
            except Exception as exc:
                self._errors += 1
                if self._error is None:
                    self._error = f"unserialisable payload on {item[1]}: {type(exc).__name__}: {exc}"
                continue
            good.append(item)
        if not good:
            return None
        items[:] = good
        return _batch_frame((_MSG_BATCH, self._dropped, good))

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
            self._read_reports(min(remaining_ns, 5 * _POLL_SLICE_NS))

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


# ---------------------------------------------------------------------- child side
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
            _write_all(fd, _frame(report), time.monotonic_ns() + _FINAL_REPORT_TIMEOUT_NS)
        else:
            os.write(fd, _frame(report))
    except OSError:
        pass  # the parent is gone or not reading; the log itself has /recorder/status


def _lower_priority() -> None:
    """Keep the writer process from taking the CPU from the control loop.

    SCHED_BATCH: a waking batch task never preempts the running one. Without it, each shipment's pipe write
    woke this process, which preempted the loop thread on its own CPU (measured: the loop's os.write p90
    188 us, p99 368 us; with SCHED_BATCH 14 / 55 us; with nice 10 as well 12 / 38 us). nice 10: the loop
    (and the plant in SITL) win when the CPUs are contended; the writer needs ~7 % of a core at 500 Hz and
    its queue holds ``queue_size`` items (65536: ~12 s of a 500 Hz flight) before anything is dropped.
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
    reader = _FrameReader(data_fd)
    init: list[Any] = []
    while not init and not reader.eof:
        init = reader.read(None)
    if not init or not isinstance(init[0], tuple) or init[0][0] != _MSG_INIT:
        return 1
    msgs = init[1:]
    try:
        engine = ThreadFlightRecorder(**init[0][1], writer="thread")
        engine.start()
    except (ConfigError, LogError) as exc:
        _send_report(status_fd, {"start_error": str(exc)}, blocking=True)
        return 2
    engine._batch = CHILD_BATCH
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


def _child_loop(engine: ThreadFlightRecorder, reader: _FrameReader, msgs: list[Any], status_fd: int) -> bool:
    """Feed the engine until the finish message (True) or EOF (False)."""
    put = engine._put
    queue = engine._queue
    room = engine._queue_size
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
            if kind == _MSG_BATCH:
                engine._dropped_upstream = msg[1]
                items = msg[2]
                if len(queue) + len(items) <= room:
                    for item in items:
                        put(item)
                    continue
                # Back-pressure instead of dropping here: no control loop waits on this process, and a full
                # queue stops the reading, fills the pipe and makes the parent drop (counted, bounded there).
                # Item by item, so that a queue smaller than one batch (queue_size < SHIP_ITEMS) still drains;
                # once the engine failed or its thread ended, put() drops and counts.
                for item in items:
                    while len(queue) >= room and not engine._failed and engine._thread.is_alive():
                        time.sleep(_BACKPRESSURE_POLL_NS / 1e9)
                    put(item)
            elif kind == _MSG_FINISH:
                engine._dropped_upstream = msg[1]
                return True
        if reader.eof:
            return False
        now = mono()
        failed = engine.stats()["failed"]
        if now >= next_report_ns or failed != was_failed:
            _send_report(status_fd, _report(engine), blocking=False)
            next_report_ns = now + REPORT_INTERVAL_NS
            was_failed = failed
        msgs = reader.read(REPORT_INTERVAL_NS // 2)
