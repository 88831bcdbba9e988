"""The plant's RK4 kernel compiled from C: the generated lines of ``sitl_plant.codegen`` built with the system
C compiler, cached on disk, loaded with ctypes, and checked bit for bit against the generated Python before use.

Why: one 1 kHz physics step of the generated Python costs ~26 us here (CPython boxes every float), so a 4 ms
lockstep period is ~100 us of the SITL's ~230 us round trip; the same lines compiled take ~1 us per period
with the call. Nothing is installed for it: a machine without a C compiler (or where the check fails) runs the
generated Python, as before.

Identity: the C source keeps every expression and its order (``codegen.generate_c_source``), and is built
with ``-ffp-contract=off`` and without ``-ffast-math`` (no fused multiply-add, no reordering), so each IEEE
double operation is the one CPython performs. :func:`load_c_kernel` does not take that on trust: it steps a
few states with both kernels (with and without ext, through the ground) and refuses the compiled one unless
every float is identical.

Build and cache: :mod:`vtol_companion.native` (shared with the controller's compiled estimator), under
``$XDG_CACHE_HOME/vtol-companion/sitl-kernels`` (default ``~/.cache/...``): one shared object per hash of the
generated Python it translates, the translator (``codegen.py``), the flags and the machine, so a cached start
generates no C and needs no compiler; built into a temporary file and ``os.replace``d, so SITL processes
starting at once never load a half-written file. An unwritable cache builds in a temporary directory instead
(~0.5 s per start).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import vtol_companion.native as native
from sitl_plant import codegen
from sitl_plant.codegen import RK4Kernel, generate_c_source, make_python_kernel, python_kernel_sources
from vtol_companion.airframe import Airframe
from vtol_companion.errors import ConfigError

KERNELS = ("auto", "c", "python")  # vtol-sitl --physics-kernel
CACHE_KIND = "sitl-kernels"
# the compiled kernel cannot be used here (no compiler, build or load failed, or it differs): native's error
KernelUnavailableError = native.NativeUnavailableError


def cache_dir() -> Path:
    return native.cache_dir(CACHE_KIND)


def _shared_object(af: Airframe, linear_drag: float, py_sources: tuple[str, str, str]) -> Any:
    """The library (a ctypes.CDLL), cached by what it computes: the generated Python it translates and the
    translator (codegen's source); the C source is generated only when it is built (vtol_companion.native)."""
    key = (*py_sources, Path(codegen.__file__).read_text(encoding="utf-8"))
    return native.load_library(CACHE_KIND, "rk4", key, lambda: generate_c_source(af, linear_drag))


def _bind(lib: Any, n_state: int, n_rotors: int) -> RK4Kernel:
    """Python callables with the generated Python's signatures over the library's three functions."""
    import ctypes

    # prototypes taking buffer addresses as plain ints: ~0.7 us less per call than POINTER argtypes' checks
    ptr, dbl = ctypes.c_void_p, ctypes.c_double
    c_step = ctypes.CFUNCTYPE(None, ptr, ptr, ptr, dbl, ptr)(("rk4_step", lib))
    c_step0 = ctypes.CFUNCTYPE(None, ptr, ptr, dbl, ptr)(("rk4_step_no_ext", lib))
    c_steps = ctypes.CFUNCTYPE(ctypes.c_int, ptr, ptr, dbl, ctypes.c_int)(("rk4_steps", lib))
    # one set of buffers per kernel, reused by every call (a plant steps on one thread)
    xb, yb = (dbl * n_state)(), (dbl * n_state)()
    wb, eb = (dbl * n_rotors)(), (dbl * 15)()
    xa, ya, wa, ea = (ctypes.addressof(b) for b in (xb, yb, wb, eb))

    def step(x: list[float], w_sp: list[float], ext: tuple[float, ...], h: float) -> list[float]:
        xb[:], wb[:], eb[:] = x, w_sp, ext
        c_step(xa, wa, ea, h, ya)
        return yb[:]

    def step_no_ext(x: list[float], w_sp: list[float], ext: tuple[float, ...], h: float) -> list[float]:
        xb[:], wb[:] = x, w_sp
        c_step0(xa, wa, h, ya)
        return yb[:]

    def steps(x: list[float], w_sp: list[float], h: float, n: int) -> tuple[list[float], int]:
        xb[:], wb[:] = x, w_sp
        done = c_steps(xa, wa, h, n)
        return xb[:], done

    return RK4Kernel(step=step, step_no_ext=step_no_ext, steps=steps, name="c", owner=lib)


def _check_identical(c: RK4Kernel, py: RK4Kernel, af: Airframe) -> None:
    """Step a few states with both kernels; any float that differs (or a different step count) refuses c."""
    k = 0

    def uniform(lo: float, hi: float) -> float:  # a fixed spread of test values (no RNG needed)
        nonlocal k
        k += 1
        frac = math.sin(12.9898 * k) * 43758.5453
        return lo + (hi - lo) * (frac - math.floor(frac))

    w_max = af.omega_max_radps
    for trial in range(4):
        q = [uniform(-1.0, 1.0) for _ in range(4)]
        qn = sum(v * v for v in q) ** 0.5
        x = [uniform(-5.0, 5.0) for _ in range(6)] + [v / qn for v in q]
        x += [uniform(-3.0, 3.0) for _ in range(3)]
        x += [uniform(0.0, w_max) for _ in range(af.n_rotors)]
        x[2] = -abs(x[2]) - 1e-3  # above the ground
        if trial == 0:
            x[2], x[5] = -0.01, 5.0  # falling onto it within two steps: rk4_steps stops there
        w_sp = [uniform(0.0, w_max) if trial else 0.0 for _ in range(af.n_rotors)]
        ext = tuple(uniform(-1.0, 1.0) for _ in range(15))
        h = 1e-3 if trial < 3 else 7.3e-4
        pairs = [
            (c.step(x, w_sp, ext, h), py.step(x, w_sp, ext, h)),
            (c.step_no_ext(x, w_sp, ext, h), py.step_no_ext(x, w_sp, ext, h)),
            (c.steps(x, w_sp, h, 6), py.steps(x, w_sp, h, 6)),
        ]
        for got, want in pairs:
            if got != want:
                raise KernelUnavailableError(f"the compiled kernel differs from the generated Python ({af.name})")


def load_c_kernel(af: Airframe, linear_drag: float) -> RK4Kernel:
    """The compiled kernel for this airframe and drag, checked identical to the generated Python; raises
    :class:`KernelUnavailableError` saying why not."""
    sources = python_kernel_sources(af, linear_drag)
    kernel = _bind(_shared_object(af, linear_drag, sources), 13 + af.n_rotors, af.n_rotors)
    _check_identical(kernel, make_python_kernel(af, linear_drag, sources), af)
    return kernel


def kernel_factory(choice: str, log: Callable[[str], None] | None = None) -> Callable[[Airframe, float], RK4Kernel]:
    """The plant's kernel factory for ``--physics-kernel``: 'c' (the compiled one or an error), 'python' (the
    generated Python) or 'auto' (the compiled one where it builds and checks, else Python, said in ``log``)."""
    if choice not in KERNELS:
        raise ConfigError(f"--physics-kernel {choice!r}: must be one of {', '.join(KERNELS)}")
    say = log or (lambda _msg: None)

    def make(af: Airframe, linear_drag: float) -> RK4Kernel:
        if choice == "python":
            return make_python_kernel(af, linear_drag)
        try:
            return load_c_kernel(af, linear_drag)
        except KernelUnavailableError as exc:
            if choice == "c":
                raise ConfigError(f"--physics-kernel c: {exc}") from None
            say(f"physics kernel: generated Python ({exc})")
            return make_python_kernel(af, linear_drag)

    return make


_SHARED: dict[tuple[int, Airframe, float], RK4Kernel] = {}


def shared_kernel(af: Airframe, linear_drag: float) -> RK4Kernel:
    """``kernel_factory("auto")`` for in-process users that build a plant per run (the evaluation's runners, the
    identification simulation): one kernel per airframe, drag and thread, so it is loaded and checked once (21 ms
    here), not per run. A kernel's buffers serve one call at a time: never shared between threads (Dask may run
    runs in threads). Where no compiler builds it, the generated Python, silently (the same floats)."""
    key = (threading.get_ident(), af, linear_drag)
    kernel = _SHARED.get(key)
    if kernel is None:
        kernel = _SHARED[key] = kernel_factory("auto")(af, linear_drag)
    return kernel
