"""The MPC's per-tick numerics around OSQP compiled from C: the reference vector, the unconstrained shortcut (with
and without an input offset: the minimiser's feasibility test and the command) and, on the ticks it fails, the
OSQP tick's vectors (``part = osqp_map @ xr``, the bounds with the box shift and the clip, ``q``, the warm start
from the last shortcut) in ONE ctypes call per tick (``mpc_tick``); on those ticks OSQP's solve is called from
Python as before (``MpcController._qp_run``) and one more call (``mpc_finish``) extracts the first input, the
largest slack and the command. Both also compute ``Supervisor._guard``'s clamped command, normalised motor command
and clamp flag for the result (``MpcController.guarded``), the same floats as its Python.

Why: on the shortcut tick (a hover, most ticks) ``MpcController`` is a handful of numpy calls on vectors of 4-30
values (concatenate, a product with the stacked shortcut map, a compare and reduce, another product, the
finiteness test, the result), ~30 us hot and ~100 us after the loop's sleep here; the same work in C is a few
microseconds. The numpy path (``control/mpc.py``) stays the reference and the fallback (``[controller]
mpc_kernel``); this module does not reimplement its set-up.

How (the pattern of ``control/estimator_kernel.py``): every matrix is handed to C once, at start-up, as a table of
pointers into the controller's own numpy arrays (the OSQP bounds ``_l``/``_u`` included, written in place); a
tick writes the reference (or a given ``r_dev``) and two flags into an input array, points the table's ``XS``
and ``OFF`` slots at the state and offset (the compiled estimator's persistent outputs when they are the
arguments: no copy), and calls ``mpc_tick(table)``. The out array holds the decision, the offset flag, the
finiteness and the command. The prototype is ``PYFUNCTYPE`` (the GIL kept, as the estimator's).

Identity: the same IEEE operations per element as the numpy expressions, the products summed in row order (not
BLAS's), compiled without fused multiply-add or fast-math (:mod:`vtol_companion.native`): commands agree with
the numpy path to rounding (tests/test_control_mpc_kernel.py bounds them at 1e-12 relative over random and
closed-loop sequences, with the same shortcut decisions every tick). :func:`difference_from_numpy` runs a
pseudo-random sequence through both paths once per process and dimensions (:data:`CHECKED`) before use.
"""

from __future__ import annotations

import ctypes
import math
from typing import Any

import numpy as np

from vtol_companion.control.estimator_kernel import C_GEMV, c_defines

LIBRARY_KIND = "mpc-kernels"  # native.cache_dir(kind)
CHECK_TICKS = 120
CHECK_RTOL = 1e-9  # the start-up check's bound (the tests' is 1e-12)

# decisions (out[O_code])
OSQP, SHORTCUT, NONFINITE = 0.0, 1.0, 2.0

_INTS = ("N", "M", "P", "NXR", "NC", "NV", "NB", "XS0", "B0", "B1", "BOX_IN", "SHORTCUT", "UF0", "SL0", "SL1")
_DBLS = ("CLIP_FREE_SS", "INF", "U_MAX", "W_MAX")
_PTRS = ("INTS", "DBLS", "IN", "OUT", "XS", "OFF", "XRO", "MARGIN", "SC_MAP", "SC_MAP_OFF", "SC_BOUND", "SC_U",
         "SC_U_OFF", "OSQP_MAP", "PART", "Q", "Q_CONST", "LO", "HI", "L0", "U0", "X_LO", "X_HI", "U_TRIM",
         "U_SCALE", "Y_TRIM", "WARM", "ST", "Z_MAP", "WARM_Z", "Z")
_IN = ("has_off", "given")  # after the p reference values: an offset passed; r_dev given (else ref - y_trim)
# then [u | u_c | c], m each: the command, the guard's clamped command and normalised motor command
_OUT = ("code", "has_off", "finite", "clamped", "slack_max")
_ST = ("box_shifted",)
# the start-up check's verdicts in this process: MpcKernel.signature -> None (agrees) or the difference
CHECKED: dict[tuple, str | None] = {}

