"""The controllers' view of the linear hover model: scaled, split into angles and the rate subsystem.

Both the LQR and the MPC work on this one object, so they share the scaling, the state mapping from a
:class:`~vtol_companion.control.types.VehicleState` and the steady-state target of the paper's eq. 20.

Scaling (why): the input ``u = Omega^2`` is of order 1e5 (rad/s)^2 and rotor speeds of order 1e2 rad/s,
while rates are of order 1 rad/s. Dividing inputs by ``omega_max^2``, rotor speeds by ``omega_max`` and
angles by the sample period ``dt`` makes every variable, constraint row and multiplier O(1), so ``Q``/``R``
weights are comparable and the Riccati equations and the QP are well conditioned.

Angles (phi, theta, and psi if the model has it) integrate the rates and do not feed back into the rate
dynamics at hover. A rate reference therefore has no steady state in the angles; the target of eq. 20 is
solved on the *rate subsystem* (rates and rotor speeds), and the angles carry no cost. The MPC still
predicts them, to enforce the attitude limit of eq. 27a.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from vtol_companion.control.types import VehicleState
from vtol_companion.errors import ModelError

ANGLE_STATES = ("phi", "theta", "psi")
_RATE_FIELDS = {"phi_dot": "p_radps", "theta_dot": "q_radps", "psi_dot": "r_radps"}
_ANGLE_FIELDS = {"phi": "roll_rad", "theta": "pitch_rad", "psi": "yaw_rad"}
_ROTOR_RE = re.compile(r"^omega(\d+)$")
OUTPUT_NAMES = ("roll_rate", "pitch_rate", "yaw_rate", "thrust")


@dataclass(frozen=True, eq=False)
class RateModel:
    """Scaled discrete-time (and continuous-time) linear model in deviation coordinates from hover trim.

    ``x_s = x_dev / x_scale``, ``u_s = u_dev / u_scale``. All matrices here are in scaled units.
    """

    state_names: tuple[str, ...]
    output_names: tuple[str, ...]
    A: np.ndarray  # discrete, scaled (n, n)
    B: np.ndarray  # (n, m)
    C: np.ndarray  # (p, n)
    D: np.ndarray  # (p, m)
    Ac: np.ndarray  # continuous, scaled
    Bc: np.ndarray
    dt_s: float
    x_scale: np.ndarray  # (n,)
    u_scale: float  # omega_max^2
    x_trim: np.ndarray  # physical (n,)
    u_trim: np.ndarray  # physical (m,), (rad/s)^2
    y_trim: np.ndarray  # physical (p,)
    constrained_idx: tuple[int, ...]  # roll and pitch angle states (eq. 27a)
    free_idx: tuple[int, ...]  # every angle state (no cost, no steady state)
    rate_idx: tuple[int, ...]  # the rate subsystem: rates and rotor speeds
    rotor_idx: tuple[int, ...]  # rotor-speed states (empty without rotor lag)
    u_lo_s: np.ndarray  # scaled deviation bounds of the input (m,)
    u_hi_s: np.ndarray
    attitude_max_rad: float
    omega_max_radps: float
    rotor_lag: bool
    target_map: np.ndarray  # (n_r + m, p): [x_ss_rate; u_ss] = target_map @ r_dev (scaled)
    _state_fields: tuple[tuple[str, int], ...]  # per state: (VehicleState field or "rotor", rotor index)

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def p(self) -> int:
        return self.C.shape[0]

    @classmethod
    def from_control_model(cls, cm: Any) -> RateModel:
        """Build from a :class:`vtol_companion.model.control_model.ControlModel` (or anything shaped like it)."""
        states = tuple(cm.states)
        outputs = tuple(cm.outputs)
        if outputs != OUTPUT_NAMES:
            raise ModelError(f"control model outputs must be {OUTPUT_NAMES}, got {outputs}")
        A_d, B_d = np.asarray(cm.A_d, float), np.asarray(cm.B_d, float)
        A_c, B_c = np.asarray(cm.A_c, float), np.asarray(cm.B_c, float)
        C, D = np.asarray(cm.C, float), np.asarray(cm.D, float)
        n, m = B_d.shape
        if A_d.shape != (n, n) or C.shape[1] != n or D.shape != (C.shape[0], m) or len(states) != n:
            raise ModelError(f"control model shapes disagree: A {A_d.shape}, B {B_d.shape}, C {C.shape}, D {D.shape}")
        omega_max = float(cm.omega_max_radps)
        fields_: list[tuple[str, int]] = []
        x_scale = np.ones(n)
        for i, name in enumerate(states):
            if name in _RATE_FIELDS:
                fields_.append((_RATE_FIELDS[name], -1))
            elif name in _ANGLE_FIELDS:
                fields_.append((_ANGLE_FIELDS[name], -1))
            elif (mt := _ROTOR_RE.match(name)) is not None:
                k = int(mt.group(1)) - 1
                if not 0 <= k < m:
                    raise ModelError(f"control model state {name!r}: rotor index out of range for {m} inputs")
                fields_.append(("rotor", k))
                x_scale[i] = omega_max
            else:
                raise ModelError(f"control model state {name!r}: the controllers do not know how to measure it")
        free = tuple(i for i, s in enumerate(states) if s in ANGLE_STATES)
        constrained = tuple(states.index(s) for s in ("phi", "theta") if s in states)
        rate = tuple(i for i in range(n) if i not in free)
        # The split is only valid if the angles do not drive the rates or the outputs (true at hover).
        coupling = max(np.abs(A_d[np.ix_(rate, free)]).max(initial=0.0), np.abs(C[:, free]).max(initial=0.0))
        if coupling > 1e-9:
            raise ModelError(f"control model: angle states feed the rate dynamics or outputs ({coupling:.3g})")
        # Angles in units of (one sample period) x rad: the angle moves by dt*rate per step, so without this
        # the attitude-constraint rows and their multipliers are 1/dt larger than everything else and
        # OSQP's ADMM needs thousands of iterations once the limit is active (measured; docs/control.md).
        x_scale[list(free)] = float(cm.dt_s)
        u_scale = omega_max**2
        Sx, Sx_inv = np.diag(x_scale), np.diag(1.0 / x_scale)
        u_trim = np.broadcast_to(np.asarray(cm.u_trim, float), (m,)).copy()
        u_min = np.broadcast_to(np.asarray(cm.u_min, float), (m,))
        u_max = np.broadcast_to(np.asarray(cm.u_max, float), (m,))
        A_s, B_s = Sx_inv @ A_d @ Sx, Sx_inv @ B_d * u_scale
        C_s, D_s = C @ Sx, D * u_scale
        model = cls(
            state_names=states,
            output_names=outputs,
            A=A_s,
            B=B_s,
            C=C_s,
            D=D_s,
            Ac=Sx_inv @ A_c @ Sx,
            Bc=Sx_inv @ B_c * u_scale,
            dt_s=float(cm.dt_s),
            x_scale=x_scale,
            u_scale=u_scale,
            x_trim=np.asarray(cm.x_trim, float).reshape(n),
            u_trim=u_trim,
            y_trim=np.asarray(cm.y_trim, float).reshape(C.shape[0]),
            constrained_idx=constrained,
            free_idx=free,
            rate_idx=rate,
            rotor_idx=tuple(i for i, (f, _) in enumerate(fields_) if f == "rotor"),
            u_lo_s=(u_min - u_trim) / u_scale,
            u_hi_s=(u_max - u_trim) / u_scale,
            attitude_max_rad=float(cm.attitude_max_rad),
            omega_max_radps=omega_max,
            rotor_lag=bool(cm.rotor_lag),
            target_map=_target_map(A_s, B_s, C_s, D_s, rate),
            _state_fields=tuple(fields_),
        )
        return model

    # --- per-tick helpers (numpy only, no allocation-heavy work) ---

    def state_vector(self, state: VehicleState) -> np.ndarray:
        """Scaled deviation state from a measured/estimated vehicle state."""
        x = np.empty(self.n)
        rotors = state.rotor_omega_radps
        for i, (name, k) in enumerate(self._state_fields):
            x[i] = rotors[k] if name == "rotor" else getattr(state, name)
        return (x - self.x_trim) / self.x_scale

    def reference_vector(self, roll_rate: float, pitch_rate: float, yaw_rate: float, thrust: float) -> np.ndarray:
        """Output reference as a deviation from the trim output (rates rad/s, thrust fraction of hover)."""
        # element by element on Python floats (the same subtractions, one numpy call instead of three); the trim
        # as floats is read once and kept beside the fields (the model is frozen, y_trim never changes)
        trim = self.__dict__.get("_y_trim_floats")
        if trim is None:
            trim = self.y_trim.tolist()
            object.__setattr__(self, "_y_trim_floats", trim)
        ref = (roll_rate, pitch_rate, yaw_rate, thrust)
        return np.array([v - t for v, t in zip(ref, trim, strict=True)])

    def target(self, r_dev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Steady state of eq. 20 for an output reference: (x_ss full scaled state, u_ss scaled)."""
        sol = self.target_map @ r_dev
        x_ss = np.zeros(self.n)
        nr = len(self.rate_idx)
        x_ss[list(self.rate_idx)] = sol[:nr]
        return x_ss, sol[nr:]

    def u_physical(self, u_s: np.ndarray) -> np.ndarray:
        """Absolute rotor-speed-squared setpoints, (rad/s)^2, from a scaled input deviation."""
        return self.u_trim + u_s * self.u_scale

    def angle_bounds_s(self) -> tuple[np.ndarray, np.ndarray]:
        """Per constrained angle (``constrained_idx``): (upper, lower) limits of its scaled *deviation* for
        +-attitude_max_rad (the trim may be non-zero). The MPC's constraint and the time-optimal bound's."""
        idx = list(self.constrained_idx)
        trim, scale = self.x_trim[idx], self.x_scale[idx]
        return (self.attitude_max_rad - trim) / scale, (-self.attitude_max_rad - trim) / scale

    def u_scaled(self, u_radps2: np.ndarray) -> np.ndarray:
        return (np.asarray(u_radps2, float) - self.u_trim) / self.u_scale

    def output(self, x_s: np.ndarray, u_s: np.ndarray) -> np.ndarray:
        """Physical outputs (rates rad/s, thrust fraction) of the linear model."""
        return self.C @ x_s + self.D @ u_s + self.y_trim

    def subsystem(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A_r, B_r, C_r, D, Ac_r, Bc_r): the rate subsystem without the angle states."""
        ri = list(self.rate_idx)
        return (
            self.A[np.ix_(ri, ri)],
            self.B[ri, :],
            self.C[:, ri],
            self.D,
            self.Ac[np.ix_(ri, ri)],
            self.Bc[ri, :],
        )


def _target_map(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, rate: tuple[int, ...]) -> np.ndarray:
    """Solve eq. 20, [[I - A, -B], [C, D]] [x_ss; u_ss] = [0; r], on the rate subsystem, as a linear map of r."""
    ri = list(rate)
    Ar, Br, Cr = A[np.ix_(ri, ri)], B[ri, :], C[:, ri]
    nr = Br.shape[0]
    p = Cr.shape[0]
    M = np.block([[np.eye(nr) - Ar, -Br], [Cr, D]])
    rhs = np.vstack([np.zeros((nr, p)), np.eye(p)])
    sol, _, rank, _ = np.linalg.lstsq(M, rhs, rcond=None)
    if rank < min(M.shape) or not np.allclose(M @ sol, rhs, atol=1e-8):
        raise ModelError(
            f"steady-state target (eq. 20) has no unique solution: rank {rank} of a {M.shape[0]}x{M.shape[1]} system"
        )
    return sol
