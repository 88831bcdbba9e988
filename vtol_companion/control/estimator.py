"""State estimator: a Kalman filter on the controllers' own rate model, with an input-disturbance state and
the round-trip delay in it. Pure numpy per tick (the matrices are built once, at start-up).

Model (scaled units of :class:`~vtol_companion.control.linear.RateModel`): ``x' = A_c x + B_c u + E d``,
``d' = 0`` (plus a random walk), ``y = [phi, theta, p, q, r] + noise``, with ``d`` three angular accelerations
on the rate states (a torque offset over the inertia, or whatever makes the plant differ from the model in
steady state; the collective is not observable from ATTITUDE and left to altitude hold). The controllers
compensate ``d`` as an input disturbance (offset-free MPC): ``M`` is the smallest rotor pattern whose
steady-state angular acceleration is ``d``, the nominal problem gives ``v = u + M d``, and ``u = v - M d``
goes out. Delay: the filter's state is the vehicle's at the newest measurement's sampling instant; with a
round trip of ``D = n + f`` periods the input over one period is the exact ZOH split of the commands sent
``n + 2`` and ``n + 1`` ticks ago, and :meth:`RateEstimator.controller_state` advances the estimate by ``D`` periods
to the instant the next command acts (fractions quantised to 1/``FRACTION_STEPS``, matrices cached). Gain:
the steady-state Kalman gain (discrete ARE) from the ``[controller]`` noise covariances.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg as sla

from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.linear import RateModel
from vtol_companion.control.types import VehicleState
from vtol_companion.errors import ControllerError

ADAPT_WINDOW_S = 0.02  # averaging time of the innovation energy that moves the filter to its fast gain
ADAPT_BASELINE_S = 1.0  # averaging time of the energy's baseline (the noise the filter actually sees)
ADAPT_START, ADAPT_SPAN = 2.5, 5.0  # fast gain from 2.5x the baseline energy, fully at 7.5x
ADAPT_FLOOR = 1e-3  # baseline floor (normalised energy per measurement): a noise-free simulation is not 0
FRACTION_STEPS = 16  # a delay is resolved to 1/16 of a control period (0.25 ms at 250 Hz)
RATE_STATES = ("phi_dot", "theta_dot", "psi_dot")  # roll, pitch, yaw rate states, in that order
MEASURED_ANGLES = ("phi", "theta")
KINEMATICS_MAX_PITCH_RAD = math.radians(60.0)  # the Euler-kinematics input's tan(theta) bound (well past the limit)


def _zoh(Ac: np.ndarray, Bc: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(exp(Ac t), int_0^t exp(Ac s) ds Bc): the exact ZOH over ``t`` seconds."""
    n, m = Bc.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n], big[:n, n:] = Ac * t, Bc * t
    E = sla.expm(big)
    return E[:n, :n], E[:n, n:]


