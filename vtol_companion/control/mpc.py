"""Constrained linear MPC for body rates (the paper's eq. 18-27), solved with OSQP 1.x.

The cost is the LQR's (same weights, the discrete-ARE terminal weight), so with no constraint active the
first MPC input is the LQR input. Constraints: the rotor box ``0 <= u <= omega_max^2`` (hard) and the
attitude limit ``|phi|, |theta| <= a_max`` (soft, with exact-penalty slacks, so the QP is feasible from every
physical state: 3000 random ones with attitudes to 69 deg, rates to 8 rad/s and any rotor speed in [0,
omega_max] all solved; OSQP reports ``infeasible`` from states with rotor speeds far outside that range, which
the rotor estimate never gives, as the start-up check's random probes do: ``ok`` is False and the LQR flies).
Per tick ``q``, ``l`` and ``u`` are precomputed linear maps of the state and reference; when the QP's
unconstrained minimiser (also a precomputed map) meets every constraint it is the solution and OSQP is
skipped (``iterations == 0``), otherwise OSQP re-solves warm-started.

Layouts (``BUILDERS``): ``blocked``, the default (LQR-pre-stabilised inputs held over move blocks, the rotor
box at each block's first step, the attitude rows at a few steps), and ``sparse`` (states as variables,
dynamics as equality rows), the direct transcription the tests hold the default against. docs/control.md
gives the cost, the constraints and the layouts in full.
"""

from __future__ import annotations

import ctypes
import math
from typing import Any

import numpy as np
import osqp

from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.linear import RateModel
from vtol_companion.control.lqr import LqrDesign, design_lqr
from vtol_companion.control.mpc_kernel import NONFINITE, SHORTCUT, MpcKernel
from vtol_companion.control.qp import BUILDERS, INF
from vtol_companion.control.types import SolveResult, all_finite, float_list, replaced
from vtol_companion.errors import ControllerError

_STATUS = {
    1: "solved",
    2: "solved_inaccurate",
    3: "infeasible",
    4: "infeasible_inaccurate",
    5: "dual_infeasible",
    6: "dual_infeasible_inaccurate",
    7: "max_iter",
    8: "time_limit",
    9: "non_convex",
    10: "interrupted",
    11: "unsolved",
}
_FEAS_TOL = 1e-9  # constraint tolerance of the unconstrained shortcut (scaled units)


def osqp_settings(config: ControllerConfig) -> dict:
    """OSQP's settings from the ``[controller]`` table (shared with the benchmark's per-tick re-setup baseline)."""
    return {
        "verbose": False,
        "eps_abs": config.osqp_eps_abs,
        "eps_rel": config.osqp_eps_rel,
        "max_iter": config.osqp_max_iter,
        "polishing": config.osqp_polish,
        "check_termination": config.osqp_check_termination,
        "rho": config.osqp_rho,
        "adaptive_rho": config.osqp_adaptive_rho,
        "sigma": config.osqp_sigma,
        "alpha": config.osqp_alpha,
    }


