"""Process helpers shared by the tests that kill controllers and their recorder's writer process."""

from __future__ import annotations

from pathlib import Path


def gone(pid: int) -> bool:
    """True when pid no longer runs (exited, or a zombie waiting for its reaper)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return True
    return state in ("Z", "X")


def run_exit_code_for(log_path: Path) -> int:
    """The exit code `vtol-companion run` must have given for the flight in this log, when the run ended by
    its duration or a signal: 6 (failsafe) if the log shows the failsafe flying (on a loaded machine a stall
    longer than the telemetry timeout can do that on a clean link), else 0."""
    from vtol_companion.recorder import open_log
    from vtol_companion.runtime.outcome import EXIT_FAILSAFE, EXIT_OK

    modes = {p["mode"] for *_t, p in open_log(log_path).messages(["/ctrl/mode"])}
    return EXIT_FAILSAFE if modes & {"failsafe", "idle"} else EXIT_OK


def hover_pwm_us(airframe: str = "f450") -> float:
    """The PWM the SITL reports (as PX4 would) for the hover rotor command: the airframe's command mapping of c
    (its ``[output]`` table), then PX4's 1500 + 500 v."""
    import numpy as np

    from vtol_companion.airframe import load_airframe
    from vtol_companion.motor_output import px4_pwm_us

    af = load_airframe(airframe)
    c = af.hover_omega_radps / af.omega_max_radps
    return float(px4_pwm_us(af.output.values(np.array([c])))[0])
