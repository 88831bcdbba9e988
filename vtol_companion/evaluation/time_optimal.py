"""Time-optimal settling bound: the shortest 2 % settling time *any* controller could reach on the
controllers' own linear model with the same constraints (rotor range, attitude limit), sampled at the loop
rate. An LP feasibility problem per candidate settling sample, bisected (scipy's HiGHS).

Feasible(k_s): there is an input sequence u_0..u_{T-1} within [0, omega_max^2] such that, from hover, the
stepped rate is within the band for every sample k_s..T, the other two rates stay within the same band
over that interval, and |roll|, |pitch| <= attitude_max throughout. Feasibility is monotone in k_s (a
sequence settling at k_s also settles at k_s + 1), so bisection finds the smallest k_s.

The LP keeps the states as variables (dynamics as sparse equality rows), which HiGHS solves in
milliseconds; the condensed (dense) form took seconds per LP.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from vtol_companion.control.linear import RateModel
from vtol_companion.errors import ControllerError

RATE_OUTPUTS = {"roll": 0, "pitch": 1, "yaw": 2}


class TimeOptimalBound:
    """Bisection on the settling sample for one axis, step size and hold (``steps`` samples after the step)."""

    def __init__(self, model: RateModel, axis: str, step: float, steps: int, band: float = 0.02):
        if axis not in RATE_OUTPUTS:
            raise ControllerError(f"time-optimal bound: unknown axis {axis!r}")
        if steps < 1:
            raise ControllerError(f"time-optimal bound: need at least one sample, got {steps!r}")
        self.model, self.axis, self.step, self.steps, self.band = model, axis, step, steps, band
        n, m, T = model.n, model.m, steps
        self.nx, self.nu = (T + 1) * n, T * m
        # Dynamics: x_0 = 0;  x_{k+1} - A x_k - B u_k = 0 (scaled units).
        eye_n = sp.identity(n, format="csr")
        blocks = [sp.hstack([eye_n, sp.csr_matrix((n, T * n + T * m))])]
        for k in range(T):
            row = sp.lil_matrix((n, self.nx + self.nu))
            row[:, k * n : (k + 1) * n] = -model.A
            row[:, (k + 1) * n : (k + 2) * n] = np.eye(n)
            row[:, self.nx + k * m : self.nx + (k + 1) * m] = -model.B
            blocks.append(row.tocsr())
        self.A_eq = sp.vstack(blocks).tocsr()
        self.b_eq = np.zeros(self.A_eq.shape[0])
        # Bounds: inputs in range, angles within the limit (physical = scaled * x_scale), the rest free.
        lo = np.full(self.nx + self.nu, -np.inf)
        hi = np.full(self.nx + self.nu, np.inf)
        hi_a, lo_a = model.angle_bounds_s()
        for j, idx in enumerate(model.constrained_idx):
            lo[idx : self.nx : n] = lo_a[j]
            hi[idx : self.nx : n] = hi_a[j]
        lo[self.nx :] = np.tile(model.u_lo_s, T)
        hi[self.nx :] = np.tile(model.u_hi_s, T)
        self.lo, self.hi = lo, hi
        self.C = model.C[:3]  # rate outputs in rad/s from the scaled state (D is zero for rates)
        self.lp_calls = 0

    def feasible(self, k_s: int) -> bool:
        n, T = self.model.n, self.steps
        tol = self.band * abs(self.step)
        ai = RATE_OUTPUTS[self.axis]
        target = np.zeros(3)
        target[ai] = self.step
        ks = list(range(k_s, T + 1))
        if ks:
            rows = sp.lil_matrix((3 * len(ks), self.nx + self.nu))
            for i, k in enumerate(ks):
                rows[3 * i : 3 * i + 3, k * n : (k + 1) * n] = self.C
            rows = rows.tocsr()
            A_ub = sp.vstack([rows, -rows]).tocsr()
            t = np.tile(target, len(ks))
            b_ub = np.concatenate([t + tol, -(t - tol)])
        else:
            A_ub, b_ub = None, None
        self.lp_calls += 1
        res = linprog(
            np.zeros(self.nx + self.nu),
            A_ub=A_ub,
            b_ub=b_ub,
            A_eq=self.A_eq,
            b_eq=self.b_eq,
            bounds=np.column_stack([self.lo, self.hi]),
            method="highs",
        )
        if res.status not in (0, 2):
            raise ControllerError(f"time-optimal bound: HiGHS failed: {res.message}")
        return res.status == 0

    def settling_samples(self) -> int | None:
        """Smallest feasible settling sample, or None if the step cannot be held within the window."""
        if not self.feasible(self.steps):
            return None
        lo, hi = 0, self.steps  # feasible(hi) is known; find the smallest feasible
        while lo < hi:
            mid = (lo + hi) // 2
            if self.feasible(mid):
                hi = mid
            else:
                lo = mid + 1
        return lo

    def settling_time_s(self) -> float:
        k = self.settling_samples()
        return math.nan if k is None else k * self.model.dt_s


def time_optimal_bounds(model: RateModel, step: float, hold_s: float, axes=("roll", "pitch", "yaw")) -> dict:
    """Per axis: the time-optimal 2 % settling time (s) of a rate step held ``hold_s`` (nan if impossible)."""
    steps = round(hold_s / model.dt_s)
    return {ax: TimeOptimalBound(model, ax, step, steps).settling_time_s() for ax in axes}
