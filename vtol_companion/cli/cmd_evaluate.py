"""`vtol-companion evaluate`: Monte-Carlo comparison of the MPC and the LQR (the paper's Table 1, Figure 4)."""

from __future__ import annotations

import argparse

NAME = "evaluate"
HELP = "Monte-Carlo comparison of MPC and LQR against the SITL plant (paper Table 1 / Figure 4)"


def _csv(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", type=int, default=100, help="runs per (scenario, axis, controller) (default 100)")
    p.add_argument("--noise", type=float, default=0.2, help="process noise std per physics step (default 0.2)")
    p.add_argument("--step", type=float, default=0.5, help="rate step in rad/s (default 0.5)")
    p.add_argument("--axes", default="roll,pitch,yaw", help="comma-separated subset of roll,pitch,yaw")
    p.add_argument("--controllers", default="mpc,lqr", help="comma-separated subset of mpc,lqr")
    p.add_argument(
        "--scenarios",
        default="table1,constraint",
        help="comma-separated subset of table1,constraint,delay,noise,mismatch (the last three: the real loop)",
    )
    p.add_argument("--seed", type=int, default=0, help="base seed; every run's plant seed derives from it")
    p.add_argument("--airframe", default="f450", help="built-in airframe name or TOML path (default f450)")
    p.add_argument("--plant-airframe", default="", metavar="F",
                   help="the vehicle the plant flies when it differs from --airframe (the controller's file), e.g. "
                   "a test truth against a nominal or identified file")
    p.add_argument("--config", default=None,
                   help="run-config TOML (or a built-in preset: default, default-tuning, px4-sih) whose [controller] "
                   "table is used")
    p.add_argument("--rate", type=float, default=250.0, help="control loop rate in Hz (default 250)")
    p.add_argument("--physics-rate", type=float, default=1000.0, help="plant physics rate in Hz (default 1000)")
    p.add_argument(
        "--solver-time-limit",
        choices=("off", "on"),
        default="off",
        help="apply the MPC's wall-clock time limit in lockstep runs (default off: results depend only on seeds)",
    )
    p.add_argument(
        "--live",
        action="store_true",
        help="fly the delay/noise scenarios in real time over UDP against vtol-sitl (through tools/lossy_proxy.py "
        "for the delay cells) instead of in process; default one worker",
    )
    p.add_argument("--executor", choices=("local", "dask"), default="local", help="local processes or Dask")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address (default: a LocalCluster)")
    p.add_argument("--workers", type=int, default=None, help="parallel workers (default: CPU count)")
    p.add_argument("--out", default=None, help="directory for runs.csv, summary.json, figure4.png, constraint.png")
    p.add_argument("--json", action="store_true", help="print the machine-readable result document")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def _controller_table(path: str | None, airframe: str) -> dict:
    """The controller fields the runs fly: the airframe file's [controller] tuning, then the --config file's
    own [controller] fields on top; {} (the defaults) when neither sets any."""
    import tomllib

    from vtol_companion.airframe import load_airframe
    from vtol_companion.control.config import layered_controller_config
    from vtol_companion.errors import ConfigError
    from vtol_companion.runtime.config import config_text

    table: dict = {}
    if path is not None:
        text, _ = config_text(path)  # a file or a built-in preset
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"--config {path!r}: not valid TOML: {exc}") from exc
        table = data.get("controller", {})
        if not isinstance(table, dict):
            raise ConfigError(f"--config {path!r}: [controller] must be a table, got {table!r}")
    af = load_airframe(airframe)
    if not table and not af.controller_tuning:
        return {}
    return layered_controller_config(af.controller_tuning, af.path or af.name, table).to_dict()  # validated here


def run(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path

    from vtol_companion.airframe import load_airframe
    from vtol_companion.errors import ConfigError
    from vtol_companion.evaluation.campaign import (
        Campaign,
        format_table,
        run_campaign,
        write_csv,
        write_figures,
    )
    from vtol_companion.evaluation.scenarios import CampaignSettings

    load_airframe(args.airframe)  # a bad airframe fails here with one clear line
    if args.plant_airframe:
        load_airframe(args.plant_airframe)
    settings = CampaignSettings(
        airframe=args.airframe,
        plant_airframe=args.plant_airframe,
        rate_hz=args.rate,
        physics_rate_hz=args.physics_rate,
        noise=args.noise,
        step_radps=args.step,
        controller_config=_controller_table(args.config, args.airframe),
        solver_time_limit=args.solver_time_limit == "on",
        live=args.live,
    )
    campaign = Campaign(
        runs=args.runs,
        axes=_csv(args.axes),
        controllers=_csv(args.controllers),
        scenarios=_csv(args.scenarios),
        seed=args.seed,
        settings=settings,
    )
    out = None
    if args.out:
        out = Path(args.out)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--out {args.out!r}: cannot create directory: {exc.strerror}") from exc
    results, summary, elapsed = run_campaign(
        campaign,
        executor=args.executor,
        workers=args.workers if args.workers is not None or not args.live else 1,
        scheduler=args.scheduler,
        progress=not args.no_progress,
    )
    written: list[Path] = []
    if out is not None:
        write_csv(out / "runs.csv", results)
        written.append(out / "runs.csv")
        full = {
            **summary["doc"],
            "detail": summary["detail"],
            "settings": {
                "runs": campaign.runs,
                "seed": campaign.seed,
                "axes": list(campaign.axes),
                "controllers": list(campaign.controllers),
                "scenarios": list(campaign.scenarios),
                "airframe": settings.airframe,
                "plant_airframe": settings.plant_airframe or settings.airframe,
                "rate_hz": settings.rate_hz,
                "physics_rate_hz": settings.physics_rate_hz,
                "noise": settings.noise,
                "step_radps": settings.step_radps,
                "solver_time_limit": settings.solver_time_limit,
                "executor": args.executor,
            },
            "elapsed_s": elapsed,
        }
        (out / "summary.json").write_text(json.dumps(full, indent=2), encoding="utf-8")
        written.append(out / "summary.json")
        written += write_figures(out, results, campaign)  # only the figures its scenarios have
    if args.json:
        print(json.dumps(summary["doc"], indent=2))
    else:
        print(format_table(summary, campaign, elapsed))
        if written:
            print(f"wrote {', '.join(str(p) for p in written)}", file=sys.stderr)
    return 0
