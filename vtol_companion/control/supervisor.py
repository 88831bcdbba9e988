"""The supervisor: MPC first, LQR in the same tick when the MPC cannot be trusted, a guard on the way out.

Each tick the MPC is solved; the (cheap) LQR is evaluated in every tick it flies, and in every tick when it
has integral action (so its integrator stays current). The MPC's answer is rejected when the QP status is
not ``solved`` (including the solver's time limit, which is tied to the loop deadline), the output is not
finite, or anything raises. A rejection switches to the LQR *in that tick*; the supervisor returns to the MPC after
``recovery_solves`` consecutive good solves (the MPC keeps being solved meanwhile, warm-started).

The final guard clamps every rotor to ``[0, omega_max^2]`` and never lets a non-finite number out: a
non-finite state or reference, or a non-finite LQR output, gives the failsafe hover command.

Pure code: no clock, socket or logging. Why each tick's command is what it is travels in
``Command.mode``/``Command.reason``; the counters say how often each reason occurred.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from typing import Any

import numpy as np

from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.delay import DelayEstimator
from vtol_companion.control.estimator import EstimatorModel, RateEstimator
from vtol_companion.control.estimator_kernel import (
    CHECKED,
    EstimatorKernel,
    SharedDelayEstimator,
    SharedRateEstimator,
    difference_from_numpy,
)
from vtol_companion.control.lqr import LqrController
from vtol_companion.control.mpc import MpcController
from vtol_companion.control.types import Command, Reference, SolveResult, VehicleState, all_finite, float_list
from vtol_companion.errors import ControllerError


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _clamp(v: float, lim: float) -> float:
    return max(-lim, min(lim, v))


class Supervisor:
    """``update(state, reference) -> Command``. ``mpc=None`` gives a plain LQR controller (same guard)."""

    def __init__(
        self,
        mpc: MpcController | None,
        lqr: LqrController,
        config: ControllerConfig,
        estimator_library: Any = None,
    ):
        """``estimator_library``: the compiled estimator (``control/estimator_kernel.py``'s C source, loaded by the
        factory), used after a start-up check against the numpy path; None computes the estimate with numpy."""
        self.mpc = mpc
        self.lqr = lqr
        self.config = config
        self.model = lqr.model
        self.u_max_radps2 = self.model.omega_max_radps**2
        # the rotor-speed states of the model and which rotor each is, for the delay prediction (fixed per model)
        self._rotor_states = list(self.model.rotor_idx)
        self._rotor_of_state = [self.model._state_fields[i][1] for i in self._rotor_states]
        self._rotor_trim = self.model.x_trim[self._rotor_states]
        self._rotor_scale = self.model.x_scale[self._rotor_states]
        self.hover_u_radps2 = np.clip(self.model.u_trim, 0.0, self.u_max_radps2)
        self._omega_trim = np.sqrt(self.hover_u_radps2)
        self._omega_trim_list = self._omega_trim.tolist()
        self._u_scale = np.broadcast_to(np.asarray(self.model.u_scale, dtype=float), (self.model.m,)).tolist()
        names = self.model.state_names  # the estimate record's rate and rotor states (fixed per model)
        self._record_idx = ([names.index(s) for s in ("phi_dot", "theta_dot", "psi_dot")], list(self.model.rotor_idx))
        # (index, trim, scale) of those states as Python floats: the record's x = trim + z * scale on floats, the
        # same two IEEE operations per value as the array expression, without its three numpy calls per tick
        n = self.model.n
        trim = np.broadcast_to(np.asarray(self.model.x_trim, dtype=float), (n,)).tolist()
        scale = np.broadcast_to(np.asarray(self.model.x_scale, dtype=float), (n,)).tolist()
        self._record_rates = [(i, trim[i], scale[i]) for i in self._record_idx[0]]
        self._record_rotors = [(i, trim[i], scale[i]) for i in self._record_idx[1]]
        self._n = n
        # the Kalman filter with the input disturbance and the online delay estimate (control/estimator.py, delay.py)
        self._estimator: RateEstimator | None = None
        self.delay: DelayEstimator | None = None
        # the command the filter's input history has not taken yet (see settle)
        self._unsettled_u: np.ndarray | None = None
        # the compiled estimate (None: numpy's), and which one runs ("c", "numpy"; "off" without the estimator)
        self._kernel: EstimatorKernel | None = None
        self.estimator_kernel = "numpy" if config.estimator else "off"
        self.estimator_kernel_note = ""  # why not "c" when the config let it be (the factory says it once)
        if config.estimator:
            self._em = EstimatorModel(self.model, config)
            self._build_estimator(estimator_library)
        self.delay_ticks = 0.0 if config.delay_ticks == "auto" else float(config.delay_ticks)  # in use this tick
        self.counters: Counter[str] = Counter()
        self.last_exception: str = ""
        self.reset()
        self._check_fallback()
        if self._kernel is not None:
            self._check_kernel()
        self._bind_mpc()

    @property
    def mpc_kernel(self) -> str:
        """Which computes the MPC's tick: "c" (control/mpc_kernel.py), "numpy", or "off" (no MPC)."""
        return "off" if self.mpc is None else getattr(self.mpc, "kernel", "numpy")

    def _bind_mpc(self) -> None:
        """The compiled MPC tick (when the MPC has it, also behind control.faults.FaultyMpc, which forwards it)
        reads the compiled estimate's outputs in place and takes the references themselves
        (:meth:`MpcController.solve_reference`). A fault campaign or a replay flies the path the flight flew: a
        faulted result is a new object, so its guard is the Python one (``guarded`` names the result it is of)."""
        mpc = self.mpc
        self._mpc_fast = mpc is not None and getattr(mpc, "_kernel", None) is not None
        if self._mpc_fast:
            k = self._kernel
            mpc.bind_inputs(None if k is None else k.x_s, None if k is None else k.offset)  # type: ignore[union-attr]

    def _check_fallback(self) -> None:
        """Evaluate the LQR once at hover: while the MPC flies the LQR is not evaluated, so a broken fallback
        must be found here, before flight, not at the MPC's first failure. (``control`` has no side effects.)"""
        x0 = np.zeros(self.model.n)
        r0 = self.model.reference_vector(0.0, 0.0, 0.0, 1.0)
        try:
            u_s = np.asarray(self.lqr.control(x0, r0), dtype=float)
        except Exception as exc:
            raise ControllerError(f"LQR fallback self-test at hover raised {type(exc).__name__}: {exc}") from exc
        if u_s.shape != (self.model.m,) or not np.isfinite(u_s).all():
            raise ControllerError(f"LQR fallback self-test at hover gave {u_s!r}, not {self.model.m} finite inputs")

    def _build_estimator(self, library: Any) -> None:
        """The filter and the delay bank: the numpy classes, or with ``library`` their shared-state variants
        and the compiled kernel over them (control/estimator_kernel.py)."""
        c, em = self.config, self._em
        shared = library is not None
        self._estimator = (SharedRateEstimator if shared else RateEstimator)(em, c.delay_max_ticks)
        if c.delay_ticks == "auto":
            bank = SharedDelayEstimator if shared else DelayEstimator
            self.delay = bank(em, c.delay_max_ticks, c.delay_smoothing_s)
        if shared:
            try:
                self._kernel = EstimatorKernel(library, self._estimator, self.delay,  # type: ignore[arg-type]
                                               self.u_max_radps2, self._omega_trim_list, self._u_scale)
            except (AttributeError, ValueError, OSError) as exc:  # a library without the symbols, a shape it lacks
                self._refuse_kernel(f"cannot be bound here ({exc})")
                return
            self.estimator_kernel = "c"
        else:
            self._kernel = None
            self.estimator_kernel = "numpy"

    def _check_kernel(self) -> None:
        """The compiled estimate against the numpy one, once per library and dimensions in a process
        (``estimator_kernel.difference_from_numpy``: a sequence from the estimator's own model that must take
        every branch of the tick on the numpy path, compared state for state); a difference, or a sequence that
        did not cover every branch, refuses the kernel: an error with ``estimator_kernel = "c"``, the numpy
        estimate (and a note saying why) with "auto"."""
        kernel = self._kernel
        assert kernel is not None
        if kernel.signature not in CHECKED:
            CHECKED[kernel.signature] = difference_from_numpy(self, kernel)
        why = CHECKED[kernel.signature]
        if why is not None:
            self._refuse_kernel(why)
            self.reset()

    def _refuse_kernel(self, why: str) -> None:
        """The compiled estimate cannot be used (``why``): an error with ``estimator_kernel = "c"``, else the numpy
        estimate and a note saying why."""
        if self.config.estimator_kernel == "c":
            raise ControllerError(f"controller.estimator_kernel = \"c\": the compiled estimator {why}")
        self._build_estimator(None)
        self.estimator_kernel_note = f"estimator kernel: numpy (the compiled estimator {why})"

    @property
    def estimator(self) -> RateEstimator | None:
        """The Kalman filter (None without it), settled: its input history holds every command returned."""
        self.settle()
        return self._estimator

    def settle(self) -> None:
        """Record the last command returned in the filter's input history (the scaled effective input). The
        next :meth:`update` needs it, the command that goes out does not: the runtime's loop calls this right
        after the send, off the rx -> tx path (~30-50 us of a cold tick on a slow machine); every method that
        reads the history does it first when the caller did not, so any driver gets the same numbers."""
        u = self._unsettled_u
        if u is not None:
            if self._kernel is not None:
                self._kernel.record(float_list(u))  # the same floats as below, in C
            else:
                self._estimator.record(self._effective_input_s(u))  # type: ignore[union-attr]
            self._unsettled_u = None  # (only once recorded: a settle that raises raises again in the next update)

    @property
    def primary(self) -> str:
        return "mpc" if self.mpc is not None else "lqr"

    @property
    def mode(self) -> str:
        return self._mode

    def reset(self, clear_counters: bool = False) -> None:
        """Back to the primary controller with a clean LQR integrator and MPC warm start.

        Counters are kept unless ``clear_counters`` (a new run reusing the same controllers).
        """
        self._mode = self.primary
        self._good_streak = 0
        self._unsettled_u = None  # (recorded, then cleared by the reset below: the same history either way)
        if self._estimator is not None:
            self._estimator.reset()
        if self.delay is not None:
            self.delay.reset()
        d = 0 if self.config.delay_ticks == "auto" else round(self.config.delay_ticks)
        self._fixed_delay = d
        self._u_hist: deque[np.ndarray] = deque(maxlen=d)  # scaled commands sent, oldest first
        self._rotor_hist: deque[np.ndarray] = deque(maxlen=d + 1)  # rotor estimates seen, oldest first
        self.lqr.reset()
        if self.mpc is not None:
            self.mpc.reset()
        if clear_counters:
            self.counters.clear()
            self.last_exception = ""

    # --- the tick ---

    def rate_references(self, state: VehicleState, ref: Reference) -> tuple[float, float, float]:
        """Rate references: the given rates plus an outer P loop on any attitude target, clamped."""
        c = self.config
        p, q, r = ref.roll_rate_radps, ref.pitch_rate_radps, ref.yaw_rate_radps
        if ref.roll_rad is not None:
            p = _clamp(p + c.attitude_kp_per_s * (ref.roll_rad - state.roll_rad), c.max_rate_ref_radps)
        if ref.pitch_rad is not None:
            q = _clamp(q + c.attitude_kp_per_s * (ref.pitch_rad - state.pitch_rad), c.max_rate_ref_radps)
        if ref.yaw_rad is not None:
            r = _clamp(r + c.yaw_kp_per_s * _wrap_pi(ref.yaw_rad - state.yaw_rad), c.max_rate_ref_radps)
        return p, q, r

    def predict(self, state: VehicleState) -> np.ndarray:
        """Scaled state at the instant the command will act, ``delay_ticks`` after the measurement.

        The attitude and rates are ``delay_ticks`` old when the command reaches the motors; the rotor
        estimator (updated with each command as it is sent) is already "current". So the model is started
        from the measurement with the rotor estimate of ``delay_ticks`` ago and advanced with the commands
        sent since (exact ZOH, the same model the controllers use). Without enough history: no prediction.
        """
        x_s = self.model.state_vector(state)
        d = self._fixed_delay
        if d == 0 or len(self._u_hist) < d or len(self._rotor_hist) < d + 1:
            return x_s
        rot = self._rotor_states
        if rot:
            past = self._rotor_hist[0]
            x_s[rot] = (past[self._rotor_of_state] - self._rotor_trim) / self._rotor_scale
        for u_s in self._u_hist:
            x_s = self.model.A @ x_s + self.model.B @ u_s
        return x_s

    def update(self, state: VehicleState, ref: Reference) -> Command:
        self.settle()
        self.counters["ticks"] += 1
        cmd = self._update(state, ref)
        if self._estimator is not None:
            self._unsettled_u = cmd.u_radps2  # into the filter's input history at settle()
        elif self._fixed_delay:
            self._u_hist.append(self.model.u_scaled(cmd.u_radps2))
        return cmd

    def _effective_input_s(self, u_radps2: np.ndarray) -> np.ndarray:
        """The scaled linear-model input whose rotor setpoint equals the real one, ``sqrt(u)``.

        The model's rotor lag is driven by ``u = Omega_sp^2`` linearised at hover,
        ``Omega_sp ~ Omega_0 + (u - u_0) / (2 Omega_0)``, which is far off for a saturated command (u = 0 gives
        Omega_0 / 2, not 0). The lag itself is linear in the speeds, so feeding the filter the input that gives
        the true setpoint keeps its rotor states exact (as the open-loop rotor estimator's are); measured, the
        linearised input made the filter's rotor speeds wrong through every saturated step (20 % overshoot)."""
        # element by element on Python floats: the same IEEE operations as the array expression (clamp, sqrt,
        # then (2 w0 (w_sp - w0)) / scale), one numpy call instead of six on a 4-vector
        hi, u = self.u_max_radps2, float_list(u_radps2)
        return np.array(
            [
                (2.0 * w0 * (math.sqrt(min(max(v, 0.0), hi)) - w0)) / s
                for v, w0, s in zip(u, self._omega_trim_list, self._u_scale, strict=True)
            ]
        )

    def _estimate(self, state: VehicleState) -> tuple[np.ndarray, np.ndarray]:
        """(scaled state at the instant this tick's command acts, scaled input offset M d) from the filter."""
        k = self._kernel
        if k is not None:  # the lines below in one call (control/estimator_kernel.py)
            self.delay_ticks = k.tick(state, self.delay_ticks)
            return k.x_s, k.offset
        est = self._estimator
        assert est is not None
        y = est.em.measurement(state)
        dt = self.model.dt_s
        if self.delay is not None:
            age = None if state.age_s is None else state.age_s / dt
            prior = None if state.command_latency_s is None else state.command_latency_s / dt
            self.delay_ticks = self.delay.update(y, est.history, age, prior, state.fresh)
        return est.step(y, self.delay_ticks, state.fresh)

    def skip_ticks(self, count: int) -> None:
        """The loop skipped ``count`` periods (a stalled machine) holding the last command: advance the estimate
        over them as the vehicle moved (without this its timeline falls behind the clock and the prediction
        is of a vehicle that no longer exists; measured: a sustained oscillation on a machine at load 10)."""
        est = self.estimator  # (settled: the history's newest row is the command held)
        if est is None or count <= 0 or not est.started:
            return
        held = est.history[0].copy()
        y = np.zeros(est.em.C.shape[0])
        k = self._kernel
        for _ in range(min(count, est.max_delay_ticks + 50)):
            if k is not None:  # the same predict-only steps, in one call
                self.delay_ticks = k.predict(self.delay_ticks)
            else:
                if self.delay is not None:
                    self.delay_ticks = self.delay.update(y, est.history, None, None, fresh=False)
                est.update(y, self.delay_ticks, fresh=False)
            est.record(held)

    def restart_estimate(self) -> None:
        """Start the state estimate again from the next measurement (commands were flown that it did not see,
        e.g. the runtime's stale-telemetry failsafe); the delay estimate and everything else are kept."""
        if self._estimator is not None:
            self._unsettled_u = None  # (recorded, then cleared by the reset: the same history either way)
            self._estimator.reset()

    def estimate_snapshot(self) -> tuple | None:
        """A cheap copy of what the estimator believes now (None without it); :meth:`estimate_record` turns it
        into the log's fields later (off the rx->tx path). It reads the state, not the input history: no settle."""
        est = self._estimator
        if est is None:
            return None
        d = self.delay
        age, lat = (-1.0, -1.0) if d is None else (d.age_ticks, d.latency_ticks)
        return (self.delay_ticks, age, lat, est.z.copy())

    def estimate_record(self, snapshot: tuple | None = None) -> dict:
        """The estimator's fields for ``/ctrl/state``: the round trip in use (periods and seconds), its measured
        and identified parts (-1: not estimated), filtered rates, rotor speeds, the disturbance. Empty without it."""
        snap = snapshot if snapshot is not None else self.estimate_snapshot()
        if snap is None:
            return {}
        delay, age, lat, z = snap
        zl = z.tolist()
        return {
            "delay_ticks": float(delay),
            "delay_s": float(delay * self.model.dt_s),
            "telemetry_age_ticks": float(age),
            "command_latency_ticks": float(lat),
            "rates_est_radps": [t + zl[i] * s for i, t, s in self._record_rates],
            "rotor_omega_est_radps": [t + zl[i] * s for i, t, s in self._record_rotors],
            "disturbance_radps2": zl[self._n :],
        }

    def _update(self, state: VehicleState, ref: Reference) -> Command:
        if not state.is_finite():
            return self._failsafe("failsafe:nonfinite_state")
        if self._fixed_delay and self._estimator is None:
            self._rotor_hist.append(np.array(state.rotor_omega_radps, dtype=float))
        # (explicit tests: a generator expression per check cost more than the checks on this path)
        for v in (ref.roll_rad, ref.pitch_rad, ref.yaw_rad):
            if v is not None and not math.isfinite(v):
                return self._failsafe("failsafe:nonfinite_reference")
        p, q, r = self.rate_references(state, ref)
        if not (math.isfinite(p) and math.isfinite(q) and math.isfinite(r) and math.isfinite(ref.thrust_frac)):
            return self._failsafe("failsafe:nonfinite_reference")
        offset = None
        if self._estimator is not None:
            x_s, offset = self._estimate(state)
        else:
            x_s = self.predict(state)
        # An LQR with integral action is evaluated every tick (its integrator must stay current); a plain one is
        # stateless, so it is evaluated only in the ticks it flies -- still in the same tick as the MPC's
        # failure. (That saves ~25 us of a 500 Hz tick's rx->tx path while the MPC flies.)
        lqr_every = self.lqr.design.n_integral or self.mpc is None
        fast = self._mpc_fast  # the compiled MPC tick takes the references themselves (the same r_dev floats)
        r_dev = None if fast and not lqr_every else self.model.reference_vector(p, q, r, ref.thrust_frac)
        lqr_res = self._lqr(x_s, r_dev, offset) if lqr_every else None

        extra: dict = {}
        if self.mpc is None:
            assert lqr_res is not None
            chosen, reason = lqr_res, "ok"
        else:
            try:
                if r_dev is None:
                    mpc_res = self.mpc.solve_reference(x_s, p, q, r, ref.thrust_frac, input_offset_s=offset)
                else:
                    mpc_res = self.mpc.solve(x_s, r_dev, input_offset_s=offset)
            except Exception as exc:  # anything at all: fall back in this tick
                self.last_exception = f"mpc: {exc!r}"
                mpc_res = SolveResult(u_radps2=np.full(self.model.m, np.nan), ok=False, status="exception")
            fault = getattr(self.mpc, "last_fault", None)  # an injected fault (control.faults.FaultyMpc)
            good = mpc_res.ok and all_finite(mpc_res.u_radps2)
            if fault is not None:
                extra["fault"] = fault
            if good:
                self._good_streak += 1
            else:
                self._good_streak = 0
                self.counters[f"mpc:{mpc_res.status}"] += 1
            if self._mode == "mpc":
                if good:
                    reason = "ok"
                else:
                    self._switch("lqr", extra)
                    reason = f"mpc:{mpc_res.status}"
            elif good and self._good_streak >= self.config.recovery_solves:
                self._switch("mpc", extra)
                reason = "recovered"
            else:
                reason = f"mpc:{mpc_res.status}" if not good else f"recovering:{self._good_streak}"
            chosen = mpc_res
            if self._mode != "mpc":
                if lqr_res is None:
                    if r_dev is None:
                        r_dev = self.model.reference_vector(p, q, r, ref.thrust_frac)
                    lqr_res = self._lqr(x_s, r_dev, offset)
                chosen = lqr_res
            extra["mpc"] = mpc_res
        # The MPC flies only when ``good``, which already checked its command finite; the LQR's is checked here.
        if self._mode != "mpc" and not all_finite(chosen.u_radps2):
            return self._failsafe(f"failsafe:{self._mode}_nonfinite", chosen)
        return self._guard(chosen, self._mode, reason, extra)

    # --- helpers ---

    def _lqr(self, x_s: np.ndarray, r_dev: np.ndarray, offset: np.ndarray | None = None) -> SolveResult:
        try:
            res = self.lqr.update(x_s, r_dev)
            if offset is None:
                return res
            return SolveResult(u_radps2=res.u_radps2 - offset * self.model.u_scale, ok=res.ok, status=res.status)
        except Exception as exc:  # a bug in the fallback must still not let anything bad out
            self.last_exception = f"lqr: {exc!r}"
            return SolveResult(u_radps2=np.full(self.model.m, np.nan), ok=False, status="exception")

    def _switch(self, to: str, extra: dict) -> None:
        extra["switch"] = f"{self._mode}->{to}"
        self.counters[f"switch:{self._mode}->{to}"] += 1
        self._mode = to

    def _guard(self, res: SolveResult, mode: str, reason: str, extra: dict) -> Command:
        # On Python floats, exactly np.minimum(np.maximum(u, 0), u_max) (NaN stays NaN, -0.0 becomes 0.0),
        # sqrt(u_c) / omega_max and (u_c != u).any(): six numpy calls on a 4-vector cost more than the
        # arithmetic, and after the loop's sleep each distinct numpy routine costs 10-40 us cold
        g = self.mpc.guarded if self._mpc_fast else None  # type: ignore[union-attr]
        if g is not None and g[0] is res:  # the compiled MPC tick's shortcut guarded its command (the same floats)
            _, u_arr, c_arr, clamped = g
        else:
            u = float_list(res.u_radps2)
            hi, w_max = self.u_max_radps2, self.model.omega_max_radps
            u_c = [v if v > 0.0 else 0.0 if v <= 0.0 else v for v in u]
            u_c = [hi if v > hi else v for v in u_c]
            clamped = any(a != b for a, b in zip(u_c, u, strict=True))
            u_arr, c_arr = np.array(u_c), np.array([math.sqrt(v) / w_max for v in u_c])
        if clamped:
            self.counters["clamped"] += 1
        self.counters[f"mode:{mode}"] += 1
        return Command(
            u_radps2=u_arr,
            motor_cmd_norm=c_arr,
            mode=mode,
            reason=reason,
            solve=res,
            clamped=clamped,
            extra=extra,
        )

    def _failsafe(self, reason: str, res: SolveResult | None = None) -> Command:
        self.counters[reason] += 1
        self.counters["mode:failsafe"] += 1
        u = self.hover_u_radps2.copy()
        return Command(
            u_radps2=u,
            motor_cmd_norm=np.sqrt(u) / self.model.omega_max_radps,
            mode="failsafe",
            reason=reason,
            solve=res if res is not None else SolveResult(u_radps2=u, ok=False, status="failsafe"),
        )
