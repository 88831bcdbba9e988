"""Symbolic equations of motion of a generic N-rotor VTOL airframe (paper §2-4, eq. 1-8, 11-15).

Everything here is sympy and runs once, at start-up or ahead of time (see :mod:`.codegen`); nothing in
this module may be called inside a control loop. Frames (docs/conventions.md): world NED, body FRD, ZYX
Euler angles. The physically correct model ("physics") has per rotor thrust ``-k_T Omega_i^2 z_b``, hub
force ``-k_H Omega_i`` times the in-plane hub velocity, reaction torque ``-s_i k_Q Omega_i^2 z_b`` and rotor
momentum; rigid-body rotation with gyroscopic terms and Euler accelerations without ``p = phi_dot``;
translation with linear drag; and the optional rotor lag of eq. 14 (``Omega_dot = (sqrt(u) - Omega) / tau``).
``paper_form=True`` gives the paper's simplified eq. 15 instead; docs/model.md writes out both and lists
every deviation.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import sympy as sp

from vtol_companion.errors import ModelError
from vtol_companion.model.names import (  # noqa: F401  (re-exported for users of the symbolic model)
    ANGLE_RATE_STATES,
    ANGLE_STATES,
    OUTPUTS,
    POSITION_STATES,
    VELOCITY_STATES,
    input_names,
    param_names,
    state_names,
)


@dataclass(frozen=True, eq=False)  # identity hash: one instance per derive() options (cached)
class SymbolicModel:
    """The derived model: ``x_dot = f(x, u; params)``, outputs ``y = h(x, u; params)``."""

    n_rotors: int
    rotor_lag: bool
    paper_form: bool
    full_inertia: bool
    states: tuple[sp.Symbol, ...]
    inputs: tuple[sp.Symbol, ...]
    params: tuple[sp.Symbol, ...]
    f: sp.Matrix
    h: sp.Matrix
    # Readable intermediate equations (label, lhs, rhs) in terms of p, q, r, body velocities, Omega_i.
    blocks: tuple[tuple[str, sp.Basic, sp.Basic], ...]

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.states)

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.inputs)

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.params)

    def jacobians(self) -> tuple[sp.Matrix, sp.Matrix, sp.Matrix, sp.Matrix]:
        """Symbolic A = df/dx, B = df/du, C = dh/dx, D = dh/du (eq. 16-17 before substitution)."""
        return _jacobians(self)

    def substitute(self, values: dict[str, float]) -> dict[sp.Symbol, float]:
        """A substitution dict from parameter names to numbers (for printing a numeric model)."""
        by_name = {s.name: s for s in self.params}
        unknown = sorted(set(values) - set(by_name))
        if unknown:
            raise ModelError(f"unknown model parameter {unknown[0]!r}")
        return {by_name[k]: v for k, v in values.items()}


def dcm_ned2body(psi: sp.Expr, theta: sp.Expr, phi: sp.Expr) -> sp.Matrix:
    """Eq. 1: DCM_GB, maps NED vectors into body FRD axes (ZYX Euler angles)."""
    c, s = sp.cos, sp.sin
    return sp.Matrix(
        [
            [c(theta) * c(psi), c(theta) * s(psi), -s(theta)],
            [
                s(phi) * s(theta) * c(psi) - c(phi) * s(psi),
                c(phi) * c(psi) + s(phi) * s(theta) * s(psi),
                s(phi) * c(theta),
            ],
            [
                s(phi) * s(psi) + c(phi) * s(theta) * c(psi),
                c(phi) * s(theta) * s(psi) - s(phi) * c(psi),
                c(phi) * c(theta),
            ],
        ]
    )


def euler_rate_matrix(theta: sp.Expr, phi: sp.Expr) -> sp.Matrix:
    """W with [p, q, r] = W [psi_dot, theta_dot, phi_dot] (ZYX, state order psi, theta, phi)."""
    c, s = sp.cos, sp.sin
    return sp.Matrix([[-s(theta), 0, 1], [s(phi) * c(theta), c(phi), 0], [c(phi) * c(theta), -s(phi), 0]])


def euler_rate_matrix_inv(theta: sp.Expr, phi: sp.Expr) -> sp.Matrix:
    """W^-1 in closed form (singular at theta = +-90 deg, the ZYX gimbal lock)."""
    c, s = sp.cos, sp.sin
    return sp.Matrix(
        [
            [0, s(phi) / c(theta), c(phi) / c(theta)],
            [0, c(phi), -s(phi)],
            [1, s(phi) * sp.tan(theta), c(phi) * sp.tan(theta)],
        ]
    )


def _cross(a: sp.Matrix, b: sp.Matrix) -> sp.Matrix:
    return sp.Matrix([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@functools.cache
def derive(
    n_rotors: int, rotor_lag: bool = True, paper_form: bool = False, full_inertia: bool = False
) -> SymbolicModel:
    """Derive the equations of motion for ``n_rotors`` rotors, symbolic in every parameter.

    ``full_inertia`` keeps the products of inertia (I_xy, I_xz, I_yz); otherwise the inertia is diagonal
    (the paper's two-plane symmetry). The paper form requires a diagonal inertia.
    """
    if not isinstance(n_rotors, int) or n_rotors < 1:
        raise ModelError(f"n_rotors must be a positive integer, got {n_rotors!r}")
    if paper_form and full_inertia:
        raise ModelError("paper_form (eq. 15) assumes a diagonal inertia; got full_inertia=True")
    xs = sp.symbols(state_names(n_rotors, rotor_lag))
    us = sp.symbols(input_names(n_rotors))
    ps = sp.symbols(param_names(n_rotors, full_inertia))
    P = dict(zip(param_names(n_rotors, full_inertia), ps, strict=True))
    S = dict(zip(state_names(n_rotors, rotor_lag), xs, strict=True))

    m, g = P["m"], P["g"]
    if full_inertia:
        Ib = sp.Matrix(
            [
                [P["I_xx"], P["I_xy"], P["I_xz"]],
                [P["I_xy"], P["I_yy"], P["I_yz"]],
                [P["I_xz"], P["I_yz"], P["I_zz"]],
            ]
        )
    else:
        Ib = sp.diag(P["I_xx"], P["I_yy"], P["I_zz"])
    k_T, k_Q, k_H, I_r, tau, c_d, c_w = (P[k] for k in ("k_T", "k_Q", "k_H", "I_r", "tau", "c_d", "c_w"))
    r_pos = [sp.Matrix([P[f"r_x{i}"], P[f"r_y{i}"], P[f"r_z{i}"]]) for i in range(1, n_rotors + 1)]
    spin = [P[f"s{i}"] for i in range(1, n_rotors + 1)]

    psi, theta, phi = (S[k] for k in ANGLE_STATES)
    eta_dot = sp.Matrix([S[k] for k in ANGLE_RATE_STATES])
    vel = sp.Matrix([S[k] for k in VELOCITY_STATES])

    # Rotor speeds and their rates: states with lag (eq. 14), the setpoints themselves without.
    Om_sp = [sp.sqrt(u) for u in us]
    if rotor_lag:
        Om = [S[f"omega{i}"] for i in range(1, n_rotors + 1)]
        Om_dot = [(Om_sp[i] - Om[i]) / tau for i in range(n_rotors)]
    else:
        Om = Om_sp
        Om_dot = [sp.Integer(0)] * n_rotors
    Om_sym = sp.symbols(f"Omega1:{n_rotors + 1}")  # for readable printing only

    z_b = sp.Matrix([0, 0, 1])
    R_n2b = dcm_ned2body(psi, theta, phi)
    W = euler_rate_matrix(theta, phi)
    W_inv = euler_rate_matrix_inv(theta, phi)
    p, q, r = sp.symbols("p q r")
    ub, vb, wb = sp.symbols("u_b v_b w_b")
    omega = sp.Matrix([p, q, r])
    v_body = sp.Matrix([ub, vb, wb])

    blocks: list[tuple[str, sp.Basic, sp.Basic]] = []
    if paper_form:
        f, h = _paper_form(S, xs, P, Ib, Om, Om_dot, r_pos, spin, Om_sym, blocks, n_rotors, rotor_lag)
        return SymbolicModel(n_rotors, rotor_lag, True, full_inertia, tuple(xs), tuple(us), tuple(ps), f, h,
                             tuple(blocks))

    # Forces and torques in body axes, written in p, q, r, u_b, v_b, w_b and Omega_i (readable), then
    # the definitions omega = W eta_dot and v_body = R_ned2body v_ned are substituted.
    F_b = sp.zeros(3, 1)
    tau_b = sp.zeros(3, 1)
    h_r = sp.zeros(3, 1)
    spin_accel = sp.Integer(0)
    for i in range(n_rotors):
        Oi = Om_sym[i]
        f_T = -k_T * Oi**2 * z_b
        v_hub = v_body + _cross(omega, r_pos[i])
        v_inplane = v_hub - (v_hub.dot(z_b)) * z_b
        f_H = -k_H * Oi * v_inplane
        F_b += f_T + f_H
        tau_b += _cross(r_pos[i], f_T + f_H) - spin[i] * k_Q * Oi**2 * z_b
        h_r += I_r * spin[i] * Oi * z_b
        spin_accel += spin[i] * sp.Symbol(f"Omega{i + 1}_dot")
    omega_dot_sym = sp.Matrix(sp.symbols("p_dot q_dot r_dot"))
    # c_w: a linear aerodynamic damper on the body rates (PX4 SIH's SIH_KDW; 0 for the F450 files)
    rhs_rot = tau_b - _cross(omega, Ib * omega + h_r) - I_r * spin_accel * z_b - c_w * omega
    omega_dot = Ib.inv() * rhs_rot if full_inertia else sp.Matrix([rhs_rot[k] / Ib[k, k] for k in range(3)])

    blocks.append(("eq. 1: DCM_GB = R_ned2body", sp.Symbol("DCM_GB"), R_n2b))
    blocks.append(("body rates from Euler rates", omega, W * eta_dot))
    blocks.append(("body velocity", v_body, R_n2b * vel))
    F_sym = sp.Matrix(sp.symbols("F_x F_y F_z"))
    blocks.append(("body force: thrust + hub force (eq. 11-12)", F_sym, F_b))
    blocks.append(("body torque: arms x forces + reaction torque (eq. 13)",
                   sp.Matrix(sp.symbols("L M N")), tau_b))
    blocks.append(("rotor angular momentum", sp.Matrix(sp.symbols("h_rx h_ry h_rz")), h_r))
    blocks.append(("Newton-Euler rotation (eq. 4-8, corrected)", Ib * omega_dot_sym, rhs_rot))
    g_ned = sp.Matrix([0, 0, g])
    v_dot_sym = sp.Matrix(sp.symbols("x_ddot y_ddot z_ddot"))
    blocks.append(("translation in NED (eq. 2-3, corrected)", v_dot_sym,
                   (R_n2b.T * F_sym) / m + g_ned - c_d * vel / m))
    W_dot = sum((W.diff(S[a]) * S[a + "_dot"] for a in ("theta", "phi")), sp.zeros(3, 3))
    wdot_sym = sp.Matrix(sp.symbols("a_p a_q a_r"))
    blocks.append(("Euler-rate kinematics term a = W_dot eta_dot", wdot_sym, W_dot * eta_dot))
    blocks.append(("Euler accelerations eta_ddot = W^-1 (omega_dot - a)",
                   sp.Matrix(sp.symbols("psi_ddot theta_ddot phi_ddot")),
                   W_inv * (omega_dot_sym - wdot_sym)))
    if rotor_lag:
        blocks.append(("rotor lag (eq. 14)", sp.Matrix(sp.symbols(f"Omega1:{n_rotors + 1}_dot")),
                       sp.Matrix([(Om_sp[i] - Om_sym[i]) / tau for i in range(n_rotors)])))

    to_states = {p: (W * eta_dot)[0], q: (W * eta_dot)[1], r: (W * eta_dot)[2]}
    v_b_expr = R_n2b * vel
    to_states.update({ub: v_b_expr[0], vb: v_b_expr[1], wb: v_b_expr[2]})
    to_states.update({Om_sym[i]: Om[i] for i in range(n_rotors)})
    to_states.update({sp.Symbol(f"Omega{i + 1}_dot"): Om_dot[i] for i in range(n_rotors)})
    F_b_x = F_b.xreplace(to_states)
    omega_dot_x = omega_dot.xreplace(to_states)

    eta_ddot = W_inv * (omega_dot_x - W_dot * eta_dot)
    v_dot = (R_n2b.T * F_b_x) / m + g_ned - c_d * vel / m

    rows = [*vel, *eta_dot, *v_dot, *eta_ddot]
    if rotor_lag:
        rows += Om_dot
    f = sp.Matrix(rows)
    rates = W * eta_dot
    thrust = sum((k_T * Om[i] ** 2 for i in range(n_rotors)), sp.Integer(0)) / (m * g)
    h = sp.Matrix([rates[0], rates[1], rates[2], thrust])
    return SymbolicModel(n_rotors, rotor_lag, False, full_inertia, tuple(xs), tuple(us), tuple(ps), f, h,
                         tuple(blocks))


def _paper_form(S, xs, P, Ib, Om, Om_dot, r_pos, spin, Om_sym, blocks, n_rotors, rotor_lag):
    """Eq. 15 as printed, with Omega^2 in the thrust and torque terms (the print has Omega).

    Kept as printed: the translational rows are body-axis equations with x_dot.. standing for u, v, w
    (eq. 10) and the Coriolis sign of eq. 15; the gyroscopic/inertia-coupling signs of eq. 15; p = phi_dot
    etc. (eq. 9). Rows are assigned by content: eq. 15 lists roll, pitch, yaw right-hand sides under the
    labels psi_ddot, theta_ddot, phi_ddot. Omega_T = sum_i s_i Omega_i. The yaw coefficient is k_Q (eq. 15
    prints k_h l). Thrust torques come from the geometry, which for the '+' layout is eq. 13 exactly.
    """
    g, m = P["g"], P["m"]
    I11, I22, I33 = Ib[0, 0], Ib[1, 1], Ib[2, 2]
    k_T, k_Q, I_r = P["k_T"], P["k_Q"], P["I_r"]
    theta, phi = S["theta"], S["phi"]
    xd, yd, zd = S["x_dot"], S["y_dot"], S["z_dot"]
    psid, thd, phid = S["psi_dot"], S["theta_dot"], S["phi_dot"]
    z_b = sp.Matrix([0, 0, 1])
    tau_T = sp.zeros(3, 1)
    for i in range(n_rotors):
        tau_T += _cross(r_pos[i], -k_T * Om_sym[i] ** 2 * z_b)
    L, M = tau_T[0], tau_T[1]
    N = -sum((spin[i] * k_Q * Om_sym[i] ** 2 for i in range(n_rotors)), sp.Integer(0))
    Om_T = sum((spin[i] * Om_sym[i] for i in range(n_rotors)), sp.Integer(0))
    T = sum((k_T * Om_sym[i] ** 2 for i in range(n_rotors)), sp.Integer(0))
    xdd = thd * zd - psid * yd - g * sp.sin(theta)
    ydd = psid * xd - phid * zd + g * sp.cos(theta) * sp.sin(phi)
    zdd = phid * yd - thd * xd + g * sp.cos(phi) * sp.cos(theta) - T / m
    phidd = (I33 - I22) * thd * psid / I11 + I_r * Om_T * thd / I11 + L / I11
    thdd = (I11 - I33) * phid * psid / I22 - I_r * Om_T * phid / I22 + M / I22
    psidd = (I22 - I11) * phid * thd / I33 + N / I33
    lhs = sp.Matrix(sp.symbols("x_ddot y_ddot z_ddot psi_ddot theta_ddot phi_ddot"))
    rhs = sp.Matrix([xdd, ydd, zdd, psidd, thdd, phidd])
    blocks.append(("eq. 15 (paper form, Omega -> Omega^2)", lhs, rhs))
    if rotor_lag:
        blocks.append(("rotor lag (eq. 14)", sp.Matrix(sp.symbols(f"Omega1:{n_rotors + 1}_dot")),
                       sp.Matrix([(sp.sqrt(sp.Symbol(f"omega{i + 1}_sq")) - Om_sym[i]) / P["tau"]
                                  for i in range(n_rotors)])))
    to_states = {Om_sym[i]: Om[i] for i in range(n_rotors)}
    rhs_x = rhs.xreplace(to_states)
    rows = [xd, yd, zd, psid, thd, phid, *rhs_x]
    if rotor_lag:
        rows += Om_dot
    f = sp.Matrix(rows)
    h = sp.Matrix([phid, thd, psid, T.xreplace(to_states) / (m * g)])  # eq. 9: p = phi_dot, ...
    return f, h


@functools.cache
def _jacobians(model: SymbolicModel) -> tuple[sp.Matrix, sp.Matrix, sp.Matrix, sp.Matrix]:
    x = sp.Matrix(model.states)
    u = sp.Matrix(model.inputs)
    return model.f.jacobian(x), model.f.jacobian(u), model.h.jacobian(x), model.h.jacobian(u)


OMEGA_HOVER = sp.Symbol("Omega_h", positive=True)


def symbolic_linearization(
    model: SymbolicModel, trim: dict[str, sp.Expr | float], subs: dict[sp.Symbol, float] | None = None
) -> tuple[sp.Matrix, sp.Matrix, sp.Matrix, sp.Matrix]:
    """Symbolic A, B, C, D at a user trim: ``trim`` maps state/input names to numbers or expressions.

    Names not in ``trim`` stay symbolic. The Jacobians are taken symbolically first, then the trim (and
    ``subs``, e.g. the rotor geometry) is substituted and each entry simplified.
    """
    by_name = {s.name: s for s in (*model.states, *model.inputs)}
    unknown = sorted(set(trim) - set(by_name))
    if unknown:
        raise ModelError(f"trim names unknown state or input {unknown[0]!r} (known: {', '.join(by_name)})")
    point = {by_name[k]: sp.sympify(v) for k, v in trim.items()}
    out = []
    for M in model.jacobians():
        M = M.xreplace(point)
        if subs:
            M = M.xreplace(subs)
        out.append(M.applyfunc(sp.simplify))
    return out[0], out[1], out[2], out[3]


def hover_linearization(
    model: SymbolicModel, subs: dict[sp.Symbol, float] | None = None
) -> tuple[sp.Matrix, sp.Matrix, sp.Matrix, sp.Matrix]:
    """Symbolic A, B, C, D at level hover at rest with every rotor at ``OMEGA_HOVER`` (u_i = Omega_h^2).

    This is the paper's "symbolic application of small perturbation theory" about hover: the Jacobians are
    taken symbolically, then the trim is substituted, leaving the parameters symbolic (``subs`` may fix
    some, e.g. the rotor geometry). Equal rotor speeds are the hover trim only for balanced layouts
    (sum of arms and of spins zero), which the generic result shows as the terms that must vanish.
    """
    trim: dict[str, sp.Expr | float] = {x.name: 0 for x in model.states}
    for x in model.states:
        if x.name.startswith("omega"):
            trim[x.name] = OMEGA_HOVER
    trim.update({u.name: OMEGA_HOVER**2 for u in model.inputs})
    return symbolic_linearization(model, trim, subs)


def nonzero_entries_text(M: sp.Matrix, rows: tuple[str, ...], cols: tuple[str, ...], name: str) -> str:
    """``name[row, col] = expr`` for every nonzero entry (a readable form of a sparse symbolic matrix)."""
    lines = []
    for i in range(M.rows):
        for j in range(M.cols):
            if M[i, j] != 0:
                lines.append(f"{name}[{rows[i]}, {cols[j]}] = {sp.sstr(M[i, j])}")
    return "\n".join(lines)


def _display_symbols(model: SymbolicModel) -> dict[sp.Symbol, sp.Symbol]:
    """Readable symbols for printing: x_dot -> x-dot accent, omega_i -> Omega_i, omega_i_sq -> u_i."""
    disp: dict[sp.Symbol, sp.Symbol] = {}
    for s in (*model.states, *sp.symbols("x_ddot y_ddot z_ddot psi_ddot theta_ddot phi_ddot p_dot q_dot r_dot")):
        name = s.name
        if name.endswith("_ddot"):
            disp[s] = sp.Symbol(name[:-5] + "ddot")
        elif name.endswith("_dot"):
            disp[s] = sp.Symbol(name[:-4] + "dot")
        elif name.startswith("omega"):
            disp[s] = sp.Symbol(f"Omega_{name[5:]}")
    for i, u in enumerate(model.inputs, start=1):
        disp[u] = sp.Symbol(f"u_{i}")
    for i in range(1, model.n_rotors + 1):
        disp[sp.Symbol(f"Omega{i}")] = sp.Symbol(f"Omega_{i}")
        disp[sp.Symbol(f"Omega{i}_dot")] = sp.Symbol(f"Omegadot_{i}")
        disp[sp.Symbol(f"omega{i}_sq")] = sp.Symbol(f"u_{i}")
    return disp


def equations_text(model: SymbolicModel, subs: dict[sp.Symbol, float] | None = None, latex: bool = False) -> str:
    """The model's equations as pretty text (or LaTeX), optionally with some parameters substituted.

    Display names: dotted symbols are time derivatives, Omega_i rotor speeds (rad/s), u_i = Omega_sp,i^2
    the inputs ``omega{i}_sq``; p, q, r body rates; u_b, v_b, w_b body velocity.
    """
    subs = dict(subs or {})
    disp = _display_symbols(model)
    out = []
    for label, lhs0, rhs0 in model.blocks:
        lhs = lhs0.xreplace(disp)
        rhs_s = rhs0.xreplace(subs).xreplace(disp)
        if latex:
            out.append(f"% {label}\n\\begin{{equation}}\n{sp.latex(lhs)} = {sp.latex(rhs_s)}\n\\end{{equation}}")
        else:
            out.append(f"# {label}\n{sp.pretty(sp.Eq(lhs, rhs_s, evaluate=False), use_unicode=True, wrap_line=False)}")
    return "\n\n".join(out)
