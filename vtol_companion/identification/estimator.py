"""Estimate the airframe's parameters from a flight: a prediction-error fit on windows of telemetry.

Two stages (docs/identification.md):

1. **Delay and rotor lag** by variable projection: for each candidate ``(tau, d)`` the three rate equations
   (:mod:`.regressors`) are linear in free coefficients and solved by least squares; ``(tau, d)`` minimise
   ``sum_axes n log SSE_axis`` (the likelihood with unknown per-axis noise), on a grid then refined.
2. **The physical parameters** ``T = k_T omega_max^2, I_xx, I_yy, I_zz, Q = k_Q omega_max^2, I_r, tau``
   (logarithms) and the linear ``D_x, D_y, D_z`` (angular damping), ``b_*`` (torque offsets), ``c_d``, by
   scipy's nonlinear least squares on the rate equations and the vertical equation together, each weighted
   by its residual spread from stage 1, with a weak prior (a factor e, one sigma) on the starting file's
   values so that a combination the flight does not determine stays at the file's split instead of
   wandering. Uncertainties: the cluster-robust (1 s blocks) sandwich covariance of that fit, so correlated
   residuals do not shrink them.

Pure numpy/scipy; no clock, no files.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from scipy.optimize import least_squares, minimize_scalar

from vtol_companion.airframe import GRAVITY_MPS2
from vtol_companion.identification.data import FlightData
from vtol_companion.identification.regressors import (
    FINE_STEP_S,
    CommandSignals,
    Windows,
    make_windows,
    rate_design,
    vertical_design,
)
from vtol_companion.identification.result import Fit, IdentificationError, IdentificationResult, Quantity

MIN_DURATION_S = 8.0
MIN_SAMPLES = 800
MIN_POSITION_SAMPLES = 100
MIN_RATE_STD_RADPS = {"roll": 0.05, "pitch": 0.05, "yaw": 0.03}  # below: that axis was never excited
TRIM_SIGMAS = 4.0
TRIM_NEIGHBOURS = 1
MAX_TRIM_FRACTION = 0.3
MAX_REL_SIGMA = 0.10  # a value known better than this counts as identified
PRIOR_LOG_SIGMA = 1.0
TRUSTED_LOG_SIGMA = 0.005  # a value the user vouches for (--trust): 0.5 %
TRUST = ("auto", "rotor-inertia", "torque-ratio", "none")
LAG_ON = ("speed", "thrust")
TAU_BOUNDS_S = (0.005, 0.5)
AXES = ("roll", "pitch", "yaw")
LOG_PARAMS = ("T", "I_xx", "I_yy", "I_zz", "Q", "I_r", "tau")
LIN_PARAMS = ("D_x", "D_y", "D_z", "b_x", "b_y", "b_z", "c_d")
I_R_FLOOR = 1e-7  # kg m^2: a log parameter needs a positive prior centre


# ------------------------------------------------------------------------------------------ checks
def check_excitation(data: FlightData) -> None:
    """Refuse, with the reason, a flight that cannot determine the parameters."""
    dur = data.duration_s
    n = data.att_t_s.size
    if dur < MIN_DURATION_S or n < MIN_SAMPLES:
        raise IdentificationError(
            f"too little data: {dur:.1f} s of controlled flight with {n} ATTITUDE samples; identification needs "
            f"at least {MIN_DURATION_S:.0f} s and {MIN_SAMPLES} samples (fly an excitation: "
            "vtol-companion run --excite all --duration 30)")
    for i, axis in enumerate(AXES):
        y = data.rates_radps[:, i]
        std = float(np.std(y - np.mean(y)))
        if std < MIN_RATE_STD_RADPS[axis]:
            raise IdentificationError(
                f"not identifiable: {axis} rate never excited (std {std:.3f} rad/s over {dur:.1f} s, at least "
                f"{MIN_RATE_STD_RADPS[axis]} needed); fly an excitation: vtol-companion run --excite all")
    if data.pos_t_s.size < MIN_POSITION_SAMPLES:
        raise IdentificationError(
            f"not identifiable: thrust scale k_T*omega_max^2 needs the vertical motion from LOCAL_POSITION_NED "
            f"({data.pos_t_s.size} samples in the log, at least {MIN_POSITION_SAMPLES})")


# ------------------------------------------------------------------------------------------ stage 1
class _Problem:
    def __init__(self, data: FlightData, window_s: float, delay_max_s: float, lag_on: str = "speed") -> None:
        self.data = data
        af = data.airframe
        fs = (data.att_t_s.size - 1) / max(data.duration_s, 1e-9)
        self.m = max(1, round(window_s * fs))
        self.win: Windows = make_windows(data.att_t_s, data.rates_radps, self.m)
        if self.win.n < 50 * self.m:
            raise IdentificationError(f"too little data: only {self.win.n // self.m} usable telemetry windows (gaps?)")
        self.delay_min_s = -2.0 / data.rate_hz
        self.delay_max_s = delay_max_s
        self.sig = CommandSignals(data, float(data.att_t_s[0]) - delay_max_s - 0.01, lag_on)
        fs_pos = (data.pos_t_s.size - 1) / max(float(data.pos_t_s[-1] - data.pos_t_s[0]), 1e-9)
        self.m_pos = max(1, round(0.2 * fs_pos))
        self.omega_max = af.omega_max_radps
        self.mass = af.mass_kg

    def designs(self, tau: float, d: float) -> list[np.ndarray]:
        return rate_design(self.sig.lagged(tau), self.sig.t, self.win, self.data.att_t_s,
                           self.data.rates_radps, d)

    def criterion(self, tau: float, d: float) -> float:
        total = 0.0
        for i, X in enumerate(self.designs(tau, d)):
            y = self.win.d_rates[:, i]
            coef, *_ = np.linalg.lstsq(X, y, rcond=None)
            sse = float(np.sum((y - X @ coef) ** 2))
            total += len(y) * math.log(max(sse, 1e-300))
        return total

    def trim(self, tau: float, d: float) -> int:
        """Drop the windows whose residual RMS in any axis lies more than ``TRIM_SIGMAS`` robust sigmas above
        the windows' median, and their neighbours: a vehicle (or a simulator) that stalled applied the
        commands of those instants late or not at all, which no parameter explains and which would bias all
        of them. Returns how many windows were dropped."""
        g = self.win.group
        counts = np.bincount(g)
        score = np.zeros(len(counts))  # the worst axis' excess, in robust sigmas
        for i, X in enumerate(self.designs(tau, d)):
            y = self.win.d_rates[:, i]
            coef, *_ = np.linalg.lstsq(X, y, rcond=None)
            rms = np.sqrt(np.bincount(g, weights=(y - X @ coef) ** 2) / counts)
            med = float(np.median(rms))
            scale = 1.4826 * float(np.median(np.abs(rms - med)))
            score = np.maximum(score, (rms - med) / max(scale, 1e-12))
        bad_g = score > TRIM_SIGMAS
        # with its neighbours: the stall's effect lingers in the rotor lag
        bad_g = np.convolve(bad_g.astype(int), np.ones(2 * TRIM_NEIGHBOURS + 1, dtype=int), mode="same") > 0
        if bad_g.mean() > MAX_TRIM_FRACTION:  # never more than this: keep the best-fitting windows
            bad_g = score > np.quantile(score, 1.0 - MAX_TRIM_FRACTION)
        self.win = self.win.subset(~bad_g[g])
        return int(bad_g.sum())

    def search(self, taus: np.ndarray | None = None, ds: np.ndarray | None = None) -> tuple[float, float, float]:
        """(tau, delay, sigma of the delay) minimising the criterion."""
        taus = np.geomspace(0.01, 0.4, 12) if taus is None else taus
        ds = np.arange(self.delay_min_s, self.delay_max_s + 1e-12, 2e-3) if ds is None else ds
        best = (math.inf, 0.0, 0.0)
        for tau in taus:
            for d in ds:
                g = self.criterion(float(tau), float(d))
                if g < best[0]:
                    best = (g, float(tau), float(d))
        _, tau, d = best
        for _ in range(2):  # alternate: tau at this delay, then the delay at this tau
            res = minimize_scalar(lambda lt, d=d: self.criterion(math.exp(lt), d),
                                  bounds=(math.log(tau) - 0.3, math.log(tau) + 0.3), method="bounded",
                                  options={"xatol": 1e-4})
            tau = math.exp(float(res.x))
            d, d_sigma = self._refine_delay(tau, d)
        return tau, d, d_sigma

    def _refine_delay(self, tau: float, d0: float) -> tuple[float, float]:
        step = FINE_STEP_S
        ds = d0 + step * np.arange(-5, 6)
        ds = ds[(ds >= self.delay_min_s - 1e-12) & (ds <= self.delay_max_s + 1e-12)]
        g = np.array([self.criterion(tau, float(d)) for d in ds])
        i = int(np.argmin(g))
        if 0 < i < len(ds) - 1:
            c2 = (g[i - 1] - 2 * g[i] + g[i + 1]) / (2 * step * step)  # g ~ g0 + c2 (d - d0)^2
            shift = 0.5 * (g[i - 1] - g[i + 1]) / (2 * c2 * step) if c2 > 0 else 0.0
            d = float(ds[i] + np.clip(shift, -step, step))
            # -2 log L = g (per axis n log SSE); one sigma where it rises by 1
            # never below the grid's resolution: the fit cannot place the delay finer than the grid
            sigma = max(1.0 / math.sqrt(c2), step / 2) if c2 > 0 else math.inf
            return d, sigma
        return float(ds[i]), math.inf


# ------------------------------------------------------------------------------------------ stage 2
class _Physical:
    """Residuals of all four equations in the physical parameters (stage 2)."""

    def __init__(self, prob: _Problem, d: float, weights: np.ndarray, prior: np.ndarray,
                 prior_sigma: np.ndarray, ratio_prior: tuple[float, float] | None) -> None:
        self.p = prob
        self.d = d
        self.w = weights  # 1 / residual std of roll, pitch, yaw, vertical
        self.prior = prior  # log-param prior centres
        self.prior_sigma = prior_sigma
        self.ratio_prior = ratio_prior  # (centre, sigma) of log(Q / T) when the torque ratio is trusted
        self.n_log = len(LOG_PARAMS)
        self._designs: dict[float, tuple] = {}

    def designs(self, tau: float) -> tuple:
        """The rate designs and the vertical design at ``tau`` (this fit's delay), cached."""
        hit = self._designs.get(tau)
        if hit is None:
            p = self.p
            hit = (p.designs(tau, self.d), vertical_design(p.sig.lagged(tau), p.sig.t, p.data, p.m_pos, self.d))
            if len(self._designs) > 8:
                self._designs.clear()
            self._designs[tau] = hit
        return hit

    def unpack(self, theta: np.ndarray) -> dict[str, float]:
        vals = {k: math.exp(v) for k, v in zip(LOG_PARAMS, theta[: self.n_log], strict=True)}
        vals.update(dict(zip(LIN_PARAMS, theta[self.n_log:], strict=True)))
        return vals

    def parts(self, theta: np.ndarray) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
        v = self.unpack(theta)
        p = self.p
        (Xr, Xp, Xy), (dvz, dt, xf, ivz, t_a) = self.designs(v["tau"])
        om = p.omega_max
        Ixx, Iyy, Izz, Ir = v["I_xx"], v["I_yy"], v["I_zz"], v["I_r"]
        pred_r = (v["T"] * Xr[:, 0] - (Izz - Iyy) * Xr[:, 1] - Ir * om * Xr[:, 2] - v["D_x"] * Xr[:, 3]
                  + v["b_x"] * Xr[:, 4]) / Ixx
        pred_p = (v["T"] * Xp[:, 0] - (Ixx - Izz) * Xp[:, 1] + Ir * om * Xp[:, 2] - v["D_y"] * Xp[:, 3]
                  + v["b_y"] * Xp[:, 4]) / Iyy
        pred_y = (v["Q"] * Xy[:, 0] - Ir * om * Xy[:, 1] - (Iyy - Ixx) * Xy[:, 2] - v["D_z"] * Xy[:, 3]
                  + v["b_z"] * Xy[:, 4]) / Izz
        res = [p.win.d_rates[:, 0] - pred_r, p.win.d_rates[:, 1] - pred_p, p.win.d_rates[:, 2] - pred_y]
        pred_v = GRAVITY_MPS2 * dt - v["T"] / p.mass * xf - v["c_d"] / p.mass * ivz
        res.append(dvz - pred_v)
        prior = (theta[: self.n_log] - self.prior) / self.prior_sigma
        if self.ratio_prior is not None:
            i_q, i_t = LOG_PARAMS.index("Q"), LOG_PARAMS.index("T")
            centre, sigma = self.ratio_prior
            prior = np.append(prior, (theta[i_q] - theta[i_t] - centre) / sigma)
        pos_block = np.floor(t_a - float(p.data.att_t_s[0])).astype(int)  # the same ~1 s blocks
        blocks = np.concatenate([p.win.block, p.win.block, p.win.block, pos_block])
        return res, prior, blocks

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        res, prior, _ = self.parts(theta)
        return np.concatenate([r * w for r, w in zip(res, self.w, strict=True)] + [prior])


def _linear_start(prob: _Problem, tau: float, d: float) -> tuple[dict[str, float], np.ndarray]:
    """Free-coefficient fits at (tau, d): starting values of the physical parameters and residual spreads."""
    af = prob.data.airframe
    coefs, stds = [], []
    for i, X in enumerate(prob.designs(tau, d)):
        y = prob.win.d_rates[:, i]
        c, *_ = np.linalg.lstsq(X, y, rcond=None)
        coefs.append(c)
        stds.append(float(np.std(y - X @ c)))
    dvz, dt, xf, ivz, _ = vertical_design(prob.sig.lagged(tau), prob.sig.t, prob.data, prob.m_pos, d)
    A = np.column_stack([-xf / prob.mass, -ivz / prob.mass])
    cv, *_ = np.linalg.lstsq(A, dvz - GRAVITY_MPS2 * dt, rcond=None)
    stds.append(float(np.std(dvz - GRAVITY_MPS2 * dt - A @ cv)))
    T = float(cv[0]) if cv[0] > 0 else af.k_thrust_N_per_radps2 * af.omega_max_radps**2
    i0 = af.inertia
    I_xx = T / coefs[0][0] if coefs[0][0] > 0 else i0[0, 0]
    I_yy = T / coefs[1][0] if coefs[1][0] > 0 else i0[1, 1]
    I_zz = float(i0[2, 2])
    Q = coefs[2][0] * I_zz if coefs[2][0] > 0 else af.k_torque_Nm_per_radps2 * af.omega_max_radps**2
    I_r = max(-coefs[2][1] * I_zz / prob.omega_max, I_R_FLOOR)
    start = {"T": T, "I_xx": I_xx, "I_yy": I_yy, "I_zz": I_zz, "Q": Q, "I_r": I_r, "tau": tau,
             "D_x": -coefs[0][3] * I_xx, "D_y": -coefs[1][3] * I_yy, "D_z": -coefs[2][3] * I_zz,
             "b_x": coefs[0][4] * I_xx, "b_y": coefs[1][4] * I_yy, "b_z": coefs[2][4] * I_zz,
             "c_d": float(cv[1])}
    return start, np.maximum(np.asarray(stds), 1e-12)


def _robust_cov(phys: _Physical, theta: np.ndarray, jac: np.ndarray) -> np.ndarray:
    """Cluster-robust sandwich covariance: residuals within a ~1 s block may be correlated."""
    res, _, blocks = phys.parts(theta)
    r = np.concatenate([ri * wi for ri, wi in zip(res, phys.w, strict=True)])
    n_data = r.size
    Jd, Jp = jac[:n_data], jac[n_data:]
    bread = np.linalg.pinv(jac.T @ jac)
    g = Jd * r[:, None]
    meat = np.zeros((jac.shape[1], jac.shape[1]))
    for b in np.unique(blocks):
        s = g[blocks == b].sum(axis=0)
        meat += np.outer(s, s)
    meat += Jp.T @ Jp
    return bread @ meat @ bread


def _time_base(data: FlightData, window_s: float, delay_max_s: float, lag_on: str) -> tuple[FlightData, str]:
    """The timing that explains the rates better: the host clock (commands at their send instants, samples at
    their vehicle instants through the clock offset: a vehicle on its own clock) or the lockstep one (a
    simulator that advances one period per command). Compared at the starting file's tau over the delay grid."""
    if data.lockstep is None:
        return data, "send instants"
    cmd_t, att_t, pos_t = data.lockstep
    lock = replace(data, cmd_t_s=cmd_t, att_t_s=att_t, pos_t_s=pos_t)
    tau = data.airframe.rotor_time_constant_s
    best = []
    for cand in (data, lock):
        prob = _Problem(cand, window_s, delay_max_s, lag_on)
        ds = np.arange(prob.delay_min_s, prob.delay_max_s + 1e-12, 2e-3)
        best.append(min(prob.criterion(tau, float(d)) for d in ds))
    if best[1] < best[0]:
        return lock, "lockstep periods (the vehicle advances one period per command)"
    return data, "send instants"


def _yaw_split(prob: _Problem, tau: float, d: float, trust: str) -> str:
    """Which known quantity splits yaw's two ratios (Q/I_zz, I_r/I_zz) into I_zz, k_Q, I_r (see TRUST)."""
    if trust != "auto":
        return trust
    if prob.data.airframe.rotor_inertia_kgm2 <= 0:
        return "none"
    X = prob.designs(tau, d)[2]
    y = prob.win.d_rates[:, 2]
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    s2 = float(np.sum((y - X @ coef) ** 2)) / max(len(y) - X.shape[1], 1)
    sigma = math.sqrt(s2 * float(np.linalg.pinv(X.T @ X)[1, 1]))
    # the rotor-reaction term (h') is in the data: the file's rotor inertia sets the scale of I_zz
    return "rotor-inertia" if abs(coef[1]) > 10 * sigma else "none"


def identify(data: FlightData, *, window_s: float = 0.1, delay_max_s: float = 0.05,
             trust: str = "auto", lag_on: str = "speed") -> IdentificationResult:
    """Identify the airframe of ``data`` (raises :class:`IdentificationError` when it cannot).

    ``trust`` (one of ``TRUST``) names the starting file's value that splits the yaw ratios: its rotor
    inertia (a bench measurement: propeller and bell), its torque ratio k_Q/k_T (a thrust stand), nothing
    (the split then rests on the weak gyroscopic couplings, or stays at the file's), or ``auto``: the rotor
    inertia when the file has one and the flight shows its reaction torque, else nothing. ``lag_on``: what
    the rotor lag acts on, ``speed`` (a motor: thrust is the square of a lagged speed) or ``thrust`` (PX4
    SIH lags the thrust fraction itself)."""
    if trust not in TRUST:
        raise IdentificationError(f"trust {trust!r}: must be one of {', '.join(TRUST)}")
    check_excitation(data)
    af = data.airframe
    if lag_on not in LAG_ON:
        raise IdentificationError(f"lag_on {lag_on!r}: must be one of {', '.join(LAG_ON)}")
    data, base = _time_base(data, window_s, delay_max_s, lag_on)
    prob = _Problem(data, window_s, delay_max_s, lag_on)
    tau, d, d_sigma = prob.search()
    n_windows = int(prob.win.group.max()) + 1
    dropped = prob.trim(tau, d)
    if dropped:  # again on the clean windows, near the first answer
        taus = np.geomspace(tau / 1.3, tau * 1.3, 5)
        ds = np.arange(max(prob.delay_min_s, d - 0.003), min(prob.delay_max_s, d + 0.003) + 1e-12, 1e-3)
        tau, d, d_sigma = prob.search(taus, ds)
    start, stds = _linear_start(prob, tau, d)
    om2 = af.omega_max_radps**2
    i0 = af.inertia
    prior = np.log([af.k_thrust_N_per_radps2 * om2, i0[0, 0], i0[1, 1], i0[2, 2],
                    max(af.k_torque_Nm_per_radps2, 1e-12) * om2, max(af.rotor_inertia_kgm2, I_R_FLOOR),
                    af.rotor_time_constant_s])
    split = _yaw_split(prob, tau, d, trust)
    prior_sigma = np.full(len(LOG_PARAMS), PRIOR_LOG_SIGMA)
    ratio_prior = None
    if split == "rotor-inertia":
        prior_sigma[LOG_PARAMS.index("I_r")] = TRUSTED_LOG_SIGMA
    elif split == "torque-ratio":
        ratio_prior = (math.log(max(af.k_torque_Nm_per_radps2, 1e-12) / af.k_thrust_N_per_radps2), TRUSTED_LOG_SIGMA)
    phys = _Physical(prob, d, 1.0 / stds, prior, prior_sigma, ratio_prior)
    theta0 = np.array([math.log(max(start[k], 1e-12)) for k in LOG_PARAMS] + [start[k] for k in LIN_PARAMS])
    # tau stays at step 1's value (its ML value with the free coefficients; the physical fit is the same model
    # with fewer parameters), so every evaluation reuses one set of designs; its column of the Jacobian, for
    # the covariance, is then taken at the solution.
    i_tau = LOG_PARAMS.index("tau")
    free = np.array([k for k in range(len(theta0)) if k != i_tau])

    def full(x: np.ndarray) -> np.ndarray:
        th = theta0.copy()
        th[free] = x
        return th

    sol = least_squares(lambda x: phys.residuals(full(x)), theta0[free], method="trf", x_scale="jac",
                        max_nfev=200)
    theta = full(sol.x)
    jac = np.zeros((sol.jac.shape[0], len(theta)))
    jac[:, free] = sol.jac
    step = 1e-4
    bumped = theta.copy()
    bumped[i_tau] += step
    jac[:, i_tau] = (phys.residuals(bumped) - sol.fun) / step
    cov = _robust_cov(phys, theta, jac)
    result = _result(data, prob, phys, theta, cov, d, d_sigma, split)
    result.notes.insert(0, f"commands timed at their {base}; {dropped} of {n_windows} telemetry windows dropped "
                           f"as outliers (more than {TRIM_SIGMAS:g} robust sigmas, with their neighbours)")
    return result


def _result(data: FlightData, prob: _Problem, phys: _Physical, theta: np.ndarray, cov: np.ndarray,
            d: float, d_sigma: float, split: str) -> IdentificationResult:
    af = data.airframe
    v = phys.unpack(theta)
    n_log = len(LOG_PARAMS)
    names = list(LOG_PARAMS) + list(LIN_PARAMS)
    # Jacobian of each reported quantity w.r.t. theta (log params: d value / d log = value)
    def grad(**parts: float) -> np.ndarray:
        g = np.zeros(len(theta))
        for k, e in parts.items():
            g[names.index(k)] = e
        return g

    def sigma_of(g: np.ndarray, value: float, log_form: bool) -> float:
        var = float(g @ cov @ g)
        return abs(value) * math.sqrt(max(var, 0.0)) if log_form else math.sqrt(max(var, 0.0))

    om2 = af.omega_max_radps**2
    q: dict[str, Quantity] = {}

    def add_log(name: str, value: float, unit: str, note: str = "", **exps: float) -> None:
        s = sigma_of(grad(**exps), value, True)
        q[name] = Quantity(name, value, s, unit, s / value <= MAX_REL_SIGMA, note)

    add_log("k_thrust", v["T"] / om2, "N/(rad/s)^2", "thrust scale k_T*omega_max^2 / omega_max^2", T=1)
    add_log("thrust_scale", v["T"], "N", "k_T*omega_max^2: thrust of one rotor at full command", T=1)
    add_log("I_xx", v["I_xx"], "kg*m^2", I_xx=1)
    add_log("I_yy", v["I_yy"], "kg*m^2", I_yy=1)
    add_log("I_zz", v["I_zz"], "kg*m^2", I_zz=1)
    add_log("I_xx_over_T", v["I_xx"] / v["T"], "kg*m^2/N", "roll inertia over thrust scale (from rates alone)",
            I_xx=1, T=-1)
    add_log("I_yy_over_T", v["I_yy"] / v["T"], "kg*m^2/N", "pitch inertia over thrust scale (from rates alone)",
            I_yy=1, T=-1)
    add_log("I_zz_over_Q", v["I_zz"] / v["Q"], "kg*m^2/(N*m)",
            "yaw inertia over reaction-torque scale (from yaw rate alone)", I_zz=1, Q=-1)
    add_log("k_torque", v["Q"] / om2, "N*m/(rad/s)^2", Q=1)
    add_log("k_torque_over_k_thrust", v["Q"] / v["T"], "m", Q=1, T=-1)
    add_log("rotor_inertia", v["I_r"], "kg*m^2", I_r=1)
    add_log("rotor_time_constant", v["tau"], "s", tau=1)
    for axis, key, inertia in (("roll", "D_x", "I_xx"), ("pitch", "D_y", "I_yy"), ("yaw", "D_z", "I_zz")):
        s = sigma_of(grad(**{key: 1.0}), v[key], False)
        present = abs(v[key]) > 3 * s
        q[f"damping_{axis}"] = Quantity(f"damping_{axis}", v[key], s, "N*m/(rad/s)", present,
                                        "linear angular damping" + ("" if present else " (not distinguishable from 0)"))
        del inertia
    s = sigma_of(grad(c_d=1.0), v["c_d"], False)
    present = abs(v["c_d"]) > 3 * s
    q["linear_drag"] = Quantity("linear_drag", v["c_d"], s, "N/(m/s)", present,
                                "vertical linear drag" + ("" if present else " (not distinguishable from 0)"))
    for axis, key in (("roll", "b_x"), ("pitch", "b_y"), ("yaw", "b_z")):
        s = sigma_of(grad(**{key: 1.0}), v[key], False)
        q[f"torque_offset_{axis}"] = Quantity(f"torque_offset_{axis}", v[key], s, "N*m", abs(v[key]) > 3 * s,
                                              "constant torque (trim imbalance, CG offset); not in the airframe file")
    res, _, _ = phys.parts(theta)
    fits = []
    units = ("rad/s", "rad/s", "rad/s", "m/s")
    eqs = ("roll rate", "pitch rate", "yaw rate", "vertical velocity")
    ys = [prob.win.d_rates[:, 0], prob.win.d_rates[:, 1], prob.win.d_rates[:, 2]]
    dvz = vertical_design(prob.sig.lagged(v["tau"]), prob.sig.t, data, prob.m_pos, d)[0]
    ys.append(dvz)
    for eq, r, y, unit in zip(eqs, res, ys, units, strict=True):
        var_y = float(np.var(y))
        vaf = 100.0 * (1.0 - float(np.var(r)) / var_y) if var_y > 0 else 0.0
        fits.append(Fit(eq, float(np.sqrt(np.mean(r * r))), unit, vaf, int(r.size)))
    notes = []
    trusted = {"rotor-inertia": "rotor_inertia", "torque-ratio": "k_torque_over_k_thrust"}.get(split)
    if trusted:
        q[trusted] = replace(q[trusted], identified=False, note=f"trusted from the starting file ({split})")
        notes.append(f"yaw gives I_zz/k_Q and I_r/I_zz; the starting file's {split.replace('-', ' ')} splits them "
                     "(trusted, --trust)")
    if not q["I_zz"].identified:
        notes.append("I_zz is not separated from k_Q by this flight (only their ratio I_zz/k_Q is): the split "
                     "stays near the starting file's (a trusted rotor inertia or torque ratio would split it: --trust)")
    del n_log
    return IdentificationResult(source=data.source, quantities=q, fits=fits, delay_s=d, delay_sigma_s=d_sigma,
                                rate_hz=data.rate_hz, duration_s=data.duration_s, notes=notes)
