"""`vtol-log plot FILE [-o PNG]`: rates against references, motor commands, attitude with its bounds, solve
time and the mode timeline, on shared time axes (seconds after the first tick)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from vtol_companion.errors import LogError
from vtol_companion.logtools.flight import (
    AXES,
    RATE_FIELDS,
    REF_FIELDS,
    Flight,
    require_controller_topics,
)
from vtol_companion.topics import TOPIC_COMMAND, TOPIC_MODE, TOPIC_REFERENCE, TOPIC_SOLVE, TOPIC_STATE

_AXIS_COLOURS = {"roll": "tab:blue", "pitch": "tab:orange", "yaw": "tab:green"}
_MODE_COLOURS = {"mpc": "tab:blue", "lqr": "tab:orange", "failsafe": "tab:red"}


def _mode_segments(flight: Flight) -> list[tuple[float, float, str]]:
    """Contiguous (start_s, end_s, mode) runs, from the per-tick commands (else from the switch events)."""
    cmd = flight.table(TOPIC_COMMAND)
    if len(cmd) and cmd.has("mode"):
        t = flight.t_s(TOPIC_COMMAND)
        modes = cmd.text("mode")
        dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    else:
        t = flight.t_s(TOPIC_MODE)
        modes = flight.table(TOPIC_MODE).text("mode")
        dt = 0.0
    end = (flight.end_ns - flight.t0_ns) * 1e-9
    segs: list[tuple[float, float, str]] = []
    for i, (ti, m) in enumerate(zip(t.tolist(), modes, strict=True)):
        if segs and segs[-1][2] == m:
            continue
        if segs:
            segs[-1] = (segs[-1][0], ti, segs[-1][2])
        segs.append((ti, end + dt if i == len(modes) - 1 else ti, m))
    if segs:
        segs[-1] = (segs[-1][0], max(end + dt, segs[-1][0]), segs[-1][2])
    return segs


def plot_flight(flight: Flight, out: Path, title: str | None = None) -> Path:
    require_controller_topics(flight, "plot")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(5, 1, figsize=(11, 12), sharex=True,
                            gridspec_kw={"height_ratios": [3, 2, 2, 1.5, 0.8]})
    ax_rate, ax_cmd, ax_att, ax_solve, ax_mode = axs

    st, rf = flight.table(TOPIC_STATE), flight.table(TOPIC_REFERENCE)
    t_st, t_rf = flight.t_s(TOPIC_STATE), flight.t_s(TOPIC_REFERENCE)
    for axis in AXES:
        c = _AXIS_COLOURS[axis]
        if len(st):
            ax_rate.plot(t_st, st.number(RATE_FIELDS[axis]), color=c, lw=1.2, label=f"{axis} rate")
        if len(rf):
            ax_rate.step(t_rf, rf.number(REF_FIELDS[axis]), where="post", color=c, lw=1.0, ls="--",
                         label=f"{axis} rate ref")
    ax_rate.set_ylabel("body rate [rad/s]")
    ax_rate.legend(ncol=3, fontsize=8, loc="upper right")
    ax_rate.grid(alpha=0.3)

    cmd = flight.table(TOPIC_COMMAND)
    if len(cmd):
        c = cmd.vector("motor_cmd_norm")
        t_cmd = flight.t_s(TOPIC_COMMAND)
        for i in range(c.shape[1]):
            ax_cmd.step(t_cmd, c[:, i], where="post", lw=1.0, label=f"motor {i + 1}")
        ax_cmd.legend(ncol=max(c.shape[1], 1), fontsize=8, loc="upper right")
    ax_cmd.set_ylabel("motor cmd c [0..1]")
    ax_cmd.set_ylim(-0.05, 1.05)
    ax_cmd.grid(alpha=0.3)

    lim_deg = math.degrees(flight.attitude_max_rad)
    if len(st):
        for axis in AXES:
            ax_att.plot(t_st, np.degrees(st.number(f"{axis}_rad")), color=_AXIS_COLOURS[axis], lw=1.0, label=axis)
    for sign in (1, -1):
        ax_att.axhline(sign * lim_deg, color="k", ls=":", lw=1.0)
    ax_att.text(0.0, lim_deg, f" ±{lim_deg:.0f}° limit", va="top", fontsize=8, transform=ax_att.get_yaxis_transform())
    ax_att.set_ylabel("attitude [deg]")
    ax_att.legend(ncol=3, fontsize=8, loc="upper right")
    ax_att.grid(alpha=0.3)

    if len(cmd) and cmd.has("mpc_solve_time_s"):
        # The MPC's own solve every tick (also while the LQR flew); failed solves (time-outs) in red.
        t_cmd = flight.t_s(TOPIC_COMMAND)
        ms = cmd.number("mpc_solve_time_s") * 1e3
        ok = np.array([s == "solved" for s in cmd.text("mpc_status")])
        ax_solve.plot(t_cmd[ok], ms[ok], ".", ms=2, color=_MODE_COLOURS["mpc"], label="MPC solve")
        if (~ok).any():
            ax_solve.plot(t_cmd[~ok], ms[~ok], "x", ms=4, color="tab:red", label="MPC solve failed")
        ax_solve.legend(fontsize=8, loc="upper right")
    else:
        solve = flight.table(TOPIC_SOLVE)
        if len(solve):
            t_sv = flight.t_s(TOPIC_SOLVE)
            ms = solve.number("solve_time_s") * 1e3
            ctrls = solve.text("controller") if solve.has("controller") else [""] * len(solve)
            for ctrl in sorted(set(ctrls)):
                idx = np.array([i for i, c in enumerate(ctrls) if c == ctrl])
                ax_solve.plot(t_sv[idx], ms[idx], ".", ms=2, color=_MODE_COLOURS.get(ctrl), label=ctrl or "solve")
            ax_solve.legend(fontsize=8, loc="upper right")
    ax_solve.set_ylabel("solve [ms]")
    ax_solve.set_yscale("symlog", linthresh=0.1)  # sub-ms solves and multi-ms stalls on one axis
    ax_solve.grid(alpha=0.3)

    segs = _mode_segments(flight)
    names = sorted({m for *_x, m in segs})
    for start, end, m in segs:
        ax_mode.broken_barh([(start, max(end - start, 1e-6))], (0, 1), color=_MODE_COLOURS.get(m, "tab:gray"))
    from matplotlib.patches import Patch

    ax_mode.legend(handles=[Patch(color=_MODE_COLOURS.get(m, "tab:gray"), label=m) for m in names],
                   ncol=max(len(names), 1), fontsize=8, loc="upper right")
    ax_mode.set_ylim(0, 1.6)
    ax_mode.set_yticks([])
    ax_mode.set_ylabel("mode")
    ax_mode.set_xlabel("time since first tick [s]")

    fig.suptitle(title or f"{flight.log.path.name}" + ("  (TRUNCATED log)" if flight.log.truncated else ""))
    fig.tight_layout()
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=110)
    except OSError as exc:
        raise LogError(f"cannot write {out}: {exc.strerror or exc}") from exc
    finally:
        plt.close(fig)
    return out
