"""A generated, airframe-specialised RK4 step: the plant's hot path.

The plant's equations (``equations.make_derivative``, the readable reference) are re-emitted here as
straight-line Python with the airframe's constants folded in, zero terms dropped (rotors in the body's
xy-plane have rz = 0; '+' layouts have rx or ry = 0) and the four RK4 stages inlined, so one physics step
is one function call on local floats. A test checks it against the reference derivative under a plain
RK4 to rounding error. This is the same idea as lambdify: generate once at start-up, call in the loop.

The same lines also translate to C (:func:`generate_c_source`): every expression kept as written, so a C
compiler that neither contracts ``a*b + c`` into a fused multiply-add nor reorders (``-ffp-contract=off``, no
``-ffast-math``) computes the same IEEE doubles in the same order, bit for bit. ``sitl_plant.ckernel``
compiles and loads it (this module stays pure: it only writes text); :class:`RK4Kernel` is what the plant
calls, either way.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vtol_companion.airframe import GRAVITY_MPS2, Airframe

RK4Step = Callable[[list[float], list[float], tuple[float, ...], float], list[float]]
RK4Steps = Callable[[list[float], list[float], float, int], tuple[list[float], int]]


@dataclass(frozen=True)
class RK4Kernel:
    """The three generated steps the plant calls: ``step`` (with ext), ``step_no_ext`` (ext = 0) and ``steps``
    (several ext = 0 steps in one call); ``name`` says which implementation ('python' or 'c'); ``owner`` is
    what the callables need kept alive (the compiled library)."""

    step: RK4Step
    step_no_ext: RK4Step
    steps: RK4Steps
    name: str = "python"
    owner: object = None


KernelFactory = Callable[[Airframe, float], RK4Kernel]


def _lin(terms: list[tuple[float, str]], const: str | None = None) -> str:
    """'c1*e1 + c2*e2 (+ const)' with zero coefficients dropped; '0.0' if nothing is left."""
    parts = [] if const is None else [const]
    for c, e in terms:
        if c == 0.0:
            continue
        if c == 1.0:
            parts.append(e)
        elif c == -1.0:
            parts.append(f"-{e}")
        else:
            parts.append(f"{c!r}*{e}")
    return " + ".join(parts) if parts else "0.0"


def _derivative_lines(af: Airframe, linear_drag: float, s: str, k: str, with_ext: bool = True) -> list[str]:
    """Lines computing k{i} (i = 0..n_state-1) from state variables s{i}, setpoints ws{j}, ext e{j}.

    ``with_ext=False``: the same lines with every ext term left out (all ext zero: no disturbance, no process
    noise). Adding or subtracting 0.0 changes no float (but the sign of a zero), so both agree bit for bit."""

    def e(j: int) -> str | None:
        return f"e{j}" if with_ext else None

    def plus(expr: str, j: int) -> str:
        return f"{expr} + e{j}" if with_ext else expr

    n = af.n_rotors
    kT = af.k_thrust_N_per_radps2
    kQ = af.k_torque_Nm_per_radps2
    kH = af.k_hub_N_per_radps_mps
    Ir = af.rotor_inertia_kgm2
    inv_tau = 1.0 / af.rotor_time_constant_s
    m_inv = 1.0 / af.mass_kg
    cd = float(linear_drag)
    I = af.inertia
    J = np.linalg.inv(I)
    qw, qx, qy, qz = f"{s}6", f"{s}7", f"{s}8", f"{s}9"
    p, q, r = f"{s}10", f"{s}11", f"{s}12"
    W = [f"{s}{13 + i}" for i in range(n)]
    L: list[str] = [
        f"r00 = 1.0 - 2.0*({qy}*{qy} + {qz}*{qz})",
        f"r01 = 2.0*({qx}*{qy} - {qw}*{qz})",
        f"r02 = 2.0*({qx}*{qz} + {qw}*{qy})",
        f"r10 = 2.0*({qx}*{qy} + {qw}*{qz})",
        f"r11 = 1.0 - 2.0*({qx}*{qx} + {qz}*{qz})",
        f"r12 = 2.0*({qy}*{qz} - {qw}*{qx})",
        f"r20 = 2.0*({qx}*{qz} - {qw}*{qy})",
        f"r21 = 2.0*({qy}*{qz} + {qw}*{qx})",
        f"r22 = 1.0 - 2.0*({qx}*{qx} + {qy}*{qy})",
        f"an = {s}3 - e6" if with_ext else f"an = {s}3",
        f"ae = {s}4 - e7" if with_ext else f"ae = {s}4",
        f"ad = {s}5 - e8" if with_ext else f"ad = {s}5",
    ]
    for i in range(n):
        L.append(f"w2_{i} = {W[i]}*{W[i]}")
    fx_terms: list[str] = []
    fy_terms: list[str] = []
    mx: list[tuple[float, str]] = []
    my: list[tuple[float, str]] = []
    mz: list[tuple[float, str]] = []
    if kH != 0.0:
        L.append("ub = r00*an + r10*ae + r20*ad")
        L.append("vb = r01*an + r11*ae + r21*ad")
    for i, rot in enumerate(af.rotors):
        rx, ry, rz = (float(v) for v in rot.position_m_frd)
        sg = float(rot.spin_sign_z_frd)
        if kH != 0.0:
            # hub velocity in-plane part: (ub + q rz - r ry, vb + r rx - p rz); f_H = -kH W (that)
            L.append(f"kw_{i} = {-kH!r}*{W[i]}")
            L.append(f"fx_{i} = kw_{i}*({_lin([(1.0, 'ub'), (rz, q), (-ry, r)])})")
            L.append(f"fy_{i} = kw_{i}*({_lin([(1.0, 'vb'), (rx, r), (-rz, p)])})")
            fx_terms.append(f"fx_{i}")
            fy_terms.append(f"fy_{i}")
            mx.append((-rz, f"fy_{i}"))
            my.append((rz, f"fx_{i}"))
            mz += [(rx, f"fy_{i}"), (-ry, f"fx_{i}")]
        # thrust f_z = -kT W^2: torque r x f = (ry fz, -rx fz, 0); reaction torque -s kQ W^2 on z
        mx.append((-ry * kT, f"w2_{i}"))
        my.append((rx * kT, f"w2_{i}"))
        mz.append((-sg * kQ, f"w2_{i}"))
        L.append(f"dw_{i} = (ws{i} - {W[i]})*{inv_tau!r}")
    spins = [float(rot.spin_sign_z_frd) for rot in af.rotors]
    L.append(f"Fx = {_lin([(1.0, t) for t in fx_terms])}")
    L.append(f"Fy = {_lin([(1.0, t) for t in fy_terms])}")
    L.append(f"Fz = {-kT!r}*({' + '.join(f'w2_{i}' for i in range(n))})")
    cw = float(af.angular_damping_Nm_per_radps)
    if cw != 0.0:  # body-rate damper -c_w omega (PX4 SIH's SIH_KDW)
        mx.append((-cw, p))
        my.append((-cw, q))
        mz.append((-cw, r))
    L.append(f"Mx = {_lin(mx, e(0))}")
    L.append(f"My = {_lin(my, e(1))}")
    L.append(f"Mz = {_lin(mz, e(2))}")
    L.append(f"hz = {_lin([(Ir * sg, W[i]) for i, sg in enumerate(spins)])}")
    L.append(f"sdw = {_lin([(Ir * sg, f'dw_{i}') for i, sg in enumerate(spins)])}")
    # L_total = I omega + h_r z_b; I omega_dot = M - omega x L_total - sdw z_b
    for a in range(3):
        row = _lin([(float(I[a, 0]), p), (float(I[a, 1]), q), (float(I[a, 2]), r)], "hz" if a == 2 else None)
        L.append(f"L{a} = {row}")
    L.append(f"bx = Mx - ({q}*L2 - {r}*L1)")
    L.append(f"by = My - ({r}*L0 - {p}*L2)")
    L.append(f"bz = Mz - ({p}*L1 - {q}*L0) - sdw")
    for a in range(3):
        jrow = [(float(J[a, 0]), "bx"), (float(J[a, 1]), "by"), (float(J[a, 2]), "bz")]
        L.append(f"{k}{10 + a} = {_lin(jrow, e(9 + a))}")
    L.append(f"{k}0 = {s}3")
    L.append(f"{k}1 = {s}4")
    L.append(f"{k}2 = {s}5")
    for a, rel in enumerate(("an", "ae", "ad")):
        force = plus(f"r{a}0*Fx + r{a}1*Fy + r{a}2*Fz", 3 + a)
        if cd != 0.0:
            force += f" - {cd!r}*{rel}"  # linear drag on the air-relative velocity
        grav = f" + {GRAVITY_MPS2!r}" if a == 2 else ""
        L.append(plus(f"{k}{3 + a} = ({force})*{m_inv!r}{grav}", 12 + a))
    L.append(f"{k}6 = 0.5*(-{qx}*{p} - {qy}*{q} - {qz}*{r})")
    L.append(f"{k}7 = 0.5*({qw}*{p} + {qy}*{r} - {qz}*{q})")
    L.append(f"{k}8 = 0.5*({qw}*{q} - {qx}*{r} + {qz}*{p})")
    L.append(f"{k}9 = 0.5*({qw}*{r} + {qx}*{q} - {qy}*{p})")
    for i in range(n):
        L.append(f"{k}{13 + i} = dw_{i}")
    return L


def _rk4_lines(af: Airframe, linear_drag: float, with_ext: bool) -> list[str]:
    """The lines of one RK4 step from the locals x{i} (state), ws{j}, e{j}, h, h2 to y{i} (renormalised, clamped)."""
    n_state = 13 + af.n_rotors
    body: list[str] = []
    for stage in range(1, 5):
        if stage > 1:
            step = "h" if stage == 4 else "h2"
            body += [f"s{i} = x{i} + {step}*k{stage - 1}_{i}" for i in range(n_state)]
        body += _derivative_lines(af, linear_drag, "x" if stage == 1 else "s", f"k{stage}_", with_ext)
    body.append("h6 = h/6.0")
    body += [f"y{i} = x{i} + h6*(k1_{i} + 2.0*(k2_{i} + k3_{i}) + k4_{i})" for i in range(n_state)]
    # back onto the unit quaternion sphere (RK4 drifts off it slowly); rotor speeds within [0, omega_max]
    body.append("qn = 1.0/(y6*y6 + y7*y7 + y8*y8 + y9*y9)**0.5")
    body += [f"y{i} *= qn" for i in range(6, 10)]
    om = float(af.omega_max_radps)
    for i in range(13, n_state):
        body += [f"if y{i} < 0.0:", f"    y{i} = 0.0", f"elif y{i} > {om!r}:", f"    y{i} = {om!r}"]
    return body


def _unpack_lines(af: Airframe, with_ext: bool) -> list[str]:
    xs = ", ".join(f"x{i}" for i in range(13 + af.n_rotors))
    ws = ", ".join(f"ws{j}" for j in range(af.n_rotors))
    es = ", ".join(f"e{j}" for j in range(15))
    return [f"{xs}, = x", f"{ws}, = w_sp", *([f"{es}, = ext"] if with_ext else []), "h2 = 0.5*h"]


def generate_rk4_source(af: Airframe, linear_drag: float, with_ext: bool = True) -> str:
    """Python source of ``rk4_step(x, w_sp, ext, h) -> x_next`` for this airframe.

    One classical RK4 step of the plant's derivative, then the quaternion renormalised and the rotor
    speeds clamped to [0, omega_max] (what ``equations.reference_rk4_step`` + ``equations.project`` do).
    ``with_ext=False``: the step for ext = 0 (the common case: no disturbance, no process noise), ~15 % fewer
    operations; ``ext`` is then not read.
    """
    n_state = 13 + af.n_rotors
    body = _unpack_lines(af, with_ext) + _rk4_lines(af, linear_drag, with_ext)
    body.append(f"return [{', '.join(f'y{i}' for i in range(n_state))}]")
    return "def rk4_step(x, w_sp, ext, h):\n" + "\n".join("    " + line for line in body) + "\n"


def generate_rk4_steps_source(af: Airframe, linear_drag: float) -> str:
    """Python source of ``rk4_steps(x, w_sp, h, n) -> (x_next, steps)``: up to ``n`` steps of ``rk4_step``
    with ext = 0 and the same setpoints, in one call (no list built and unpacked between steps), the same
    floats as ``n`` calls. It stops early, after the step that reaches the ground (z >= 0), for the caller's
    ground contact; ``steps`` is the number of steps taken."""
    n_state = 13 + af.n_rotors
    ys = ", ".join(f"y{i}" for i in range(n_state))
    loop = ["for k in range(n):", *("    " + line for line in _rk4_lines(af, linear_drag, False))]
    loop += ["    if y2 >= 0.0:", f"        return [{ys}], k + 1"]
    loop += [f"    {', '.join(f'x{i}' for i in range(n_state))} = {ys}"]
    body = _unpack_lines(af, False) + loop
    body.append(f"return [{', '.join(f'x{i}' for i in range(n_state))}], n")
    return "def rk4_steps(x, w_sp, h, n):\n" + "\n".join("    " + line for line in body) + "\n"


def _compile(src: str, name: str, af: Airframe) -> Callable:
    namespace: dict[str, object] = {}
    exec(compile(src, f"<sitl_plant {name} {af.name}>", "exec"), namespace)  # generated from numbers only
    return namespace[name]  # type: ignore[return-value]


def make_rk4_step(af: Airframe, linear_drag: float, with_ext: bool = True) -> RK4Step:
    """Compile the generated RK4 step (done once per Plant); ``with_ext``: see :func:`generate_rk4_source`."""
    return _compile(generate_rk4_source(af, linear_drag, with_ext), "rk4_step", af)


def make_rk4_steps(af: Airframe, linear_drag: float) -> RK4Steps:
    """Compile the generated multi-step RK4 (done once per Plant); see :func:`generate_rk4_steps_source`."""
    return _compile(generate_rk4_steps_source(af, linear_drag), "rk4_steps", af)


def python_kernel_sources(af: Airframe, linear_drag: float) -> tuple[str, str, str]:
    """The Python sources of :class:`RK4Kernel`'s three steps (step, step_no_ext, steps). They determine the
    C source too (it is their lines translated), so ``sitl_plant.ckernel`` keys its cache on them."""
    return (
        generate_rk4_source(af, linear_drag),
        generate_rk4_source(af, linear_drag, with_ext=False),
        generate_rk4_steps_source(af, linear_drag),
    )


def make_python_kernel(
    af: Airframe, linear_drag: float, sources: tuple[str, str, str] | None = None
) -> RK4Kernel:
    """The generated Python steps (the plant's default kernel, and the oracle of the compiled one), compiled
    from ``sources`` (:func:`python_kernel_sources`, generated here when None)."""
    step, step_no_ext, steps = sources or python_kernel_sources(af, linear_drag)
    return RK4Kernel(
        step=_compile(step, "rk4_step", af),
        step_no_ext=_compile(step_no_ext, "rk4_step", af),
        steps=_compile(steps, "rk4_steps", af),
        name="python",
    )


# -- the same lines as C ----------------------------------------------------------------------------------

_ASSIGN = re.compile(r"^(\w+) = (.*)$")
_SCALE = re.compile(r"^(\w+) \*= (\w+)$")
_BRANCH = re.compile(r"^(if|elif) (.*):$")
_SQRT = re.compile(r"\(([^()]*)\)\*\*0\.5")


def _c_lines(lines: list[str]) -> tuple[list[str], set[str]]:
    """The generated Python lines as C statements (same expressions, same order), and the names assigned.

    Only the forms the generator writes are accepted (assignments, ``a *= b``, one-statement ``if``/``elif``);
    ``(...)**0.5`` becomes ``pow(..., 0.5)``, which is what CPython's float power calls."""
    out: list[str] = []
    names: set[str] = set()
    for line in lines:
        text = line.strip()
        indent = line[: len(line) - len(line.lstrip())]
        if m := _ASSIGN.match(text):
            expr = _SQRT.sub(r"pow(\1, 0.5)", m.group(2))
            if "**" in expr or re.search(r"\b(inf|nan)\b", expr):
                raise ValueError(f"cannot translate {line.strip()!r} to C")
            names.add(m.group(1))
            out.append(f"{indent}{m.group(1)} = {expr};")
        elif m := _SCALE.match(text):
            out.append(f"{indent}{m.group(1)} *= {m.group(2)};")
        elif m := _BRANCH.match(text):
            out.append(f"{indent}{'if' if m.group(1) == 'if' else 'else if'} ({m.group(2)})")
        else:
            raise ValueError(f"cannot translate {line.strip()!r} to C")
    return out, names


def _c_function(head: str, prologue: list[str], body: list[str], epilogue: list[str], given: set[str]) -> str:
    lines, names = _c_lines(body)
    decl = sorted(names - given)
    out = [head + " {", *("    " + p for p in prologue)]
    if decl:
        out.append(f"    double {', '.join(decl)};")
    out += ["    " + line for line in lines]
    out += ["    " + e for e in epilogue]
    return "\n".join(out) + "\n}\n"


def generate_c_source(af: Airframe, linear_drag: float) -> str:
    """C source of the three steps of :class:`RK4Kernel` for this airframe, from the same generated lines:

    - ``void rk4_step(const double *x, const double *w_sp, const double *ext, double h, double *y)``,
    - ``void rk4_step_no_ext(const double *x, const double *w_sp, double h, double *y)``,
    - ``int rk4_steps(double *x, const double *w_sp, double h, int n)`` (in place; returns the steps taken,
      stopping after the one that reaches the ground, as :func:`generate_rk4_steps_source`).
    """
    n_state, n_rot = 13 + af.n_rotors, af.n_rotors
    xs = ", ".join(f"x{i} = x[{i}]" for i in range(n_state))
    ws = ", ".join(f"ws{j} = w_sp[{j}]" for j in range(n_rot))
    es = ", ".join(f"e{j} = ext[{j}]" for j in range(15))
    given = {f"x{i}" for i in range(n_state)} | {"h2"}
    store_y = [f"y[{i}] = y{i};" for i in range(n_state)]
    parts = ["/* generated by sitl_plant.codegen from the plant's RK4 lines; do not edit */", "#include <math.h>", ""]
    parts.append(_c_function(
        "void rk4_step(const double *x, const double *w_sp, const double *ext, double h, double *y)",
        [f"const double {xs};", f"const double {ws};", f"const double {es};", "const double h2 = 0.5*h;"],
        _rk4_lines(af, linear_drag, True), store_y, given,
    ))  # fmt: skip
    parts.append(_c_function(
        "void rk4_step_no_ext(const double *x, const double *w_sp, double h, double *y)",
        [f"const double {xs};", f"const double {ws};", "const double h2 = 0.5*h;"],
        _rk4_lines(af, linear_drag, False), store_y, given,
    ))  # fmt: skip
    # rk4_steps: the no-ext lines in a loop over the state held in locals, written back at the end
    translated, names = _c_lines(_rk4_lines(af, linear_drag, False))
    store_x = " ".join(f"x[{i}] = y{i};" for i in range(n_state))
    out = ["int rk4_steps(double *x, const double *w_sp, double h, int n) {", f"    double {xs};"]
    out += [f"    const double {ws};"]
    out += ["    const double h2 = 0.5*h;", f"    double {', '.join(sorted(names - given))};"]
    out += ["    for (int k = 0; k < n; k++) {", *("        " + line for line in translated)]
    out += [f"        if (y2 >= 0.0) {{ {store_x} return k + 1; }}"]
    out += ["        " + " ".join(f"x{i} = y{i};" for i in range(n_state)), "    }"]
    out += ["    " + " ".join(f"x[{i}] = x{i};" for i in range(n_state)), "    return n;", "}"]
    parts.append("\n".join(out) + "\n")
    return "\n".join(parts)
