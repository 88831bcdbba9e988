"""Side by side on PX4 SITL (SIH): the companion's controller through the px4 profile against PX4's own rate
controller (mc_rate_control) fed offboard body-rate setpoints (SET_ATTITUDE_TARGET, as MAVSDK and px4-mpc
users do), on the same simulated vehicle, the same take-off, the same three Table-1 rate steps (0.5 rad/s,
held 0.5 s) and the same altitude hold; both step tables from the two kinds of logs with the project's own
metrics, measured on SIH's true body rates (HIL_STATE_QUATERNION).

    .venv/bin/python tools/px4_compare.py --px4 build/px4_sitl_default --runs 3 --out out/px4-compare

``--px4-param NAME=VALUE`` (repeatable) sets a PX4 parameter at boot for both kinds of flight, e.g. SIH at
1 kHz instead of its 250 Hz: ``--px4-param IMU_GYRO_RATEMAX=1000 --px4-param IMU_INTEG_RATE=1000``.
``--airframe F`` (repeatable) flies ours with each airframe file in turn (e.g. the hand-written
``px4-sih-quadx`` against one identified by ``vtol-log identify``), a table per file; ``--no-px4`` leaves out
PX4's own flights. PX4's own flights always use ``px4-sih-quadx`` (its hover thrust only).

Each flight gets a fresh PX4 instance. Ours: ``vtol-companion px4-setup --apply`` then ``vtol-companion run
--output px4 --takeoff-altitude 2 --land``. PX4's: arm in offboard, the same climb and reference flown as
attitude/body-rate setpoints with the collective from the same altitude loop, then PX4's own Land mode.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from vtol_companion.airframe import GRAVITY_MPS2, load_airframe
from vtol_companion.errors import ConfigError
from vtol_companion.logtools.flight import load_flight
from vtol_companion.logtools.truth import hover_figures, hover_ticks, truth_step_results
from vtol_companion.mavlink.adapter import AdapterConfig, MavlinkAdapter
from vtol_companion.mavlink.codec import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_NAV_LAND,
)
from vtol_companion.mavlink.links import open_link
from vtol_companion.px4_sitl import ENV_BUILD, parse_boot_param, px4_sitl
from vtol_companion.recorder import LogReader, open_recorder
from vtol_companion.runtime.config import AltitudeHoldSection, TakeoffSection
from vtol_companion.runtime.demo import DEMO_DURATION_S, DEMO_REFERENCE
from vtol_companion.runtime.phases import FlightPhases
from vtol_companion.runtime.reference import ReferenceSchedule
from vtol_companion.telemetry import Attitude, LocalPosition
from vtol_companion.topics import TOPIC_REFERENCE, reference_payload

AIRFRAME = "px4-sih-quadx"
TAKEOFF_M = 2.0
HOLD_S = 0.5  # the Table-1 step's hold: each step is measured over its first 0.5 s
PX4_OFFBOARD = 6  # PX4 main mode in custom_mode bits 16-23
IGNORE_RATES, IGNORE_ATTITUDE = 7, 128  # SET_ATTITUDE_TARGET type_mask bits
VENV_BIN = Path(sys.executable).parent


def _quat_from_euler(roll: float, pitch: float, yaw: float) -> list[float]:
    cr, sr, cp, sp, cy, sy = (f(a / 2) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy]  # fmt: skip


def _label(airframe: str) -> str:
    """A file-name-safe label of an airframe name or file (the logs of each airframe: ours-LABEL-i.mcap)."""
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in Path(airframe).stem)


def _logs(out: Path, prefix: str) -> list[Path]:
    """The logs PREFIX-<run>.mcap in ``out`` (not those of a longer label that starts with the same text)."""
    return sorted(p for p in out.glob(f"{prefix}-*.mcap") if p.stem[len(prefix) + 1 :].isdigit())


def fly_ours(build: str, out: Path, i: int, rate_hz: float, controller: str, airframe: str = AIRFRAME,
             config: str | None = None, params: dict[str, float] | None = None) -> tuple[Path, str]:  # fmt: skip
    name = f"ours-{_label(airframe)}-{i}"
    log = out / f"{name}.mcap"
    with px4_sitl(build, workdir=out / f"px4-{name}", params=params) as px4:
        setup = [str(VENV_BIN / "vtol-companion"), "px4-setup", "--connect", px4.connect_url, "--sitl", "--no-rc",
                 "--airframe", airframe, "--apply", "--record", str(out / f"setup-{name}.toml")]  # fmt: skip
        subprocess.run(setup, check=True, capture_output=True, timeout=60)
        px4.stream("HIL_STATE_QUATERNION", rate_hz)
        run = [str(VENV_BIN / "vtol-companion"), "run", "--connect", px4.connect_url, "--output", "px4",
               "--airframe", airframe, "--controller", controller, "--rate", f"{rate_hz:g}",
               "--takeoff-altitude", f"{TAKEOFF_M:g}", "--land", "--reference", DEMO_REFERENCE,
               "--duration", f"{DEMO_DURATION_S:g}", "--record", str(log), "--quiet"]  # fmt: skip
        if config:
            run += ["--config", config]
        try:
            done = subprocess.run(run, capture_output=True, text=True, timeout=240, check=False)
            (out / f"{name}.stderr").write_text(done.stderr)
        except subprocess.TimeoutExpired as exc:  # run() has killed it; the log is what it wrote
            (out / f"{name}.stderr").write_text(str(exc.stderr or ""))
        return log, px4.log_text()


class _Px4Flight:
    """PX4's own controllers flying the reference from offboard setpoints, every frame recorded."""

    def __init__(self, adapter: MavlinkAdapter, recorder, rate_hz: float) -> None:
        self.ad, self.rec, self.period_ns = adapter, recorder, round(1e9 / rate_hz)
        self.epoch_ns = time.time_ns() - time.monotonic_ns()
        self.att: Attitude | None = None
        self.pos: LocalPosition | None = None
        self.alt = AltitudeHoldSection()
        self.hover_thrust = load_airframe(AIRFRAME).weight_N / load_airframe(AIRFRAME).max_thrust_N
        self.setpoint_m: float | None = None

    def io(self) -> int:
        now = self.epoch_ns + time.monotonic_ns()
        for rx in self.ad.drain(now):
            f = rx.frame
            self.rec.raw("rx", f.raw, now, now)
            self.rec.decoded(f.sysid, f.compid, f.msg_name, f.fields, f.seq, now, now)
            if self.ad.is_vehicle(f) and isinstance(f.telemetry, Attitude):
                self.att = f.telemetry
            elif self.ad.is_vehicle(f) and isinstance(f.telemetry, LocalPosition):
                self.pos = f.telemetry
        self.ad.service(now)
        for buf in self.ad.take_tx():
            self.rec.raw("tx", buf, now, now)
        return now

    def send(self, now: int, roll_pitch: tuple[float | None, float | None], rates: tuple[float, float, float],
             thrust: float) -> None:  # fmt: skip
        att = self.att
        roll_t, pitch_t = roll_pitch
        if (roll_t is None and pitch_t is None) or att is None:
            q, mask = [1.0, 0.0, 0.0, 0.0], IGNORE_ATTITUDE
        else:  # an axis without a target holds its angle
            r = att.roll_rad if roll_t is None else roll_t
            p = att.pitch_rad if pitch_t is None else pitch_t
            q, mask = _quat_from_euler(r, p, att.yaw_rad), IGNORE_RATES
        ms = (now // 1_000_000) & 0xFFFFFFFF
        assert self.ad.encoder is not None
        buf = self.ad.encoder.set_attitude_target(self.ad.target, ms, q, rates, thrust, mask)
        self.ad.link.write(buf)
        self.rec.raw("tx", buf, now, now)

    def collective(self, thrust_frac: float, setpoint_m: float | None, climb_sp: float) -> float:
        """The companion's altitude loop (runtime/core.py) on the same settings, as PX4's normalised thrust."""
        thrust = thrust_frac
        if self.pos is not None and thrust_frac == 1.0:
            alt, climb = -self.pos.z_m, -self.pos.vz_mps
            if setpoint_m is not None:
                self.setpoint_m = setpoint_m
            if self.setpoint_m is None:
                self.setpoint_m = alt
            wn, z = self.alt.natural_frequency_radps, self.alt.damping
            acc = wn * wn * (self.setpoint_m - alt) - 2.0 * z * wn * (climb - climb_sp)
            thrust = 1.0 + max(-self.alt.max_correction, min(self.alt.max_correction, acc / GRAVITY_MPS2))
        if self.att is not None:
            tilt = math.cos(self.att.roll_rad) * math.cos(self.att.pitch_rad)
            thrust /= max(tilt, math.cos(load_airframe(AIRFRAME).attitude_max_rad) ** 2)
        return max(0.0, min(1.0, thrust * self.hover_thrust))

    def run(self, schedule: ReferenceSchedule, duration_s: float) -> None:
        ad = self.ad
        deadline = time.monotonic_ns()
        t0 = time.monotonic_ns()
        state = "stream"
        phases = FlightPhases(TakeoffSection(altitude_m=TAKEOFF_M))
        k, fly_end_ns, land_sent_ns = 0, None, None
        while True:
            deadline += self.period_ns
            time.sleep(max(0.0, (deadline - time.monotonic_ns()) / 1e9))
            now = self.io()
            hb = ad.vehicle_heartbeat
            if state == "stream":  # setpoints must stream before PX4 accepts offboard
                self.send(now, (0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
                if time.monotonic_ns() - t0 > 1_500_000_000:
                    ad.send_command(MAV_CMD_DO_SET_MODE, [1.0, float(PX4_OFFBOARD)], now)
                    state = "mode"
            elif state == "mode":
                self.send(now, (0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
                if hb is not None and (hb.custom_mode >> 16) & 0xFF == PX4_OFFBOARD:
                    ad.send_command(MAV_CMD_COMPONENT_ARM_DISARM, [1.0], now)
                    state = "arm"
            elif state == "arm":
                self.send(now, (0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
                if hb is not None and hb.armed:
                    state = "fly"
            elif state == "fly":
                alt = None if self.pos is None else -self.pos.z_m
                climb = None if self.pos is None else -self.pos.vz_mps
                ph = phases.step(now, alt, climb)
                if ph.level:
                    ref_rates, targets = (0.0, 0.0, 0.0), (0.0, 0.0)
                    thrust_frac = ph.thrust_frac if ph.thrust_frac is not None else 1.0
                    ref = schedule.at(-1.0)
                else:
                    ref = schedule.at(ph.reference_time_s or 0.0)
                    ref_rates = (ref.roll_rate_radps, ref.pitch_rate_radps, ref.yaw_rate_radps)
                    targets, thrust_frac = (ref.roll_rad, ref.pitch_rad), ref.thrust_frac
                    if fly_end_ns is None:
                        fly_end_ns = now + round(duration_s * 1e9)
                self.send(now, targets, ref_rates, self.collective(thrust_frac, ph.altitude_setpoint_m,
                                                                   ph.climb_setpoint_mps))  # fmt: skip
                self.rec.record(TOPIC_REFERENCE, reference_payload(k, ref, phase=ph.phase), now, now)
                k += 1
                if fly_end_ns is not None and now >= fly_end_ns:
                    ad.send_command(MAV_CMD_NAV_LAND, [], now)
                    land_sent_ns, state = now, "land"
            elif state == "land" and ((hb is not None and not hb.armed) or now - (land_sent_ns or now) > 40e9):
                return  # PX4's own Land mode brought it down and its land detector disarmed
            if time.monotonic_ns() - t0 > 120e9:
                raise RuntimeError(f"PX4 flight stuck in state {state}")


def fly_px4(build: str, out: Path, i: int, rate_hz: float, params: dict[str, float] | None = None) -> tuple[Path, str]:
    log = out / f"px4-{i}.mcap"
    with px4_sitl(build, workdir=out / f"px4-own-{i}", params=params) as px4:
        streams = {"LOCAL_POSITION_NED": 50.0, "ACTUATOR_OUTPUT_STATUS": 100.0, "ATTITUDE_QUATERNION": 0.0}
        ad = MavlinkAdapter(open_link(px4.connect_url), load_airframe(AIRFRAME),
                            AdapterConfig(rate_hz=rate_hz, extra_streams_hz=streams))  # fmt: skip
        try:
            t_end = time.monotonic() + 10
            while not ad.identified and time.monotonic() < t_end:
                ad.drain(time.monotonic_ns())
                ad.service(time.monotonic_ns())
                time.sleep(0.01)
            for name, value, ptype in (("COM_RC_IN_MODE", 4, "INT32"), ("COM_DISARM_PRFLT", -1.0, "REAL32")):
                if not ad.set_param(name, value, ptype).ok:
                    raise RuntimeError(f"PX4 did not take {name}")
            px4.stream("HIL_STATE_QUATERNION", rate_hz)
            ad.request_streams(time.monotonic_ns())
            rec = open_recorder(log, writer="thread")
            rec.start()
            try:
                _Px4Flight(ad, rec, rate_hz).run(ReferenceSchedule.from_spec(DEMO_REFERENCE), DEMO_DURATION_S)
            finally:
                rec.close()
        finally:
            ad.close()
        return log, px4.log_text()


def _px4_hover_at_limit(flight) -> float | None:
    """PX4's own flight: hover ticks whose ACTUATOR_OUTPUT_STATUS shows a motor at 1000 or 2000 us."""
    mask = hover_ticks(flight)
    t_ref = flight.t_s(TOPIC_REFERENCE)
    t_hover = t_ref[mask]
    topics = [t for t in flight.log.summary()["topics"] if t.endswith("/1/ACTUATOR_OUTPUT_STATUS")]
    t, limit = [], []
    for _topic, log_ns, _pub, p in LogReader(flight.log.path).messages(topics):
        out = p["message"]["actuator"][:4]
        t.append((log_ns - flight.t0_ns) / 1e9)
        limit.append(any(v <= 1000.5 or v >= 1999.5 for v in out))
    if not t or not t_hover.size:
        return None
    t, limit = np.asarray(t), np.asarray(limit)
    idx = np.clip(np.searchsorted(t_ref, t, side="right") - 1, 0, len(mask) - 1)
    inside = mask[idx] & (t >= t_ref[0]) & (t <= t_ref[-1])
    return float(limit[inside].mean()) if inside.any() else None


def analyse(log: Path, own: bool) -> dict:
    flight = load_flight(LogReader(log))
    steps = truth_step_results(flight, max_hold_s=HOLD_S) or []
    hover = hover_figures(flight)
    if own:
        hover["hover_at_limit_fraction"] = _px4_hover_at_limit(flight)
    return {"steps": steps, "hover": hover}


def _med(values: list) -> str:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return f"{statistics.median(vals):.3f}" if vals else "-"


def print_table(name: str, results: list[dict]) -> None:
    print(f"\n{name} ({len(results)} runs; medians on the true rate, each step held {HOLD_S:g} s)")
    print(f"  {'step':<16} {'ts5% [s]':>9} {'settled':>8} {'rise [s]':>9} {'overshoot':>10} {'ss err':>8}")
    for axis in ("roll", "pitch", "yaw"):
        for frm, to in ((0.0, 0.5), (0.5, 0.0)):
            rows = [s for r in results for s in r["steps"] if s["axis"] == axis and s["from"] == frm and s["to"] == to]
            if not rows:
                continue
            settled = sum(s.get("settling_time_5pct_s") is not None for s in rows)
            print(f"  {axis} {frm:g} -> {to:g}{'':<5} {_med([s.get('settling_time_5pct_s') for s in rows]):>9} "
                  f"{settled:>4}/{len(rows):<3} {_med([s.get('rise_time_s') for s in rows]):>9} "
                  f"{_med([100 * s['overshoot'] if s.get('overshoot') is not None else None for s in rows]):>8} % "
                  f"{_med([s.get('steady_state_error') for s in rows]):>8}")
    lim = [r["hover"].get("hover_at_limit_fraction") for r in results]
    std = [r["hover"].get("hover_true_rate_std_radps") for r in results]
    print(f"  hover: a motor at a limit in {_med([100 * v if v is not None else None for v in lim])} % of hover ticks;"
          f" true-rate std roll/pitch/yaw {_med([s['roll'] for s in std if s])}/"
          f"{_med([s['pitch'] for s in std if s])}/{_med([s['yaw'] for s in std if s])} rad/s")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--px4", default=os.environ.get(ENV_BUILD, ""), help=f"PX4 build folder (default ${ENV_BUILD})")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--rate", type=float, default=250.0, help="control / setpoint rate (Hz)")
    ap.add_argument("--controller", choices=("mpc", "lqr"), default="mpc")
    ap.add_argument("--airframe", action="append", metavar="F",
                    help=f"our airframe name or TOML file; repeat for several, a table each (default {AIRFRAME})")
    ap.add_argument("--no-px4", action="store_true", help="fly only ours, not PX4's own rate controller")
    ap.add_argument("--config", metavar="RUN.toml", help="our run config: a file or a built-in preset (px4-sih)")
    ap.add_argument("--px4-param", action="append", default=[], metavar="NAME=VALUE",
                    help="PX4 parameter set at boot for every flight, both kinds (repeatable), e.g. "
                    "IMU_GYRO_RATEMAX=1000 with IMU_INTEG_RATE=1000 for a 1 kHz SIH")
    ap.add_argument("--out", default="out/px4-compare")
    ap.add_argument("--analyse-only", action="store_true", help="only print the tables of the logs in --out")
    args = ap.parse_args()
    airframes = args.airframe or [AIRFRAME]
    try:
        params = dict(parse_boot_param(text) for text in args.px4_param)
    except ConfigError as exc:
        print(f"px4_compare: --px4-param: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.analyse_only:
        kinds = [*airframes, *([] if args.no_px4 else [None])]
        for i in range(args.runs):  # interleaved, so that a change of the machine's load hits every kind alike
            for airframe in kinds:
                if airframe is not None:
                    log, px4_log = fly_ours(args.px4, out, i, args.rate, args.controller, airframe, args.config, params)
                else:
                    log, px4_log = fly_px4(args.px4, out, i, args.rate, params)
                bad = [ln for ln in px4_log.splitlines() if "failsafe" in ln.lower()]
                print(f"run {i} {airframe or 'px4'}: {log} (load {os.getloadavg()[0]:.1f})"
                      + (f"  PX4: {bad[0]}" if bad else ""), flush=True)  # fmt: skip
    for airframe in airframes:
        ours = [analyse(p, own=False) for p in _logs(out, f"ours-{_label(airframe)}")]
        print_table(f"companion ({args.controller}, px4 profile, airframe {airframe})", ours)
    if not args.no_px4:
        theirs = [analyse(p, own=True) for p in _logs(out, "px4")]
        print_table("PX4 mc_rate_control (offboard body rates)", theirs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
