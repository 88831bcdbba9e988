"""The estimator's per-tick numerics compiled from C: the supervisor's whole estimate (the measurement's scaling,
the delay bank's update and decision, the Kalman filter's step with its adaptive gain and the controllers' view
of the prediction) in ONE ctypes call per tick, and the input history's update (``settle``) in one more.

Why: both estimator classes are one stacked matrix product per tick already, and on vectors this small what
is left is Python's and numpy's per-call cost (2-4 us per numpy call hot, 5-15 us after the loop's sleep):
``Supervisor._estimate`` took p50 ~72 us hot, ~190-240 us after a 1.5 ms sleep at 500 Hz here; the same work
in C takes ~8 us hot, ~21-28 us after the sleep (docs/control.md: the estimator's cost per tick). The numpy
classes (``control/estimator.py``, ``control/delay.py``) stay the reference and the fallback (``[controller]
estimator_kernel``): this module does not reimplement their set-up.

How: the kernel works on the numpy classes' own memory. :class:`SharedRateEstimator` and
:class:`SharedDelayEstimator` are the numpy classes with their scalar state (the filter's started flag, the
innovation energies and the fast-gain share; the bank's current buffer, prior, bias, latency, round trip in use,
age and sample counts) kept in a ctypes array the C side reads and writes: every numpy method still works on
them (``reset``, ``skip_ticks``, a direct ``update``) and reads what the kernel wrote, and the kernel reads what
they wrote. Every matrix and buffer is handed to C once, at start-up, as a table of pointers into those arrays
(:class:`EstimatorKernel`); a tick writes 9 floats into an input array and calls ``est_tick(table)`` (a
skipped tick, ``predict``, the same without a sample; ``settle``, ``est_record``). The
prototypes are ``PYFUNCTYPE``: the call keeps the GIL (a few microseconds of C; releasing it would let
another thread, e.g. the recorder's, take the loop thread's GIL for up to the switch interval).

Identity: the same IEEE operations in the same order for every scalar expression (Python's ``min``/``max``
semantics, round-half-even, libm's sin/cos/tan/sqrt), compiled without fused multiply-add or fast-math
(:mod:`vtol_companion.native`); the matrix products sum in row order, not BLAS's, so states and outputs agree
with the numpy path to rounding (~1e-13 relative at most; tests/test_control_estimator_kernel.py bounds it at
1e-12 over long random and closed-loop sequences, and the delay bank's discrete decisions are the same).
``Supervisor._check_kernel`` runs :func:`difference_from_numpy`'s sequence through both paths at start-up (once
per process and dimensions: :data:`CHECKED`; one that takes every branch of the tick at any rate) and refuses
the kernel if they differ, or if the sequence did not take every branch.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from vtol_companion.control.delay import DELAY_HYSTERESIS, LATENCY_MARGIN_TICKS, WARMUP_TICKS, DelayEstimator
from vtol_companion.control.estimator import (
    ADAPT_FLOOR,
    ADAPT_SPAN,
    ADAPT_START,
    FRACTION_STEPS,
    KINEMATICS_MAX_PITCH_RAD,
    EstimatorModel,
    RateEstimator,
)
from vtol_companion.control.types import VehicleState

LIBRARY_KIND = "estimator-kernels"  # native.cache_dir(kind)
# the start-up check's sequence (control periods; difference_from_numpy): long enough for the bank's warm-up, a
# candidate switch, a restart and a second warm-up
CHECK_TICKS = 360
CHECK_AGE_TICKS = 3.0  # measured age: whole periods >= 2, so the candidates past the command history are used
CHECK_PRIOR_TICKS = 1.0  # the TIMESYNC prior (the candidates up to 2 x it + 3 are compared)
CHECK_LATENCY_TICKS = 3.0  # the true latency (the bank must switch to it from the prior's)
CHECK_HOLD_TICKS = 4  # each command is held this many periods
CHECK_NOISE = 0.01  # measurement noise, scaled units
CHECK_STEPS_AT = (200,)  # sensor steps (30 periods each) that drive the fast gain
CHECK_STEPS = (0.05, 0.4, 3.2)  # their sizes tried (scaled units) until the fast gain blends in
CHECK_STRETCH = (1, 2, 4)  # and the sequence's lengths (x CHECK_TICKS) until the bank switches (fast rates)
CHECK_SKIP_AT = 150  # three predict-only ticks (skip_ticks) after this one
CHECK_POISON_AT = 250  # the finite but absurd sample
CHECK_RTOL = 1e-9  # the start-up check's bound (the tests' is 1e-12): a miscompiled kernel is far outside it
GEMM_MAX = 4096  # the C side's accumulator for the delay bank's product (candidates x bank width)

# The tables the C side indexes (their #defines are generated from these, so the two cannot disagree).
_INTS = ("N", "M", "NZ", "P", "LEAD", "DMAX", "FSTEPS", "K", "HROWS", "CU", "CS", "WD", "HAS_DELAY", "WARMUP")
_DBLS = ("DT", "ADAPT_W", "BASE_W", "ADAPT_FLOOR_P", "ADAPT_START", "ADAPT_SPAN", "KIN_G0", "KIN_G1", "KIN_MAX",
         "AGE_W", "SLEW", "HYST", "MARGIN", "U_MAX")
_PTRS = ("INTS", "DBLS", "BUF", "FRESH", "ONLY", "FASTV", "CTRL", "VIEW", "DL", "INNOV", "EST", "YTRIM", "YSCALE",
         "MEAS", "BANK0", "BANK1", "PRED", "CORR", "SW", "DEL", "IN", "OUT", "UIN", "WTRIM", "USCALE", "SCRATCH")
_EST = ("started", "energy", "baseline", "samples", "fast")  # RateEstimator's scalar state
_DEL = ("cur", "prior", "bias", "prior_seen", "latency", "in_use", "slewing", "age_ticks", "ages", "fresh_samples")
_IN = ("roll", "pitch", "p", "q", "r", "age_s", "latency_s", "fresh", "delay_fixed")  # a tick's input (NaN: None)
# the start-up check's verdicts in this process: EstimatorKernel.signature -> None (agrees) or the difference
CHECKED: dict[tuple, str | None] = {}

def c_defines(prefix: str, names: Sequence[str]) -> list[str]:
    """``#define PREFIX_NAME i`` for each name's index i: how both controller kernels' C sources (this one's and
    control/mpc_kernel.py's) address their Python-filled tables."""
    return [f"#define {prefix}_{name} {i}" for i, name in enumerate(names)]


