"""The identification model's regressors: rotor thrust from the commands through the lag, integrated per window.

The model (the rigid-body rows of the symbolic model, docs/model.md, in body FRD with per-rotor thrust
fraction ``f_i = w_i^2``, ``w_i = Omega_i / omega_max`` the lagged command, ``T = k_T omega_max^2``,
``Q = k_Q omega_max^2``, ``h = sum s_i w_i``)::

    w_i' = (c_i(t - d) - w_i) / tau
    I_xx p' = T sum(-y_i f_i) - (I_zz - I_yy) q r - I_r omega_max q h - D_x p + b_x
    I_yy q' = T sum( x_i f_i) - (I_xx - I_zz) r p + I_r omega_max p h - D_y q + b_y
    I_zz r' = -Q sum(s_i f_i) - (I_yy - I_xx) p q - I_r omega_max h'  - D_z r + b_z
    m vz'   = m g - T cos(roll) cos(pitch) sum f_i - c_d vz

Each equation is integrated over short windows of telemetry samples (``y(t_b) - y(t_a) = integral of the
right-hand side``), which makes it linear in the physical groups for a given ``tau`` and loop delay ``d``.
The command-driven terms are integrated exactly on a fine grid (ZOH commands, exact lag discretisation);
the terms in the measured rates by the trapezoid rule over the samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter, lfilter_zi

from vtol_companion.identification.data import FlightData

FINE_STEP_S = 5e-4  # grid of the command-driven integrals; the delay resolves to about this


def _cumtrapz(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    out = np.zeros_like(y, dtype=float)
    out[1:] = np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(t))
    return out


def _cumleft(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Left Riemann cumulative integral: the value at sample j uses samples before j only (so a measured
    signal's noise at j never enters a regressor of row j)."""
    out = np.zeros_like(y, dtype=float)
    out[1:] = np.cumsum(y[:-1] * np.diff(t))
    return out


