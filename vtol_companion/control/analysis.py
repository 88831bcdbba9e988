"""The linear closed loop of the defaults: delay margin and noise-to-command gain. Pure numpy, start-up only.

The loop is the controllers' own sampled rate model as the plant (with its rotor lag), the Kalman filter of
``estimator.py`` with its delay prediction, and the LQR (which the unconstrained MPC equals), all at the
loop rate, the plant's input delayed by the true round trip and the estimator assuming ``assumed_ticks``:

- **Delay margin**: how much longer (and shorter) the true round trip may be than the estimator assumes before
  the closed loop loses stability (spectral radius 1, found by bisection; the round trip's fraction of a
  period is the exact ZOH split, as in the filter).
- **Noise-to-command gain**: the standard deviation of each rotor's normalised command ``c`` (fraction of
  the range) per rad/s of white noise on each measured rate (the H2 gain, summed over the impulse response),
  so ``gain * sigma_gyro`` is the hover command noise a gyro of that noise causes.

The two angle states integrate the rates and feed nothing the controller acts on (the LQR has no angle
columns), so the loop keeps their two eigenvalues at exactly 1; they are left out of the stability test.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vtol_companion.control.estimator import FRACTION_STEPS, EstimatorModel
from vtol_companion.control.lqr import LqrDesign


@dataclass(frozen=True)
class LoopAnalysis:
    assumed_ticks: float
    dt_s: float
    margin_up_ticks: float  # extra true delay (periods) the loop tolerates
    margin_down_ticks: float  # how much shorter than assumed it may be (capped at the assumed delay)
    noise_gain: float  # std of c per rad/s of gyro noise (per rotor, mean over rotors)
    spectral_radius: float  # at the assumed delay

    def describe(self, gyro_std_radps: float) -> str:
        ms = self.dt_s * 1e3
        return (
            f"linear closed loop (LQR = unconstrained MPC, Kalman filter, delay prediction) at an assumed round trip "
            f"of {self.assumed_ticks:g} periods ({self.assumed_ticks * ms:.1f} ms): spectral radius "
            f"{self.spectral_radius:.4f}; delay margin +{self.margin_up_ticks:.2f} / -{self.margin_down_ticks:.2f} "
            f"periods (+{self.margin_up_ticks * ms:.1f} / -{self.margin_down_ticks * ms:.1f} ms) of unmodelled "
            "round trip; "
            f"noise-to-command gain {self.noise_gain:.3f} (std of c per rad/s of gyro noise): "
            f"{self.noise_gain * gyro_std_radps:.3f} of the range at {gyro_std_radps:g} rad/s"
        )


class ClosedLoop:
    """Builds the closed-loop matrices for an assumed and a true round trip (periods)."""

    def __init__(self, em: EstimatorModel, design: LqrDesign, buffer_ticks: int = 30):
        self.em, self.design = em, design
        self.N = buffer_ticks
        model = em.model
        self.n, self.m, self.nz = model.n, model.m, em.nz
        self.K = np.zeros((self.m, self.n))
        self.K[:, list(model.rate_idx)] = design.K_p
        # plant: the rate model's own continuous matrices, without the disturbance
        self.Az_plant = em.Az[: self.n, : self.n]
        self.rate_meas_rows = [em.C.shape[0] - 3 + i for i in range(3)]  # p, q, r rows of the measurement
        w0 = np.sqrt(np.maximum(model.u_trim, 0.0))
        self.c_per_u = model.u_scale / (2.0 * model.omega_max_radps * w0)  # dc / du_s at hover, per rotor

    def _plant_split(self, ticks: float) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        whole, j = self.em.quantise(ticks)
        Bo, Bn = self.em.split(j)
        return whole, self.em.Phi[: self.n, : self.n], Bo[: self.n], Bn[: self.n]

    def matrices(self, assumed: float, true: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A_cl, B_noise, C_cmd) on s = [x_p; z_prev; u_{k-1} .. u_{k-N}]: s+ = A_cl s + B_noise v (v: the three
        rate-measurement noises), u_k = C_cmd s + D v with D folded into C by the caller (returned as B for u)."""
        em, n, m, nz, N = self.em, self.n, self.m, self.nz, self.N
        ns = n + nz + N * m
        xs, zs = slice(0, n), slice(n, n + nz)

        def U(j: int) -> slice:  # u_{k-j}, j = 1..N
            return slice(n + nz + (j - 1) * m, n + nz + j * m)

        # the filter at tick k (estimator.RateEstimator.update with the assumed delay)
        wa, ja = em.quantise(assumed)
        Bo, Bn = em.split(ja)
        zm = np.zeros((nz, ns))  # z- as a map of s
        zm[:, zs] = em.Phi
        zm[:, U(wa + 2)] += Bo
        zm[:, U(wa + 1)] += Bn
        y_map = np.zeros((em.C.shape[0], ns))  # y_k = C_meas x_p + v
        y_map[:, xs] = em.C[:, :n]
        zk = zm + em.L @ (y_map - em.C @ zm)
        zk_v = em.L[:, self.rate_meas_rows]  # noise enters through the rate rows
        # prediction and the control law (RateEstimator.controller_state, EstimatorModel.prediction; LQR at r = 0)
        F, G = em.prediction(wa, ja) if (wa, ja) != (0, 0) else (np.eye(nz), np.zeros((nz, m)))
        pred = F @ zk
        pred_v = F @ zk_v
        for j in range(G.shape[1] // m):
            pred[:, U(j + 1)] += G[:, j * m : (j + 1) * m]
        xc = pred[:n] + em.T @ pred[n:]
        xc_v = pred_v[:n] + em.T @ pred_v[n:]
        u = -self.K @ xc - em.M @ pred[n:]
        u_v = -self.K @ xc_v - em.M @ pred_v[n:]
        # the plant with the true delay (n_t + f_t): u_k itself acts when n_t = 0
        wt, Pp, Bop, Bnp = self._plant_split(true)
        A = np.zeros((ns, ns))
        Bv = np.zeros((ns, 3))

        def add_input(rows: slice, B: np.ndarray, j: int) -> None:  # B @ u_{k-j} (j = 0: this tick's)
            if j == 0:
                A[rows] += B @ u
                Bv[rows] += B @ u_v
            else:
                A[rows, U(j)] += B

        A[xs, xs] = Pp
        add_input(xs, Bop, wt + 1)
        add_input(xs, Bnp, wt)
        A[zs] = zk
        Bv[zs] = zk_v
        A[U(1)] = u
        Bv[U(1)] = u_v
        for j in range(2, N + 1):
            A[U(j), U(j - 1)] = np.eye(m)
        return A, Bv, u, u_v

    def spectral_radius(self, assumed: float, true: float) -> float:
        A, _, _, _ = self.matrices(assumed, true)
        ev = np.linalg.eigvals(A)
        ev = ev[np.abs(ev - 1.0) > 1e-7]  # the two angle integrators (see the module doc)
        return float(np.max(np.abs(ev)))

    def noise_gain(self, assumed: float, steps: int = 1500) -> float:
        A, Bv, u, u_v = self.matrices(assumed, assumed)
        total = np.zeros(self.m)
        for i in range(3):
            s = Bv[:, i].copy()
            h = [u_v[:, i]]
            for _ in range(steps):
                h.append(u @ s)
                s = A @ s
            total += np.sum(np.square(np.array(h)), axis=0)
        return float(np.mean(np.sqrt(total) * self.c_per_u))  # the three channels' variances add


def _bisect(f, lo: float, hi: float, iters: int = 12) -> float:
    """Largest x in [lo, hi] with f(x) (f(lo) true, monotone)."""
    if f(hi):
        return hi
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if f(mid):
            lo = mid
        else:
            hi = mid
    return lo


def analyse_loop(
    em: EstimatorModel, design: LqrDesign, assumed_ticks: float = 0.0, max_extra: float = 10.0
) -> LoopAnalysis:
    """Delay margin and noise gain of the linear closed loop at ``assumed_ticks`` of round trip."""
    cl = ClosedLoop(em, design, buffer_ticks=int(assumed_ticks + max_extra) + 4)
    step = 1.0 / FRACTION_STEPS

    def stable(true: float) -> bool:
        return cl.spectral_radius(assumed_ticks, true) < 1.0

    rho = cl.spectral_radius(assumed_ticks, assumed_ticks)
    up = _bisect(lambda e: stable(assumed_ticks + e), 0.0, max_extra) if rho < 1 else 0.0
    down = _bisect(lambda e: stable(assumed_ticks - e), 0.0, assumed_ticks) if rho < 1 and assumed_ticks else 0.0
    return LoopAnalysis(
        assumed_ticks=assumed_ticks,
        dt_s=em.model.dt_s,
        margin_up_ticks=round(up / step) * step,
        margin_down_ticks=round(down / step) * step,
        noise_gain=cl.noise_gain(assumed_ticks),
        spectral_radius=rho,
    )