# C both controller kernels include (this one's and control/mpc_kernel.py's): the matrix-vector product, in one place
C_GEMV = r"""
/* out[r] = sum_c A[r, c] x[c] (A rows x cols, C order), each summed in column order; four rows at a time (four
   independent sums: the same order per row, without waiting on one add chain) */
static void gemv(const double *restrict A, const double *restrict x, long rows, long cols, double *restrict out) {
    long r = 0;
    for (; r + 4 <= rows; r += 4) {
        const double *a0 = A + r * cols, *a1 = a0 + cols, *a2 = a1 + cols, *a3 = a2 + cols;
        double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
        for (long c = 0; c < cols; c++) {
            double xc = x[c];
            s0 += a0[c] * xc;
            s1 += a1[c] * xc;
            s2 += a2[c] * xc;
            s3 += a3[c] * xc;
        }
        out[r] = s0;
        out[r + 1] = s1;
        out[r + 2] = s2;
        out[r + 3] = s3;
    }
    for (; r < rows; r++) {
        const double *a = A + r * cols;
        double s = 0.0;
        for (long c = 0; c < cols; c++) s += a[c] * x[c];
        out[r] = s;
    }
}
"""

_C_BODY = r"""
#include <math.h>
#include <stdint.h>
#include <string.h>

typedef void *const *Table;
""" + C_GEMV + r"""
/* Python's max(a, b) / min(a, b): the first argument unless the second compares greater / smaller */
static double py_max(double a, double b) { return b > a ? b : a; }
static double py_min(double a, double b) { return b < a ? b : a; }

/* Python's round(x) for x >= 0: to nearest, ties to even (x - floor(x) is exact) */
static double py_round(double x) {
    double f = floor(x), d = x - f;
    if (d > 0.5) return f + 1.0;
    if (d < 0.5) return f;
    return fmod(f, 2.0) == 0.0 ? f : f + 1.0;
}


/* OUT = X A (X rows x inner with row stride ldx, A inner x cols, OUT rows with row stride ldo): every entry
   summed in the order of A's rows, accumulated in a local array (no aliasing: the compiler may vectorise over
   the columns, which changes no sum) */
static void gemm(const double *restrict X, long ldx, const double *restrict A, long rows, long inner, long cols,
                 double *restrict out, long ldo) {
    double acc[GEMM_MAX];
    for (long i = 0; i < rows * cols; i++) acc[i] = 0.0;
    for (long r = 0; r < inner; r++) {
        const double *restrict a = A + r * cols;
        for (long i = 0; i < rows; i++) {
            const double xr = X[i * ldx + r];
            double *restrict o = acc + i * cols;
            long c = 0;
            for (; c + 4 <= cols; c += 4) { /* (in fours: the compiler's basic-block vectoriser pairs them) */
                o[c] += xr * a[c];
                o[c + 1] += xr * a[c + 1];
                o[c + 2] += xr * a[c + 2];
                o[c + 3] += xr * a[c + 3];
            }
            for (; c < cols; c++) o[c] += xr * a[c];
        }
    }
    for (long i = 0; i < rows; i++) memcpy(out + i * ldo, acc + i * cols, (size_t)cols * sizeof(double));
}

/* EstimatorModel.quantise(d): (whole periods, sixteenths) */
static void quantise(const int64_t *I, double d, long *whole, long *j) {
    if (!(d >= 0.0)) d = 0.0; /* (NaN: Python raises; EstimatorKernel.tick refuses one before it gets here) */
    long q = (long)py_round(py_max(d, 0.0) * (double)I[I_FSTEPS]);
    *whole = q / I[I_FSTEPS];
    *j = q % I[I_FSTEPS];
}

/* EstimatorModel.kinematics(y); -1 (nothing written) where Python's math.sin raises (an infinite roll) */
static int kinematics(Table V, const double *y, double *kin) {
    const double *K = V[V_DBLS], *t = V[V_YTRIM], *sc = V[V_YSCALE];
    double phi = t[0] + y[0] * sc[0], theta = t[1] + y[1] * sc[1];
    double q = t[3] + y[3] * sc[3], r = t[4] + y[4] * sc[4];
    if (isinf(phi)) return -1;
    theta = py_min(py_max(theta, -K[D_KIN_MAX]), K[D_KIN_MAX]);
    double sp = sin(phi), cp = cos(phi), tt = tan(theta);
    double d_phi = K[D_KIN_G0] * (sp * tt * q + cp * tt * r);
    double d_theta = K[D_KIN_G1] * ((cp - 1.0) * q - sp * r);
    if (!(isfinite(d_phi) && isfinite(d_theta))) d_phi = d_theta = 0.0;
    kin[0] = d_phi;
    kin[1] = d_theta;
    return 0;
}

/* RateEstimator.controller_state(delay) into out (n + m) */
static void controller_state(Table V, double delay, double *out) {
    const int64_t *I = V[V_INTS];
    long n = I[I_N], m = I[I_M], nz = I[I_NZ], whole, j;
    const double *zh = (const double *)V[V_BUF] + I[I_LEAD];
    quantise(I, py_min(delay, (double)I[I_DMAX]), &whole, &j);
    if (whole == 0 && j == 0)
        gemv(V[V_VIEW], zh, n + m, nz, out);
    else
        gemv(((const double *const *)V[V_CTRL])[whole * I[I_FSTEPS] + j], zh, n + m, nz + (whole + 1) * m, out);
}

/* RateEstimator.step(y, delay, fresh) -> the controllers' view (n + m) in out; -1: math.sin would raise */
static int rate_step(Table V, const double *y, double delay, int fresh, double *out) {
    const int64_t *I = V[V_INTS], *meas = V[V_MEAS];
    const double *K = V[V_DBLS];
    long n = I[I_N], m = I[I_M], nz = I[I_NZ], p = I[I_P], lead = I[I_LEAD], nv = n + m;
    double *buf = V[V_BUF], *z = buf + lead, *st = V[V_EST], *scr = V[V_SCRATCH];
    if (st[E_started] == 0.0) {
        for (long i = 0; i < nz; i++) z[i] = 0.0;
        for (long i = 0; i < p; i++) z[meas[i]] = y[i];
        st[E_started] = 1.0;
        controller_state(V, delay, out);
        return 0;
    }
    long whole, j;
    quantise(I, py_min(delay, (double)I[I_DMAX]), &whole, &j);
    long idx = whole * I[I_FSTEPS] + j, width = lead + nz + (whole + 2) * m;
    if (kinematics(V, y, buf + p)) return -1;
    if (!fresh) {
        gemv(((const double *const *)V[V_ONLY])[idx], buf, nz + nv, width, scr);
        memcpy(z, scr, (size_t)nz * sizeof(double));
        memcpy(out, scr + nz, (size_t)nv * sizeof(double));
        return 0;
    }
    memcpy(buf, y, (size_t)p * sizeof(double));
    gemv(((const double *const *)V[V_FRESH])[idx], buf, nz + 2 * p + nv, width, scr);
    const double *e = scr + nz, *ew = scr + nz + p, *view = scr + nz + 2 * p;
    memcpy(V[V_INNOV], e, (size_t)p * sizeof(double));
    double energy = 0.0;
    for (long i = 0; i < p; i++) energy += ew[i] * ew[i];
    if (!isfinite(energy)) { /* the filter starts again from the next sample (RateEstimator._advance) */
        memcpy(z, scr, (size_t)nz * sizeof(double));
        memcpy(out, view, (size_t)nv * sizeof(double));
        st[E_started] = 0.0;
        st[E_energy] = st[E_baseline] = (double)p;
        st[E_samples] = 0.0;
        st[E_fast] = 0.0;
        return 0;
    }
    st[E_samples] += 1.0;
    double w_short = py_max(1.0 / st[E_samples], K[D_ADAPT_W]);
    double w_base = py_max(1.0 / st[E_samples], K[D_BASE_W]);
    st[E_energy] += w_short * (energy - st[E_energy]);
    st[E_baseline] += w_base * (energy - st[E_baseline]);
    double ratio = st[E_energy] / py_max(st[E_baseline], K[D_ADAPT_FLOOR_P]);
    double fast = py_min(py_max((ratio - K[D_ADAPT_START]) / K[D_ADAPT_SPAN], 0.0), 1.0);
    st[E_fast] = fast;
    if (fast == 0.0) {
        memcpy(z, scr, (size_t)nz * sizeof(double));
        memcpy(out, view, (size_t)nv * sizeof(double));
        return 0;
    }
    double *tmp = scr + nz + 2 * p + nv;
    gemv(V[V_DL], e, nz, p, tmp);
    for (long i = 0; i < nz; i++) z[i] = scr[i] + fast * tmp[i];
    gemv(((const double *const *)V[V_FASTV])[idx], e, nv, p, tmp);
    for (long i = 0; i < nv; i++) out[i] = view[i] + fast * tmp[i];
    return 0;
}

/* DelayEstimator._step_in_use() */
static double step_in_use(Table V) {
    const int64_t *I = V[V_INTS];
    const double *K = V[V_DBLS];
    double *L = V[V_DEL];
    double target = L[L_age_ticks] + (isnan(L[L_latency]) ? 0.0 : L[L_latency]);
    if (isnan(L[L_in_use]) || (L[L_slewing] == 0.0 && L[L_fresh_samples] <= (double)I[I_WARMUP])) {
        L[L_in_use] = target;
    } else {
        L[L_slewing] = 1.0;
        L[L_in_use] += py_min(py_max(target - L[L_in_use], -K[D_SLEW]), K[D_SLEW]);
    }
    return L[L_in_use];
}

/* DelayEstimator._restart_bank() */
static void restart_bank(Table V) {
    const int64_t *I = V[V_INTS];
    long k = I[I_K], wd = I[I_WD];
    double *b0 = V[V_BANK0], *b1 = V[V_BANK1], *L = V[V_DEL];
    memset(b0, 0, (size_t)(k * wd) * sizeof(double));
    memset(b1, 0, (size_t)(k * wd) * sizeof(double));
    L[L_cur] = 0.0;
    for (long i = 0; i < k; i++) b0[i * wd + I[I_CS]] = 1.0;
    L[L_fresh_samples] = 0.0;
}

/* DelayEstimator._decide() on the current buffer's scores */
static void decide(Table V) {
    const int64_t *I = V[V_INTS];
    const double *K = V[V_DBLS];
    double *L = V[V_DEL];
    long k = I[I_K], wd = I[I_WD], len = k;
    const double *s = (const double *)(L[L_cur] != 0.0 ? V[V_BANK1] : V[V_BANK0]) + I[I_CS];
    if (L[L_prior_seen] != 0.0) {
        long cap = (long)(2.0 * L[L_prior] + K[D_MARGIN]);
        if (cap > k - 1) cap = k - 1;
        len = cap + 1;
    }
    double total = 0.0;
    for (long i = 0; i < len; i++) total += s[i * wd];
    if (!isfinite(total)) {
        restart_bank(V);
        return;
    }
    long best = 0;
    for (long i = 1; i < len; i++)
        if (s[i * wd] < s[best * wd]) best = i;
    double def = py_min(py_max(L[L_prior] + L[L_bias], 0.0), (double)(len - 1));
    long near = (long)py_round(def);
    if (near > len - 1) near = len - 1;
    if (best == near || s[best * wd] >= K[D_HYST] * s[near * wd]) {
        L[L_latency] = def;
        return;
    }
    double frac = 0.0;
    if (0 < best && best < len - 1) {
        double lo = s[(best - 1) * wd], mid = s[best * wd], hi = s[(best + 1) * wd];
        double curv = lo - 2.0 * mid + hi;
        frac = curv > 0 ? py_min(py_max(0.5 * (lo - hi) / curv, -0.5), 0.5) : 0.0;
    }
    L[L_latency] = py_max((double)best + frac, 0.0);
    L[L_bias] = L[L_latency] - L[L_prior];
}

/* DelayEstimator.update(y, history, age, prior, fresh) -> the round trip in use */
static double delay_update(Table V, const double *y, double age, double prior, int fresh) {
    const int64_t *I = V[V_INTS], *meas = V[V_MEAS];
    const double *K = V[V_DBLS], *hist = (const double *)V[V_BUF] + I[I_LEAD] + I[I_NZ];
    double *L = V[V_DEL];
    long k = I[I_K], wd = I[I_WD], nz = I[I_NZ], p = I[I_P], m = I[I_M], cu = I[I_CU], cs = I[I_CS];
    if (fresh && isfinite(age)) {
        double a = py_min(py_max(age, 0.0), (double)(k - 1));
        L[L_ages] += 1.0;
        double w = py_max(1.0 / L[L_ages], K[D_AGE_W]);
        L[L_age_ticks] += w * (a - L[L_age_ticks]);
    }
    if (isfinite(prior)) {
        L[L_prior] = py_min(py_max(prior, 0.0), (double)(k - 1));
        L[L_prior_seen] = 1.0;
    }
    if (isnan(L[L_latency])) L[L_latency] = L[L_prior];
    double *X = L[L_cur] != 0.0 ? V[V_BANK1] : V[V_BANK0];
    if (L[L_fresh_samples] == 0.0) {
        if (fresh) {
            for (long i = 0; i < k; i++) {
                for (long c = 0; c < nz; c++) X[i * wd + c] = 0.0;
                for (long c = 0; c < p; c++) X[i * wd + meas[c]] = y[c];
            }
            L[L_fresh_samples] = 1.0;
        }
        return step_in_use(V);
    }
    long whole, j;
    quantise(I, L[L_age_ticks], &whole, &j);
    long last = I[I_HROWS] - 2, rows = last + 1 - whole;
    if (rows > k) rows = k;
    for (long i = 0; i < k; i++) /* candidate i: the commands sent whole + i + 1 and + 2 ticks ago */
        memcpy(X + i * wd + cu, hist + (i < rows ? whole + i : last) * m, (size_t)(2 * m) * sizeof(double));
    L[L_cur] = L[L_cur] != 0.0 ? 0.0 : 1.0;
    double *Nx = L[L_cur] != 0.0 ? V[V_BANK1] : V[V_BANK0];
    if (fresh) {
        const double *corr = ((const double *const *)V[V_CORR])[j], *sw = V[V_SW];
        for (long i = 0; i < k; i++) memcpy(X + i * wd + nz, y, (size_t)p * sizeof(double));
        gemm(X, wd, corr, k, wd, cu + 1, Nx, wd); /* [Z corrected | e whitened | lam * score] */
        for (long i = 0; i < k; i++) {
            double *o = Nx + i * wd, s = 0.0;
            for (long c = nz; c < cu; c++) o[c] = o[c] * o[c];
            for (long c = 0; c <= p; c++) s += o[nz + c] * sw[c];
            o[cs] = s;
        }
        L[L_fresh_samples] += 1.0;
        if (L[L_fresh_samples] > (double)I[I_WARMUP]) decide(V);
    } else {
        gemm(X, wd, ((const double *const *)V[V_PRED])[j], k, wd, wd, Nx, wd); /* [Z predicted | 0 | 0 | score] */
    }
    return step_in_use(V);
}

/* Supervisor._estimate: the measurement, the round trip, the filter step; out = [delay | x_s + T d | M d];
   -1 where the numpy path raises ValueError (math.sin of an infinite roll: the bank has updated, the filter not) */
int est_tick(Table V) {
    const int64_t *I = V[V_INTS];
    const double *K = V[V_DBLS], *in = V[V_IN], *t = V[V_YTRIM], *sc = V[V_YSCALE];
    double *out = V[V_OUT], y[5];
    long p = I[I_P];
    for (long i = 0; i < p; i++) y[i] = (in[i] - t[i]) / sc[i];
    int fresh = in[IN_fresh] != 0.0;
    double delay = in[IN_delay_fixed];
    if (I[I_HAS_DELAY]) delay = delay_update(V, y, in[IN_age_s] / K[D_DT], in[IN_latency_s] / K[D_DT], fresh);
    out[0] = delay;
    return rate_step(V, y, delay, fresh, out + 1);
}

/* Supervisor.settle: RateEstimator.record(Supervisor._effective_input_s(u)) for u in UIN (rad^2/s^2) */
void est_record(Table V) {
    const int64_t *I = V[V_INTS];
    const double *K = V[V_DBLS], *u = V[V_UIN], *w0 = V[V_WTRIM], *s = V[V_USCALE];
    long m = I[I_M];
    double *hist = (double *)V[V_BUF] + I[I_LEAD] + I[I_NZ];
    memmove(hist + m, hist, (size_t)((I[I_HROWS] - 1) * m) * sizeof(double));
    for (long i = 0; i < m; i++)
        hist[i] = (2.0 * w0[i] * (sqrt(py_min(py_max(u[i], 0.0), K[D_U_MAX])) - w0[i])) / s[i];
}
"""


