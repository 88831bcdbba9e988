"""Numeric model of an airframe: f(x, u), its Jacobians, trim, linearisation and ZOH discretisation.

The functions are generated from the symbolic model (:mod:`.symbolic`) by :mod:`.codegen`, so nothing
symbolic runs after :func:`build_model` returns.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from vtol_companion.airframe import GRAVITY_MPS2, Airframe
from vtol_companion.errors import ModelError
from vtol_companion.model.codegen import load_functions
from vtol_companion.model.names import OUTPUTS, param_names


@dataclass(frozen=True)
class LinearModel:
    """``dx/dt = xdot0 + A (x - x0) + B (u - u0)``, ``y = y0 + C (x - x0) + D (u - u0)`` (eq. 16-17).

    ``xdot0`` is zero at an equilibrium (hover); it is kept so a linearisation about a non-trim point is
    still exact to first order.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    x0: np.ndarray
    u0: np.ndarray
    y0: np.ndarray
    xdot0: np.ndarray = field(default_factory=lambda: np.zeros(0))


def discretize_zoh(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]."""
    if not (isinstance(dt_s, int | float) and np.isfinite(dt_s) and dt_s > 0):
        raise ModelError(f"dt_s must be a positive finite number of seconds, got {dt_s!r}")
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n, m = B.shape
    if A.shape != (n, n):
        raise ModelError(f"A must be {n}x{n} to match B {B.shape}, got {A.shape}")
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = A
    aug[:n, n:] = B
    e = scipy.linalg.expm(aug * float(dt_s))
    return e[:n, :n], e[:n, n:]


def param_vector(airframe: Airframe, full_inertia: bool) -> np.ndarray:
    """The airframe's numbers in the order of :func:`symbolic.param_names`."""
    I = airframe.inertia
    values = {
        "m": airframe.mass_kg,
        "g": GRAVITY_MPS2,
        "I_xx": I[0, 0],
        "I_yy": I[1, 1],
        "I_zz": I[2, 2],
        "I_xy": I[0, 1],
        "I_xz": I[0, 2],
        "I_yz": I[1, 2],
        "k_T": airframe.k_thrust_N_per_radps2,
        "k_Q": airframe.k_torque_Nm_per_radps2,
        "k_H": airframe.k_hub_N_per_radps_mps,
        "I_r": airframe.rotor_inertia_kgm2,
        "tau": airframe.rotor_time_constant_s,
        "c_d": airframe.linear_drag_N_per_mps,
        "c_w": airframe.angular_damping_Nm_per_radps,
    }
    for i, rot in enumerate(airframe.rotors, start=1):
        values[f"r_x{i}"], values[f"r_y{i}"], values[f"r_z{i}"] = rot.position_m_frd
        values[f"s{i}"] = float(rot.spin_sign_z_frd)
    return np.array([values[k] for k in param_names(airframe.n_rotors, full_inertia)], dtype=float)


def wrench_map(airframe: Airframe) -> np.ndarray:
    """Static map u = Omega^2 -> [L, M, N, T] (N*m, N*m, N*m, N): body torques and total thrust (up).

    For the '+' layout this is eq. 13 (with k_Q in the yaw row). Used for trim; the dynamics use f.
    """
    kT, kQ = airframe.k_thrust_N_per_radps2, airframe.k_torque_Nm_per_radps2
    cols = []
    for rot in airframe.rotors:
        x, y, _ = rot.position_m_frd
        # r x (-kT z_b) = (-kT y, kT x, 0); reaction torque -s kQ z_b
        cols.append([-kT * y, kT * x, -rot.spin_sign_z_frd * kQ, kT])
    return np.array(cols, dtype=float).T


