"""Step-response metrics: pure functions on sampled arrays ``(t_s, y)``. The evaluation and the log tools
both use these, so a number in a log summary and in the Monte-Carlo table mean the same thing.

A step from ``r_initial`` to ``r_final`` at ``t_step_s`` is held until ``t_end_s`` (the window). Settling
time (2 % or 5 % band of the step): from the step to the earliest sample after which the window stays in the
band (``nan`` if its last sample is outside). Rise time: 10 % to 90 % of the step (interpolated). Overshoot:
the largest excursion beyond ``r_final`` as a fraction of the step. Steady-state error: the mean error over
the last ``tail_fraction`` of the window (signed). Constraint violations: samples with ``|value| > limit``.
docs/evaluation.md gives the same definitions.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from vtol_companion.errors import ConfigError


@dataclass(frozen=True)
class StepMetrics:
    settling_time_s: float  # 2 % band
    settling_time_5pct_s: float
    rise_time_s: float
    overshoot: float  # fraction of |delta|
    steady_state_error: float  # same unit as y, signed

    def to_dict(self) -> dict[str, float | None]:
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(self).items()}


def _window(t_s, y, t_step_s: float, t_end_s: float | None) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(y, dtype=float)
    if t.ndim != 1 or t.shape != v.shape:
        raise ConfigError(f"metrics: t_s and y must be 1-D arrays of the same length, got {t.shape} and {v.shape}")
    if t.size >= 2 and np.any(np.diff(t) <= 0):
        raise ConfigError("metrics: t_s must be strictly increasing")
    end = math.inf if t_end_s is None else t_end_s
    m = (t >= t_step_s - 1e-12) & (t <= end + 1e-12)
    return t[m], v[m]


def _delta(r_initial: float, r_final: float) -> float:
    d = r_final - r_initial
    if d == 0 or not math.isfinite(d):
        raise ConfigError(f"metrics: step size must be non-zero and finite, got {r_initial!r} -> {r_final!r}")
    return d


def settling_time(
    t_s,
    y,
    r_final: float,
    t_step_s: float,
    *,
    r_initial: float = 0.0,
    band: float = 0.02,
    t_end_s: float | None = None,
) -> float:
    """Time from the step until ``y`` enters and stays within ``band * |delta|`` of ``r_final`` (nan: never)."""
    if not 0 < band < 1:
        raise ConfigError(f"metrics: band must be in (0, 1), got {band!r}")
    tol = band * abs(_delta(r_initial, r_final))
    t, v = _window(t_s, y, t_step_s, t_end_s)
    if t.size == 0:
        return math.nan
    outside = np.nonzero(~(np.abs(v - r_final) <= tol))[0]  # nan counts as outside
    if outside.size == 0:
        return float(t[0] - t_step_s)
    last = outside[-1]
    if last == t.size - 1:
        return math.nan
    return float(t[last + 1] - t_step_s)


def _first_crossing(t: np.ndarray, s: np.ndarray, level: float) -> float:
    """First time the (delta-normalised, increasing) signal s reaches level, interpolated."""
    idx = np.nonzero(s >= level)[0]
    if idx.size == 0:
        return math.nan
    i = idx[0]
    if i == 0:
        return float(t[0])
    s0, s1 = s[i - 1], s[i]
    frac = (level - s0) / (s1 - s0) if s1 != s0 else 0.0
    return float(t[i - 1] + frac * (t[i] - t[i - 1]))


def rise_time(t_s, y, r_final: float, t_step_s: float, *, r_initial: float = 0.0, t_end_s: float | None = None):
    """10-90 % rise time (nan if the response never reaches 90 %)."""
    d = _delta(r_initial, r_final)
    t, v = _window(t_s, y, t_step_s, t_end_s)
    s = (v - r_initial) / d
    return _first_crossing(t, s, 0.9) - _first_crossing(t, s, 0.1)


def overshoot(t_s, y, r_final: float, t_step_s: float, *, r_initial: float = 0.0, t_end_s: float | None = None):
    """Peak excursion beyond the final value in the step's direction, as a fraction of |delta| (>= 0)."""
    d = _delta(r_initial, r_final)
    _, v = _window(t_s, y, t_step_s, t_end_s)
    if v.size == 0:
        return math.nan
    return float(max(0.0, np.nanmax((v - r_final) * math.copysign(1.0, d))) / abs(d))


def steady_state_error(
    t_s, y, r_final: float, t_step_s: float, *, t_end_s: float | None = None, tail_fraction: float = 0.2
) -> float:
    """Mean of y - r_final over the last ``tail_fraction`` of the window (signed)."""
    if not 0 < tail_fraction <= 1:
        raise ConfigError(f"metrics: tail_fraction must be in (0, 1], got {tail_fraction!r}")
    t, v = _window(t_s, y, t_step_s, t_end_s)
    if t.size == 0:
        return math.nan
    t_from = t[-1] - tail_fraction * (t[-1] - t[0])
    return float(np.mean(v[t >= t_from - 1e-12] - r_final))


def count_exceedances(values, limit: float) -> int:
    """Number of samples with |value| > limit (non-finite samples count as exceeding)."""
    v = np.asarray(values, dtype=float)
    return int(np.count_nonzero(~(np.abs(v) <= limit)))


def step_metrics(
    t_s,
    y,
    r_final: float,
    t_step_s: float,
    *,
    r_initial: float = 0.0,
    t_end_s: float | None = None,
    tail_fraction: float = 0.2,
) -> StepMetrics:
    """All step metrics at once."""
    kw = dict(r_initial=r_initial, t_end_s=t_end_s)
    return StepMetrics(
        settling_time_s=settling_time(t_s, y, r_final, t_step_s, band=0.02, **kw),
        settling_time_5pct_s=settling_time(t_s, y, r_final, t_step_s, band=0.05, **kw),
        rise_time_s=rise_time(t_s, y, r_final, t_step_s, **kw),
        overshoot=overshoot(t_s, y, r_final, t_step_s, **kw),
        steady_state_error=steady_state_error(t_s, y, r_final, t_step_s, t_end_s=t_end_s, tail_fraction=tail_fraction),
    )


def find_steps(t: np.ndarray, ref: np.ndarray, min_step: float) -> list[tuple[int, int, float, float]]:
    """[(start index, end index exclusive, from, to)] for each change of ``ref`` by >= min_step.

    NaN (no attitude target) is not a level: a target appearing counts as a step from the response's
    own value at that tick only when the caller provides it; here NaN segments are skipped.
    """
    steps: list[tuple[int, int, float, float]] = []
    n = len(ref)
    change = [k for k in range(1, n)
              if not (math.isnan(ref[k]) and math.isnan(ref[k - 1]))
              and (math.isnan(ref[k]) != math.isnan(ref[k - 1]) or abs(ref[k] - ref[k - 1]) > 1e-12)]
    bounds = [*change, n]
    for i, k in enumerate(change):
        end = bounds[i + 1]
        before, after = ref[k - 1], ref[k]
        if math.isnan(after) or math.isnan(before):
            continue
        if abs(after - before) >= min_step:
            steps.append((k, end, float(before), float(after)))
    return steps