def c_source() -> str:
    """The kernel's C source: the index tables' #defines, then the body."""
    tables = (("I", _INTS), ("D", _DBLS), ("V", _PTRS), ("E", _EST), ("L", _DEL), ("IN", _IN))
    defines = [line for prefix, names in tables for line in c_defines(prefix, names)]
    defines.append(f"#define GEMM_MAX {GEMM_MAX}")
    return "/* vtol_companion.control.estimator_kernel: generated, do not edit */\n" + "\n".join(defines) + _C_BODY


# --- the numpy classes with their scalar state in memory the kernel shares ---


def _slot(i: int, kind: str) -> property:
    """An attribute stored at ``self._st[i]`` (a ctypes double array): float, int, bool, or float-or-None (NaN)."""

    def get(self: Any) -> Any:
        v = self._st[i]
        if kind == "int":
            return int(v)
        if kind == "bool":
            return v != 0.0
        if kind == "optional":
            return None if math.isnan(v) else v
        return v

    def put(self: Any, value: Any) -> None:
        self._st[i] = math.nan if value is None else float(value)

    return property(get, put)


class SharedRateEstimator(RateEstimator):
    """:class:`RateEstimator` whose scalar state lives in ``_st`` (the kernel's ``EST`` table) and whose innovation
    is one array written in place: the same methods, on state the kernel reads and writes."""

    started = _slot(_EST.index("started"), "bool")
    energy = _slot(_EST.index("energy"), "float")
    baseline = _slot(_EST.index("baseline"), "float")
    _samples = _slot(_EST.index("samples"), "int")
    fast = _slot(_EST.index("fast"), "float")

    def __init__(self, em: EstimatorModel, max_delay_ticks: int):
        self._st = (ctypes.c_double * len(_EST))()
        self._innovation = np.zeros(em.p)
        super().__init__(em, max_delay_ticks)

    @property  # type: ignore[override]
    def innovation(self) -> np.ndarray:
        return self._innovation

    @innovation.setter
    def innovation(self, value: np.ndarray) -> None:
        self._innovation[...] = value


