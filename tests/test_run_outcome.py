"""The exit codes of `vtol-companion run` (vtol_companion.runtime.outcome) and its status line."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from vtol_companion.cli.cmd_run import format_status
from vtol_companion.runtime import outcome as o

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("stopped_by", "modes", "link_lost", "rec", "code"),
    [
        ("duration", {"mpc": 10}, False, {"failed": False, "error": None}, o.EXIT_OK),
        ("signal SIGTERM", {"lqr": 10}, False, None, o.EXIT_OK),
        ("landed", {"mpc": 10}, False, None, o.EXIT_OK),
        ("duration", {"mpc": 10, "failsafe": 3}, False, None, o.EXIT_FAILSAFE),
        ("duration", {"mpc": 10, "idle": 3}, False, None, o.EXIT_FAILSAFE),
        ("core_error", {"failsafe": 600}, False, None, o.EXIT_CORE_ERROR),
        ("link", {"mpc": 10}, True, None, o.EXIT_LINK_LOST),
        ("landing_timeout", {"mpc": 10}, False, None, o.EXIT_LANDING_TIMEOUT),
        ("duration", {"mpc": 10}, False, {"failed": True, "error": "ENOSPC"}, o.EXIT_RECORDER_FAILED),
        ("duration", {"mpc": 10, "failsafe": 1}, False, {"failed": True, "error": "x"}, o.EXIT_FAILSAFE),
        ("failsafe: attitude beyond 60 deg for 0.1 s (roll 94)", {"mpc": 10}, False, None, o.EXIT_FAILSAFE),
        ("outputs_not_following", {"lqr": 250}, False, None, o.EXIT_FAILSAFE),
        ("autopilot_disarmed", {"mpc": 10, "failsafe": 2}, False, None, o.EXIT_AUTOPILOT_DISARMED),
        ("autopilot_disarmed", {"mpc": 10}, False, {"failed": True, "error": "x"}, o.EXIT_AUTOPILOT_DISARMED),
    ],
)
def test_exit_code_is_the_first_row_that_applies(stopped_by, modes, link_lost, rec, code):
    assert o.exit_code(stopped_by, modes, link_lost, rec) == code


def test_every_exit_code_is_documented_in_the_runtime_doc():
    doc = (ROOT / "docs/runtime.md").read_text(encoding="utf-8")
    documented = {int(c) for c in re.findall(r"^\| `(\d+)` \|", doc, flags=re.M)}
    assert documented == {c for c, _ in o.EXIT_CODES} | {o.EXIT_ERROR, 130}


def test_status_line_says_mode_rate_misses_delay_and_outputs():
    line = format_status(
        {"mode": "mpc", "attitude_rate_hz": 249.6, "deadline_misses": 3, "delay_estimate_s": 0.0121,
         "outputs_following": "yes"}
    )  # fmt: skip
    assert line == "mode mpc | ATTITUDE 250 Hz | misses 3 | delay 12.1 ms | outputs following yes"
    assert format_status({"attitude_rate_hz": -1.0}) == (
        "mode - | ATTITUDE - | misses 0 | delay - | outputs following unknown"
    )


@pytest.mark.parametrize("result", ["TEMPORARILY_REJECTED", "DENIED"])  # the SITL says the first, as PX4 does
def test_the_demo_reports_the_sitls_refused_disarm_once_and_not_as_an_error(result):
    from vtol_companion.runtime.demo import _demo_event

    said: list[str] = []
    refused = f"MAV_CMD_COMPONENT_ARM_DISARM: MAV_RESULT_{result}"
    for msg in ("armed", refused, f"disarm: {refused}", "disarm failed: link down"):
        _demo_event("mpc", msg, said.append)
    assert said == [
        "mpc: armed",
        "mpc: flight done; the SITL refuses a disarm in the air (as PX4 does) and is stopped instead",
        "mpc: disarm failed: link down",
    ]
