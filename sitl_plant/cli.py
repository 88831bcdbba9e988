"""``vtol-sitl``: run the bundled plant with its MAVLink face on a UDP socket.

Prints exactly one line on stdout when ready (``vtol-sitl: listening on udpin:HOST:PORT seed=N``, with the
real bound port when PORT was 0); everything else goes to stderr. SIGINT/SIGTERM end it with exit 0; a bad
argument prints one ``vtol-sitl: error: ...`` line and exits 2.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
from collections.abc import Callable

from vtol_companion.errors import VtolError

PROG = "vtol-sitl"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse prints the usage block otherwise)
        print(f"{PROG}: error: {message}", file=sys.stderr, flush=True)
        raise SystemExit(2)


def _seconds_to_ns(name: str, value: float, allow_zero: bool = False) -> int:
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise VtolError(f"{name} must be a positive number of seconds, got {value!r}")
    return round(value * 1e9)


def _gyro_noise(text: str) -> tuple[float, ...]:
    """``--gyro-noise``: one std for every axis, or three comma-separated (p, q, r)."""
    parts = [x.strip() for x in str(text).split(",")]
    try:
        values = tuple(float(x) for x in parts)
    except ValueError:
        raise VtolError(f"--gyro-noise must be one number or three (p,q,r) in rad/s, got {text!r}") from None
    if len(values) not in (1, 3):
        raise VtolError(f"--gyro-noise must be one number or three (p,q,r) in rad/s, got {text!r}")
    return values


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Nonlinear multirotor SITL plant with the MAVLink face of a PX4 autopilot.")
    p.add_argument(
        "--listen", default="udpin:127.0.0.1:14560", help="udpin:HOST:PORT (port 0: any) or udpout:HOST:PORT"
    )
    p.add_argument(
        "--airframe", default="f450", help="built-in airframe name (f450, f450-x, px4-sih-quadx) or a TOML file"
    )
    p.add_argument("--physics-rate", type=float, default=1000.0, metavar="HZ", help="RK4 rate (default 1000)")
    p.add_argument(
        "--physics-kernel", choices=("auto", "c", "python"), default="auto",
        help="the RK4's implementation: c (the generated steps compiled with the system C compiler, cached, checked"
        " bit-identical), python (the generated Python) or auto (c where it builds, else python; default)",
    )  # fmt: skip
    p.add_argument("--lockstep", action="store_true", help="advance simulated time per motor command received")
    p.add_argument("--lockstep-period", type=float, default=1 / 250, metavar="S", help="time per command (1/250)")
    p.add_argument(
        "--lockstep-spin", type=float, default=0.0003, metavar="S",
        help="lockstep: poll this long for the next command before sleeping, while the client answers that fast"
        " (a sleeping CPU of a virtual machine wakes slowly); 0: always sleep (0.0003)",
    )  # fmt: skip
    p.add_argument(
        "--clock-rate",
        type=float,
        default=1.0,
        metavar="R",
        help="real time only: simulated seconds per wall second (PX4 SITL's ran at ~0.987; default 1)",
    )
    p.add_argument(
        "--noise",
        type=float,
        default=0.0,
        metavar="STD",
        help="process noise std per physics step (rad/s^2 angular, m/s^2 linear)",
    )
    p.add_argument(
        "--gyro-noise",
        default="0",
        metavar="STD",
        help="reported body-rate noise std per physics step, rad/s: one number, or p,q,r "
        "(PX4 SIH's 0.14,0.07,0.03 per 250 Hz sample are 0.28,0.14,0.06 at 1 kHz)",
    )
    p.add_argument(
        "--gyro-lowpass",
        type=float,
        default=0.0,
        metavar="HZ",
        help="2nd-order low-pass of the reported rates, as PX4's IMU_GYRO_CUTOFF (40 Hz); default 0: off",
    )
    p.add_argument(
        "--attitude-noise", type=float, default=0.0, metavar="STD", help="reported Euler angle noise std, rad"
    )
    p.add_argument(
        "--attitude-drift-tau",
        type=float,
        default=0.0,
        metavar="S",
        help="the reported angles integrate the --gyro-noise, forgotten with this time constant, as an autopilot's "
        "estimate does (the evaluation's px4-sih cell: 3 s); default 0: off",
    )
    p.add_argument(
        "--altitude-drift",
        type=float,
        default=0.0,
        metavar="M_PER_S",
        help="the reported altitude reads high by this much more per second, as an autopilot's baro-driven "
        "estimate drifts (PX4 SITL's EKF2: ~0.1 m/s over a flight); default 0: off",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw (reported on the ready line)")
    p.add_argument(
        "--initial",
        choices=("ground", "hover"),
        default="ground",
        help="on the ground, or held at --altitude (rotors at hover speed) until armed",
    )
    p.add_argument("--altitude", type=float, default=10.0, metavar="M", help="altitude of --initial hover (m)")
    p.add_argument(
        "--disturbance",
        default="",
        metavar="SPEC",
        help="e.g. torque_roll=0.05@1.0,gust_north=3@2.0~1.0 (docs/sitl.md)",
    )
    p.add_argument("--linear-drag", type=float, default=None, metavar="N_PER_MPS", help="override airframe drag")
    p.add_argument(
        "--command-timeout",
        type=float,
        default=0.0,
        metavar="S",
        help="idle the Actuator-Set outputs after S without commands (default 0: never, as PX4)",
    )
    p.add_argument(
        "--profile",
        choices=("any", "hil", "px4", "px4-legacy"),
        default="any",
        help="which motor-command messages are accepted (default: all three)",
    )
    p.add_argument(
        "--signing-key",
        default="",
        metavar="FILE",
        help="MAVLink 2 signing key file (32 bytes, mode 0600): sign everything, obey only signed frames",
    )
    p.add_argument(
        "--allow",
        default="",
        metavar="SYS:COMP[,..]",
        help="only these senders may command (arm, motors, message intervals); * is a wildcard, e.g. 255:*",
    )
    p.add_argument("--quiet", action="store_true", help="no status lines on stderr")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except VtolError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr, flush=True)
        return 2


def _run(args: argparse.Namespace) -> int:
    from sitl_plant.dynamics import PlantConfig
    from sitl_plant.endpoint import parse_endpoint
    from sitl_plant.server import ServerConfig, SitlServer
    from vtol_companion.airframe import load_airframe

    endpoint = parse_endpoint(args.listen)
    airframe = load_airframe(args.airframe)
    if not math.isfinite(args.altitude) or args.altitude <= 0:
        raise VtolError(f"--altitude must be a positive number of metres, got {args.altitude!r}")
    gyro = _gyro_noise(args.gyro_noise)
    noises = (("--noise", args.noise), *(("--gyro-noise", g) for g in gyro), ("--attitude-noise", args.attitude_noise))
    for opt, v in noises:
        if not math.isfinite(v) or v < 0:
            raise VtolError(f"{opt} must be a finite number >= 0, got {v!r}")
    if not math.isfinite(args.gyro_lowpass) or not 0 <= args.gyro_lowpass < args.physics_rate / 2:
        raise VtolError(f"--gyro-lowpass must be >= 0 Hz and below half the physics rate, got {args.gyro_lowpass!r}")
    if args.seed < 0:
        raise VtolError(f"--seed must be >= 0, got {args.seed}")
    if not math.isfinite(args.physics_rate) or args.physics_rate <= 0:
        raise VtolError(f"--physics-rate must be a positive number of Hz, got {args.physics_rate!r}")
    tau, tau_min = args.attitude_drift_tau, 10.0 / args.physics_rate
    if not math.isfinite(tau) or not (tau == 0 or tau >= tau_min):
        raise VtolError(
            f"--attitude-drift-tau must be 0 (off) or at least {tau_min:g} s (10 physics steps), got {tau!r}"
        )
    if not math.isfinite(args.altitude_drift) or abs(args.altitude_drift) > 1.0:
        raise VtolError(f"--altitude-drift must be within +-1 m/s, got {args.altitude_drift!r}")
    plant_config = PlantConfig(
        physics_rate_hz=args.physics_rate,
        process_noise_std=args.noise,
        gyro_noise_std_radps=gyro[0] if len(gyro) == 1 else gyro,
        gyro_lowpass_hz=args.gyro_lowpass,
        attitude_noise_std_rad=args.attitude_noise,
        attitude_drift_tau_s=args.attitude_drift_tau,
        altitude_drift_mps=args.altitude_drift,
        seed=args.seed,
        disturbances=args.disturbance,
        linear_drag=args.linear_drag,
    )
    from vtol_companion.security import AllowList, load_signing_key

    signing_key = load_signing_key(args.signing_key) if args.signing_key else None
    allow = AllowList.parse(args.allow) if args.allow else None
    config = ServerConfig(
        endpoint=endpoint,
        lockstep=args.lockstep,
        lockstep_period_ns=_seconds_to_ns("--lockstep-period", args.lockstep_period),
        lockstep_spin_ns=_seconds_to_ns("--lockstep-spin", args.lockstep_spin, allow_zero=True),
        command_timeout_ns=_seconds_to_ns("--command-timeout", args.command_timeout, allow_zero=True),
        initial=args.initial,
        altitude_m=args.altitude,
        profile=args.profile,
        signing_key=signing_key,
        allow=allow,
        clock_rate=args.clock_rate,
        physics_kernel=args.physics_kernel,
    )
    log = debug_log(args.quiet)
    server = SitlServer(airframe, plant_config, config, log=log)

    stopping = {"flag": False}

    def _stop(signum, _frame):
        stopping["flag"] = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    host, port = server.local_address
    extra = f" udpout={endpoint.host}:{endpoint.port}" if endpoint.mode == "udpout" else ""
    if signing_key is not None:
        extra += f" signing={signing_key.fingerprint_short}"  # the fingerprint only, never the key
    if allow is not None:
        extra += f" allow={allow}"
    mode = "lockstep" if args.lockstep else "realtime"
    print(f"{PROG}: listening on udpin:{host}:{port} seed={args.seed}{extra}", flush=True)
    log(
        f"airframe={airframe.name} physics={args.physics_rate:g}Hz kernel={server.plant.kernel_name} mode={mode}"
        f" initial={args.initial}"
    )
    server.run(lambda: stopping["flag"])
    stats = server.face.stats.as_dict() | server.face.security_stats()
    log("stopped: " + " ".join(f"{k}={v}" for k, v in stats.items()) + f" sim_t={server.plant.t_ns / 1e9:.3f}s")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


def debug_log(quiet: bool) -> Callable[[str], None]:
    """A logger writing ``vtol-sitl: ...`` lines to stderr (silent when quiet)."""
    if quiet:
        return lambda _msg: None

    def log(msg: str) -> None:
        print(f"vtol-sitl: {msg}", file=sys.stderr, flush=True)

    return log