class SharedDelayEstimator(DelayEstimator):
    """:class:`DelayEstimator` whose scalar state lives in ``_st`` (the kernel's ``DEL`` table)."""

    _cur = _slot(_DEL.index("cur"), "int")
    prior = _slot(_DEL.index("prior"), "float")
    bias = _slot(_DEL.index("bias"), "float")
    _prior_seen = _slot(_DEL.index("prior_seen"), "bool")
    latency = _slot(_DEL.index("latency"), "optional")
    in_use = _slot(_DEL.index("in_use"), "optional")
    _slewing = _slot(_DEL.index("slewing"), "bool")
    age_ticks = _slot(_DEL.index("age_ticks"), "float")
    _ages = _slot(_DEL.index("ages"), "int")
    fresh_samples = _slot(_DEL.index("fresh_samples"), "int")

    def __init__(self, em: EstimatorModel, max_delay_ticks: int, smoothing_s: float):
        self._st = (ctypes.c_double * len(_DEL))()
        super().__init__(em, max_delay_ticks, smoothing_s)


def _addr(a: np.ndarray) -> int:
    if a.dtype not in (np.float64, np.int64) or not a.flags.c_contiguous:
        raise ValueError(f"estimator kernel: an operand is not a C-contiguous 64-bit array ({a.dtype}, {a.shape})")
    return int(a.ctypes.data)


