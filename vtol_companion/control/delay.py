"""Online round-trip delay estimate: the measured telemetry age plus a command-to-actuation latency identified
from the vehicle's response to the commands sent. Pure numpy per tick.

The round trip ``D`` (control periods) that the estimator's prediction needs is the age of the measurement
when the tick uses it plus the time from sending a command to the motors acting on it. The first part is
measured per sample when the link gives it (ATTITUDE ``time_boot_ms`` mapped to the companion clock through
TIMESYNC: ``VehicleState.age_s``), smoothed over ``AGE_SMOOTHING_S``. The second cannot be measured from
the companion (no one-way clock), so it is identified: a bank of Kalman filters, one per candidate latency
of 0, 1, ..., ``delay_max_ticks`` periods beyond the measured age, all with the same gain and the commands
actually sent, each scores its normalised innovation energy (exponentially weighted over
``delay_smoothing_s``). The filter whose delay is right predicts the measurements best. The chosen candidate
changes only when another one's score is ``DELAY_HYSTERESIS`` lower (in hover with nothing but noise the
scores are nearly equal, and the estimate stays where it is), and a parabola through the chosen score and its
neighbours gives the fraction of a period. ``VehicleState.command_latency_s`` (e.g. half the TIMESYNC round
trip) is where the latency starts before the response says otherwise.
"""

from __future__ import annotations

import math

import numpy as np

from vtol_companion.control.estimator import FRACTION_STEPS, EstimatorModel

AGE_SMOOTHING_S = 0.1  # averaging time of the measured telemetry age (jitter out, a delay change followed fast)
SLEW_PERIODS_PER_S = 10.0  # the round trip in use moves towards the estimate at most this fast (no jumps mid-step)
LATENCY_MARGIN_TICKS = 3.0  # the identified latency stays below the TIMESYNC round trip plus this (when known)
DELAY_HYSTERESIS = 0.10  # another candidate must explain the response this much better (score ratio) to win
WARMUP_TICKS = 25  # scores are not compared before this many fresh samples


