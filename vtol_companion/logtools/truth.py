"""Step metrics on the vehicle's TRUE body rates, where the log has them, and the hover figures of a flight.

A simulator's ground truth (PX4 SITL: HIL_STATE_QUATERNION, SIH's true attitude and body rates, streamed on
the companion's link) measures control; ATTITUDE's rates are the filtered, noisy gyro (PX4 SITL: std up to
0.1 rad/s in hover, a few ms late), so a 5 % band or an overshoot read on them measures noise. The steps are
those of ``/ctrl/reference`` in the reference phase (the same :func:`~vtol_companion.metrics.find_steps`),
the response is the truth stream on its own receive times, and the metrics are
:func:`vtol_companion.metrics.step_metrics`, the ones of the evaluation and ``vtol-log metrics``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vtol_companion.logtools.flight import AXES, REF_FIELDS, Flight
from vtol_companion.metrics import find_steps, step_metrics
from vtol_companion.topics import TOPIC_COMMAND, TOPIC_REFERENCE

TRUTH_MESSAGE = "HIL_STATE_QUATERNION"
_RATE_FIELDS = {"roll": "rollspeed", "pitch": "pitchspeed", "yaw": "yawspeed"}
SENSOR_LAGS_MS = tuple(range(0, 21))  # ATTITUDE's lag behind the truth is searched over 0..20 ms
SENSOR_LOWPASS_S = 0.06  # the low-frequency share of ATTITUDE's error: its 60 ms running mean (below ~8 Hz)
HOVER_SETTLE_S = 0.5  # a hover tick: reference phase, every rate reference 0, this long after the last change


def _logged_rates(flight: Flight, message: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(receive ns, rows of roll/pitch/yaw rates) of the vehicle's ``message`` frames (ATTITUDE and
    HIL_STATE_QUATERNION name the rates alike), or None when the log has none."""
    topics = [t for t in flight.log.summary()["topics"] if t.endswith(f"/1/{message}")]
    if not topics:
        return None
    rx, rows = [], []
    for _topic, log_ns, _pub, payload in flight.log.messages(topics):
        msg = payload.get("message", payload) if isinstance(payload, dict) else None
        if msg:
            rx.append(log_ns)
            rows.append([msg.get(_RATE_FIELDS[a]) for a in AXES])
    if not rows:
        return None
    return np.asarray(rx, dtype=np.int64), np.asarray(rows, dtype=float)


def truth_rates(flight: Flight) -> dict[str, np.ndarray] | None:
    """{"t_s", "roll", "pitch", "yaw"} from the log's HIL_STATE_QUATERNION frames, or None when it has none.

    Times are receive times in seconds after the first tick (PX4 leaves HIL_STATE_QUATERNION's ``time_usec``
    at 0), so the response includes the link's delay, as the controller sees it."""
    logged = _logged_rates(flight, TRUTH_MESSAGE)
    if logged is None:
        return None
    rx_ns, arr = logged
    # frames drained in one tick share a receive time: keep the newest of each (the stream and the loop both
    # run at about the tick rate, so this drops few)
    keep = np.r_[np.diff(rx_ns) > 0, True]
    arr = arr[keep]
    out = {"t_s": (rx_ns[keep] - flight.t0_ns) / 1e9}
    out.update({a: arr[:, i] for i, a in enumerate(AXES)})
    return out