def _table(addresses: list[int]) -> Any:
    return (ctypes.c_void_p * len(addresses))(*addresses)


class EstimatorKernel:
    """The compiled tick over a :class:`SharedRateEstimator` and an optional :class:`SharedDelayEstimator` (None:
    a fixed round trip). :meth:`tick` is ``Supervisor._estimate``'s numerics, :meth:`record` its ``settle``.

    ``lib`` is the library built from :func:`c_source` (``vtol_companion.native.load_library``); ``u_max_radps2``,
    ``omega_trim_radps`` and ``u_scale`` are the supervisor's effective-input constants."""

    def __init__(self, lib: Any, est: SharedRateEstimator, delay: SharedDelayEstimator | None,
                 u_max_radps2: float, omega_trim_radps: list[float], u_scale: list[float]):
        em = est.em
        n, m, nz, p = em.n, em.m, em.nz, em.p
        if p != 5:  # the input array and EstimatorModel.kinematics: roll, pitch, p, q, r
            raise ValueError(f"estimator kernel: {p} measurements (the C side takes exactly 5)")
        if delay is not None and delay.k * delay._bufs[0].shape[1] > GEMM_MAX:
            raise ValueError(f"estimator kernel: a delay bank of {delay.k} x {delay._bufs[0].shape[1]} (the C side "
                             f"holds {GEMM_MAX} values)")
        self.est, self.delay = est, delay
        steps = FRACTION_STEPS
        dmax = est.max_delay_ticks
        keys = [(w, j) for w in range(dmax + 1) for j in range(steps)]
        k = delay.k if delay is not None else 0
        ints = {"N": n, "M": m, "NZ": nz, "P": p, "LEAD": est._lead, "DMAX": dmax, "FSTEPS": steps, "K": k,
                "HROWS": est._hist.shape[0], "CU": delay._cu if delay else 0, "CS": delay._cs if delay else 0,
                "WD": delay._bufs[0].shape[1] if delay else 0, "HAS_DELAY": int(delay is not None),
                "WARMUP": WARMUP_TICKS}
        dbls = {"DT": em.model.dt_s, "ADAPT_W": 1.0 - em.adapt_lam, "BASE_W": 1.0 - em.base_lam,
                "ADAPT_FLOOR_P": ADAPT_FLOOR * em.p, "ADAPT_START": ADAPT_START, "ADAPT_SPAN": ADAPT_SPAN,
                "KIN_G0": em._kin_gain[0], "KIN_G1": em._kin_gain[1], "KIN_MAX": KINEMATICS_MAX_PITCH_RAD,
                "AGE_W": 1.0 - delay.age_lam if delay else 0.0, "SLEW": delay._slew if delay else 0.0,
                "HYST": 1.0 - DELAY_HYSTERESIS, "MARGIN": LATENCY_MARGIN_TICKS, "U_MAX": u_max_radps2}
        self._ints = np.array([ints[name] for name in _INTS], dtype=np.int64)
        self._dbls = np.array([float(dbls[name]) for name in _DBLS])
        self._y_trim, self._y_scale = np.array(em._y_trim), np.array(em._y_scale)
        self._meas = np.array(em._meas_idx, dtype=np.int64)
        self._w_trim, self._u_scale = np.array(omega_trim_radps, dtype=float), np.array(u_scale, dtype=float)
        # per (whole, j): the tick's products, as the numpy class built them (kept alive by it)
        self._fresh = _table([_addr(a) for a in est._fresh])
        self._only = _table([_addr(a) for a in est._only])
        self._fastv = _table([_addr(a) for a in est._fast_view])
        self._ctrl = _table([_addr(est._controller[key]) for key in keys])
        rows = nz + 2 * p + n + m
        self._scratch = np.zeros(rows + max(nz, n + m))
        self.inp = (ctypes.c_double * len(_IN))()
        self.out = (ctypes.c_double * (1 + n + m))()
        self.uin = (ctypes.c_double * m)()
        out_np = np.ctypeslib.as_array(self.out)
        # views of out, NOT copies: the next tick, predict or reset of the kernel's state overwrites them (what
        # Supervisor._estimate returns with the kernel; copy them to keep a tick's values)
        self.x_s, self.offset = out_np[1 : 1 + n], out_np[1 + n :]
        if delay is not None:
            self._pred = _table([_addr(delay._step[j][0]) for j in range(steps)])
            self._corr = _table([_addr(delay._step[j][1]) for j in range(steps)])
            bank = (_addr(delay._bufs[0]), _addr(delay._bufs[1]), _addr(delay._score_weight))
            del_st = ctypes.addressof(delay._st)
        else:
            self._pred = self._corr = _table([0])
            bank, del_st = (0, 0, 0), 0
        ptrs = {"INTS": _addr(self._ints), "DBLS": _addr(self._dbls), "BUF": _addr(est._buf),
                "FRESH": ctypes.addressof(self._fresh), "ONLY": ctypes.addressof(self._only),
                "FASTV": ctypes.addressof(self._fastv), "CTRL": ctypes.addressof(self._ctrl),
                "VIEW": _addr(est._view), "DL": _addr(est._dL), "INNOV": _addr(est._innovation),
                "EST": ctypes.addressof(est._st), "YTRIM": _addr(self._y_trim), "YSCALE": _addr(self._y_scale),
                "MEAS": _addr(self._meas), "BANK0": bank[0], "BANK1": bank[1], "PRED": ctypes.addressof(self._pred),
                "CORR": ctypes.addressof(self._corr), "SW": bank[2], "DEL": del_st,
                "IN": ctypes.addressof(self.inp), "OUT": ctypes.addressof(self.out), "UIN": ctypes.addressof(self.uin),
                "WTRIM": _addr(self._w_trim), "USCALE": _addr(self._u_scale), "SCRATCH": _addr(self._scratch)}
        self._ptrs = _table([ptrs[name] for name in _PTRS])
        self.table = ctypes.addressof(self._ptrs)  # the one argument of every call
        # what the start-up check's verdict holds for: this library on these dimensions (the code is the same
        # for any matrices of them)
        self.signature = (getattr(lib, "_name", id(lib)), tuple(self._ints.tolist()))
        proto = ctypes.PYFUNCTYPE(None, ctypes.c_void_p)  # keeps the GIL (see the module doc)
        self.c_tick = ctypes.PYFUNCTYPE(ctypes.c_int, ctypes.c_void_p)(("est_tick", lib))  # -1: see tick
        self.c_record = proto(("est_record", lib))
        self._lib = lib  # the library outlives the function pointers

    def tick(self, state: VehicleState, delay_ticks: float) -> float:
        """``Supervisor._estimate``'s numerics for one sample: returns the round trip in use (periods); ``x_s``
        and ``offset`` then hold the controllers' view (views: the next call overwrites them). ``delay_ticks``:
        the fixed round trip (no delay bank). ValueError where the numpy path raises one: a NaN fixed round trip
        (nothing changed), an infinite roll (math.sin's domain: the delay bank has taken the sample, the filter
        not)."""
        if self.delay is None and math.isnan(delay_ticks):
            raise ValueError("estimator kernel: the round trip is NaN")
        a, c = state.age_s, state.command_latency_s
        self.inp[:] = (state.roll_rad, state.pitch_rad, state.p_radps, state.q_radps, state.r_radps,
                       math.nan if a is None else a, math.nan if c is None else c, 1.0 if state.fresh else 0.0,
                       delay_ticks)  # fmt: skip
        if self.c_tick(self.table):
            raise ValueError(f"estimator kernel: roll {state.roll_rad!r} rad is out of sin's domain")
        return self.out[0]

    def predict(self, delay_ticks: float) -> float:
        """A tick without a sample (``Supervisor.skip_ticks``): the bank and the filter predict only, from the
        zero scaled measurement (the trim, which scales to exactly 0); returns the round trip in use."""
        if self.delay is None and math.isnan(delay_ticks):
            raise ValueError("estimator kernel: the round trip is NaN")
        self.inp[:] = (*self.est.em._y_trim, math.nan, math.nan, 0.0, delay_ticks)
        self.c_tick(self.table)
        return self.out[0]

    def record(self, u_radps2: list[float]) -> None:
        """The command returned (rad^2/s^2) into the filter's input history as its effective scaled input."""
        self.uin[:] = u_radps2
        self.c_record(self.table)