class DelayEstimator:
    """``update(y_s, history, age_ticks, prior_ticks, fresh) -> round trip (periods)``; see the module doc."""

    def __init__(self, em: EstimatorModel, max_delay_ticks: int, smoothing_s: float):
        self.em = em
        self.k = int(max_delay_ticks) + 1
        self.lam = math.exp(-em.model.dt_s / smoothing_s)
        self.age_lam = math.exp(-em.model.dt_s / AGE_SMOOTHING_S)
        self._slew = SLEW_PERIODS_PER_S * em.model.dt_s
        self._W = np.linalg.cholesky(em.S_inv)  # innovation whitening: |e W|^2 = e' S^-1 e
        # One period of every candidate, its correction, its whitened innovation and its score in TWO products
        # per tick (a bank of 13 filters is tiny: numpy's per-call cost, not the arithmetic, is its price, and
        # after the loop's sleep each numpy call costs ~5-15 us of cold caches). Row i of a buffer holds
        #   [Z_i (nz) | y (p) | u_new u_old (2m) | s_i]
        # a candidate's state, the measurement, the two commands its period is driven by (the older for the
        # first j/16: adjacent rows of the command history, so all candidates' command columns are one slice of
        # a sliding window over it) and its score. With C a selection of states and M_j = [Phi'; B_new'; B_old'],
        #   predicted   Z+ = [Z u] M_j
        #   innovation  E  = y - Z+ C'
        #   corrected   Z  = Z+ + E L' = [Z u] M_j (I - C'L') + (L y)'
        #   whitened    e  = E W = (y W)' - [Z u] M_j C' W
        # so the row times one matrix stacked at start-up gives [Z | e | lam s] at once, written into the OTHER
        # buffer (two buffers take turns: nothing is copied back); e * e in place; then [e * e | lam s] times
        # [1 - lam, ..., 1 - lam, 1] is the new score, written into that buffer's score column. These are the
        # filter equations summed in another order (~1e-16 apart; tests/test_control_estimator.py checks the
        # bank against them written out).
        nz, m, p = em.nz, em.m, em.p
        self._cu = nz + p  # first command column (in a product's output: lam * score)
        self._cs = nz + p + 2 * m  # the score column
        width = self._cs + 1
        self._bufs = (np.zeros((self.k, width)), np.zeros((self.k, width)))
        self._cur = 0  # which buffer holds the current states and scores
        self._score_weight = np.append(np.full(p, 1.0 - self.lam), 1.0)
        LW = np.concatenate((em.L.T, self._W), axis=1)  # y @ it = [(L y)' | (y W)']
        keep = np.eye(nz) - em.C.T @ em.L.T
        CW = em.C.T @ self._W
        self._step: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # j -> (predict only, predict and correct)
        for j in range(FRACTION_STEPS):
            Bo, Bn = em.split(j)
            M = np.concatenate((em.Phi.T, Bn.T, Bo.T))  # rows: Z, u_new, u_old
            MK = np.concatenate((M @ keep, -(M @ CW)), axis=1)
            correct = np.zeros((width, nz + p + 1))
            correct[:nz, : nz + p] = MK[:nz]
            correct[nz : nz + p, : nz + p] = LW
            correct[self._cu : self._cs, : nz + p] = MK[nz:]
            correct[self._cs, nz + p] = self.lam
            predict = np.zeros((width, width))  # Z+ and the score carried over (the other columns: zeros)
            predict[:nz, :nz] = M[:nz]
            predict[self._cu : self._cs, :nz] = M[nz:]
            predict[self._cs, self._cs] = 1.0
            self._step[j] = (predict, correct)
        self._windows_of: np.ndarray | None = None  # the history array the windows view reads
        self._windows = np.empty((0, 2 * m))
        # Every slice a tick takes, made once: per buffer its measurement columns (= the whitened innovation's in a
        # product's output), the product's output columns, [e * e | lam s], the score and state columns, and per
        # row count n the command columns of rows :n and n:; per (whole, n) the rows of the windows that fill them
        # (_window_rows, rebuilt with the windows). A slice is a numpy call, ~2-5 us each after the loop's sleep;
        # the views are the same memory (the buffers are only ever written in place).
        cu, cs = self._cu, self._cs
        self._views = [
            (b[:, nz:cu], b[:, : cu + 1], b[:, nz : cu + 1], b[:, cs], b[:, :nz]) for b in self._bufs
        ]
        self._cmd_cols = [[(b[:r, cu:cs], b[r:, cu:cs]) for r in range(self.k + 1)] for b in self._bufs]
        self._window_rows: dict[tuple[int, int], np.ndarray] = {}
        self.reset()

    def _command_windows(self, history: np.ndarray) -> np.ndarray:
        """Row r = [history[r], history[r + 1]] (commands sent r + 1 and r + 2 ticks ago), a view that follows
        the history array in place (built once per array; a copy for a non-contiguous one)."""
        if history is self._windows_of:
            return self._windows
        h = np.ascontiguousarray(history, dtype=float)
        rows, m = h.shape
        windows = np.lib.stride_tricks.as_strided(h, shape=(rows - 1, 2 * m), strides=(h.strides[0], h.strides[1]))
        windows.flags.writeable = False
        if h is history:  # the view tracks the array: keep it
            self._windows_of, self._windows = history, windows
            self._window_rows = {}
        return windows

    @property
    def Z(self) -> np.ndarray:
        """The candidates' states (k, nz): a view into the current buffer."""
        return self._views[self._cur][4]

    @property
    def score(self) -> np.ndarray:
        """The candidates' scores (k,): a view into the current buffer."""
        return self._views[self._cur][3]

    def reset(self) -> None:
        for buf in self._bufs:
            buf[:] = 0.0
        self._cur = 0
        self._bufs[0][:, self._cs] = 1.0
        self.prior = 0.0  # the latency expected from the link (TIMESYNC), periods
        self.bias = 0.0  # what the response says the latency is beyond the prior, periods
        self._prior_seen = False
        self.latency: float | None = None  # the command latency estimate, periods
        self.in_use: float | None = None  # the round trip last returned
        self._slewing = False  # the warm-up is over: the round trip in use moves at a bounded rate from then on
        self.age_ticks = 0.0
        self._ages = 0
        self.fresh_samples = 0

    @property
    def latency_ticks(self) -> float:
        return 0.0 if self.latency is None else self.latency

    @property
    def estimate_ticks(self) -> float:
        """The current estimate (measured age + identified latency)."""
        return self.age_ticks + self.latency_ticks

    def _step_in_use(self) -> float:
        """The round trip in use: the estimate, approached at a bounded rate (``SLEW_PERIODS_PER_S``)."""
        # (estimate_ticks written out: two property calls less per tick)
        target = self.age_ticks + (0.0 if self.latency is None else self.latency)
        # start-up: no flight to disturb yet (once over, a bank restart's new warm-up keeps the bounded rate)
        if self.in_use is None or (not self._slewing and self.fresh_samples <= WARMUP_TICKS):
            self.in_use = target
        else:
            self._slewing = True
            self.in_use += min(max(target - self.in_use, -self._slew), self._slew)
        return self.in_use

    def update(
        self,
        y_s: np.ndarray,
        history: np.ndarray,
        age_ticks: float | None,
        prior_ticks: float | None,
        fresh: bool = True,
    ) -> float:
        """One tick; returns the round trip in periods. ``history`` row j-1 is the scaled command sent j ticks
        ago (the main filter's), ``age_ticks`` the measured age of this sample (None: not measured, 0 used)."""
        em = self.em
        if age_ticks is not None and fresh and math.isfinite(age_ticks):
            a = min(max(age_ticks, 0.0), float(self.k - 1))
            self._ages += 1
            w = max(1.0 / self._ages, 1.0 - self.age_lam)  # a running mean until the window is full, then EWMA
            self.age_ticks += w * (a - self.age_ticks)
        if prior_ticks is not None and math.isfinite(prior_ticks):
            self.prior = min(max(prior_ticks, 0.0), float(self.k - 1))
            self._prior_seen = True
        if self.latency is None:
            self.latency = self.prior
        nz = em.nz
        X = self._bufs[self._cur]
        if self.fresh_samples == 0:
            if fresh:
                X[:, :nz] = 0.0
                X[:, em._meas_idx] = y_s
                self.fresh_samples = 1
            return self._step_in_use()
        whole, j = em.quantise(self.age_ticks)
        # candidate i is driven by the commands sent whole + i + 1 and whole + i + 2 ticks ago, the oldest pair
        # the history holds beyond its end
        windows = self._command_windows(history)
        last = windows.shape[0] - 1
        n = min(self.k, last + 1 - whole)
        head, rest = self._cmd_cols[self._cur][n]  # X[:n, cu:cs], X[n:, cu:cs]
        rows = self._window_rows.get((whole, n)) if windows is self._windows else None
        if rows is None:
            rows = windows[whole : whole + n]
            if windows is self._windows:
                self._window_rows[(whole, n)] = rows
        head[...] = rows
        if n < self.k:
            rest[...] = windows[last]
        predict, correct = self._step[j]
        meas = self._views[self._cur][0]  # X[:, nz:cu]
        self._cur ^= 1
        nxt = self._bufs[self._cur]
        if fresh:
            meas[...] = y_s
            e, out, tail, score, _ = self._views[self._cur]
            np.matmul(X, correct, out=out)  # [Z corrected | e whitened | lam * score]
            np.multiply(e, e, out=e)
            np.matmul(tail, self._score_weight, out=score)  # (1 - lam) |e|^2 + lam * score
            self.fresh_samples += 1
            if self.fresh_samples > WARMUP_TICKS:
                self._decide()
        else:
            np.matmul(X, predict, out=nxt)  # [Z predicted | 0 | 0 | score]
        return self._step_in_use()

    def _restart_bank(self) -> None:
        """A score that is not finite (a non-finite sample or command reached the bank: the supervisor fails
        safe on those before the estimate, so only a direct caller can) would stay so in every later EWMA and
        pin the latency to whatever index it sits at. Start the candidates again from the next fresh sample;
        the latency, its bias and the measured age are kept."""
        for buf in self._bufs:
            buf[:] = 0.0
        self._cur = 0
        self._bufs[0][:, self._cs] = 1.0
        self.fresh_samples = 0

    def _decide(self) -> None:
        """The latency: the link's prior plus the bias learnt from the response (0 until it says anything),
        unless another candidate explains the response clearly (``DELAY_HYSTERESIS``) better; then the bias
        is re-learnt, so a later change of the prior (the link's delay moved) carries the estimate along."""
        # on Python floats (one tolist instead of a numpy call per scalar; the same IEEE operations, and a
        # latency that stays a float: a numpy scalar here made every later round() of the delay a numpy call)
        s = self.score.tolist()
        if self._prior_seen:
            # the uplink is part of the TIMESYNC round trip: a latency beyond it (plus the vehicle's own few
            # periods) is not physical; a loop already oscillating (a stalled machine) otherwise talked the
            # bank into 30-60 ms on a direct link, which made it worse (measured live at load 10)
            cap = min(int(2.0 * self.prior + LATENCY_MARGIN_TICKS), self.k - 1)
            s = s[: cap + 1]
        total = sum(s)  # scores are >= 0: not finite exactly when one is NaN or infinite
        if not math.isfinite(total):
            self._restart_bank()
            return
        best = s.index(min(s))
        default = min(max(self.prior + self.bias, 0.0), float(len(s) - 1))
        near = min(round(default), len(s) - 1)
        if best == near or s[best] >= (1.0 - DELAY_HYSTERESIS) * s[near]:
            self.latency = default
            return
        frac = 0.0
        if 0 < best < len(s) - 1:
            lo, mid, hi = s[best - 1], s[best], s[best + 1]
            curv = lo - 2.0 * mid + hi
            frac = min(max(0.5 * (lo - hi) / curv, -0.5), 0.5) if curv > 0 else 0.0
        self.latency = max(best + frac, 0.0)
        self.bias = self.latency - self.prior
