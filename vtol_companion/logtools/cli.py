"""`vtol-log`: summary, metrics, plot, replay, export and identify of vtol-companion MCAP flight logs.

Every command reads finished and truncated logs alike (truncated ones by streaming, and says so on stderr);
a corrupt or non-MCAP file gives one line ``vtol-log CMD: error: ...`` and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from vtol_companion import __version__

PROG = "vtol-log"
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _open(path: str):
    from vtol_companion.recorder import open_log

    log = open_log(path)
    if log.truncated:
        why = f" ({log.truncation_reason})" if log.truncation_reason else ""
        print(f"{PROG}: warning: {path} is truncated (the recorder did not finish it){why}; "
              f"read by streaming up to the cut", file=sys.stderr)
    return log


def _print_json(obj: object) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False, default=str, allow_nan=False))


def cmd_summary(args: argparse.Namespace) -> int:
    from vtol_companion.logtools.summary import build_summary, format_summary

    summary = build_summary(_open(args.file))
    if args.json:
        _print_json(summary)
    else:
        print(format_summary(summary))
    return 0


def cmd_metrics(args: argparse.Namespace) -> int:
    log = _open(args.file)
    from vtol_companion.logtools.flight import load_flight
    from vtol_companion.logtools.stepmetrics import flight_metrics, format_metrics
    from vtol_companion.logtools.truth import hover_figures, sensor_error, truth_step_results

    flight = load_flight(log)
    result = flight_metrics(flight, min_step=args.min_step)
    result["true_rate_steps"] = truth_step_results(flight, args.min_step)  # None: no ground truth in the log
    result["hover"] = hover_figures(flight)
    result["sensor_error"] = sensor_error(flight)  # None: no ground truth in the log
    if args.json:
        _print_json(result)
    else:
        print(format_metrics(result))
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from vtol_companion.logtools.flight import beside_log, load_flight
    from vtol_companion.logtools.plot import plot_flight

    out = Path(args.output) if args.output else beside_log(Path(args.file), ".png")
    path = plot_flight(load_flight(_open(args.file)), out)
    print(f"wrote {path}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from vtol_companion.logtools.export import export_csv
    from vtol_companion.logtools.flight import beside_log

    out_dir = Path(args.output) if args.output else beside_log(Path(args.file), "_csv")
    result = export_csv(_open(args.file), out_dir)
    for topic, info in result.items():
        print(f"{info['path']}  {info['rows']} rows x {info['columns']} columns  ({topic})")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from vtol_companion.logtools.replay import format_replay, replay_log

    result = replay_log(_open(args.file), controller=args.controller, config_path=args.config,
                        output=Path(args.output) if args.output else None)
    if args.json:
        _print_json(result)
    else:
        print(format_replay(result))
    # A replay with the recorded control config must reproduce the commands: anything else fails (CI gate).
    return 1 if result["same_control"] and not result["identical"] else 0


def cmd_identify(args: argparse.Namespace) -> int:
    log = _open(args.file)  # first: a bad path is refused at once, not after ~4 s of importing scipy.signal
    from vtol_companion.identification.report import format_report, run_identify
    from vtol_companion.logtools.flight import beside_log

    out = None if args.no_write else Path(args.out) if args.out else beside_log(Path(args.file), "-identified.toml")
    result, start, written = run_identify(log, airframe=args.airframe, out=out, window_s=args.window,
                                          trust=args.trust, lag_on=args.lag_on)
    if args.json:
        _print_json(result.to_dict() | {"written": str(written) if written else None})
    else:
        print(format_report(result, start, written))
    return 0


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, Callable[[argparse.Namespace], int]]]:
    parser = argparse.ArgumentParser(prog=PROG, description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("summary", help="topics, counts, rates, gaps, duration, modes, fallbacks, loop statistics")
    p.add_argument("file", help="flight log (.mcap, or a .mcap.part left by a crash)")
    p.add_argument("--json", action="store_true", help="machine-readable output")

    p = sub.add_parser("metrics", help="step metrics (settling, rise, overshoot, steady-state error), "
                       "constraint violations, solve times")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--min-step", type=float, default=0.05, metavar="RAD_S",
                   help="ignore reference changes smaller than this (default 0.05 rad/s or rad)")

    p = sub.add_parser("plot", help="rates vs references, motor commands, attitude with bounds, solve time, modes")
    p.add_argument("file")
    p.add_argument("-o", "--output", metavar="PNG", help="output image (default: next to the log)")

    p = sub.add_parser("replay", help="re-run a controller on the recorded rx frames and compare the commands")
    p.add_argument("file")
    p.add_argument("--controller", choices=("mpc", "lqr"), help="controller to replay (default: the recorded one)")
    p.add_argument("--config", metavar="FILE", help="run config TOML to use instead of the one in the log")
    p.add_argument("-o", "--output", metavar="OUT.mcap", help="write the replayed (counterfactual) commands here")
    p.add_argument("--json", action="store_true", help="machine-readable output")

    p = sub.add_parser("export", help="one CSV per decoded topic")
    p.add_argument("file")
    p.add_argument("--format", choices=("csv",), default="csv", help="output format (csv)")
    p.add_argument("-o", "--output", metavar="DIR", help="output directory (default: <log>_csv next to the log)")

    p = sub.add_parser("identify", help="identify the airframe (inertia, thrust and torque scales, rotor lag, "
                       "loop delay) from an excitation flight and write it as an airframe file")
    p.add_argument("file")
    p.add_argument("--out", metavar="AIRFRAME.toml", help="identified airframe file (default: <log>-identified.toml)")
    p.add_argument("--no-write", action="store_true", help="report only, write no file")
    p.add_argument("--airframe", metavar="F", help="starting airframe (default: the one the flight used)")
    p.add_argument("--trust", choices=("auto", "rotor-inertia", "torque-ratio", "none"), default="auto",
                   help="the starting file's value that splits yaw's ratios into I_zz and k_torque (default auto: "
                   "its rotor inertia when the flight shows the rotors' reaction torque)")
    p.add_argument("--lag-on", choices=("speed", "thrust"), default="speed",
                   help="what the rotor lag acts on: speed (motors, default) or thrust (PX4 SIH)")
    p.add_argument("--window", type=float, default=0.1, metavar="S",
                   help="telemetry window of the windowed equations (default 0.1 s)")
    p.add_argument("--json", action="store_true", help="machine-readable output")

    table = {"summary": cmd_summary, "metrics": cmd_metrics, "plot": cmd_plot, "replay": cmd_replay,
             "export": cmd_export, "identify": cmd_identify}
    return parser, table


def main(argv: Sequence[str] | None = None) -> int:
    # One BLAS thread (unless the user sets it), before numpy is first imported: the tools' matrices are small
    # (identify: 10^4 x 5 least squares), and OpenBLAS's pool of spinning threads cost identify on a 60 s log
    # 8 s of CPU for 5.7 s wall against 5 s for 5.2 s with one, and starves other work on a loaded machine.
    for name in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
    from vtol_companion.cli import dispatch

    parser, table = build_parser()
    args = parser.parse_args(argv)
    return dispatch(PROG, args.command, lambda: table[args.command](args))


if __name__ == "__main__":
    sys.exit(main())