def _check_sequence(sup: Any, step: float, stretch: int = 1) -> tuple[list[VehicleState], list[np.ndarray], int, int]:
    """The start-up check's samples and commands: the estimator's own model (``Phi``, ``Gam``) driven by the
    commands with a known round trip (:data:`CHECK_AGE_TICKS` of measured age plus :data:`CHECK_LATENCY_TICKS`,
    not the TIMESYNC prior's :data:`CHECK_PRIOR_TICKS`, so the delay bank must leave its default candidate),
    small noise, sensor steps of ``step`` (scaled units: the fast gain), ages and latencies given or not,
    predict-only ticks, held commands that saturate both ways, and at :data:`CHECK_POISON_AT` a finite but
    absurd roll rate (both filters restart). Periods and scaled units throughout: any rate and tuning; every
    length and time ``stretch`` times longer. Returns (samples, commands, the tick after which three are
    skipped, the absurd sample's tick)."""
    rng = np.random.default_rng(15)
    est = sup._estimator
    em = est.em
    dt, hover, hi = sup.model.dt_s, sup.hover_u_radps2, sup.u_max_radps2
    trim, scale = np.asarray(em.y_trim, dtype=float), np.asarray(em.y_scale, dtype=float)
    lag = int(CHECK_AGE_TICKS + CHECK_LATENCY_TICKS) + 1  # the command that drives the period (see delay.py)
    x = np.zeros(em.nz)
    u = np.full(sup.model.m, hover)
    states: list[VehicleState] = []
    commands: list[np.ndarray] = []
    inputs: list[np.ndarray] = []
    poison_at, steps_at = CHECK_POISON_AT * stretch, [a * stretch for a in CHECK_STEPS_AT]
    for t in range(CHECK_TICKS * stretch):
        if t >= lag:
            x = em.Phi @ x + em.Gam @ inputs[t - lag]
        on = any(a <= t < a + 30 * stretch for a in steps_at)
        y = em.C @ x + CHECK_NOISE * rng.standard_normal(em.p) + (step if on else 0.0)
        v = (trim + y * scale).tolist()
        if t == poison_at:
            v[2] = 1e306  # finite: passes the supervisor's guard; the innovation energy and the scores overflow
        age = None if t % 13 == 6 else float(CHECK_AGE_TICKS + rng.uniform(-0.2, 0.2)) * dt
        latency = None if t % 5 == 2 else CHECK_PRIOR_TICKS * dt
        states.append(VehicleState(v[0], v[1], 0.0, v[2], v[3], v[4], (), age_s=age, command_latency_s=latency,
                                   fresh=t % 7 != 3 or t == poison_at))
        if t % CHECK_HOLD_TICKS == 0:  # held a few periods: the rotors follow, the candidates' responses differ
            u = np.clip(hover * (1.0 + 1.5 * rng.standard_normal(sup.model.m)), -0.1 * hi, 1.1 * hi)
        commands.append(u)
        inputs.append(sup._effective_input_s(u))
    return states, commands, CHECK_SKIP_AT * stretch, poison_at


