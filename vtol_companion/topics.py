"""The controller's log topics: their names and the builders of their payloads (pure: no mcap, no I/O).

The control core, the loop, log replay, the tests and the log tools all use these, so they agree on topic
and field names. Each builder returns a plain dict ready for the recorder's ``record()``. Field names carry
units (docs/conventions.md). ``tick`` is the loop tick index; the tick instant itself is the message's
``publish_time`` (integer ns), and ``log_time`` is when the loop produced the record. The log tools
(``vtol-log``) read exactly these names; extra fields are allowed and ignored by the tools.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vtol_companion.control.types import Command, Reference, SolveResult, VehicleState

# Controller topics; the runtime writes them with the recorder's record().
TOPIC_STATE = "/ctrl/state"
TOPIC_REFERENCE = "/ctrl/reference"
TOPIC_COMMAND = "/ctrl/command"
TOPIC_SOLVE = "/ctrl/solve"
TOPIC_MODE = "/ctrl/mode"
TOPIC_LOOP = "/ctrl/loop"
# Link topics; the runtime loop writes them.
TOPIC_LINK_STATUS = "/link/status"
TOPIC_LINK_COMMAND = "/link/command"
TOPIC_HANDBACK = "/handback"  # vtol_companion.runtime.handback: the hand-back's milestones and their times


def _floats(values: Any) -> list[float]:
    if type(values) is np.ndarray and values.dtype == np.float64 and values.ndim == 1:
        return values.tolist()  # the common case: one numpy call instead of three (the same list)
    return np.asarray(values, dtype=float).ravel().tolist()  # Python floats, ~4x cheaper than float() per value


def _opt(value: float | None) -> float | None:
    return None if value is None else float(value)


def state_payload(tick: int, state: VehicleState, **extra: Any) -> dict[str, Any]:
    """/ctrl/state: what the controller saw (ZYX Euler angles, body FRD rates, estimated rotor speeds)."""
    return {
        "tick": int(tick),
        "roll_rad": float(state.roll_rad),
        "pitch_rad": float(state.pitch_rad),
        "yaw_rad": float(state.yaw_rad),
        "p_radps": float(state.p_radps),
        "q_radps": float(state.q_radps),
        "r_radps": float(state.r_radps),
        "rotor_omega_radps": _floats(state.rotor_omega_radps),
        **extra,
    }


def reference_payload(tick: int, ref: Reference, **extra: Any) -> dict[str, Any]:
    """/ctrl/reference: what the controller was asked for (attitude targets null when not set)."""
    return {
        "tick": int(tick),
        "roll_rate_radps": float(ref.roll_rate_radps),
        "pitch_rate_radps": float(ref.pitch_rate_radps),
        "yaw_rate_radps": float(ref.yaw_rate_radps),
        "thrust_frac": float(ref.thrust_frac),
        "roll_rad": _opt(ref.roll_rad),
        "pitch_rad": _opt(ref.pitch_rad),
        "yaw_rad": _opt(ref.yaw_rad),
        **extra,
    }


def command_payload(tick: int, cmd: Command, **extra: Any) -> dict[str, Any]:
    """/ctrl/command: what was sent (normalised motor commands c in [0, 1] and u = Omega^2).

    When the supervisor ran the MPC this tick, its own outcome is included (``mpc_status``,
    ``mpc_iterations``, ``mpc_solve_time_s``) even when the LQR flew: replay needs the iteration count at
    which a live solve was cut off by the wall-clock time limit to reproduce it exactly.
    """
    out: dict[str, Any] = {
        "tick": int(tick),
        "mode": str(cmd.mode),
        "reason": str(cmd.reason),
        "motor_cmd_norm": _floats(cmd.motor_cmd_norm),
        "u_radps2": _floats(cmd.u_radps2),
        "clamped": bool(cmd.clamped),
    }
    mpc = cmd.extra.get("mpc") if isinstance(cmd.extra, dict) else None
    if isinstance(mpc, SolveResult):
        out["mpc_status"] = str(mpc.status)
        out["mpc_iterations"] = int(mpc.iterations)
        out["mpc_solve_time_s"] = float(mpc.solve_time_s)
    if isinstance(cmd.extra, dict) and cmd.extra.get("fault"):
        out["fault"] = str(cmd.extra["fault"])
    out.update(extra)
    return out


def solve_payload(tick: int, solve: SolveResult, controller: str, **extra: Any) -> dict[str, Any]:
    """/ctrl/solve: one controller evaluation (status, iterations, solver-reported time, cost, slack)."""
    return {
        "tick": int(tick),
        "controller": str(controller),
        "status": str(solve.status),
        "ok": bool(solve.ok),
        "iterations": int(solve.iterations),
        "solve_time_s": float(solve.solve_time_s),
        "cost": float(solve.cost),
        "slack_max": float(solve.slack_max),
        **extra,
    }


def mode_payload(tick: int, mode: str, previous: str, reason: str, **extra: Any) -> dict[str, Any]:
    """/ctrl/mode: written at the first tick and at every switch (mpc, lqr, failsafe, idle, ...)."""
    return {"tick": int(tick), "mode": str(mode), "previous": str(previous), "reason": str(reason), **extra}


def loop_payload(tick: int, *, period_ns: int, jitter_ns: int, compute_ns: int, deadline_miss: bool,
                 deadline_misses_total: int, rx_to_tx_ns: int | None, rx_frames_total: int,
                 **extra: Any) -> dict[str, Any]:
    """/ctrl/loop: per-tick timing. ``rx_frames_total`` = rx frames consumed up to and including this tick,
    in ``/mavlink/rx`` order, so replay can feed each tick exactly the frames the loop saw."""
    return {
        "tick": int(tick),
        "period_ns": int(period_ns),
        "jitter_ns": int(jitter_ns),
        "compute_ns": int(compute_ns),
        "deadline_miss": bool(deadline_miss),
        "deadline_misses_total": int(deadline_misses_total),
        "rx_to_tx_ns": None if rx_to_tx_ns is None else int(rx_to_tx_ns),
        "rx_frames_total": int(rx_frames_total),
        **extra,
    }