_C_BODY = r"""
#include <math.h>
#include <stdint.h>
#include <string.h>

typedef void *const *Table;
""" + C_GEMV + r"""

/* not (margin < bound).any(): a NaN margin compares false, as numpy's */
static int feasible(const double *margin, const double *bound, long rows) {
    for (long i = 0; i < rows; i++)
        if (margin[i] < bound[i]) return 0;
    return 1;
}

static int all_finite(const double *v, long k) {
    for (long i = 0; i < k; i++)
        if (!isfinite(v[i])) return 0;
    return 1;
}

/* Supervisor._guard's numbers for a shortcut's command: u_c = min(max(u, 0), u_max) with NaN kept, c = sqrt(u_c)
   / omega_max, clamped = any(u_c != u) */
static void guard(Table V, double *out, long m) {
    const double *K = V[V_DBLS], *u = out + OUT_U;
    double *uc = out + OUT_U + m, *c = out + OUT_U + 2 * m;
    int clamped = 0;
    for (long i = 0; i < m; i++) {
        double v = u[i] > 0.0 ? u[i] : (u[i] <= 0.0 ? 0.0 : u[i]);
        v = v > K[D_U_MAX] ? K[D_U_MAX] : v;
        if (v != u[i]) clamped = 1;
        uc[i] = v;
        c[i] = sqrt(v) / K[D_W_MAX];
    }
    out[OUT_clamped] = clamped;
}

/* MpcController.solve up to OSQP: out = [code | has_off | finite | clamped | u | u_c | c (m each)] */
void mpc_tick(Table V) {
    const int64_t *I = V[V_INTS];
    const double *K = V[V_DBLS], *in = V[V_IN], *xs = V[V_XS], *off = V[V_OFF];
    const double *ut = V[V_U_TRIM], *us = V[V_U_SCALE], *bound = V[V_SC_BOUND];
    double *out = V[V_OUT], *xro = V[V_XRO], *margin = V[V_MARGIN], *u = out + OUT_U;
    long n = I[I_N], m = I[I_M], p = I[I_P], nxr = I[I_NXR], nc = I[I_NC];
    memcpy(xro, xs, (size_t)n * sizeof(double));
    if (in[p + IN_given] != 0.0) {
        memcpy(xro + n, in, (size_t)p * sizeof(double));
    } else {
        const double *yt = V[V_Y_TRIM];
        for (long i = 0; i < p; i++) xro[n + i] = in[i] - yt[i]; /* RateModel.reference_vector */
    }
    int has_off = 0;
    if (in[p + IN_has_off] != 0.0) { /* any(offset): -0.0 false, NaN true */
        for (long i = 0; i < m; i++) {
            xro[nxr + i] = off[i];
            if (off[i] != 0.0) has_off = 1;
        }
    }
    out[OUT_has_off] = has_off;
    double ss = 0.0;
    for (long i = 0; i < nxr; i++) ss += xro[i] * xro[i];
    if (has_off && I[I_SHORTCUT] && isfinite(ss)) { /* MpcController._shortcut_offset */
        gemv(V[V_SC_MAP_OFF], xro, 2 * nc, nxr + m, margin);
        if (feasible(margin, bound, 2 * nc)) {
            gemv(V[V_SC_U_OFF], xro, m, nxr + m, u);
            for (long i = 0; i < m; i++) u[i] += ut[i];
            memcpy(V[V_WARM], xro, (size_t)nxr * sizeof(double));
            out[OUT_finite] = all_finite(u, m);
            guard(V, out, m);
            out[OUT_code] = CODE_SHORTCUT;
            return;
        }
    }
    /* MpcController._solve */
    if (!isfinite(ss) && !all_finite(xro, nxr)) {
        out[OUT_code] = CODE_NONFINITE;
        return;
    }
    long b0 = I[I_B0], b1 = I[I_B1];
    gemv(V[V_SC_MAP], xro, 2 * nc, nxr, margin);
    if (has_off) {
        for (long k = b0; k < b1; k++) {
            double o = off[(k - b0) % m];
            margin[k] -= o;
            margin[nc + k] += o;
        }
    }
    if (I[I_SHORTCUT] && feasible(margin, bound, 2 * nc)) {
        double u_s[64];
        gemv(V[V_SC_U], xro, m, nxr, u_s);
        for (long i = 0; i < m; i++) u[i] = ut[i] + u_s[i] * us[i];
        out[OUT_finite] = all_finite(u, m);
        if (has_off)
            for (long i = 0; i < m; i++) u[i] = u[i] - off[i] * us[i];
        memcpy(V[V_WARM], xro, (size_t)nxr * sizeof(double));
        guard(V, out, m);
        out[OUT_code] = CODE_SHORTCUT;
        return;
    }
    /* the OSQP tick's vectors: part = osqp_map @ xr, the bounds, q */
    long nv = I[I_NV], nb = I[I_NB], xs0 = I[I_XS0];
    double *part = V[V_PART], *lo = V[V_LO], *hi = V[V_HI], *st = V[V_ST], *q = V[V_Q];
    const double *xlo = V[V_X_LO], *xhi = V[V_X_HI], *qc = V[V_Q_CONST];
    gemv(V[V_OSQP_MAP], xro, nv + nb + m, nxr, part);
    for (long i = 0; i < nb; i++) {
        lo[xs0 + i] = xlo[i] + part[nv + i];
        hi[xs0 + i] = xhi[i] + part[nv + i];
    }
    if (has_off || st[ST_box_shifted] != 0.0) {
        const double *l0 = V[V_L0], *u0 = V[V_U0];
        for (long k = b0; k < b1; k++) {
            double s = has_off ? off[(k - b0) % m] : 0.0;
            double bl = I[I_BOX_IN] ? lo[k] : l0[k], bh = I[I_BOX_IN] ? hi[k] : u0[k];
            lo[k] = bl + s;
            hi[k] = bh + s;
        }
        st[ST_box_shifted] = has_off;
    }
    if (ss > K[D_CLIP_FREE_SS] || !isfinite(ss)) { /* np.clip(., -INF, INF): NaN stays NaN */
        double inf = K[D_INF];
        for (long i = 0; i < nc; i++) {
            lo[i] = lo[i] < -inf ? -inf : (lo[i] > inf ? inf : lo[i]);
            hi[i] = hi[i] < -inf ? -inf : (hi[i] > inf ? inf : hi[i]);
        }
    }
    for (long i = 0; i < nv; i++) q[i] = part[i] + qc[i];
    gemv(V[V_Z_MAP], V[V_WARM], nv, nxr, V[V_WARM_Z]); /* the last shortcut's solution: the warm start if it is */
    out[OUT_code] = CODE_OSQP;
}

/* after the QP solve (its solution in Z): the first input, the largest slack, the command (less the offset) and
   its guard, as MpcController._osqp's extraction and _result */
void mpc_finish(Table V) {
    const int64_t *I = V[V_INTS];
    const double *z = V[V_Z], *part = V[V_PART], *ut = V[V_U_TRIM], *us = V[V_U_SCALE], *off = V[V_OFF];
    double *out = V[V_OUT], *u = out + OUT_U;
    long m = I[I_M], uf = I[I_UF0], pu = I[I_NV] + I[I_NB];
    for (long i = 0; i < m; i++) u[i] = ut[i] + (z[uf + i] + part[pu + i]) * us[i];
    double smax = 0.0;
    if (I[I_SL1] > I[I_SL0]) { /* np.max: NaN if any is */
        smax = z[I[I_SL0]];
        for (long i = I[I_SL0]; i < I[I_SL1]; i++) {
            if (isnan(z[i])) { smax = z[i]; break; }
            if (z[i] > smax) smax = z[i];
        }
    }
    out[OUT_slack_max] = smax;
    out[OUT_finite] = all_finite(u, m);
    if (out[OUT_has_off] != 0.0)
        for (long i = 0; i < m; i++) u[i] = u[i] - off[i] * us[i];
    guard(V, out, m);
}
"""


