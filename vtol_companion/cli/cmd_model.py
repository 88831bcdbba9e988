"""`vtol-companion model`: the symbolic equations and the hover linearisation of an airframe."""

from __future__ import annotations

import argparse
import json
import sys

NAME = "model"
HELP = "print the symbolic equations of motion and the linearised A, B, C, D at hover"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--airframe", default="f450", metavar="F",
                        help="built-in airframe name (f450, f450-x, px4-sih-quadx) or an airframe TOML (default f450)")
    fmt = parser.add_mutually_exclusive_group()
    fmt.add_argument("--json", action="store_true", help="machine-readable hover linearisation (no equations)")
    fmt.add_argument("--latex", action="store_true", help="equations and matrices as LaTeX")
    parser.add_argument("--paper-form", action="store_true",
                        help="use the paper's simplified eq. 15 (with Omega^2) instead of the full model")
    parser.add_argument("--no-lag", action="store_true",
                        help="no rotor-lag states: rotor speed = setpoint (eq. 14 dropped)")
    parser.add_argument("--loop", action="store_true",
                        help="instead: the linear closed loop of the configured controller (LQR = unconstrained MPC, "
                             "Kalman filter, delay prediction): delay margin and noise-to-command gain")
    parser.add_argument("--rate", type=float, default=250.0, help="--loop: control rate in Hz (default 250)")
    parser.add_argument("--config", default=None, metavar="RUN.toml",
                        help="--loop: run config (or a built-in preset: default, default-tuning, px4-sih) whose "
                        "[controller] is used")
    parser.add_argument("--round-trip-ms", type=float, action="append", default=None, metavar="MS",
                        help="--loop: round trip the estimator assumes (repeatable; default 0, 4, 8 and 12 ms)")


def _loop(args: argparse.Namespace) -> int:
    from vtol_companion.airframe import load_airframe
    from vtol_companion.cli.cmd_evaluate import _controller_table
    from vtol_companion.control.analysis import analyse_loop
    from vtol_companion.control.config import ControllerConfig
    from vtol_companion.control.estimator import EstimatorModel
    from vtol_companion.control.factory import build_rate_model
    from vtol_companion.control.lqr import design_lqr
    from vtol_companion.evaluation.realloop import PX4_GYRO_STD_RADPS

    af = load_airframe(args.airframe)
    cfg = ControllerConfig.from_dict(_controller_table(args.config, args.airframe) or None)
    model = build_rate_model(af, args.rate, cfg)
    em, design = EstimatorModel(model, cfg), design_lqr(model, cfg)
    docs = []
    for ms in args.round_trip_ms or [0.0, 4.0, 8.0, 12.0]:
        a = analyse_loop(em, design, ms * 1e-3 * args.rate)
        docs.append(a)
        if not args.json:
            print(f"{af.name} at {args.rate:g} Hz: " + a.describe(cfg.gyro_noise_std_radps)
                  + f" ({a.noise_gain * PX4_GYRO_STD_RADPS:.3f} at PX4 SITL's {PX4_GYRO_STD_RADPS:g} rad/s)")
    if args.json:
        print(json.dumps([{**a.__dict__, "gyro_noise_std_radps": cfg.gyro_noise_std_radps} for a in docs], indent=2))
    return 0


def _matrix_text(M, rows, cols) -> str:
    width = max(10, *(len(c) for c in cols))
    head = " " * 12 + "".join(f"{c:>{width + 1}}" for c in cols)
    lines = [head]
    for name, row in zip(rows, M, strict=True):
        lines.append(f"{name:>12}" + "".join(f" {v:>{width}.4g}" for v in row))
    return "\n".join(lines)


def _matrix_latex(M) -> str:
    body = " \\\\\n".join(" & ".join(f"{v:.6g}" for v in row) for row in M)
    return "\\begin{bmatrix}\n" + body + "\n\\end{bmatrix}"


