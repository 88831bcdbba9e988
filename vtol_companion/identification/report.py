"""``vtol-log identify``: log -> identification -> report (text or JSON) and the identified airframe file."""

from __future__ import annotations

import time
from pathlib import Path

from vtol_companion.airframe import Airframe, load_airframe
from vtol_companion.identification.data import load_flight_data
from vtol_companion.identification.estimator import IdentificationResult, identify
from vtol_companion.identification.writer import hub_damping, identified_airframe_toml


def _T(a: Airframe) -> float:
    return a.k_thrust_N_per_radps2 * a.omega_max_radps**2


def _Q(a: Airframe) -> float:
    return a.k_torque_Nm_per_radps2 * a.omega_max_radps**2 or float("nan")


# (quantity key, label, starting-file value getter) in report order
_ROWS = (
    ("thrust_scale", "thrust scale k_T*omega_max^2", _T),
    ("k_thrust", "k_thrust", lambda a: a.k_thrust_N_per_radps2),
    ("I_xx", "inertia I_xx", lambda a: a.inertia[0, 0]),
    ("I_yy", "inertia I_yy", lambda a: a.inertia[1, 1]),
    ("I_zz", "inertia I_zz", lambda a: a.inertia[2, 2]),
    ("I_xx_over_T", "I_xx / (k_T omega_max^2)", lambda a: a.inertia[0, 0] / _T(a)),
    ("I_yy_over_T", "I_yy / (k_T omega_max^2)", lambda a: a.inertia[1, 1] / _T(a)),
    ("I_zz_over_Q", "I_zz / (k_Q omega_max^2)", lambda a: a.inertia[2, 2] / _Q(a)),
    ("k_torque", "k_torque", lambda a: a.k_torque_Nm_per_radps2),
    ("k_torque_over_k_thrust", "k_Q / k_T", lambda a: a.k_torque_Nm_per_radps2 / a.k_thrust_N_per_radps2),
    ("rotor_time_constant", "rotor time constant tau", lambda a: a.rotor_time_constant_s),
    ("rotor_inertia", "rotor inertia I_r", lambda a: a.rotor_inertia_kgm2),
    ("damping_roll", "angular damping roll", lambda a: hub_damping(a)[0] + a.angular_damping_Nm_per_radps),
    ("damping_pitch", "angular damping pitch", lambda a: hub_damping(a)[1] + a.angular_damping_Nm_per_radps),
    ("damping_yaw", "angular damping yaw", lambda a: hub_damping(a)[2] + a.angular_damping_Nm_per_radps),
    ("linear_drag", "linear drag (vertical)", lambda a: a.linear_drag_N_per_mps),
    ("torque_offset_roll", "torque offset roll", lambda a: 0.0),
    ("torque_offset_pitch", "torque offset pitch", lambda a: 0.0),
    ("torque_offset_yaw", "torque offset yaw", lambda a: 0.0),
)


def format_report(result: IdentificationResult, start: Airframe, out: Path | None) -> str:
    lines = [f"identified from {result.source}: {result.duration_s:.1f} s at {result.rate_hz:g} Hz, "
             f"starting file {start.name} ({result.elapsed_s:.1f} s)",
             f"{'quantity':30s} {'value':>12s} {'±1 sigma':>10s} {'rel':>8s} {'start file':>12s}  unit"]
    for key, label, start_value in _ROWS:
        q = result.quantities[key]
        flag = "" if q.identified else "  (not determined by this flight)"
        lines.append(f"{label:30s} {q.value:12.5g} {q.sigma:10.3g} {100 * q.rel_sigma:7.2f}% "
                     f"{start_value(start):12.5g}  {q.unit}{flag}")
    lines.append(f"{'loop round-trip delay':30s} {1e3 * result.delay_s:12.3f} {1e3 * result.delay_sigma_s:10.3g} "
                 f"{'':8s} {'':12s}  ms -> [controller] delay_ticks = {result.delay_ticks}")
    lines.append("fit residuals (windows of telemetry): " + "; ".join(
        f"{f.equation} rms {f.rms:.3g} {f.unit}, VAF {f.vaf_percent:.2f} % ({f.windows})" for f in result.fits))
    lines.append("the angular damping's start-file value is what its hub force (k_hub) gives at hover plus its "
                 "angular_damping (copied into the identified file, not fitted); the airframe format has no field "
                 "for torque offsets")
    lines.extend(result.notes)
    if out is not None:
        lines.append(f"wrote {out}")
    return "\n".join(lines)


def run_identify(log, *, airframe: str | None, out: Path | None, window_s: float,
                 trust: str = "auto", lag_on: str = "speed") -> tuple[IdentificationResult, Airframe, Path | None]:
    """Identify the log's airframe and write the file (``out`` None: do not write)."""
    t0 = time.perf_counter()
    start = load_airframe(airframe) if airframe else None
    data = load_flight_data(log, start)
    result = identify(data, window_s=window_s, trust=trust, lag_on=lag_on)
    text, _ = identified_airframe_toml(result, data.airframe, data.airframe_toml, Path(str(log.path)).name)
    result.elapsed_s = time.perf_counter() - t0
    if out is not None:
        out.write_text(text, encoding="utf-8")
    return result, data.airframe, out
