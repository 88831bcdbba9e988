"""Deterministic fault injection for the MPC path (tests, hardening, log replay), outside the controller.

:class:`FaultyMpc` wraps an MPC controller: before each solve it asks its injector (:class:`FaultInjector`,
seeded, so a failing run can be replayed exactly, or any object with ``draw() -> fault | None``) whether this
solve fails and how. Faults: ``exception`` (the solve raises), ``time_limit`` (as if OSQP hit its time
limit), ``nonfinite`` (the solution is NaN), ``infeasible``. The wrapped controller solves as always (its
warm start moves on as it would live); only the outcome the supervisor sees is corrupted.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from vtol_companion.control.types import SolveResult, replaced
from vtol_companion.errors import ConfigError

FAULTS = ("exception", "time_limit", "nonfinite", "infeasible")


class InjectedFaultError(RuntimeError):
    """Raised by :class:`FaultyMpc` for an injected ``exception`` fault."""


class FaultInjector:
    """Either a fixed schedule ``{tick: fault}``, random faults with per-kind probabilities, or both.

    ``draw()`` is called once per MPC solve (FaultyMpc, before it solves) and returns the fault for that tick (or None).
    """

    def __init__(
        self,
        seed: int = 0,
        probabilities: Mapping[str, float] | None = None,
        schedule: Mapping[int, str] | None = None,
    ):
        self.probabilities = dict(probabilities or {})
        self.schedule = dict(schedule or {})
        for kind, p in self.probabilities.items():
            if kind not in FAULTS:
                raise ConfigError(f"fault injector: unknown fault {kind!r} (known: {', '.join(FAULTS)})")
            if not 0.0 <= p <= 1.0:
                raise ConfigError(f"fault injector: probability of {kind!r} must be in [0, 1], got {p!r}")
        if sum(self.probabilities.values()) > 1.0:
            raise ConfigError(f"fault injector: probabilities sum above 1: {self.probabilities!r}")
        for tick, kind in self.schedule.items():
            if kind not in FAULTS:
                raise ConfigError(f"fault injector: schedule[{tick}] unknown fault {kind!r}")
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._kinds = list(self.probabilities)
        self._cum = np.cumsum([self.probabilities[k] for k in self._kinds])
        self.tick = 0
        self.injected: dict[str, int] = {}

    def draw(self) -> str | None:
        tick = self.tick
        self.tick += 1
        fault = self.schedule.get(tick)
        if fault is None and self._kinds:
            x = self._rng.random()
            i = int(np.searchsorted(self._cum, x, side="right"))
            fault = self._kinds[i] if i < len(self._kinds) else None
        if fault is not None:
            self.injected[fault] = self.injected.get(fault, 0) + 1
        return fault


class FaultyMpc:
    """An MPC controller whose solves fail when its injector says so; everything else is the controller's.

    ``last_fault`` is the fault of the latest solve (None: none), so the caller can log it.
    """

    def __init__(self, mpc: Any, injector: Any) -> None:
        self.mpc = mpc
        self.injector = injector
        self.last_fault: str | None = None

    def solve(self, x_s: np.ndarray, r_dev: np.ndarray, input_offset_s: np.ndarray | None = None) -> SolveResult:
        fault = self._draw()
        return self._faulted(fault, self.mpc.solve(x_s, r_dev, input_offset_s=input_offset_s))

    def solve_reference(self, x_s: np.ndarray, roll_rate: float, pitch_rate: float, yaw_rate: float, thrust: float,
                        input_offset_s: np.ndarray | None = None) -> SolveResult:
        """The controller's :meth:`~vtol_companion.control.mpc.MpcController.solve_reference` (the compiled
        tick's entry), with the same faults as :meth:`solve` (replay's re-imposed time limits among them)."""
        fault = self._draw()
        res = self.mpc.solve_reference(x_s, roll_rate, pitch_rate, yaw_rate, thrust, input_offset_s=input_offset_s)
        return self._faulted(fault, res)

    def _draw(self) -> str | None:
        fault = self.last_fault = self.injector.draw()
        if fault == "exception":
            raise InjectedFaultError("injected fault: exception in the MPC solve path")
        return fault

    @staticmethod
    def _faulted(fault: str | None, res: SolveResult) -> SolveResult:
        if fault == "time_limit":
            return replaced(res, ok=False, status="time_limit")
        if fault == "infeasible":
            return replaced(res, ok=False, status="infeasible")
        if fault == "nonfinite":
            status = "nonfinite" if res.status == "solved" else res.status
            return replaced(res, u_radps2=np.full_like(res.u_radps2, np.nan), ok=False, status=status,
                            slack_max=float("nan"))
        return res

    def __getattr__(self, name: str) -> Any:  # the controller's own API (limits, reset, model, qp, ...)
        return getattr(self.mpc, name)
