"""The identified airframe file: the starting file with every identified value replaced and sourced.

Each replaced value's ``source`` reads ``identified from LOG (+-sigma unit, rel %)``; every other value and
source is copied from the starting file (``angular_damping`` too: the fit's damping is reported in the header
comment, not written; the ``[output]`` and ``[controller]`` tables as they stand). What the format has no
field for (the loop delay, torque offsets) goes there as well.
The text is parsed back by the airframe loader before it is returned, so a file that would not load is never
written.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

from vtol_companion.airframe import Airframe, parse_airframe
from vtol_companion.errors import ConfigError
from vtol_companion.identification.estimator import IdentificationError, IdentificationResult, Quantity

_SCALAR_ORDER = ("mass", "k_thrust", "k_torque", "k_hub", "rotor_inertia", "rotor_time_constant", "omega_max",
                 "attitude_max", "linear_drag")
_UNITS = {"mass": "kg", "k_thrust": "N/(rad/s)^2", "k_torque": "N*m/(rad/s)^2", "k_hub": "N/((rad/s)*(m/s))",
          "rotor_inertia": "kg*m^2", "rotor_time_constant": "s", "omega_max": "rad/s", "attitude_max": "deg",
          "linear_drag": "N/(m/s)"}


def _tables_from_airframe(af: Airframe) -> dict[str, Any]:
    """The TOML structure of an airframe known only as values (its file text is not available)."""
    vals = {"mass": af.mass_kg, "k_thrust": af.k_thrust_N_per_radps2, "k_torque": af.k_torque_Nm_per_radps2,
            "k_hub": af.k_hub_N_per_radps_mps, "rotor_inertia": af.rotor_inertia_kgm2,
            "rotor_time_constant": af.rotor_time_constant_s, "omega_max": af.omega_max_radps,
            "attitude_max": float(__import__("math").degrees(af.attitude_max_rad)),
            "linear_drag": af.linear_drag_N_per_mps}
    src = af.sources
    out: dict[str, Any] = {"airframe": {"name": af.name, "description": af.description, "layout": af.layout}}
    for k in _SCALAR_ORDER:
        out[k] = {"value": vals[k], "unit": _UNITS[k], "source": src.get(k, f"copied from {af.name}")}
    if af.angular_damping_Nm_per_radps:
        out["angular_damping"] = {"value": af.angular_damping_Nm_per_radps, "unit": "N*m/(rad/s)",
                                  "source": src.get("angular_damping", f"copied from {af.name}")}
    if af.controller_tuning:
        out["controller"] = dict(af.controller_tuning)
    out["inertia"] = {"value": [list(r) for r in af.inertia_kgm2], "unit": "kg*m^2",
                      "source": src.get("inertia", f"copied from {af.name}")}
    out["rotor"] = [{"position": list(r.position_m_frd), "unit": "m", "spin": r.spin,
                     "source": f"copied from {af.name}"} for r in af.rotors]
    return out


def _source(q: Quantity, log_name: str, extra: str = "") -> str:
    text = f"identified from {log_name} (±{q.sigma:.3g} {q.unit}, {100 * q.rel_sigma:.2f} %)"
    if q.note.startswith("trusted"):
        text += f"; {q.note}"
    elif not q.identified:
        text += "; weakly determined by this flight, held near the starting file's value by the fit's prior"
    return text + (f"; {extra}" if extra else "")


def _s(v: str) -> str:
    return json.dumps(v, ensure_ascii=False)  # a TOML basic string


def _toml_scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return _s(v)
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_scalar(x) for x in v) + "]"
    raise IdentificationError(f"cannot copy {v!r} from the starting file's [output] or [controller] table")


def _render(d: dict[str, Any], header: list[str]) -> str:
    lines = [f"# {h}" if h else "#" for h in header]
    a = d["airframe"]
    lines += ["[airframe]", f"name = {_s(a['name'])}", f"description = {_s(a['description'])}",
              f"layout = {_s(a['layout'])}", ""]
    for k in ("mass", "inertia", *_SCALAR_ORDER[1:]):
        t = d[k]
        value = t["value"]
        vtext = "[" + ", ".join("[" + ", ".join(repr(float(x)) for x in row) + "]" for row in value) + "]" \
            if k == "inertia" else repr(float(value))
        lines += [f"[{k}]", f"value = {vtext}", f"unit = {_s(t['unit'])}", f"source = {_s(t['source'])}", ""]
    if "angular_damping" in d:  # optional; copied (the fit's damping is too loose to write, see identify)
        t = d["angular_damping"]
        lines += ["[angular_damping]", f"value = {float(t['value'])!r}", f"unit = {_s(t['unit'])}",
                  f"source = {_s(t['source'])}", ""]
    if "output" in d:  # the command mapping, copied as it stands
        lines.append("[output]")
        for k, v in d["output"].items():
            lines.append(f"{k} = {_toml_scalar(v)}")
        lines.append("")
    if "controller" in d:  # the vehicle's controller tuning, copied as it stands (it is not identified)
        lines.append("[controller]")
        for k, v in d["controller"].items():
            lines.append(f"{k} = {_toml_scalar(v)}")
        lines.append("")
    for r in d["rotor"]:
        pos = ", ".join(repr(float(x)) for x in r["position"])
        lines += ["[[rotor]]", f"position = [{pos}]", f"unit = {_s(r['unit'])}", f"spin = {_s(r['spin'])}",
                  f"source = {_s(r['source'])}", ""]
    return "\n".join(lines)


def hub_damping(af: Airframe) -> tuple[float, float, float]:
    """The angular damping (N*m/(rad/s)) the hub-force model of ``af`` gives at hover, per axis."""
    w = af.k_hub_N_per_radps_mps * af.hover_omega_radps
    x2 = sum(r.position_m_frd[0] ** 2 for r in af.rotors)
    y2 = sum(r.position_m_frd[1] ** 2 for r in af.rotors)
    z2 = sum(r.position_m_frd[2] ** 2 for r in af.rotors)
    return w * z2, w * z2, w * (x2 + y2)


def identified_airframe_toml(result: IdentificationResult, start: Airframe, start_text: str = "",
                             log_name: str = "") -> tuple[str, Airframe]:
    """(TOML text, the Airframe the loader makes of it) for the identified values on top of ``start``."""
    log_name = log_name or Path(result.source).name
    d = tomllib.loads(start_text) if start_text else _tables_from_airframe(start)
    q = result.quantities
    ident = q["I_xx"], q["I_yy"], q["I_zz"]
    inertia = [list(map(float, row)) for row in d["inertia"]["value"]]
    for i, qi in enumerate(ident):
        inertia[i][i] = qi.value
    d["inertia"]["value"] = inertia
    d["inertia"]["source"] = (
        f"identified from {log_name} (±{ident[0].sigma:.3g}, ±{ident[1].sigma:.3g}, "
        f"±{ident[2].sigma:.3g} kg*m^2; {', '.join(f'{100 * x.rel_sigma:.2f} %' for x in ident)}): the diagonal"
        + ("" if all(x.identified for x in ident) else
           "; I_zz weakly determined by this flight (its ratio to k_torque is not), held near the starting file's")
        + "; products of inertia copied from the starting file")
    d["k_thrust"].update(value=q["k_thrust"].value,
                         source=_source(q["thrust_scale"], log_name, "from the thrust scale k_T*omega_max^2 = "
                                        f"{q['thrust_scale'].value:.4g} N with omega_max and the mass of the file"))
    d["k_torque"].update(value=q["k_torque"].value, source=_source(q["k_torque"], log_name))
    d["rotor_time_constant"].update(value=q["rotor_time_constant"].value,
                                    source=_source(q["rotor_time_constant"], log_name))
    # always the fit's value, determined or not: the controllers use I_r/I_zz, and the fit keeps that ratio
    # right even where it cannot say which of the two is off
    d["rotor_inertia"].update(value=q["rotor_inertia"].value, source=_source(q["rotor_inertia"], log_name))
    if q["linear_drag"].identified and q["linear_drag"].value > 0:
        d["linear_drag"].update(value=q["linear_drag"].value, source=_source(q["linear_drag"], log_name))
    d["airframe"]["name"] = f"{start.name}-identified"
    d["airframe"]["description"] = f"{start.description}; parameters identified from {log_name}"
    header = [
        f"{start.name} identified from {log_name} ({result.duration_s:.1f} s at {result.rate_hz:g} Hz) by "
        "vtol-log identify;",
        "values without 'identified from' in their source are copied from the starting file.",
        f"Loop round-trip delay: {1e3 * result.delay_s:.2f} ms (±{1e3 * result.delay_sigma_s:.2f}) -> run config "
        f"[controller] delay_ticks = {result.delay_ticks} (not an airframe field).",
    ]
    text = _render(d, header) + "\n"
    hub = hub_damping(parse_airframe(text, origin="identified"))
    for axis, d_hub in zip(("roll", "pitch", "yaw"), hub, strict=True):
        qd = q[f"damping_{axis}"]
        if qd.identified:
            header.append(f"Linear angular damping {axis}: {qd.value:.4g} ± {qd.sigma:.2g} N*m/(rad/s) in all, of "
                          f"which the file's hub force (k_hub) gives {d_hub:.3g} at hover and its angular_damping "
                          f"{start.angular_damping_Nm_per_radps:.3g} (copied, not fitted)")
    text = _render(d, header) + "\n"
    try:
        af = parse_airframe(text, origin=f"identified from {log_name}")
    except ConfigError as exc:
        raise IdentificationError(f"the identified values do not make a valid airframe: {exc}") from exc
    return text, af