def _reference(flight: Flight) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Tick times and rate references of the reference phase (all ticks when the log has no phases)."""
    rf = flight.table(TOPIC_REFERENCE)
    t = flight.t_s(TOPIC_REFERENCE)
    keep = np.ones(len(rf), dtype=bool)
    if rf.has("phase"):
        keep = np.array([p in ("fly", "") for p in rf.text("phase")], dtype=bool)
    return t[keep], {a: rf.number(REF_FIELDS[a])[keep] for a in AXES}


def truth_step_results(
    flight: Flight, min_step: float = 0.05, max_hold_s: float | None = None
) -> list[dict[str, Any]] | None:
    """Rate steps measured on the true rates (None without a truth stream in the log); ``max_hold_s`` cuts
    each hold (e.g. to the Table-1 step's 0.5 s)."""
    truth = truth_rates(flight)
    if truth is None:
        return None
    t_ref, refs = _reference(flight)
    out = []
    for axis in AXES:
        for k, end, before, after in find_steps(t_ref, refs[axis], min_step):
            t_step, t_end = float(t_ref[k]), float(t_ref[end - 1])
            if max_hold_s is not None:
                t_end = min(t_end, t_step + max_hold_s)
            sel = (truth["t_s"] >= t_step - 0.05) & (truth["t_s"] <= t_end) & np.isfinite(truth[axis])
            res = step_metrics(truth["t_s"][sel], truth[axis][sel], after, t_step, r_initial=before, t_end_s=t_end)
            out.append(
                {"axis": axis, "kind": "rate", "t_step_s": t_step, "from": before, "to": after,
                 "hold_s": t_end - t_step, "samples": int(sel.sum()), **res.to_dict()}
            )  # fmt: skip
    out.sort(key=lambda s: (s["t_step_s"], s["axis"]))
    return out


def hover_ticks(flight: Flight) -> np.ndarray:
    """Mask over /ctrl/reference ticks: reference phase, all rate references 0, no angle reference (a
    levelling manoeuvre is not hover), settled ``HOVER_SETTLE_S`` after any change of either."""
    rf = flight.table(TOPIC_REFERENCE)
    if not len(rf):
        return np.zeros(0, dtype=bool)
    t = flight.t_s(TOPIC_REFERENCE)
    fly = np.ones(len(t), dtype=bool)
    if rf.has("phase"):
        fly = np.array([p in ("fly", "") for p in rf.text("phase")], dtype=bool)
    rates = np.vstack([rf.number(REF_FIELDS[a]) for a in AXES])
    zero = np.all(rates == 0.0, axis=0)
    angle_names = [f"{a}_rad" for a in AXES if rf.has(f"{a}_rad")]
    angle_set = (
        np.any(np.vstack([np.isfinite(rf.number(n)) for n in angle_names]), axis=0)
        if angle_names
        else np.zeros(len(t), dtype=bool)
    )
    zero &= ~angle_set
    changed = np.r_[True, np.any(np.diff(rates, axis=1) != 0.0, axis=0) | (np.diff(angle_set) != 0)]
    last_change = np.maximum.accumulate(np.where(changed, t, -np.inf))
    return fly & zero & (t - last_change >= HOVER_SETTLE_S)


def hover_figures(flight: Flight) -> dict[str, Any]:
    """Hover ticks with a rotor at a limit (0 or 1), motor-command std, true-rate std (when logged)."""
    mask = hover_ticks(flight)
    cmd = flight.table(TOPIC_COMMAND)
    out: dict[str, Any] = {"hover_ticks": int(mask.sum())}
    if len(cmd) == len(mask) and mask.any():
        c = cmd.vector("motor_cmd_norm")[mask]
        at_limit = np.any((c <= 0.0) | (c >= 1.0), axis=1)
        out["hover_ticks_at_limit"] = int(at_limit.sum())
        out["hover_at_limit_fraction"] = float(at_limit.mean())
        out["hover_cmd_std"] = float(np.mean(np.std(c, axis=0)))
    truth = truth_rates(flight)
    if truth is not None and mask.any():
        t_ref = flight.t_s(TOPIC_REFERENCE)
        idx = np.clip(np.searchsorted(t_ref, truth["t_s"], side="right") - 1, 0, len(mask) - 1)
        sel = mask[idx] & (truth["t_s"] >= t_ref[0])
        out["hover_true_rate_std_radps"] = {a: float(np.nanstd(truth[a][sel])) for a in AXES}
    return out


def sensor_error(flight: Flight) -> dict[str, Any] | None:
    """ATTITUDE's body rates against the truth (None without both): the lag that fits best (ms), and per axis
    the error's std and the std of its ``SENSOR_LOWPASS_S`` running mean. The low-frequency part lies inside
    any rate loop's bandwidth: a loop holds what it measures, so the true rate wanders by about that much and
    no controller can settle the true rate into a tighter band."""
    truth = truth_rates(flight)
    logged = _logged_rates(flight, "ATTITUDE")
    if truth is None or logged is None or len(truth["t_s"]) < 50:
        return None
    t_att = (logged[0] - flight.t0_ns) / 1e9
    att = logged[1]
    inside = (t_att >= truth["t_s"][0] + 0.05) & (t_att <= truth["t_s"][-1])
    t_att, att = t_att[inside], att[inside]
    if len(t_att) < 50:
        return None

    def errors(lag_s: float) -> np.ndarray:
        cols = [att[:, i] - np.interp(t_att - lag_s, truth["t_s"], truth[a]) for i, a in enumerate(AXES)]
        return np.column_stack(cols)

    lag_ms = min(SENSOR_LAGS_MS, key=lambda ms: float(np.nansum(np.nanvar(errors(ms / 1e3), axis=0))))
    e = errors(lag_ms / 1e3)
    dt = float(np.median(np.diff(t_att))) if len(t_att) > 1 else 0.0
    w = max(round(SENSOR_LOWPASS_S / dt), 1) if dt > 0 else 1
    out: dict[str, Any] = {"lag_ms": float(lag_ms), "samples": len(t_att)}
    for i, a in enumerate(AXES):
        ei = e[:, i] - np.nanmean(e[:, i])
        low = np.convolve(ei, np.ones(w) / w, mode="valid")
        out[a] = {"std_radps": float(np.nanstd(ei)), "lowpass_std_radps": float(np.nanstd(low))}
    return out
