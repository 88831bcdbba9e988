"""Take-off and landing phases (pure): spool-up, climb ramp, the reference clock from the end of the climb,
descent until the ground holds the vehicle up, idle and one disarm request; without take-off the reference runs
from the first tick."""

from __future__ import annotations

import pytest

from vtol_companion.errors import ConfigError
from vtol_companion.runtime.config import TakeoffSection
from vtol_companion.runtime.phases import FlightPhases

MS = 1_000_000


def _run(ph: FlightPhases, t0_ms: int, t1_ms: int, alt, climb=lambda _t: 0.0, dt_ms: int = 4):
    out = []
    for t in range(t0_ms, t1_ms, dt_ms):
        out.append((t, ph.step(t * MS, alt(t), climb(t))))
    return out


def test_without_takeoff_the_reference_runs_from_the_first_tick():
    ph = FlightPhases()
    first = ph.step(7 * MS, 10.0, 0.0)
    later = ph.step(507 * MS, 10.0, 0.0)
    assert first.phase == "fly" and not first.level and first.reference_time_s == 0.0
    assert later.reference_time_s == pytest.approx(0.5)
    ph.begin_landing()  # land = false: a stop does not start a landing
    assert ph.step(600 * MS, 10.0, 0.0).phase == "fly"


def test_takeoff_spools_up_climbs_and_starts_the_reference_after_the_climb():
    s = TakeoffSection(altitude_m=2.0, spool_up_s=1.0, spool_thrust=0.8, climb_rate_mps=1.0, settle_s=0.5)
    ph = FlightPhases(s)
    spool = _run(ph, 0, 1000, lambda _t: 0.0)
    assert all(o.phase == "spool_up" and o.level and o.altitude_setpoint_m is None for _, o in spool)
    assert spool[0][1].thrust_frac == 0.0 and spool[-1][1].thrust_frac == pytest.approx(0.8, abs=0.01)
    climb = _run(ph, 1000, 3500, lambda _t: 0.0)
    sps = [o.altitude_setpoint_m for _, o in climb]
    assert all(o.phase == "climb" and o.thrust_frac is None for _, o in climb)
    assert sps[0] == pytest.approx(0.0) and sps[250] == pytest.approx(1.0) and max(sps) == pytest.approx(2.0)
    assert climb[100][1].climb_setpoint_mps == 1.0 and climb[-1][1].climb_setpoint_mps == 0.0
    first = ph.step(3500 * MS, 2.0, 0.0)  # the first tick after the climb's 2 s ramp and 0.5 s settle
    fly = ph.step(3600 * MS, 2.0, 0.0)
    assert first.phase == fly.phase == "fly" and not fly.level and first.reference_time_s == 0.0
    assert fly.reference_time_s == pytest.approx(0.1)  # reference time 0 = end of the climb


def test_a_vehicle_that_sinks_during_spool_up_goes_to_altitude_hold_at_once():
    ph = FlightPhases(TakeoffSection(altitude_m=2.0))
    ph.step(0, 10.0, 0.0)
    out = ph.step(100 * MS, 9.5, -1.0)  # it was flying, not on the ground
    assert out.phase == "climb" and out.altitude_setpoint_m == pytest.approx(9.5)


def test_landing_descends_until_the_ground_holds_the_vehicle_then_idles_and_asks_one_disarm():
    s = TakeoffSection(land=True, descent_rate_mps=1.0, touchdown_s=0.5, touchdown_lag_m=0.3)
    ph = FlightPhases(s)
    ph.step(0, 3.0, 0.0)
    ph.begin_landing()
    ground = 0.05  # no take-off in this run: the local frame's origin is the ground

    def alt(t):
        return max(ground, 3.0 - (t - 4) / 1000.0)

    def climb(t):
        return 0.0 if alt(t) <= ground else -1.0

    out = _run(ph, 4, 5000, alt, climb)
    phases = [o.phase for _, o in out]
    first_landed = phases.index("landed")
    t_landed = out[first_landed][0]
    # on the ground at 2.95 s; held up 0.3 m above the setpoint from 3.25 s, and 0.5 s more
    assert 3700 <= t_landed <= 3800
    assert all(p == "descend" for p in phases[:first_landed])
    assert out[10][1].climb_setpoint_mps == -1.0 and out[10][1].level
    landed = [o for _, o in out[first_landed:]]
    assert all(o.idle for o in landed) and sum(o.request_disarm for o in landed) == 1


def test_a_vehicle_that_stalls_in_the_air_is_never_taken_for_landed():
    ph = FlightPhases(TakeoffSection(land=True, descent_rate_mps=1.0))
    ph.step(0, 3.0, 0.0)
    ph.begin_landing()
    # it stops at 1.6 m (a controller that cannot follow the setpoint), far above a descending setpoint
    out = _run(ph, 4, 10_000, lambda t: max(1.6, 3.0 - t / 1000.0), lambda _t: 0.0)
    assert all(o.phase == "descend" and not o.idle for _, o in out)


def test_landing_after_a_takeoff_touches_down_near_the_takeoff_ground():
    s = TakeoffSection(altitude_m=1.0, land=True, spool_up_s=0.0, settle_s=0.0)
    ph = FlightPhases(s)
    ph.step(0, 5.02, 0.0)  # the take-off ground: 5 m in the local frame
    _run(ph, 4, 1500, lambda t: 5.0 + min(1.0, t / 1000.0))
    assert ph.phase == "fly"
    ph.begin_landing()
    out = _run(ph, 1500, 5500, lambda t: max(5.05, 6.0 - (t - 1500) / 2000.0), lambda _t: 0.0)
    assert out[-1][1].phase == "landed" and ph.ground_altitude_m == pytest.approx(5.02)


def test_takeoff_settings_are_validated():
    with pytest.raises(ConfigError, match=r"takeoff\.altitude_m"):
        TakeoffSection(altitude_m=-1.0)
    with pytest.raises(ConfigError, match=r"takeoff\.descent_rate_mps"):
        TakeoffSection(descent_rate_mps=0.0)


def test_after_touchdown_the_disarm_waits_for_the_autopilots_land_detector_until_the_forced_one():
    from vtol_companion.runtime.landing import LandingExit
    from vtol_companion.telemetry import MAV_LANDED_STATE_ON_GROUND

    ph = FlightPhases(TakeoffSection(land=True))
    exit_ = LandingExit(ph)
    said: list[str] = []
    assert not exit_.autopilot_disagrees(2, said.append)  # in the air: the failsafe's own disarm is not held back
    ph.phase = "landed"
    assert not exit_.autopilot_disagrees(None, said.append)  # no EXTENDED_SYS_STATE: ask, as without it
    assert not exit_.autopilot_disagrees(MAV_LANDED_STATE_ON_GROUND, said.append)
    assert exit_.autopilot_disagrees(4, said.append) and exit_.autopilot_disagrees(2, said.append)  # landing, air
    assert len(said) == 1 and "waiting for the autopilot's land detector" in said[0]
    # the forced disarm still comes FORCE_AFTER_NS after the first request on the ground (loop.py sends it anyway)
    assert exit_.disarm_params(0) == [0.0]
    assert len(exit_.disarm_params(LandingExit.FORCE_AFTER_NS)) == 2
