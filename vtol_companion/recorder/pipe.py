"""The pipe protocol between the flight recorder and its writer process: length-prefixed pickles.

A frame is a little-endian u32 length and a pickle. The recorder's batches are pickled by
:class:`ScreeningPickler`, which sends only what the writer process can rebuild (it imports the recorder,
mcap and numpy only); :class:`FrameReader` reads frames on either side and skips, and counts, one that does
not unpickle; :func:`write_all` writes with a deadline on a non-blocking pipe.
"""

from __future__ import annotations

import io
import os
import pickle
import select
import struct
import time
from typing import Any

MSG_INIT = 0
MSG_BATCH = 1
MSG_FINISH = 2
_HEADER = struct.Struct("<I")  # frame = little-endian u32 payload length + pickle
POLL_SLICE_NS = 100_000_000  # longest single wait in a bounded wait
_READ_SIZE = 1 << 20  # bytes a FrameReader takes from its pipe per read


def pack_frame(obj: object) -> bytes:
    payload = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return _HEADER.pack(len(payload)) + payload


# Modules whose objects the writer process can rebuild without importing anything of the caller's (it imports
# the recorder, mcap and numpy only, under -I).
_SAFE_MODULES = frozenset({"builtins", "numpy", "collections", "copyreg", "_codecs"})
_BUILTIN_BASES = (str, int, float, dict, list, tuple)
_SAFE_TYPES: set[type] = set()  # types from _SAFE_MODULES seen so far (not builtins: their callables vary)


class ScreeningPickler(pickle.Pickler):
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


def batch_frame(obj: object) -> bytes:
    buf = io.BytesIO()
    buf.write(b"\0\0\0\0")
    ScreeningPickler(buf, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
    view = buf.getbuffer()
    _HEADER.pack_into(view, 0, len(view) - _HEADER.size)
    del view
    return buf.getvalue()


class FrameReader:
    """Length-prefixed pickles from a pipe (either side); ``read()`` returns what arrived, [] if nothing.

    A frame that does not unpickle is skipped (the length prefix keeps the framing in sync) and counted in
    ``undecodable``, with the first error's text in ``undecodable_error``.
    """

    def __init__(self, fd: int, read_size: int = _READ_SIZE) -> None:
        self.fd = fd
        self.buf = bytearray()
        self.eof = False
        self.undecodable = 0
        self.undecodable_error: str | None = None
        self._poll = select.poll()  # poll, not select: no FD_SETSIZE (1024) limit on the fd number
        self._poll.register(fd, select.POLLIN)
        # one read buffer for every read: os.read(fd, 1 MiB) allocates (and maps) 1 MiB per call, ~36 us after
        # an idle wait against ~12 us for a readv into this
        self._chunk = memoryview(bytearray(read_size))

    def read(self, timeout_ns: int | None) -> list[Any]:
        """Frames that arrived within ``timeout_ns`` (None: wait for data or EOF)."""
        if self.eof:
            return []
        if not self._poll.poll(None if timeout_ns is None else timeout_ns / 1e6):
            return []
        try:
            got = os.readv(self.fd, [self._chunk])
        except BlockingIOError:
            return []
        if not got:
            self.eof = True
            return []
        self.buf += self._chunk[:got]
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


def write_all(fd: int, data: bytes | memoryview, deadline_ns: int) -> bool:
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
        poller.poll(min(remaining_ns, POLL_SLICE_NS) / 1e6)
    return True
