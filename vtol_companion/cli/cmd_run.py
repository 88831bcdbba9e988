"""`vtol-companion run`: the deployed controller (fixed-rate MAVLink loop with the flight recorder)."""

from __future__ import annotations

import argparse
import signal
import sys

NAME = "run"
HELP = "run the controller against a vehicle or SITL over MAVLink (SIGINT/SIGTERM end it cleanly)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", metavar="URL", help="udpin:/udpout:/tcp:HOST:PORT or /dev/ttyAMA0,921600")
    p.add_argument("--config", metavar="FILE",
                   help="run config TOML, or a built-in preset by name (default, default-tuning, px4-sih) "
                   "(default: the embedded default.toml)")
    p.add_argument("--controller", choices=("mpc", "lqr"), help="mpc (LQR fallback) or lqr")
    p.add_argument("--rate", type=float, metavar="HZ", help="control rate (default 250)")
    p.add_argument("--output", choices=("hil", "px4", "px4-legacy"), help="motor-command profile")
    p.add_argument("--reference", metavar="SPEC", help='e.g. "roll_rate=0.5@1.0,roll_rate=0@1.5"')
    p.add_argument("--duration", type=float, metavar="S", help="seconds of control (0: until a signal)")
    p.add_argument("--excite", nargs="?", const="all", metavar="AXES",
                   help="identification flight: multisine rate excitation on AXES (default all; e.g. roll,pitch) "
                   "designed from the airframe file, level attitude and altitude held (then: vtol-log identify)")
    p.add_argument("--excite-seed", type=int, metavar="N", help="seed of the excitation's phases (default 0)")
    p.add_argument("--record", metavar="FILE.mcap", help="log file (default: recorder.directory/flight-*.mcap)")
    p.add_argument("--no-record", action="store_true", help="do not record")
    p.add_argument("--airframe", metavar="F", help="airframe name or TOML file")
    p.add_argument("--sysid", type=int, metavar="N", help="vehicle system id (default: learn from HEARTBEAT)")
    p.add_argument(
        "--takeoff-altitude", type=float, metavar="M", help="take off from the ground and climb to M metres first"
    )
    p.add_argument("--land", action="store_true", help="end by descending to the ground and disarming there")
    p.add_argument("--no-arm", action="store_true", help="do not arm/disarm (someone else arms the vehicle)")
    p.add_argument(
        "--no-handback",
        action="store_true",
        help="end with a disarm request only, no hand-back to the autopilot (a test stand; docs/safety.md)",
    )
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key file (docs/signing.md)")
    p.add_argument(
        "--realtime-priority", type=int, metavar="N", help="SCHED_FIFO priority 1-99 of the loop thread (0: normal)"
    )
    p.add_argument("--quiet", action="store_true", help="print only the final summary (no start-up or status lines)")


def config_from_args(args: argparse.Namespace):
    from vtol_companion.runtime.config import load_config, with_overrides

    cfg = load_config(args.config)
    return with_overrides(
        cfg,
        link__connect=args.connect,
        run__controller=args.controller,
        loop__rate_hz=args.rate,
        link__output=args.output,
        run__reference=args.reference,
        run__duration_s=args.duration,
        run__excite=args.excite,
        run__excite_seed=args.excite_seed,
        recorder__path=args.record,
        recorder__enabled=False if args.no_record else None,
        run__airframe=args.airframe,
        link__sysid=args.sysid,
        link__arm=False if args.no_arm else None,
        handback__enabled=False if args.no_handback else None,
        link__signing_key=args.signing_key,
        loop__realtime_priority=args.realtime_priority,
        takeoff__altitude_m=args.takeoff_altitude,
        takeoff__land=True if args.land else None,
    )


def format_summary(result, log_path) -> str:
    s = result.stats.summary()
    lines = [
        f"stopped by {result.stopped_by}: {s['ticks']} ticks, {s['motor_commands']} motor commands, "
        f"{s['deadline_misses']} deadline misses ({100 * s['miss_fraction']:.3f} %)",
        f"jitter |p99| {s['jitter_abs_p99_us']:.0f} us, compute p99 {s['compute_p99_us']:.0f} us, "
        f"rx->tx p99 {s['rx_to_tx_p99_us']:.0f} us, telemetry age p99 {s['telemetry_age_p99_us']:.0f} us",
        "modes: " + ", ".join(f"{k} {v}" for k, v in sorted(s["modes"].items())),
    ]
    if log_path:
        lines.append(f"log: {log_path}")
    return "\n".join(lines)


def format_status(status: dict) -> str:
    """The once-a-second line: mode, ATTITUDE rate, deadline misses, delay estimate, outputs following."""
    hz = status.get("attitude_rate_hz", -1.0)
    delay = status.get("delay_estimate_s")
    return (
        f"mode {status.get('mode') or '-'} | ATTITUDE {f'{hz:.0f} Hz' if hz >= 0 else '-'} | "
        f"misses {status.get('deadline_misses', 0)} | "
        f"delay {f'{1e3 * delay:.1f} ms' if delay is not None and delay >= 0 else '-'} | "
        f"outputs following {status.get('outputs_following', 'unknown')}"
    )


def run(args: argparse.Namespace) -> int:
    from vtol_companion.errors import LinkError
    from vtol_companion.runtime import outcome
    from vtol_companion.runtime.loop_types import RunResult
    from vtol_companion.runtime.session import open_session

    cfg = config_from_args(args)

    def event(msg: str) -> None:
        if not args.quiet:
            print(f"vtol-companion run: {msg}", file=sys.stderr, flush=True)

    def status(st: dict) -> None:
        event(format_status(st))

    session = open_session(cfg, on_event=event, on_status=None if args.quiet else status)
    old = {}

    def on_signal(signum, _frame) -> None:
        session.loop.stop(f"signal {signal.Signals(signum).name}")

    for sig in (signal.SIGINT, signal.SIGTERM):
        old[sig] = signal.signal(sig, on_signal)
    recorder = session.recorder
    link_error = None
    try:
        try:
            result = session.run()
        except LinkError as exc:
            if session.loop.stats.ticks == 0:
                raise  # before control (no vehicle, arming refused): exit 2 with the error line
            link_error = exc
            result = RunResult(session.loop.stats, "link", [])
    finally:
        final = session.close()
        # after close: a writer process reports its final counts when it has finished the log
        rec_stats = recorder.stats() if recorder is not None else None
        for sig, handler in old.items():
            signal.signal(sig, handler)
    print(format_summary(result, final))
    if rec_stats is not None:
        line = f"recorder: {rec_stats.get('written', 0)} messages written, {rec_stats.get('dropped', 0)} dropped"
        if rec_stats.get("error"):
            line += f", FAILED: {rec_stats['error']}"
        print(line)
    code = outcome.exit_code(result.stopped_by, result.stats.modes, link_error is not None, rec_stats)
    if link_error is not None:
        print(f"vtol-companion run: error: {link_error}", file=sys.stderr)
    if code:
        print(f"vtol-companion run: exit {code}: {outcome.describe(code)}", file=sys.stderr)
    return code