def c_source() -> str:
    """The kernel's C source: the index tables' #defines, then the body."""
    tables = (("I", _INTS), ("D", _DBLS), ("V", _PTRS), ("IN", _IN), ("OUT", _OUT))
    defines = [line for prefix, names in tables for line in c_defines(prefix, names)]
    defines.append(f"#define OUT_U {len(_OUT)}")
    defines += c_defines("ST", _ST)
    defines += [f"#define CODE_OSQP {OSQP}", f"#define CODE_SHORTCUT {SHORTCUT}", f"#define CODE_NONFINITE {NONFINITE}"]
    return "/* vtol_companion.control.mpc_kernel: generated, do not edit */\n" + "\n".join(defines) + _C_BODY


def _addr(a: np.ndarray) -> int:
    if a.dtype not in (np.float64, np.int64) or not a.flags.c_contiguous:
        raise ValueError(f"MPC kernel: an operand is not a C-contiguous 64-bit array ({a.dtype}, {a.shape})")
    return int(a.ctypes.data)


class MpcKernel:
    """The compiled tick over an :class:`~vtol_companion.control.mpc.MpcController`'s own arrays. After
    :meth:`tick`, ``out[0]`` is the decision (:data:`SHORTCUT`: ``u`` holds the command; :data:`OSQP`: the
    controller's ``_l``/``_u``, :attr:`q` and :attr:`part` hold the OSQP tick's vectors; :data:`NONFINITE`)."""

    def __init__(self, lib: Any, mpc: Any):
        model, qp = mpc.model, mpc.qp
        n, m, p = model.n, model.m, model.p
        if m > 64:
            raise ValueError(f"MPC kernel: {m} inputs (the C side holds 64)")
        nxr, nc, nv, nb = n + p, qp.n_cons, qp.n_vars, len(qp.x_rows)
        b, xs = qp.box_rows, mpc._xs
        ints = {"N": n, "M": m, "P": p, "NXR": nxr, "NC": nc, "NV": nv, "NB": nb, "XS0": xs.start,
                "B0": b.start, "B1": b.stop, "BOX_IN": int(b.start >= xs.start and b.stop <= xs.stop),
                "SHORTCUT": int(bool(mpc.shortcut)), "UF0": qp.u_first.start, "SL0": qp.slack.start,
                "SL1": qp.slack.stop}
        if qp.u_first.stop - qp.u_first.start != m or (qp.u_first.step or 1) != 1 or (qp.slack.step or 1) != 1:
            raise ValueError("MPC kernel: the first input or the slacks are not a contiguous slice")
        from vtol_companion.control.qp import INF

        self._ints = np.array([ints[k] for k in _INTS], dtype=np.int64)
        w_max = float(model.omega_max_radps)
        self._dbls = np.array([float(mpc._clip_free_ss), float(INF), w_max**2, w_max])  # (u_max as the supervisor's)
        self._u_trim = np.ascontiguousarray(np.broadcast_to(np.asarray(model.u_trim, dtype=float), (m,)))
        self._u_scale = np.ascontiguousarray(np.broadcast_to(np.asarray(model.u_scale, dtype=float), (m,)))
        self._y_trim = np.ascontiguousarray(np.asarray(model.y_trim, dtype=float))
        self._q_const = np.ascontiguousarray(qp.q_const, dtype=float)
        self._l0, self._u0 = np.ascontiguousarray(qp.l0, dtype=float), np.ascontiguousarray(qp.u0, dtype=float)
        self._x_lo, self._x_hi = np.ascontiguousarray(mpc._x_lo), np.ascontiguousarray(mpc._x_hi)
        self._xro = np.zeros(nxr + m)
        self._margin = np.zeros(2 * nc)
        self.part = np.zeros(nv + nb + m)  # osqp_map @ xr of the last OSQP tick
        self.q = np.zeros(nv)
        self.warm = np.zeros(nxr)  # xr of the last shortcut tick (the controller's _warm_xr then)
        self.warm_z = np.zeros(nv)  # z_map @ warm, computed on each OSQP tick
        self.z = np.zeros(nv)  # the QP's solution, copied in for mpc_finish
        self.xs_buf, self.off_buf = np.zeros(n), np.zeros(m)  # the state and offset when not bound ones
        self.inp = (ctypes.c_double * (p + len(_IN)))()
        self.out = (ctypes.c_double * (len(_OUT) + 3 * m))()
        self.st = mpc._st  # the controller's _box_shifted (ctypes, len(_ST))
        # [u | u_c | c] of a shortcut tick: copied into each result (u) and its guard (u_c, c)
        self.block = np.ctypeslib.as_array(self.out)[len(_OUT) :]
        self.u = self.block[:m]
        self.p = p
        ptrs = {"INTS": _addr(self._ints), "DBLS": _addr(self._dbls), "IN": ctypes.addressof(self.inp),
                "OUT": ctypes.addressof(self.out), "XS": _addr(self.xs_buf), "OFF": _addr(self.off_buf),
                "XRO": _addr(self._xro), "MARGIN": _addr(self._margin), "SC_MAP": _addr(mpc._sc_map),
                "SC_MAP_OFF": _addr(mpc._sc_map_off), "SC_BOUND": _addr(mpc._sc_bound), "SC_U": _addr(mpc._sc_u_map),
                "SC_U_OFF": _addr(mpc._sc_u_off), "OSQP_MAP": _addr(mpc._osqp_map), "PART": _addr(self.part),
                "Q": _addr(self.q), "Q_CONST": _addr(self._q_const), "LO": _addr(mpc._l), "HI": _addr(mpc._u),
                "L0": _addr(self._l0), "U0": _addr(self._u0), "X_LO": _addr(self._x_lo), "X_HI": _addr(self._x_hi),
                "U_TRIM": _addr(self._u_trim), "U_SCALE": _addr(self._u_scale), "Y_TRIM": _addr(self._y_trim),
                "WARM": _addr(self.warm), "ST": ctypes.addressof(self.st), "Z_MAP": _addr(mpc._z_map),
                "WARM_Z": _addr(self.warm_z), "Z": _addr(self.z)}
        self._ptrs = (ctypes.c_void_p * len(_PTRS))(*[ptrs[k] for k in _PTRS])
        self._xs_slot, self._off_slot = _PTRS.index("XS"), _PTRS.index("OFF")
        self._xs_addr, self._off_addr = ptrs["XS"], ptrs["OFF"]
        self._bound: tuple[Any, Any, int, int] = (None, None, 0, 0)
        self.table = ctypes.addressof(self._ptrs)
        self.signature = (getattr(lib, "_name", id(lib)), tuple(self._ints.tolist()))
        proto = ctypes.PYFUNCTYPE(None, ctypes.c_void_p)  # keeps the GIL (see the module doc)
        self.c_tick = proto(("mpc_tick", lib))
        self.c_finish = proto(("mpc_finish", lib))
        self._lib = lib

    def bind(self, x_s: np.ndarray | None, offset: np.ndarray | None) -> None:
        """Arrays that are read in place when they are the arguments (the compiled estimator's persistent
        outputs): float64, C-contiguous, alive as long as this kernel is used with them."""
        if x_s is None or offset is None:
            self._bound = (None, None, 0, 0)
            return
        # (the C side reads n and m doubles from them: a shorter array would be read past its end)
        if x_s.shape != self.xs_buf.shape or offset.shape != self.off_buf.shape or x_s.dtype != np.float64 \
                or offset.dtype != np.float64:
            raise ValueError(f"MPC kernel: bound state {x_s.shape} {x_s.dtype} / offset {offset.shape} {offset.dtype}, "
                             f"expected {self.xs_buf.shape} / {self.off_buf.shape} float64")
        self._bound = (x_s, offset, _addr(x_s), _addr(offset))

    def tick(self, x_s: np.ndarray, offset: np.ndarray | None) -> float:
        """Run the tick on ``inp`` (filled by the caller) for ``x_s`` and ``offset``; returns the decision."""
        bx, bo, ax, ao = self._bound
        ptrs = self._ptrs
        if x_s is bx:
            ptrs[self._xs_slot] = ax
        else:
            self.xs_buf[:] = x_s
            ptrs[self._xs_slot] = self._xs_addr
        if offset is not None:
            if offset is bo:
                ptrs[self._off_slot] = ao
            else:
                self.off_buf[:] = offset
                ptrs[self._off_slot] = self._off_addr
        self.c_tick(self.table)
        return self.out[0]