def run(args: argparse.Namespace) -> int:  # `| head` (a broken pipe) is handled by cli.dispatch
    if args.loop:
        return _loop(args)
    from vtol_companion.airframe import load_airframe
    from vtol_companion.model import build_model

    af = load_airframe(args.airframe)
    model = build_model(af, rotor_lag=not args.no_lag, paper_form=args.paper_form)
    x0, u0 = model.hover_trim()
    lin = model.linearize(x0, u0)
    rotors = [
        {"index": i + 1, "position_m_frd": list(r.position_m_frd), "spin": r.spin}
        for i, r in enumerate(af.rotors)
    ]
    if args.json:
        doc = {
            "airframe": af.name,
            "rotor_lag": model.rotor_lag,
            "paper_form": model.paper_form,
            "states": list(lin.states),
            "inputs": list(lin.inputs),
            "outputs": list(lin.outputs),
            "A": lin.A.tolist(),
            "B": lin.B.tolist(),
            "C": lin.C.tolist(),
            "D": lin.D.tolist(),
            "trim": {"x": lin.x0.tolist(), "u": lin.u0.tolist(), "y": lin.y0.tolist()},
            "limits": {"omega_max_radps": af.omega_max_radps, "attitude_max_rad": af.attitude_max_rad},
            "rotors": rotors,
        }
        json.dump(doc, sys.stdout, indent=1)
        sys.stdout.write("\n")
        return 0

    from vtol_companion.model.symbolic import equations_text, hover_linearization, nonzero_entries_text

    sym = model.symbolic()
    # Show the airframe's geometry as numbers so the motor map reads like eq. 13; keep physics symbolic.
    geo = {}
    for i, r in enumerate(af.rotors, start=1):
        geo.update({f"r_x{i}": r.position_m_frd[0], f"r_y{i}": r.position_m_frd[1],
                    f"r_z{i}": r.position_m_frd[2], f"s{i}": r.spin_sign_z_frd})
    subs = sym.substitute(geo)
    form = "paper eq. 15 (Omega^2)" if model.paper_form else "full Newton-Euler"
    lag = "with rotor lag" if model.rotor_lag else "without rotor lag"
    out = sys.stdout
    if args.latex:
        out.write(f"% airframe {af.name}: {form}, {lag}\n")
        out.write(equations_text(sym, subs, latex=True) + "\n\n")
        for name, M in (("A", lin.A), ("B", lin.B), ("C", lin.C), ("D", lin.D)):
            out.write(f"% hover linearisation\n\\begin{{equation}}\n{name} = {_matrix_latex(M)}\n\\end{{equation}}\n")
        out.write("% states: " + ", ".join(lin.states) + "\n% inputs: " + ", ".join(lin.inputs) + "\n")
        return 0
    out.write(f"airframe {af.name} ({af.layout} layout): {form}, {lag}\n")
    out.write("rotors (body FRD, m; spin seen from above):\n")
    for r in rotors:
        x, y, z = r["position_m_frd"]
        out.write(f"  {r['index']}: ({x:+.4f}, {y:+.4f}, {z:+.4f})  {r['spin']}\n")
    out.write("\n" + equations_text(sym, subs) + "\n\n")
    A_s, B_s, C_s, D_s = hover_linearization(sym, subs)
    out.write("symbolic hover linearisation (level, at rest, every rotor at Omega_h, u = Omega_h^2; "
              "this airframe's geometry substituted), nonzero entries:\n")
    for name, M, rows, cols in (("A", A_s, lin.states, lin.states), ("B", B_s, lin.states, lin.inputs),
                                ("C", C_s, lin.outputs, lin.states), ("D", D_s, lin.outputs, lin.inputs)):
        text = nonzero_entries_text(M, rows, cols, name)
        if text:
            out.write(text + "\n")
    out.write("\n")
    out.write(f"hover trim: Omega = {', '.join(f'{v:.2f}' for v in u0**0.5)} rad/s "
              f"(omega_max {af.omega_max_radps:g} rad/s, attitude limit {af.attitude_max_rad:.4f} rad)\n\n")
    for name, M, rows, cols in (
        ("A", lin.A, lin.states, lin.states),
        ("B", lin.B, lin.states, lin.inputs),
        ("C", lin.C, lin.outputs, lin.states),
        ("D", lin.D, lin.outputs, lin.inputs),
    ):
        out.write(f"{name} =\n{_matrix_text(M, rows, cols)}\n\n")
    return 0