class MpcController:
    """The OSQP-backed MPC. ``solve`` returns a :class:`SolveResult` and never raises on a solver failure."""

    def __init__(
        self,
        model: RateModel,
        config: ControllerConfig,
        design: LqrDesign | None = None,
        formulation: str | None = None,
        library: Any = None,
    ):
        """``library``: the compiled tick (``control/mpc_kernel.py``'s C source, loaded by the factory), used after
        a start-up check against the numpy path (``mpc_kernel``: "c" raises where it is refused, else numpy's
        and :attr:`kernel_note` says why); None runs the numpy path."""
        self.model = model
        self.config = config
        self.design = design if design is not None else design_lqr(model, config)
        self.formulation = formulation or config.formulation
        self.qp = BUILDERS[self.formulation](model, config, self.design)
        self.time_limit_s = config.time_limit_fraction * model.dt_s
        self.shortcut = config.unconstrained_shortcut
        self._l = self.qp.l0.copy()
        self._u = self.qp.u0.copy()
        self._solver = osqp.OSQP()
        try:
            self._solver.setup(
                self.qp.P,
                self.qp.q_const.copy(),
                self.qp.A,
                self._l,
                self._u,
                **osqp_settings(config),
                warm_starting=True,
                time_limit=1e10,  # OSQP requires a positive limit; the real one is armed after the warm-up
            )
            # Solve once at hover so the first real tick does not pay for first-solve bookkeeping (OSQP
            # counts setup time against the time limit on the first solve), then arm the time limit.
            self._solver.solve(raise_error=False)
            self._solver.update_settings(time_limit=self.time_limit_s)
        except (ValueError, osqp.OSQPException) as exc:
            raise ControllerError(f"MPC: OSQP setup failed for the {self.formulation} QP: {exc!r}") from exc
        # Per-tick overhead: the Python/numpy around OSQP costs more than a short OSQP solve itself.
        # Everything a tick needs is one matrix-vector product with xr = [x_s; r_dev] per path, and OSQP's
        # extension object is called directly (the wrapper's update/solve re-clip the bounds and copy every info
        # field into a namespace per call: ~15 us). Same C calls, so the same iterates.
        qp = self.qp
        nxr = model.n + model.p
        shift = np.zeros((qp.n_cons, nxr))  # the bounds' dependence on xr
        shift[qp.x_rows] = np.hstack([qp.lu_x, qp.lu_r])
        z_map = np.hstack([qp.z_x, qp.z_r])  # unconstrained minimiser z* = z_map @ xr (slacks 0)
        u0_map = np.hstack([qp.u0_x, qp.u0_r])
        margin = qp.A.toarray() @ z_map - shift  # A z* minus the bound shift
        # shortcut feasible iff sc_map @ xr >= sc_bound: l0 <= margin @ xr <= u0, to _FEAS_TOL
        self._sc_map = np.ascontiguousarray(np.vstack([margin, -margin]))
        self._sc_bound = np.concatenate([qp.l0 - _FEAS_TOL, -(qp.u0 + _FEAS_TOL)])
        self._sc_u_map = np.ascontiguousarray(z_map[qp.u_first] + u0_map)  # first input of z*, scaled
        self._z_map = np.ascontiguousarray(z_map)
        # OSQP ticks: [q - q_const; bound shift; first-input offset] = osqp_map @ xr
        self._osqp_map = np.ascontiguousarray(np.vstack([np.hstack([qp.q_x, qp.q_r]), shift[qp.x_rows], u0_map]))
        nv, nb = qp.n_vars, len(qp.x_rows)
        self._q_part, self._b_part, self._u_part = slice(0, nv), slice(nv, nv + nb), slice(nv + nb, None)
        if not np.array_equal(qp.x_rows, np.arange(qp.x_rows[0], qp.x_rows[-1] + 1)):
            raise ControllerError("MPC: the state-dependent constraint rows must be contiguous")  # every layout's are
        self._xs = slice(int(qp.x_rows[0]), int(qp.x_rows[-1]) + 1)
        self._x_lo = qp.l0[qp.x_rows]
        self._x_hi = qp.u0[qp.x_rows]
        # |bound shift| <= row_sum * max|xr| <= row_sum * sqrt(xr.xr): below this xr.xr no bound can reach OSQP's
        # infinity (1e30), so the clip the wrapper would do is provably a no-op and is skipped
        row_sum = float(np.abs(shift).sum(axis=1).max()) + float(np.abs(np.concatenate([self._x_lo, self._x_hi])).max())
        self._clip_free_ss = (1e29 / max(row_sum, 1.0)) ** 2
        self._y0 = np.zeros(qp.n_cons)
        ext = getattr(self._solver, "_solver", None)
        self._ext = ext if all(hasattr(ext, a) for a in ("update_data_vec", "warm_start", "solve", "info")) else None
        # qp_solver = "daqp": the same QP to DAQP instead (OSQP stays set up: replay and the limits address it)
        self._daqp = None
        if config.qp_solver == "daqp":
            from vtol_companion.control.qp_daqp import DaqpQp

            self._daqp = DaqpQp(qp.P, qp.A, qp.q_const, qp.l0, qp.u0)
            self._daqp.set_limits(None, self.time_limit_s)
        self._warm_xr: np.ndarray | None = None  # xr of the last shortcut tick (OSQP's iterate is stale after it)
        # start the next OSQP solve from hover: set here too, so that a fresh controller and a reset() one solve
        # alike (the kernel's start-up check ends in a reset; a flight must not depend on whether it ran)
        self._warm_zero = True
        self._st = (ctypes.c_double * 1)()  # _box_shifted, in memory the compiled tick shares
        self._box_shifted = False  # the persistent bounds of the box rows carry an input offset
        self._box_shift = np.zeros(qp.box_rows.stop - qp.box_rows.start)
        # The shortcut with an input offset o in one product each with xro = [x_s; r_dev; o]: the box rows'
        # margins move by -o and +o (the bounds shift by the tiled o), and the command is u_trim + scale (u_s - o)
        # (the same sums as shifting the bounds and subtracting the offset after, in another order).
        m, b = model.m, qp.box_rows
        tile = np.tile(np.eye(m), ((b.stop - b.start) // m, 1))
        off_margin = np.zeros((2 * qp.n_cons, m))
        off_margin[b] = -tile
        off_margin[qp.n_cons + b.start : qp.n_cons + b.stop] = tile
        self._sc_map_off = np.ascontiguousarray(np.hstack([self._sc_map, off_margin]))
        scale = np.diag(np.broadcast_to(np.asarray(model.u_scale, dtype=float), (m,)))
        self._sc_u_off = np.ascontiguousarray(np.hstack([scale @ self._sc_u_map, -scale]))
        self._nxr = nxr
        self._kernel: MpcKernel | None = None
        # (result, u_c, c, clamped) of the last compiled shortcut tick: Supervisor._guard's numbers for that result
        self.guarded: tuple | None = None
        self.kernel = "numpy"  # which computes the tick: "c" (control/mpc_kernel.py) or "numpy"
        self.kernel_note = ""  # why not "c" when the config let it be
        # the shortcut's results but for u (the fields _shortcut_offset and _solve give it)
        self._sc_ok = SolveResult(u_radps2=np.zeros(model.m), ok=True, status="solved", slack_max=0.0)
        self._sc_bad = SolveResult(u_radps2=np.zeros(model.m), ok=False, status="nonfinite", slack_max=0.0)
        if library is not None:
            self._bind_kernel(library)

    @property
    def _box_shifted(self) -> bool:
        return self._st[0] != 0.0

    @_box_shifted.setter
    def _box_shifted(self, value: bool) -> None:
        self._st[0] = 1.0 if value else 0.0

    def _bind_kernel(self, library: Any) -> None:
        """The compiled tick over this controller's arrays, checked against the numpy path once per library and
        dimensions in a process (``mpc_kernel.CHECKED``); refused: an error with ``mpc_kernel = "c"``, else numpy's
        and a note."""
        from vtol_companion.control import mpc_kernel

        try:
            kernel = mpc_kernel.MpcKernel(library, self)
        except (AttributeError, ValueError, OSError) as exc:  # a library without the symbol, a shape it lacks
            self._refuse_kernel(f"cannot be bound here ({exc})")
            return
        if kernel.signature not in mpc_kernel.CHECKED:
            mpc_kernel.CHECKED[kernel.signature] = mpc_kernel.difference_from_numpy(self, kernel)
        why = mpc_kernel.CHECKED[kernel.signature]
        self._kernel = None
        self.reset()
        if why is not None:
            self._refuse_kernel(why)
            return
        self._kernel, self.kernel = kernel, "c"

    def _refuse_kernel(self, why: str) -> None:
        if self.config.mpc_kernel == "c":
            raise ControllerError(f'controller.mpc_kernel = "c": the compiled MPC tick {why}')
        self._kernel, self.kernel = None, "numpy"
        self.kernel_note = f"MPC kernel: numpy (the compiled MPC tick {why})"

    def bind_inputs(self, x_s: np.ndarray | None, offset: np.ndarray | None) -> None:
        """Arrays the compiled tick reads in place when they are :meth:`solve`'s arguments (the compiled
        estimator's persistent outputs); None unbinds. No effect on the numpy path."""
        if self._kernel is not None:
            self._kernel.bind(x_s, offset)

    def set_iteration_limit(self, iterations: int | None) -> None:
        """Override OSQP's iteration limit (None: back to ``config.osqp_max_iter``); replay uses it to rerun a
        live solve that the clock ended after a known number of iterations."""
        limit = self.config.osqp_max_iter if iterations is None else iterations
        self._solver.update_settings(max_iter=int(limit))
        daqp = getattr(self, "_daqp", None)  # (replay's stand-in solvers run this method on their own objects)
        if daqp is not None:
            daqp.set_limits(iterations, self.time_limit_s)

    def set_time_limit(self, seconds: float | None) -> None:
        """Override the solver time limit (None: no limit, for bit-reproducible lockstep evaluation)."""
        self.time_limit_s = 1e10 if seconds is None else float(seconds)
        self._solver.update_settings(time_limit=self.time_limit_s)
        daqp = getattr(self, "_daqp", None)
        if daqp is not None:
            daqp.set_limits(None, None if seconds is None else self.time_limit_s)

    def reset(self) -> None:
        """Start the next OSQP solve from hover (e.g. after a long pause); DAQP from an empty active set. The state
        is a fresh controller's: with ``osqp_adaptive_rho`` OSQP's rho goes back to the configured one (OSQP keeps
        an adapted rho across solves; re-setting it re-factorises the KKT matrix, so only then)."""
        self._warm_xr, self._warm_zero = None, True
        if self.config.osqp_adaptive_rho and self._daqp is None:  # (with DAQP, OSQP never solves)
            self._solver.update_settings(rho=self.config.osqp_rho)
        daqp = getattr(self, "_daqp", None)
        if daqp is not None:
            daqp.reset()

    def solve(self, x_s: np.ndarray, r_dev: np.ndarray, input_offset_s: np.ndarray | None = None) -> SolveResult:
        """One MPC evaluation for a scaled state and an output reference deviation.

        ``input_offset_s`` (scaled, per rotor) is an estimated input disturbance ``o``: the plant is driven by
        ``v = u + o``, so the QP plans the nominal ``v`` with the rotor box shifted by ``o`` and returns
        ``u = v - o`` (offset-free MPC; ``None`` or zeros: the nominal problem).
        """
        k = self._kernel
        if k is not None:
            k.inp[:] = [*float_list(r_dev), 0.0 if input_offset_s is None else 1.0, 1.0]
            return self._kernel_tick(k, x_s, input_offset_s)
        # (any() of the values as Python floats: the same truth as np.logical_or.reduce, -0.0 false and NaN true,
        # through the array's tolist instead of the ufunc reduction's set-up, ~15 us of a cold tick here)
        if input_offset_s is not None and any(float_list(input_offset_s)):
            if self.shortcut:
                res = self._shortcut_offset(x_s, r_dev, input_offset_s)
                if res is not None:
                    return res
            return self._solve_offset(x_s, r_dev, input_offset_s)
        return self._solve(x_s, r_dev, None)

    def solve_reference(self, x_s: np.ndarray, roll_rate: float, pitch_rate: float, yaw_rate: float, thrust: float,
                        input_offset_s: np.ndarray | None = None) -> SolveResult:
        """:meth:`solve` for ``r_dev = model.reference_vector(roll_rate, pitch_rate, yaw_rate, thrust)``: with the
        compiled tick the reference's subtractions run in it too (the same floats)."""
        k = self._kernel
        if k is None or k.p != 4:
            return self.solve(x_s, self.model.reference_vector(roll_rate, pitch_rate, yaw_rate, thrust), input_offset_s)
        k.inp[:] = (roll_rate, pitch_rate, yaw_rate, thrust, 0.0 if input_offset_s is None else 1.0, 0.0)
        return self._kernel_tick(k, x_s, input_offset_s)

    def _kernel_tick(self, k: MpcKernel, x_s: np.ndarray, offset: np.ndarray | None) -> SolveResult:
        """:meth:`solve` through the compiled tick (``k.inp`` filled): the shortcut whole, else OSQP on the
        vectors it built, then the numpy path's extraction."""
        code = k.tick(x_s, offset)
        out = k.out
        if code == SHORTCUT:
            self._warm_xr, self._warm_zero = k.warm, False  # (k.warm: rewritten only by a later shortcut tick)
            block = k.block.copy()  # this tick's own: a result outlives the next tick
            m = self.model.m
            res = replaced(self._sc_ok if out[2] != 0.0 else self._sc_bad, u_radps2=block[:m])
            self.guarded = (res, block[m : 2 * m], block[2 * m :], out[3] != 0.0)  # Supervisor._guard's numbers
            return res
        if code == NONFINITE:
            return SolveResult(u_radps2=np.full(self.model.m, np.nan), ok=False, status="nonfinite_input")
        status, iterations, run_time, cost, z = self._qp_run(k.q, self._l, self._u, self._warm_start(k))
        k.z[:] = z
        k.c_finish(k.table)  # _osqp's extraction, _result's finiteness, the offset and the guard
        block = k.block.copy()
        m = self.model.m
        res = self._result(block[:m], status, iterations, run_time, cost, out[4], finite=out[2] != 0.0)
        self.guarded = (res, block[m : 2 * m], block[2 * m :], out[3] != 0.0)
        return res

    def _shortcut_offset(self, x_s, r_dev, offset) -> SolveResult | None:
        """The shortcut tick with an input offset, when the unconstrained minimiser is feasible (else None:
        :meth:`_solve_offset` decides, as without this path)."""
        xro = np.concatenate((x_s, r_dev, offset))
        xr = xro[: self._nxr]
        ss = float(xr.dot(xr))  # finite exactly when xr is, but for an overflow
        if not math.isfinite(ss):
            return None
        if np.logical_or.reduce(self._sc_map_off.dot(xro) < self._sc_bound):
            return None
        u = self._sc_u_off.dot(xro)
        u += self.model.u_trim
        self._warm_xr, self._warm_zero = xr, False
        finite = all_finite(u)
        return SolveResult(u_radps2=u, ok=finite, status="solved" if finite else "nonfinite", slack_max=0.0)

    def _solve_offset(self, x_s, r_dev, offset) -> SolveResult:
        res = self._solve(x_s, r_dev, offset)
        return replaced(res, u_radps2=res.u_radps2 - offset * self.model.u_scale)

    def _solve(self, x_s, r_dev, offset) -> SolveResult:
        xr = np.concatenate((x_s, r_dev))
        ss = float(xr.dot(xr))  # one dot product instead of an isfinite scan: a NaN or inf makes it non-finite
        if not math.isfinite(ss) and not np.isfinite(xr).all():  # (finite but huge: decided exactly)
            return SolveResult(u_radps2=np.full(self.model.m, np.nan), ok=False, status="nonfinite_input")
        qp = self.qp
        iterations, run_time, cost = 0, 0.0, float("nan")
        box_shift = None
        if offset is not None:
            box_shift = self._box_shift  # np.tile(offset, blocks) into a preallocated buffer (np.tile: ~6 us)
            box_shift.reshape(-1, self.model.m)[:] = offset
        if offset is None:
            feasible = not (self._sc_map.dot(xr) < self._sc_bound).any()
        else:
            margin = self._sc_map.dot(xr)
            nc = qp.n_cons
            margin[qp.box_rows] -= box_shift
            margin[nc + qp.box_rows.start : nc + qp.box_rows.stop] += box_shift
            feasible = not (margin < self._sc_bound).any()
        if self.shortcut and feasible:
            u_s, status, slack_max = self._sc_u_map.dot(xr), "solved", 0.0  # z*'s slacks are zero
            self._warm_xr, self._warm_zero = xr, False
        else:
            part = self._osqp_map.dot(xr)
            bx = part[self._b_part]
            lo, hi = self._l, self._u
            np.add(self._x_lo, bx, out=lo[self._xs])
            np.add(self._x_hi, bx, out=hi[self._xs])
            if box_shift is not None or self._box_shifted:
                b = qp.box_rows
                if b.start >= self._xs.start and b.stop <= self._xs.stop:  # just rebuilt from the x_rows' bounds
                    base_lo, base_hi = lo[b], hi[b]
                else:
                    base_lo, base_hi = qp.l0[b], qp.u0[b]
                shift = box_shift if box_shift is not None else 0.0
                lo[b], hi[b] = base_lo + shift, base_hi + shift
                self._box_shifted = box_shift is not None
            if ss > self._clip_free_ss or not math.isfinite(ss):  # OSQP's infinity, as its wrapper clips
                np.clip(lo, -INF, INF, out=lo)
                np.clip(hi, -INF, INF, out=hi)
            q = part[self._q_part] + qp.q_const
            status, iterations, run_time, cost, u_s, slack_max = self._osqp(q, lo, hi, part)
        return self._result(self.model.u_physical(u_s), status, iterations, run_time, cost, slack_max)

    def _result(self, u, status, iterations, run_time, cost, slack_max, finite: bool | None = None) -> SolveResult:
        """The SolveResult of an OSQP (or DAQP) tick; ``finite``: whether ``u`` is (None: found here; the
        compiled tick's finish computed it)."""
        finite = all_finite(u) if finite is None else finite
        if status == "solved" and not finite:
            status = "nonfinite"
        return SolveResult(
            u_radps2=u,
            ok=status == "solved" and finite,
            status=status,
            iterations=iterations,
            solve_time_s=run_time,
            cost=cost,
            slack_max=max(slack_max, 0.0) if math.isfinite(slack_max) else slack_max,
        )

    def _osqp(self, q, lo, hi, part) -> tuple[str, int, float, float, np.ndarray, float]:
        """One QP solve on the tick's vectors (warm-started as the last tick left it): (status, iterations, run
        time, cost, the first input u_s scaled, the largest slack)."""
        qp = self.qp
        status, iterations, run_time, cost, z = self._qp_run(q, lo, hi, self._warm_start())
        u_s = z[qp.u_first] + part[self._u_part]
        slack = z[qp.slack]
        slack_max = float(slack.max()) if slack.size else 0.0  # NaN if OSQP returned NaN
        return status, iterations, run_time, cost, u_s, slack_max

    def _warm_start(self, k: MpcKernel | None = None) -> np.ndarray | None:
        """The OSQP tick's warm start: hover after a reset, the last shortcut tick's solution after one (z_map @ xr;
        the compiled tick ``k`` computed it as ``k.warm_z`` when xr is its own), else None (OSQP's own iterate)."""
        if self._warm_zero:
            return np.zeros(self.qp.n_vars)
        if self._warm_xr is None:
            return None
        if k is not None and self._warm_xr is k.warm:
            return k.warm_z
        return self._z_map.dot(self._warm_xr)

    def _qp_run(self, q, lo, hi, warm) -> tuple[str, int, float, float, np.ndarray]:
        """The QP solver on the tick's vectors, warm-started from ``warm`` (None: its own last iterate): (status,
        iterations, run time, cost, the solution z)."""
        self._warm_xr, self._warm_zero = None, False
        iterations, run_time, cost = 0, 0.0, float("nan")
        if self._daqp is not None:
            status, iterations, run_time, cost, z = self._daqp.solve(q, lo, hi)
        elif self._ext is not None:
            ext = self._ext
            ext.update_data_vec(q=q, l=lo, u=hi)
            if warm is not None:
                ext.warm_start(warm, self._y0)
            ext.solve()
            info, z = ext.info, ext.solution.x
        else:  # pragma: no cover - an OSQP build without the extension attribute
            self._solver.update(q=q, l=lo, u=hi)
            if warm is not None:
                self._solver.warm_start(x=warm, y=self._y0)
            res = self._solver.solve(raise_error=False)
            info, z = res.info, res.x
        if self._daqp is None:
            status = _STATUS.get(int(info.status_val), f"status_{int(info.status_val)}")
            iterations, run_time = int(info.iter), float(info.run_time)
            cost = float(info.obj_val) if math.isfinite(info.obj_val) else float("nan")
        return status, iterations, run_time, cost, z