def _check_run(sup: Any, use: EstimatorKernel | None, states: list[VehicleState], commands: list[np.ndarray],
               skip_at: int, poison_at: int) -> tuple[np.ndarray, set[str]]:
    """The sequence through ``sup._estimate`` and ``sup.settle`` (and ``skip_ticks`` after ``skip_at``; the
    absurd sample at ``poison_at``) on the numpy path (``use`` None) or the kernel: per tick every state the two share,
    and which of the branches the check must cover were taken."""
    sup._kernel = use
    sup.reset()
    rows, seen = [], set()
    est, d = sup._estimator, sup.delay
    for t, (st_, u) in enumerate(zip(states, commands, strict=True)):
        before = (d.bias, d.fresh_samples) if d is not None else (0.0, 0)
        x_s, off = sup._estimate(st_)
        row = [sup.delay_ticks, *x_s.tolist(), *off.tolist(), *est.z.tolist(), est.fast, est.energy, est.baseline,
               float(est._samples), float(est.started), *est.innovation.tolist(), *est.history.ravel().tolist()]
        if est.fast > 0.0:
            seen.add("fast gain")
        if d is not None:
            row += [d.latency_ticks, d.age_ticks, d.prior, d.bias, -1.0 if d.in_use is None else d.in_use,
                    float(d.fresh_samples), *d.score.tolist(), *d.Z.ravel().tolist()]
            if d.bias != before[0]:
                seen.add("candidate switch")
                if d.latency_ticks != round(d.latency_ticks):
                    seen.add("parabola fraction")
            if est.em.quantise(d.age_ticks)[0] >= 2 and d.fresh_samples > 1:
                seen.add("rest rows")
            if before[1] > WARMUP_TICKS and d.fresh_samples == 0:
                seen.add("bank restart")
        if t == poison_at and not est.started:
            seen.add("filter restart")
        rows.append(row)
        sup._unsettled_u = u
        sup.settle()
        if t == skip_at:
            if est.started:
                seen.add("predict")
            sup.skip_ticks(3)
            skipped = [sup.delay_ticks, *est.z.tolist(), *est.history.ravel().tolist()]
            if d is not None:
                skipped += [d.latency_ticks, d.age_ticks, float(d.fresh_samples), *d.score.tolist(),
                            *d.Z.ravel().tolist()]
            rows.append(skipped)
    width = max(len(r) for r in rows)
    return np.array([r + [0.0] * (width - len(r)) for r in rows]), seen