def _python_guard(u: Any, u_max: float, w_max: float) -> tuple[list[float], list[float], bool]:
    """Supervisor._guard's numbers on Python floats (its own expressions): the clamped command, c, the flag."""
    u = [float(v) for v in u]
    u_c = [v if v > 0.0 else 0.0 if v <= 0.0 else v for v in u]
    u_c = [u_max if v > u_max else v for v in u_c]
    return u_c, [math.sqrt(v) / w_max for v in u_c], any(a != b for a, b in zip(u_c, u, strict=True))


def difference_from_numpy(mpc: Any, kernel: MpcKernel) -> str | None:
    """The start-up check: None if ``kernel`` and the numpy path of ``mpc`` agree over :data:`CHECK_TICKS` of a
    fixed pseudo-random sequence, run once with each from a reset, without the time limit; else what differed.

    The sequence: states and references near hover and far from it (the shortcut, OSQP, the boundary between
    them, saturated commands), offsets none, zero, small, large and one with a NaN, one non-finite state and one
    finite state whose square overflows (OSQP's infinity clip); every other tick through
    :meth:`~vtol_companion.control.mpc.MpcController.solve_reference` (the entry the supervisor flies, with the
    reference's own subtraction), the rest through ``solve``. Per tick: the same status, ``ok`` and iteration
    count; for a result that flies (``ok``), the command within :data:`CHECK_RTOL` of that tick's own largest
    |u| (at least 1), and the compiled tick's guard numbers (``MpcController.guarded``: what goes to the motors
    on the fast path) bit for bit Supervisor._guard's Python; the NaN pattern of every command the same. A
    sequence that never exercised the guard, a clamp, both entries, the shortcut and OSQP refuses the kernel
    ("not checked"). Leaves ``mpc`` reset with its time limit."""
    rng = np.random.default_rng(15)
    model = mpc.model
    n, m, p = model.n, model.m, model.p
    trim = model.y_trim.tolist()
    seq = []
    for t in range(CHECK_TICKS):
        big = (0.003, 0.3, 0.02, 2.0)[(t // 15) % 4]  # the shortcut's, OSQP's, the boundary's, far
        x_s = big * rng.standard_normal(n)
        r_dev = big * rng.standard_normal(p)
        off = None if t % 3 == 0 else (np.zeros(m) if t % 3 == 1 else big * rng.standard_normal(m))
        if t == CHECK_TICKS - 7:
            x_s[0] = math.nan
        if t == CHECK_TICKS - 11:
            x_s[0] = 1e160  # finite, its square not: OSQP's infinity clip
        if t == CHECK_TICKS - 13:
            off = np.zeros(m)
            off[0] = math.nan  # (the only non-zero entry: a NaN is an offset, not "no offset")
        seq.append((x_s, r_dev, off))
    w_max = float(model.omega_max_radps)
    u_max = w_max * w_max  # (the supervisor's, computed here, not read from the kernel)
    # (the 1e160 state overflows on the numpy path, on purpose: no RuntimeWarning on every run's stderr)
    with np.errstate(over="ignore", invalid="ignore"):
        return _check_runs(mpc, kernel, seq, trim, u_max, w_max)


def _check_runs(
    mpc: Any, kernel: MpcKernel, seq: list[Any], trim: list[float], u_max: float, w_max: float
) -> str | None:
    """:func:`difference_from_numpy`'s two runs of ``seq`` (numpy, then ``kernel``) and their comparison."""
    limit = mpc.time_limit_s
    traces: list[list[Any]] = []
    guards: list[Any] = []
    try:
        for use in (None, kernel):
            mpc._kernel = use
            mpc.set_time_limit(None)
            mpc.reset()
            out = []
            for t, (x, r, o) in enumerate(seq):
                mpc.guarded = None
                oc = None if o is None else o.copy()
                if t % 2:  # the supervisor's entry: the references themselves
                    ref = [v + tv for v, tv in zip(r.tolist(), trim, strict=True)]
                    res = mpc.solve_reference(x.copy(), *ref, input_offset_s=oc)
                else:
                    res = mpc.solve(x.copy(), r.copy(), oc)
                out.append(res)
                if use is not None:
                    g = getattr(mpc, "guarded", None)
                    guards.append(g if g is not None and g[0] is res else None)
            traces.append(out)
    finally:
        mpc._kernel = kernel
        mpc.set_time_limit(limit)
        mpc.reset()
    ref_trace, got = traces
    seen = {"guard": 0, "clamped": 0, "shortcut": 0, "osqp": 0}
    for t, (a, b) in enumerate(zip(ref_trace, got, strict=True)):
        if (a.status, a.ok, a.iterations) != (b.status, b.ok, b.iterations):
            return (f"differs from the numpy MPC (tick {t}: {b.status}, {b.iterations} iterations vs {a.status}, "
                    f"{a.iterations})")
        ua, ub = np.asarray(a.u_radps2), np.asarray(b.u_radps2)
        if not np.array_equal(np.isnan(ua), np.isnan(ub)):
            return f"differs from the numpy MPC (tick {t}: u {ub.tolist()!r} vs {ua.tolist()!r})"
        if a.ok:
            seen["shortcut" if a.iterations == 0 else "osqp"] += 1
            scale = max(float(np.max(np.abs(ua))), 1.0)
            if (np.abs(ub - ua) > CHECK_RTOL * scale).any():
                return f"differs from the numpy MPC (tick {t}: u {ub.tolist()!r} vs {ua.tolist()!r})"
            if abs(b.slack_max - a.slack_max) > CHECK_RTOL * max(abs(a.slack_max), 1.0):
                return f"differs from the numpy MPC (tick {t}: largest slack {b.slack_max!r} vs {a.slack_max!r})"
        g = guards[t]
        if g is not None and b.ok:
            u_c, c, clamped = _python_guard(b.u_radps2, u_max, w_max)
            if g[1].tolist() != u_c or g[2].tolist() != c or bool(g[3]) != clamped:
                return f"differs from the Python guard (tick {t}: {g[1].tolist()!r}, {g[3]} vs {u_c!r}, {clamped})"
            seen["guard"] += 1
            seen["clamped"] += clamped
    missing = [k for k, v in seen.items() if v == 0]
    if missing:
        return f"was not checked: the start-up sequence did not reach {', '.join(missing)}"
    return None
