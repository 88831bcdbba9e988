"""How a run of ``vtol-companion run`` ended, as an exit code a supervisor (systemd, CI, a script) can act on.

The first row of :data:`EXIT_CODES` that applies is the exit code; docs/runtime.md has the same table.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from vtol_companion.runtime.core import MODE_FAILSAFE, MODE_IDLE

EXIT_OK = 0
EXIT_ERROR = 2  # one line on stderr: bad input, or no vehicle / arming refused before control (VtolError)
EXIT_CORE_ERROR = 3
EXIT_LINK_LOST = 4
EXIT_LANDING_TIMEOUT = 5
EXIT_FAILSAFE = 6
EXIT_RECORDER_FAILED = 7
EXIT_AUTOPILOT_DISARMED = 8

STOP_AUTOPILOT_DISARMED = "autopilot_disarmed"  # ControlLoop's stop reason: the autopilot disarmed during control

EXIT_CODES: tuple[tuple[int, str], ...] = (
    (EXIT_CORE_ERROR, "the control core kept raising and the run was ended (stopped by core_error)"),
    (EXIT_LINK_LOST, "the link failed during control (a send or receive error, the TCP peer closed)"),
    (EXIT_LANDING_TIMEOUT, "the landing did not end in a disarm in time"),
    (
        EXIT_AUTOPILOT_DISARMED,
        "the autopilot disarmed the vehicle we armed, during control (a pilot or ground station, or its own"
        " disarm): confirmed by a second HEARTBEAT, after which no motor command but one idle (px4) went out"
        " (stopped by autopilot_disarmed)",
    ),
    (
        EXIT_FAILSAFE,
        "the failsafe flew: stale telemetry (level hover, then the hand-back or idle), the attitude beyond "
        "failsafe.attitude_limit_deg (the hand-back), a core error that recovered, or rotor outputs that did not "
        "follow the commands (no take-off, or in the air the hand-back)",
    ),
    (EXIT_RECORDER_FAILED, "the flight recorder failed (disk full, I/O error, writer process gone)"),
    (EXIT_OK, "the run ended as asked: duration, SIGINT/SIGTERM, or landed"),
)


def exit_code(
    stopped_by: str, modes: Mapping[str, int], link_lost: bool, recorder_stats: Mapping[str, Any] | None
) -> int:
    """The exit code of a run that reached control (errors before it exit with :data:`EXIT_ERROR`)."""
    if stopped_by == "core_error":
        return EXIT_CORE_ERROR
    if link_lost:
        return EXIT_LINK_LOST
    if stopped_by == "landing_timeout":
        return EXIT_LANDING_TIMEOUT
    if stopped_by == STOP_AUTOPILOT_DISARMED:
        return EXIT_AUTOPILOT_DISARMED
    if (
        modes.get(MODE_FAILSAFE, 0)
        or modes.get(MODE_IDLE, 0)
        or stopped_by.startswith("failsafe")
        or stopped_by == "outputs_not_following"
    ):
        return EXIT_FAILSAFE
    if recorder_stats is not None and (recorder_stats.get("failed") or recorder_stats.get("error")):
        return EXIT_RECORDER_FAILED
    return EXIT_OK


def describe(code: int) -> str:
    return next((text for c, text in EXIT_CODES if c == code), f"exit code {code}")