class VtolModel:
    """Nonlinear model of one airframe with generated numeric functions (no sympy after construction)."""

    def __init__(self, airframe: Airframe, rotor_lag: bool = True, paper_form: bool = False,
                 use_cache: bool = True) -> None:
        I = airframe.inertia
        self.full_inertia = bool(np.any(I - np.diag(np.diag(I)) != 0.0))
        if paper_form and self.full_inertia:
            raise ModelError(
                f"paper_form (eq. 15) needs a diagonal inertia; airframe {airframe.name!r} has products of "
                f"inertia {I[0, 1]!r}, {I[0, 2]!r}, {I[1, 2]!r}"
            )
        if paper_form and airframe.angular_damping_Nm_per_radps != 0.0:
            raise ModelError(
                f"paper_form (eq. 15) has no angular damping; airframe {airframe.name!r} has angular_damping "
                f"{airframe.angular_damping_Nm_per_radps!r}"
            )
        self.airframe = airframe
        self.rotor_lag = bool(rotor_lag)
        self.paper_form = bool(paper_form)
        self._fns = load_functions(airframe.n_rotors, self.rotor_lag, self.paper_form, self.full_inertia,
                                   use_cache=use_cache)
        self.params = param_vector(airframe, self.full_inertia)
        self.states: tuple[str, ...] = tuple(self._fns.STATES)
        self.inputs: tuple[str, ...] = tuple(self._fns.INPUTS)
        self.outputs: tuple[str, ...] = OUTPUTS
        self.n_x = len(self.states)
        self.n_u = len(self.inputs)

    def symbolic(self):
        """The :class:`SymbolicModel` behind this model (derives it with sympy if not done yet)."""
        from vtol_companion.model.symbolic import derive

        return derive(self.airframe.n_rotors, self.rotor_lag, self.paper_form, self.full_inertia)

    def _check(self, x, u) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=float).reshape(-1)
        u = np.asarray(u, dtype=float).reshape(-1)
        if x.shape != (self.n_x,):
            raise ModelError(f"state must have {self.n_x} entries {self.states}, got shape {x.shape}")
        if u.shape != (self.n_u,):
            raise ModelError(f"input must have {self.n_u} entries {self.inputs}, got shape {u.shape}")
        return x, u

    def f(self, x, u) -> np.ndarray:
        """State derivative. Negative inputs are clamped to 0 (a rotor cannot be asked for Omega^2 < 0)."""
        x, u = self._check(x, u)
        (out,) = self._fns.f(x, np.maximum(u, 0.0), self.params)
        return out

    def output(self, x, u) -> np.ndarray:
        """Outputs [roll_rate, pitch_rate, yaw_rate, thrust]: body rates (rad/s), thrust / hover weight."""
        x, u = self._check(x, u)
        (out,) = self._fns.h(x, np.maximum(u, 0.0), self.params)
        return out

    def _check_positive_inputs(self, u: np.ndarray) -> None:
        if np.any(u <= 0.0):
            i = int(np.argmin(u))
            raise ModelError(
                f"cannot linearise at {self.inputs[i]} = {u[i]!r}: d sqrt(u)/du is unbounded at u <= 0; "
                "linearise about a point with every rotor spinning"
            )

    def jacobians(self, x, u) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) = (df/dx, df/du) at (x, u), from the symbolic Jacobians."""
        x, u = self._check(x, u)
        self._check_positive_inputs(u)
        A, B = self._fns.jac_f(x, u, self.params)
        return A, B.reshape(self.n_x, self.n_u)

    def output_jacobians(self, x, u) -> tuple[np.ndarray, np.ndarray]:
        """(C, D) = (dh/dx, dh/du) at (x, u)."""
        x, u = self._check(x, u)
        self._check_positive_inputs(u)
        C, D = self._fns.jac_h(x, u, self.params)
        return C.reshape(len(self.outputs), self.n_x), D.reshape(len(self.outputs), self.n_u)

    def hover_trim(self, z_m: float = 0.0, psi_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Level hover at rest: the least-norm Omega^2 giving zero torque and thrust = weight.

        For symmetric frames every rotor gets ``airframe.hover_omega_radps``. Raises ModelError if the
        airframe cannot hover within 0 < Omega <= omega_max.
        """
        af = self.airframe
        Wm = wrench_map(af)
        target = np.array([0.0, 0.0, 0.0, af.weight_N])
        u0, *_ = np.linalg.lstsq(Wm, target, rcond=None)
        if not np.allclose(Wm @ u0, target, rtol=0, atol=1e-9 * af.weight_N):
            raise ModelError(f"airframe {af.name!r} cannot produce zero torque with thrust = weight (rotor layout)")
        if np.any(u0 <= 0) or np.any(u0 > af.omega_max_radps**2):
            raise ModelError(f"airframe {af.name!r}: hover needs Omega^2 = {u0.tolist()} outside (0, omega_max^2]")
        x0 = np.zeros(self.n_x)
        x0[self.states.index("z")] = float(z_m)
        x0[self.states.index("psi")] = float(psi_rad)
        if self.rotor_lag:
            x0[self.states.index("omega1"):] = np.sqrt(u0)
        return x0, u0

    def linearize(self, x0=None, u0=None) -> LinearModel:
        """A, B, C, D about (x0, u0); hover trim (z = 0) for whichever is not given."""
        if x0 is None or u0 is None:
            xh, uh = self.hover_trim()
            x0 = xh if x0 is None else x0
            u0 = uh if u0 is None else u0
        x0, u0 = self._check(x0, u0)
        A, B = self.jacobians(x0, u0)
        C, D = self.output_jacobians(x0, u0)
        return LinearModel(A=A, B=B, C=C, D=D, states=self.states, inputs=self.inputs, outputs=self.outputs,
                           x0=x0.copy(), u0=u0.copy(), y0=self.output(x0, u0), xdot0=self.f(x0, u0))


def build_model(airframe: Airframe, rotor_lag: bool = True, paper_form: bool = False) -> VtolModel:
    """The nonlinear model of ``airframe`` with numeric f, Jacobians and trim (cached code generation)."""
    return VtolModel(airframe, rotor_lag=rotor_lag, paper_form=paper_form)