class EstimatorModel:
    """The augmented model's matrices (``nz = n + 3`` states: the rate model's and ``d``), built once."""

    def __init__(self, model: RateModel, config: ControllerConfig):
        self.model = model
        n, m, dt = model.n, model.m, model.dt_s
        names = model.state_names
        self.n, self.m, self.nz = n, m, n + 3
        try:
            self.rate_idx = [names.index(s) for s in RATE_STATES]
            self.angle_idx = [names.index(s) for s in MEASURED_ANGLES]
        except ValueError as exc:
            raise ControllerError(f"estimator: the rate model lacks a measured state ({exc})") from exc
        # Steady-state angular acceleration per scaled input offset (through the rotor lag when it is modelled).
        Ac, Bc = model.Ac, model.Bc
        rot = list(model.rotor_idx)
        if rot:
            G = Ac[np.ix_(self.rate_idx, rot)] @ np.linalg.solve(-Ac[np.ix_(rot, rot)], Bc[rot, :])
        else:
            G = Bc[self.rate_idx, :]
        self.G_acc = G  # (3, m): rad/s^2 per scaled input
        self.M = np.linalg.pinv(G)  # (m, 3): the smallest input offset producing each unit acceleration
        # The controllers see d as the input offset M d, which in their model drives the rotor states through the
        # lag; the filter's rotor states are driven by u alone. So the state handed to them has the rotor
        # states shifted by M d's steady-state share (T d): then the torque they predict is the filter's, at
        # once, and the two models agree in steady state (without it a steady rate offset was measured).
        self.T = np.zeros((n, 3))
        if rot:
            self.T[rot] = np.linalg.solve(-Ac[np.ix_(rot, rot)], Bc[rot, :]) @ self.M
        Az = np.zeros((self.nz, self.nz))
        Az[:n, :n] = Ac
        Az[self.rate_idx, n + np.arange(3)] = 1.0  # d is an angular acceleration on each rate
        Bz = np.zeros((self.nz, m))
        Bz[:n] = Bc
        self.Az, self.Bz = Az, Bz
        self.Phi, self.Gam = _zoh(Az, Bz, dt)
        # measurement rows: phi, theta (scaled angles), then p, q, r
        meas = [*self.angle_idx, *self.rate_idx]
        self.C = np.zeros((len(meas), self.nz))
        self.C[np.arange(len(meas)), meas] = 1.0
        self.y_trim = model.x_trim[meas]
        self.y_scale = model.x_scale[meas]
        self._y_trim, self._y_scale = self.y_trim.tolist(), self.y_scale.tolist()
        # scaled angle change per (rad/s of Euler-angle rate beyond p, q) over one period: see RateEstimator._advance
        self._kin_gain = (dt / float(model.x_scale[self.angle_idx[0]]), dt / float(model.x_scale[self.angle_idx[1]]))
        self._meas_idx = meas
        # noise covariances (scaled units)
        q = np.zeros(self.nz)
        q[self.rate_idx] = (config.accel_process_std_radps2 * dt) ** 2
        q[self.angle_idx] = (config.accel_process_std_radps2 * dt * dt / 2.0 / dt) ** 2  # angles are scaled by dt
        q[rot] = config.rotor_process_std**2
        q[n:] = (config.disturbance_process_std_radps2) ** 2  # roll, pitch, yaw
        q[n + 2] *= config.yaw_disturbance_scale**2
        self.Qn = np.diag(q)
        r = np.empty(len(meas))
        r[: len(self.angle_idx)] = (config.attitude_noise_std_rad / dt) ** 2
        r[len(self.angle_idx) :] = config.gyro_noise_std_radps**2
        self.Rn = np.diag(r)
        self.L, self.S_inv, self.P_prior = self._kalman(self.Rn)
        # The fast gain: the rate model trusted as if its unmodelled acceleration were ``adaptive_accel_std_radps2``
        # and the rotor lag ``adaptive_rotor_scale`` times less (see update).
        Qn_slow = self.Qn
        self.Qn = Qn_slow.copy()
        self.Qn[self.rate_idx, self.rate_idx] = (config.adaptive_accel_std_radps2 * dt) ** 2
        self.Qn[rot, rot] *= config.adaptive_rotor_scale**2
        self.L_fast, _, _ = self._kalman(self.Rn)
        self.Qn = Qn_slow
        self.adapt_lam = np.exp(-dt / ADAPT_WINDOW_S)
        self.base_lam = np.exp(-dt / ADAPT_BASELINE_S)
        self.p = len(meas)
        self.eig_error = np.linalg.eigvals((np.eye(self.nz) - self.L @ self.C) @ self.Phi)
        if np.max(np.abs(self.eig_error)) >= 1.0:
            raise ControllerError("estimator: the Kalman filter's error dynamics are not stable")
        self._split: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._part: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._pred: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        # every fraction now, at start-up: built lazily, each new fraction cost a matrix exponential (scipy's
        # expm, ~0.1-1 ms) inside a control tick when the delay estimate first reached it (py-spy: 2 % of a
        # 500 Hz run's loop samples)
        for j in range(FRACTION_STEPS):
            self.split(j)  # parts j and 16 - j with it

    def _kalman(self, Rn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(steady-state gain L, inverse innovation covariance, a-priori covariance) for noise ``Qn``, ``Rn``."""
        try:
            P = sla.solve_discrete_are(self.Phi.T, self.C.T, self.Qn, Rn)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ControllerError(f"estimator: the Kalman filter's Riccati equation has no solution: {exc}") from exc
        S = self.C @ P @ self.C.T + Rn
        return P @ self.C.T @ np.linalg.inv(S), np.linalg.inv(S), P

    def quantise(self, delay_ticks: float) -> tuple[int, int]:
        """(whole periods, sixteenths) of a delay in periods."""
        q = round(max(delay_ticks, 0.0) * FRACTION_STEPS)
        return q // FRACTION_STEPS, q % FRACTION_STEPS

    def part(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """ZOH over j/16 of a period."""
        if j not in self._part:
            self._part[j] = _zoh(self.Az, self.Bz, self.model.dt_s * j / FRACTION_STEPS)
        return self._part[j]

    def split(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """(B_old, B_new) of one period whose first j/16 is driven by the older command."""
        if j not in self._split:
            _, Gf = self.part(j)
            Pr, Gr = self.part(FRACTION_STEPS - j)
            self._split[j] = (Pr @ Gf, Gr)
        return self._split[j]

    def prediction(self, whole: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """(F, G) with z(now + delay) = F z + G @ [u sent 1, 2, ..., whole + 1 ticks ago] (stacked)."""
        key = (whole, j)
        if key not in self._pred:
            m = self.m
            Bo, Bn = self.split(j)
            F = np.eye(self.nz)
            G = np.zeros((self.nz, (whole + 1) * m))
            for i in range(whole):  # step i uses the commands sent whole+1-i (first j/16) and whole-i ticks ago
                F, G = self.Phi @ F, self.Phi @ G
                a, b = whole + 1 - i, whole - i
                G[:, (a - 1) * m : a * m] += Bo
                G[:, (b - 1) * m : b * m] += Bn
            Pf, Gf = self.part(j)  # the last fraction: the command sent one tick ago acts
            F, G = Pf @ F, Pf @ G
            G[:, 0:m] += Gf
            self._pred[key] = (F, G)
        return self._pred[key]

    def kinematics(self, y_s: np.ndarray) -> tuple[float, float]:
        """The scaled roll and pitch change over one period that the hover linearisation (phi' = p, theta' = q)
        leaves out, at the measured attitude and rates ``y_s``: phi' = p + sin(phi) tan(theta) q + cos(phi)
        tan(theta) r and theta' = cos(phi) q - sin(phi) r. Tilted and turning, the angles move with q and r too;
        unmodelled, the filter takes that motion, which the gyros do not see, for roll and pitch rate and a
        disturbance (docs/control.md). tan(theta) is taken at |theta| <= KINEMATICS_MAX_PITCH_RAD: near 90 deg
        (a flip, a bad sample) it would drive the filter with tens of rad/s of made-up roll rate."""
        t, sc = self._y_trim, self._y_scale
        y = y_s.tolist()  # (one call instead of four numpy scalar reads: the same float values)
        phi, theta = t[0] + y[0] * sc[0], t[1] + y[1] * sc[1]
        q, r = t[3] + y[3] * sc[3], t[4] + y[4] * sc[4]
        theta = min(max(theta, -KINEMATICS_MAX_PITCH_RAD), KINEMATICS_MAX_PITCH_RAD)
        sp, cp, tt = math.sin(phi), math.cos(phi), math.tan(theta)
        d_phi = self._kin_gain[0] * (sp * tt * q + cp * tt * r)
        d_theta = self._kin_gain[1] * ((cp - 1.0) * q - sp * r)
        if not (math.isfinite(d_phi) and math.isfinite(d_theta)):
            return 0.0, 0.0
        return d_phi, d_theta

    def measurement(self, state: VehicleState) -> np.ndarray:
        # element by element on Python floats (the same IEEE operations as the array expression, one numpy call
        # instead of four on a 5-vector)
        raw = (state.roll_rad, state.pitch_rad, state.p_radps, state.q_radps, state.r_radps)
        return np.array([(v - t) / s for v, t, s in zip(raw, self._y_trim, self._y_scale, strict=True)])


class RateEstimator:
    """One Kalman filter on the delayed timeline. ``update`` once per tick (or :meth:`step`: the update and the
    controllers' view of the prediction in one), ``controller_state`` for the controller, ``record`` with the scaled
    command that went out.

    One buffer holds ``[y | kinematics (2) | z | command sent 1 tick ago | 2 ticks ago | ...]``, so a tick's
    whole filter step -- the prediction over one period with the two commands it is driven by, the Euler
    kinematics input, the innovation, the slow-gain correction, the whitened innovation and the controllers'
    view of the prediction over the round trip -- is ONE product of a matrix stacked at start-up (per whole
    periods and sixteenths of the round trip) with a prefix of that buffer (on vectors this small numpy's
    per-call cost, not the arithmetic, is the price, and after the loop's sleep each numpy call costs ~5-15 us
    of cold caches). Only the adaptive gain's blend (nonlinear in the innovation) is applied after it, and only
    when it is not 0. The same equations as the products' block in ``__init__`` writes out, summed in another
    order (~1e-14 relative at most; tests/test_control_estimator.py checks them written out)."""

    def __init__(self, em: EstimatorModel, max_delay_ticks: int):
        self.em = em
        self.max_delay_ticks = int(max_delay_ticks)
        nz, m, n, p = em.nz, em.m, em.n, em.p
        self._lead = lead = p + 2
        self._buf = np.zeros(lead + nz + (self.max_delay_ticks + 3) * m)
        self._zh = self._buf[lead:]  # [z | history]
        self.z = self._zh[:nz]  # a view: written in place, never rebound
        self._hist = self._zh[nz:].reshape(self.max_delay_ticks + 3, m)  # row j-1: scaled command sent j ticks ago
        # the slices a tick writes and reads, made once (a slice is a numpy call, ~2-5 us after the loop's sleep;
        # these are views of the same memory, which is only ever written in place)
        self._y_slot, self._kin_slot = self._buf[:p], self._buf[p : p + 2]
        self._prefix = [self._buf[: lead + nz + (whole + 2) * m] for whole in range(self.max_delay_ticks + 1)]
        self._hist_new, self._hist_older, self._hist_newer = self._hist[0], self._hist[1:], self._hist[:-1]
        # the controllers' view of an augmented state: rows [x_s (n) | M d (m)] of [[I, T], [0, M]] z
        view = np.zeros((n + m, nz))
        view[:n, :n] = np.eye(n)
        view[:n, n:] = em.T
        view[n:, n:] = em.M
        self._view = view
        # the prediction over the round trip and that view as one product per (whole, j): built with the
        # predictions at start-up (no matrix work inside a control tick on first use)
        self._controller: dict[tuple[int, int], np.ndarray] = {}
        for whole in range(self.max_delay_ticks + 1):
            for j in range(FRACTION_STEPS):
                F, G = em.prediction(whole, j)
                self._controller[(whole, j)] = view @ np.concatenate((F, G), axis=1)
        # The tick's products, per (whole, j), over b = buffer[: lead + nz + (whole + 2) m]:
        #   predicted  P b = Phi z + B_new u(whole + 1 ago) + B_old u(whole + 2 ago) + E k   (k: kinematics)
        #   innovation e = y - C P b
        #   corrected  z_slow = P b + L e                     (the slow gain)
        #   whitened   e W' (|.|^2 = e' S^-1 e)
        #   view       V = Ctrl_z z_new + Ctrl_h [u 1 .. whole + 1 ago]
        # rows [z_slow | e | eW | V] for a fresh sample, [P b | V] for a prediction only; with the fast gain's
        # share f, z_new = z_slow + f (L_fast - L) e and V += f Ctrl_z (L_fast - L) e.
        W = np.linalg.cholesky(em.S_inv)
        dL = em.L_fast - em.L
        self._dL = dL
        self._fresh: list[np.ndarray] = []
        self._only: list[np.ndarray] = []
        self._fast_view: list[np.ndarray] = []
        for whole in range(self.max_delay_ticks + 1):
            width = lead + nz + (whole + 2) * m
            for j in range(FRACTION_STEPS):
                Bo, Bn = em.split(j)
                P = np.zeros((nz, width))
                P[em.angle_idx[0], p] = 1.0  # the kinematics input on the angle states
                P[em.angle_idx[1], p + 1] = 1.0
                P[:, lead : lead + nz] = em.Phi
                c_new = lead + nz + whole * m  # u sent whole + 1 ticks ago, then whole + 2
                P[:, c_new : c_new + m] = Bn
                P[:, c_new + m : c_new + 2 * m] = Bo
                Y = np.zeros((p, width))
                Y[:, :p] = np.eye(p)
                E = Y - em.C @ P
                ctrl = self._controller[(whole, j)]
                Cz, Ch = ctrl[:, :nz], np.zeros((n + m, width))
                Ch[:, lead + nz : lead + nz + (whole + 1) * m] = ctrl[:, nz:]
                slow = P + em.L @ E
                self._fresh.append(np.concatenate((slow, E, W.T @ E, Cz @ slow + Ch)))
                self._only.append(np.concatenate((P, Cz @ P + Ch)))
                self._fast_view.append(Cz @ dL)
        self.innovation = np.zeros(em.C.shape[0])
        self.started = False
        self.energy = float(em.p)  # short EWMA of the normalised innovation energy
        self.baseline = float(em.p)  # its long EWMA: what the noise alone gives
        self._samples = 0
        self.fast = 0.0  # blend of the fast gain in use, 0..1

    def reset(self) -> None:
        self._buf[:] = 0.0
        self.innovation = np.zeros(self.em.C.shape[0])
        self.started = False
        self.energy = self.baseline = float(self.em.p)
        self._samples = 0
        self.fast = 0.0

    @property
    def history(self) -> np.ndarray:
        return self._hist

    def record(self, u_s: np.ndarray) -> None:
        """The scaled command that was sent this tick (the trim input is 0)."""
        self._hist_older[...] = self._hist_newer  # (overlapping: numpy copies through a buffer, as before)
        self._hist_new[...] = u_s

    def update(self, y_s: np.ndarray, delay_ticks: float, fresh: bool = True) -> None:
        """Advance the filter one period on the timeline ``delay_ticks`` behind now; correct with ``y_s``
        (scaled measurement) if it is a new sample. The first call initialises from the measurement."""
        self._advance(y_s, delay_ticks, fresh)

    def step(self, y_s: np.ndarray, delay_ticks: float, fresh: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``update(y_s, delay_ticks, fresh)`` then ``controller_state(delay_ticks)``, in one product."""
        v = self._advance(y_s, delay_ticks, fresh)
        if v is None:
            return self.controller_state(delay_ticks)
        n = self.em.n
        return v[:n], v[n:]

    def _advance(self, y_s: np.ndarray, delay_ticks: float, fresh: bool) -> np.ndarray | None:
        """The filter step; returns the controllers' view of the prediction (rows [x_s | M d]), None on the
        first call (which initialises from the measurement)."""
        em = self.em
        z = self.z
        if not self.started:
            z[:] = 0.0
            z[em._meas_idx] = y_s
            self.started = True
            return None
        whole, j = em.quantise(min(delay_ticks, self.max_delay_ticks))
        nz, p = em.nz, em.p
        # the angles' motion beyond p and q (tilted and turning): an input of the product
        self._kin_slot[...] = em.kinematics(y_s)
        prefix = self._prefix[whole]  # buffer[: lead + nz + (whole + 2) m]
        # (ndarray.dot, not @: the same BLAS gemv on these C-contiguous operands, without the matmul ufunc's
        # dispatch, ~1-2 us less per product warm and more cold; every per-tick product here and in mpc.py)
        if not fresh:
            out = self._only[whole * FRACTION_STEPS + j].dot(prefix)
            z[:] = out[:nz]
            return out[nz:]
        self._y_slot[...] = y_s
        out = self._fresh[whole * FRACTION_STEPS + j].dot(prefix)  # [z_slow | e | eW | view]
        e = out[nz : nz + p]
        self.innovation = e
        # Innovation-adaptive gain: while the innovations look like the noise the filter has been seeing
        # (their short average near its long one) the slow gain filters it; when they stop fitting (a plant
        # that is not the model, in a transient) the filter blends to the fast gain and follows the measured
        # rates instead of its model. Relative to the observed baseline, not to the configured noise: a
        # quieter sensor than configured would otherwise hide every model error below the threshold.
        ew = out[nz + p : nz + 2 * p]
        energy = float(ew.dot(ew))  # e' S^-1 e
        view = out[nz + 2 * p :]
        if not math.isfinite(energy):
            # a finite but absurd sample (1e306 rad/s: the supervisor fails safe only on non-finite ones) would
            # stay in every later EWMA and make the fast gain's share NaN, so the state NaN for good: take the slow
            # correction this tick and start the filter again from the next sample (as the delay bank restarts)
            z[:] = out[:nz]
            self.started = False
            self.energy = self.baseline = float(em.p)
            self._samples = 0
            self.fast = 0.0
            return view
        self._samples += 1
        w_short = max(1.0 / self._samples, 1.0 - em.adapt_lam)  # running means until the windows fill
        w_base = max(1.0 / self._samples, 1.0 - em.base_lam)
        self.energy += w_short * (energy - self.energy)
        self.baseline += w_base * (energy - self.baseline)
        ratio = self.energy / max(self.baseline, ADAPT_FLOOR * em.p)
        self.fast = min(max((ratio - ADAPT_START) / ADAPT_SPAN, 0.0), 1.0)
        if self.fast == 0.0:
            z[:] = out[:nz]
        else:  # gain (1 - f) L + f L_fast = L + f (L_fast - L)
            z[:] = out[:nz] + self.fast * self._dL.dot(e)
            view += self.fast * self._fast_view[whole * FRACTION_STEPS + j].dot(e)
        return view

    def controller_state(self, delay_ticks: float) -> tuple[np.ndarray, np.ndarray]:
        """(scaled state ``x_s + T d``, scaled input offset ``M d``) in the controllers' model, of the augmented
        state predicted ``delay_ticks`` after the estimate's instant with the commands in flight
        (``EstimatorModel.prediction``), as one product."""
        em = self.em
        whole, j = em.quantise(min(delay_ticks, self.max_delay_ticks))
        if whole == 0 and j == 0:
            v = self._view.dot(self.z)
        else:
            v = self._controller[(whole, j)].dot(self._zh[: em.nz + (whole + 1) * em.m])
        return v[: em.n], v[em.n :]

    def rotor_omega_radps(self) -> np.ndarray:
        """Estimated rotor speeds, rad/s."""
        m = self.em.model
        rot = list(m.rotor_idx)
        return m.x_trim[rot] + self.z[rot] * m.x_scale[rot]

    @property
    def disturbance_radps2(self) -> np.ndarray:
        """Estimated angular-acceleration offsets (roll, pitch, yaw), rad/s^2."""
        return self.z[self.em.n :].copy()
