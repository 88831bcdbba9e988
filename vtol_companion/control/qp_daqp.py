"""DAQP, a dual active-set QP solver made for small MPC problems, behind the MPC's QP step
(``[controller] qp_solver = "daqp"``; the optional package ``daqp``).

The MPC's QP (``mpc.QpData``: P's upper triangle, A, the bounds) is handed over once as dense matrices; per
tick only q and the bounds change (``Model.update``) and DAQP starts from the previous QP tick's active set,
as OSQP starts from its previous iterate. It stops at the exact optimum of the active set it finds (no ADMM
tolerance), so its first input is the QP's, where OSQP's is within its ``eps`` of it. `vtol-companion bench
--only solver` times both on the same QPs (docs/control.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vtol_companion.errors import ConfigError, ControllerError

INF = 1e30  # OSQP's infinity; DAQP treats |bound| >= 1e30 as no bound
# DAQP's exit flags (daqp's api): 1 optimal, 2 optimal with soft slack, 4 optimal within its noise floor
_STATUS = {
    1: "solved",
    2: "solved",
    4: "solved",
    -1: "infeasible",
    -2: "cycling",
    -3: "unbounded",
    -4: "max_iter",
    -5: "non_convex",
    -6: "infeasible",
    -7: "time_limit",
    -8: "unsupported",
}


def daqp_module() -> Any:
    """The daqp package, or a ConfigError naming the setting when it is not installed."""
    try:
        import daqp
    except ImportError as exc:
        raise ConfigError(
            "controller.qp_solver = 'daqp': the daqp package is not installed (pip install daqp)"
        ) from exc
    return daqp


class DaqpQp:
    """One DAQP workspace for one parametric QP (``solve(q, l, u)`` per tick)."""

    def __init__(self, P_upper: Any, A: Any, q0: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        self._daqp = daqp_module()
        Pd = P_upper.toarray() if hasattr(P_upper, "toarray") else np.asarray(P_upper, dtype=float)
        self._H = np.ascontiguousarray(Pd + Pd.T - np.diag(np.diag(Pd)))  # OSQP keeps the upper triangle
        self._A = np.ascontiguousarray(A.toarray() if hasattr(A, "toarray") else np.asarray(A, dtype=float))
        self._q0 = np.array(q0, dtype=float)
        self._lo0 = np.clip(lo, -INF, INF)
        self._hi0 = np.clip(hi, -INF, INF)
        self._settings: dict[str, float] = {}
        self.reset()

    def reset(self) -> None:
        """A fresh workspace: the next solve starts from an empty active set."""
        model = self._daqp.Model()
        flag, _ = model.setup(self._H, self._q0.copy(), self._A, self._hi0.copy(), self._lo0.copy())
        if flag < 0:
            raise ControllerError(f"MPC: DAQP setup failed (exit flag {flag})")
        if self._settings:
            model.settings = dict(self._settings)
        self._model = model

    def set_limits(self, iterations: int | None = None, time_s: float | None = None) -> None:
        """Iteration and time limits (None: DAQP's defaults, no time limit)."""
        self._settings = {"iter_limit": 10000 if iterations is None else int(iterations)}
        self._settings["time_limit"] = 0.0 if time_s is None or time_s >= 1e9 else float(time_s)
        self._model.settings = dict(self._settings)

    def solve(self, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[str, int, float, float, np.ndarray]:
        """(status, iterations, solve time s, cost 1/2 z'Hz + q'z, z) of the QP with this tick's q and bounds."""
        model = self._model
        model.update(f=q, bupper=hi, blower=lo)
        z, fval, flag, info = model.solve()
        status = _STATUS.get(int(flag), f"daqp_{int(flag)}")
        return status, int(info["iterations"]), float(info["solve_time"]), float(fval), np.asarray(z)