def demean(group: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``v`` minus its mean over each group (rows of one window): a free intercept per window."""
    counts = np.bincount(group)
    if v.ndim == 1:
        return v - (np.bincount(group, weights=v) / counts)[group]
    return np.column_stack([demean(group, v[:, k]) for k in range(v.shape[1])])


@dataclass(frozen=True)
class Windows:
    """Rows (window start a, sample b) of windows of telemetry samples, with the measured-signal integrals.

    Every sample b of a window is a row: its change from the window's first sample a is the integral of the
    right-hand side from t_a to t_b. Each window has a free intercept (rows demeaned per window), which takes
    the noise of the first sample, so a measurement's noise enters only its own row; the measured-signal
    integrals are left Riemann sums for the same reason. Hence the fit is consistent in closed loop with
    sensor noise, where the controller's commands react to that noise."""

    a: np.ndarray
    b: np.ndarray
    t_a: np.ndarray
    t_b: np.ndarray
    group: np.ndarray  # (R,) window index of the row
    d_rates: np.ndarray  # (R, 3) rate change from the window start, demeaned per window
    i_rates: np.ndarray  # (R, 3) integral of p, q, r, demeaned
    i_cross: np.ndarray  # (R, 3) integral of q r, r p, p q, demeaned
    block: np.ndarray  # (R,) index of the ~1 s block of the window's start (robust covariance)

    @property
    def n(self) -> int:
        return len(self.a)

    @property
    def dt(self) -> np.ndarray:
        return demean(self.group, self.t_b - self.t_a)

    def subset(self, keep: np.ndarray) -> Windows:
        """The rows ``keep`` (whole windows), groups renumbered."""
        _, group = np.unique(self.group[keep], return_inverse=True)
        return Windows(a=self.a[keep], b=self.b[keep], t_a=self.t_a[keep], t_b=self.t_b[keep], group=group,
                       d_rates=self.d_rates[keep], i_rates=self.i_rates[keep], i_cross=self.i_cross[keep],
                       block=self.block[keep])


def make_windows(t: np.ndarray, rates: np.ndarray, m: int, block_s: float = 1.0) -> Windows:
    """Non-overlapping windows of ``m`` sample intervals; a window across a telemetry gap is dropped."""
    dt = np.diff(t)
    med = float(np.median(dt)) if dt.size else 0.0
    good = (dt > 0) & (dt <= 3.0 * med)
    # a window [a, a + m] is usable when all its m intervals are
    ok_run = np.convolve(good.astype(int), np.ones(m, dtype=int), mode="valid") == m
    starts = []
    a = 0
    while a + m < len(t):
        if ok_run[a]:
            starts.append(a)
            a += m
        else:
            a += 1
    a_idx = np.repeat(np.asarray(starts, dtype=int), m)
    b_idx = a_idx + np.tile(np.arange(1, m + 1), len(starts))
    group = np.repeat(np.arange(len(starts)), m)
    p, q, r = rates[:, 0], rates[:, 1], rates[:, 2]
    cum = [_cumleft(t, v) for v in (p, q, r, q * r, r * p, p * q)]
    ints = np.stack([c[b_idx] - c[a_idx] for c in cum], axis=1) if a_idx.size else np.zeros((0, 6))
    t_a, t_b = t[a_idx], t[b_idx]
    if not a_idx.size:
        z = np.zeros((0, 3))
        return Windows(a_idx, b_idx, t_a, t_b, group, z, z, z, group)
    return Windows(a=a_idx, b=b_idx, t_a=t_a, t_b=t_b, group=group,
                   d_rates=demean(group, rates[b_idx] - rates[a_idx]), i_rates=demean(group, ints[:, :3]),
                   i_cross=demean(group, ints[:, 3:]), block=np.floor((t_a - t[0]) / block_s).astype(int))


class CommandSignals:
    """The commands on the fine grid and, per rotor time constant, the lagged-thrust integrals (cached)."""

    def __init__(self, data: FlightData, t_start_s: float, lag_on: str = "speed") -> None:
        af = data.airframe
        self.lag_on = lag_on  # "speed": w lags c and f = w^2 (a motor); "thrust": f lags c^2 (PX4 SIH)
        self.x = np.array([r.position_m_frd[0] for r in af.rotors])
        self.y = np.array([r.position_m_frd[1] for r in af.rotors])
        self.s = np.array([float(r.spin_sign_z_frd) for r in af.rotors])
        t0 = min(float(data.cmd_t_s[0]), t_start_s)
        t1 = float(max(data.att_t_s[-1], data.pos_t_s[-1] if data.pos_t_s.size else -np.inf))
        self.t = t0 + FINE_STEP_S * np.arange(int(np.ceil((t1 - t0) / FINE_STEP_S)) + 2)
        # a grid point at a command's instant (to rounding) already holds that command
        idx = np.searchsorted(data.cmd_t_s, self.t + 1e-9, side="right") - 1
        idx = np.clip(idx, 0, len(data.cmd_t_s) - 1)
        self.c = np.clip(data.cmd_norm[idx], 0.0, 1.0)
        self._cache: dict[float, dict[str, np.ndarray]] = {}

    def lagged(self, tau_s: float) -> dict[str, np.ndarray]:
        """Cumulative integrals of the torque/thrust signals and h for one tau (on the fine grid)."""
        key = float(tau_s)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        a = np.exp(-FINE_STEP_S / tau_s)
        # exact ZOH: w[n] = a w[n-1] + (1 - a) c[n-1] (the command held over the step before n), from rest at c[0]
        b_, a_ = [0.0, 1.0 - a], [1.0, -a]
        zi = lfilter_zi(b_, a_)
        u = self.c if self.lag_on == "speed" else self.c * self.c
        lagged = np.empty_like(u)
        for i in range(u.shape[1]):
            lagged[:, i], _ = lfilter(b_, a_, u[:, i], zi=zi * u[0, i])
        if self.lag_on == "speed":
            w, f = lagged, lagged * lagged
        else:
            f = lagged
            w = np.sqrt(np.maximum(f, 0.0))
        out = {
            "L": _cumtrapz(self.t, f @ (-self.y)),
            "M": _cumtrapz(self.t, f @ self.x),
            "N": _cumtrapz(self.t, f @ (-self.s)),
            "F": f.sum(axis=1),
            "h": w @ self.s,
        }
        if len(self._cache) > 64:
            self._cache.clear()
        self._cache[key] = out
        return out


def rate_design(sig: dict[str, np.ndarray], grid_t: np.ndarray, win: Windows, att_t: np.ndarray,
                rates: np.ndarray, delay_s: float) -> list[np.ndarray]:
    """Per axis the regressor matrix of the windowed rate equation (columns as in ``RATE_COLUMNS``)."""
    def at(cum: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.interp(t - delay_s, grid_t, cum)

    h_s = np.interp(att_t - delay_s, grid_t, sig["h"])  # h at the samples, delayed
    qh = _cumleft(att_t, rates[:, 1] * h_s)
    ph = _cumleft(att_t, rates[:, 0] * h_s)
    a, b, g = win.a, win.b, win.group
    dt = win.dt
    xl = demean(g, at(sig["L"], win.t_b) - at(sig["L"], win.t_a))
    xm = demean(g, at(sig["M"], win.t_b) - at(sig["M"], win.t_a))
    xn = demean(g, at(sig["N"], win.t_b) - at(sig["N"], win.t_a))
    dh = demean(g, h_s[b] - h_s[a])
    roll = np.column_stack([xl, win.i_cross[:, 0], demean(g, qh[b] - qh[a]), win.i_rates[:, 0], dt])
    pitch = np.column_stack([xm, win.i_cross[:, 1], demean(g, ph[b] - ph[a]), win.i_rates[:, 1], dt])
    yaw = np.column_stack([xn, dh, win.i_cross[:, 2], win.i_rates[:, 2], dt])
    return [roll, pitch, yaw]


RATE_COLUMNS = (
    ("thrust torque", "q r", "q h", "p", "1"),
    ("thrust torque", "r p", "p h", "q", "1"),
    ("reaction torque", "h'", "p q", "r", "1"),
)


def vertical_design(sig: dict[str, np.ndarray], grid_t: np.ndarray, data: FlightData, m: int,
                    delay_s: float) -> tuple[np.ndarray, ...]:
    """Windows of LOCAL_POSITION_NED: (dvz, dt, integral cos(roll)cos(pitch) sum f, integral vz, t_a)."""
    t = data.pos_t_s
    if t.size < m + 1:
        z = np.zeros(0)
        return z, z, z, z, z
    cc = np.interp(grid_t, data.att_t_s, np.cos(data.angles_rad[:, 0]) * np.cos(data.angles_rad[:, 1]))
    k = round(delay_s / FINE_STEP_S)
    f = sig["F"]
    fd = np.concatenate([np.full(max(k, 0), f[0]), f[: len(f) - max(k, 0)]]) if k >= 0 else \
        np.concatenate([f[-k:], np.full(-k, f[-1])])
    cum = _cumtrapz(grid_t, cc * fd)
    win = make_windows(t, np.column_stack([data.vz_mps, data.vz_mps, data.vz_mps]), m)
    xf = demean(win.group, np.interp(win.t_b, grid_t, cum) - np.interp(win.t_a, grid_t, cum))
    return win.d_rates[:, 0], win.dt, xf, win.i_rates[:, 0], win.t_a
