"""A synthetic flight log written through the real recorder and payload builders (no SITL needed).

Roll rate follows a first-order lag (time constant TAU_S) to a 0.5 rad/s step at 1.0 s and back to 0 at
1.5 s; pitch and yaw stay at 0. The MPC falls back to the LQR for 3 ticks at 1.2 s (reason
"mpc:time_limit"). Known answers: the 5 % settling time of a first-order lag is TAU_S * ln(20).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from vtol_companion import topics
from vtol_companion.control.types import Command, Reference, SolveResult, VehicleState
from vtol_companion.recorder import FlightRecorder, open_recorder

RATE_HZ = 250
TAU_S = 0.02
DURATION_S = 2.0
STEP_T_S = 1.0
BACK_T_S = 1.5
T0_NS = 1_700_000_000_000_000_000


def write_synthetic_log(path: Path, *, close: bool = True) -> tuple[Path, FlightRecorder]:
    rec = open_recorder(path, metadata={"run": {"controller": "mpc", "rate_hz": str(RATE_HZ)},
                                         "airframe": {"name": "f450"}},
                         attachments={"config.toml": b"[loop]\nrate_hz = 250\n"})
    rec.start()
    dt = 1.0 / RATE_HZ
    p = 0.0
    mode = ""
    n = int(DURATION_S * RATE_HZ)
    for k in range(n):
        t = k * dt
        tick_ns = T0_NS + round(t * 1e9)
        ref_p = 0.5 if STEP_T_S <= t + 1e-12 < BACK_T_S else 0.0
        # exact discretisation of dp/dt = (ref - p) / tau, applied after the sample (causal)
        state = VehicleState(0.0, 0.0, 0.0, p, 0.0, 0.0, np.full(4, 600.0))
        fallback = 300 <= k < 303
        cmd_mode = "lqr" if fallback else "mpc"
        reason = "mpc:time_limit" if fallback else "ok"
        solve = SolveResult(np.full(4, 3.6e5), ok=not fallback, status="time_limit" if fallback else "solved",
                            iterations=12, solve_time_s=1e-4 * (1 + (k % 7)))
        c = 0.5 + 0.1 * math.sin(2 * math.pi * t)
        cmd = Command(np.full(4, (c * 1100) ** 2), np.full(4, c), cmd_mode, reason, solve)
        rec.raw("rx", bytes([0xFD, 28, 0, 0, k % 256, 1, 1, 30, 0, 0]), tick_ns - 300_000)
        rec.record("/ctrl/state", topics.state_payload(k, state, t_s=t), tick_ns + 50_000, tick_ns)
        rec.record("/ctrl/reference", topics.reference_payload(k, Reference(roll_rate_radps=ref_p), t_s=t),
                   tick_ns + 50_000, tick_ns)
        rec.record("/ctrl/command", topics.command_payload(k, cmd, t_s=t), tick_ns + 50_000, tick_ns)
        rec.record("/ctrl/solve", topics.solve_payload(k, solve, "mpc", t_s=t), tick_ns + 50_000, tick_ns)
        if cmd_mode != mode:
            rec.record("/ctrl/mode", topics.mode_payload(k, cmd_mode, mode, reason, t_s=t), tick_ns + 50_000,
                       tick_ns)
            mode = cmd_mode
        rec.record("/ctrl/loop", topics.loop_payload(k, period_ns=4_000_000, jitter_ns=(k % 5) * 10_000,
                                                       compute_ns=300_000, deadline_miss=k == 100,
                                                       # one late tick (100), and a stall before tick 200 that
                                                       # skipped 4 ticks (each a miss too)
                                                       deadline_misses_total=int(k >= 100) + 4 * int(k >= 200),
                                                       skipped_ticks_total=4 * int(k >= 200), rx_to_tx_ns=400_000,
                                                       rx_frames_total=k + 1), tick_ns + 60_000, tick_ns)
        p = ref_p + (p - ref_p) * math.exp(-dt / TAU_S)
    if close:
        rec.close()
    return path, rec
