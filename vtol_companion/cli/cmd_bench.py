"""`vtol-companion bench`: solver, SITL and loop benchmarks, each beside its baseline in the same run."""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import platform
import sys

from vtol_companion import __version__

NAME = "bench"
HELP = "run the benchmarks (MPC solver, MAVLink codec, SITL lockstep, control loop) with their baselines side by side"


def _benches() -> list:
    import vtol_companion.bench as pkg

    return [
        importlib.import_module(f"vtol_companion.bench.{i.name}")
        for i in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda i: i.name)
        if i.name.startswith("bench_")
    ]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.add_argument("--only", default="", help="comma-separated subset of benchmarks to run (solver, codec, sitl, loop)")
    for mod in _benches():
        mod.add_arguments(p)


def run(args: argparse.Namespace) -> int:
    from vtol_companion.errors import ConfigError

    mods = {m.NAME: m for m in _benches()}
    wanted = [w for w in args.only.split(",") if w] or list(mods)
    unknown = [w for w in wanted if w not in mods]
    if unknown:
        raise ConfigError(f"--only: unknown benchmark {unknown[0]!r} (known: {', '.join(mods)})")
    out = {
        "version": __version__,
        "python": sys.version.split()[0],
        "machine": platform.machine(),
        "benchmarks": {},
    }
    for name in wanted:
        if not args.json:
            print(f"== {name}: {mods[name].DESCRIPTION}", file=sys.stderr, flush=True)
        res = mods[name].run(args)
        out["benchmarks"][name] = res
        if not args.json:
            print(mods[name].format_text(res), flush=True)
    if args.json:
        print(json.dumps(out, indent=2))
    return 0
