"""`vtol-companion demo`: MPC and LQR fly 0.5 rad/s rate steps against the bundled SITL over UDP loopback."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

NAME = "demo"
HELP = "start the bundled SITL, fly roll/pitch/yaw rate steps with MPC and LQR, record MCAP, print metrics, plot"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="out", metavar="DIR", help="output directory (default ./out)")
    p.add_argument("--rate", type=float, default=250.0, metavar="HZ", help="control rate (default 250)")
    p.add_argument("--controllers", default="mpc,lqr", help="comma-separated, in flight order (default mpc,lqr)")
    p.add_argument("--seed", type=int, default=0, help="SITL seed (default 0)")
    p.add_argument("--realtime", action="store_true",
                   help="fly vtol-sitl in real time (the loop a companion flies) instead of in lockstep")
    p.add_argument("--link-delay-ms", type=float, default=0.0, metavar="MS",
                   help="through tools/lossy_proxy.py with this delay each way (implies --realtime)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args: argparse.Namespace) -> int:
    from vtol_companion.errors import ConfigError
    from vtol_companion.runtime.demo import format_table, run_demo

    ctrls = tuple(c for c in args.controllers.split(",") if c)
    bad = [c for c in ctrls if c not in ("mpc", "lqr")]
    if bad or not ctrls:
        raise ConfigError(f"--controllers: {bad[0] if bad else args.controllers!r} is not mpc or lqr")
    if not 10 <= args.rate <= 2000:
        raise ConfigError(f"--rate: {args.rate} Hz out of range [10, 2000]")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {args.out!r}: cannot create directory: {exc.strerror or exc}") from exc

    def event(msg: str) -> None:
        if not args.quiet:
            print(f"vtol-companion demo: {msg}", file=sys.stderr, flush=True)

    if not 0.0 <= args.link_delay_ms <= 100.0:
        raise ConfigError(f"--link-delay-ms: {args.link_delay_ms} out of range [0, 100]")
    res = run_demo(out, rate_hz=args.rate, controllers=ctrls, seed=args.seed, on_event=event,
                   realtime=args.realtime, link_delay_ms=args.link_delay_ms)
    if args.json:
        print(json.dumps(res, indent=2, default=float))
        return 0
    print(format_table(res["rows"]))
    for ctrl, s in res["loop"].items():
        print(
            f"{ctrl}: {s['ticks']} ticks, {s['deadline_misses']} deadline misses, jitter |p99| "
            f"{s['jitter_abs_p99_us']:.0f} us, compute p99 {s['compute_p99_us']:.0f} us, modes {s['modes']}"
        )
    for ctrl, path in res["logs"].items():
        print(f"log ({ctrl}): {path}")
    print(f"plot: {res['png']}")
    return 0