def difference_from_numpy(sup: Any, kernel: EstimatorKernel) -> str | None:
    """The start-up check: None if ``kernel`` and the numpy path of the supervisor ``sup`` (built on the kernel's
    shared-state estimators) agree over :func:`_check_sequence`, run through ``sup._estimate``, ``sup.settle``
    and ``sup.skip_ticks`` once with each; else what differed. Every branch of the tick must be taken on the
    numpy path (the fast gain's blend, the bank's candidate switch with its parabola fraction, the candidates
    beyond the command history, the bank's and the filter's restart, predict-only ticks): the sensor steps grow
    (:data:`CHECK_STEPS`) and the sequence lengthens (:data:`CHECK_STRETCH`) until they are, and a kernel is
    refused if no sequence covers them. Leaves ``sup``
    reset. Relative to each quantity's largest magnitude over the sequence (at least 1; the absurd sample's
    tick relative to its own values), bound :data:`CHECK_RTOL`."""
    delay0 = sup.delay_ticks
    need = {"fast gain", "predict", "filter restart"}
    if sup.delay is not None:
        need |= {"candidate switch", "parabola fraction", "rest rows", "bank restart"}
    missing: set[str] = set(need)
    try:
        with np.errstate(over="ignore", invalid="ignore"):  # (the absurd sample overflows, on purpose)
            for stretch, step in ((s, x) for s in CHECK_STRETCH for x in CHECK_STEPS):
                states, commands, skip_at, poison_at = _check_sequence(sup, step, stretch)
                sup.delay_ticks = delay0
                ref, seen = _check_run(sup, None, states, commands, skip_at, poison_at)
                missing = need - seen
                if not missing:
                    break
            else:
                return f"was not checked: the start-up sequence did not reach {', '.join(sorted(missing))}"
            sup.delay_ticks = delay0
            got, _ = _check_run(sup, kernel, states, commands, skip_at, poison_at)
    finally:
        sup._kernel = kernel
        sup.reset()
        sup.delay_ticks = delay0
    if got.shape != ref.shape:
        return f"differs from the numpy estimate (the trace's shape {got.shape} vs {ref.shape})"
    poison = poison_at + (poison_at > skip_at)  # its row (the skip adds one)
    normal = np.ones(ref.shape[0], dtype=bool)
    normal[poison] = False
    fin = np.isfinite(ref)
    scale = np.maximum(np.where(fin & normal[:, None], np.abs(ref), 0.0).max(axis=0), 1.0)
    tol = np.where(normal[:, None], CHECK_RTOL * scale, CHECK_RTOL * np.maximum(np.abs(ref), 1.0))
    with np.errstate(invalid="ignore"):
        bad = ~((np.abs(got - ref) <= tol) | (got == ref) | (np.isnan(got) & np.isnan(ref)))
    if bad.any():
        t, col = np.argwhere(bad)[0]
        return f"differs from the numpy estimate (tick {t}, value {col}: {got[t, col]!r} vs {ref[t, col]!r})"
    return None
