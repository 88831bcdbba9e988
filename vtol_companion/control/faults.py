"""Deterministic fault injection for the MPC path (tests and the hardening work).

A :class:`FaultInjector` decides, per supervisor tick, whether the MPC solve should fail and how. It is
seeded, so a failing run can be replayed exactly. Faults: ``exception`` (the solve path raises),
``time_limit`` (as if OSQP hit its time limit), ``nonfinite`` (the QP solution is NaN), ``infeasible``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from vtol_companion.control.mpc import FAULTS
from vtol_companion.errors import ConfigError


class FaultInjector:
    """Either a fixed schedule ``{tick: fault}``, random faults with per-kind probabilities, or both.

    ``draw()`` is called once per tick by the supervisor and returns the fault for that tick (or None).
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
