"""Small C kernels built with the system C compiler at start-up, cached on disk and loaded with ctypes.

Shared by the SITL plant's compiled RK4 (``sitl_plant.ckernel``) and the controller's compiled estimator
(``vtol_companion.control.estimator_kernel``): each hands its C source and a cache key here and gets a
``ctypes.CDLL`` back, or :class:`NativeUnavailableError` saying why not; each checks the library against its
Python reference before use (this module only builds and loads).

Flags: ``-O2 -std=c99``, no fused multiply-add (``-ffp-contract=off``), no fast-math and standard excess
precision, so each IEEE double operation of the source is the one written (on SSE2 and ARM targets; an x87-only
i386 build would evaluate in long double). Nothing is installed for it: a
machine without a C compiler gets the error and its caller runs its Python path.

Cache: ``$XDG_CACHE_HOME/vtol-companion/<kind>`` (default ``~/.cache/...``), one shared object per hash of what
the library computes (the caller's key parts, the flags and the machine), so a cached start needs no compiler;
built into a temporary file and ``os.replace``d, so processes starting at once never load a half-written file.
An unwritable cache builds in a temporary directory instead (~0.5 s per start).
"""

from __future__ import annotations

import hashlib
import os
import struct
import sysconfig
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from vtol_companion.errors import VtolError

CFLAGS = ("-O2", "-std=c99", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math", "-fexcess-precision=standard")
COMPILERS = ("cc", "gcc", "clang")
BUILD_TIMEOUT_S = 60.0


class NativeUnavailableError(VtolError, RuntimeError):
    """A compiled kernel cannot be used here (no compiler, build or load failed, or it differs from Python)."""


def cache_dir(kind: str) -> Path:
    """Where the libraries of one ``kind`` (e.g. ``sitl-kernels``) are cached."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "vtol-companion" / kind


def find_compiler() -> str:
    """The first of :data:`COMPILERS` on PATH."""
    import shutil  # only to build (a cached library needs neither the compiler nor these imports)

    for name in COMPILERS:
        path = shutil.which(name)
        if path:
            return path
    raise NativeUnavailableError(f"no C compiler on PATH ({', '.join(COMPILERS)})")


def build(src: str, cc: str, out: Path) -> None:
    """Compile ``src`` to the shared object ``out`` (atomically: a temporary file in its directory, renamed)."""
    import subprocess

    fd, tmp_so = tempfile.mkstemp(suffix=".so.tmp", dir=out.parent)
    os.close(fd)
    c_path = Path(tmp_so).with_suffix(".c")
    try:
        c_path.write_text(src, encoding="utf-8")
        proc = subprocess.run(
            [cc, *CFLAGS, "-o", tmp_so, str(c_path), "-lm"],
            capture_output=True, text=True, timeout=BUILD_TIMEOUT_S,
        )  # fmt: skip
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            raise NativeUnavailableError(f"{cc} failed (exit {proc.returncode}): {last}")
        os.replace(tmp_so, out)
    except (OSError, subprocess.SubprocessError) as exc:
        raise NativeUnavailableError(f"building the C kernel with {cc}: {exc}") from exc
    finally:
        c_path.unlink(missing_ok=True)
        Path(tmp_so).unlink(missing_ok=True)


def cache_key(parts: Iterable[str]) -> str:
    """What a library computes: the caller's parts (its source, or what the source is generated from), the
    flags and the machine; not which compiler built it (whichever did, the library is checked before use)."""
    h = hashlib.sha256()
    # the machine as the userland sees it: a 32-bit userland on a 64-bit kernel (Raspberry Pi OS armhf on an
    # aarch64 kernel) reports the kernel's uname machine, so the pointer size is in the key too
    for part in (*parts, *CFLAGS, os.uname().machine, str(struct.calcsize("P")), sysconfig.get_platform()):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:24]


def load_library(kind: str, stem: str, key_parts: Iterable[str], source: Callable[[], str]) -> Any:
    """The library (a ctypes.CDLL) ``<stem>-<key>.so`` of ``cache_dir(kind)``: from the cache, else built there
    from ``source()`` (called only then); a cached file that does not load (truncated, foreign, a newer libc) is
    built again once in its place; with an unusable cache (unwritable, read-only) it is built in a temporary
    directory for this process only. Raises :class:`NativeUnavailableError` saying why not, never anything else
    (the callers' "auto" falls back to their Python path on it)."""
    import ctypes

    path = cache_dir(kind) / f"{stem}-{cache_key(key_parts)}.so"
    try:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            writable = os.access(path.parent, os.W_OK)
        except OSError:  # EROFS, EACCES, ... on the way to the cache: as an unwritable one
            writable = False
        if not writable:
            with tempfile.TemporaryDirectory() as tmp:
                private = Path(tmp) / f"{stem}.so"
                build(source(), find_compiler(), private)
                return ctypes.CDLL(str(private))  # the mapping outlives the file
        if path.exists():
            try:
                return ctypes.CDLL(str(path))
            except OSError:
                pass  # a cached file that does not load: built again below (build replaces it atomically)
        build(source(), find_compiler(), path)
        return ctypes.CDLL(str(path))
    except OSError as exc:  # e.g. a noexec temporary directory, or a library that still does not load
        raise NativeUnavailableError(f"loading the C kernel ({path.name}): {exc}") from exc
