"""The pure control core: failsafe on stale telemetry, telemetry filtering, altitude hold, determinism,
rotor-estimate catch-up, and a closed loop against the in-process SITL dynamics (no sockets)."""

from __future__ import annotations

import os
from dataclasses import replace

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2

from vtol_companion.airframe import load_airframe
from vtol_companion.control.factory import build_controllers
from vtol_companion.mavlink.codec import FrameDecoder
from vtol_companion.runtime.config import AltitudeHoldSection, FailsafeSection
from vtol_companion.runtime.core import MODE_FAILSAFE, MODE_IDLE, ControlCore
from vtol_companion.runtime.reference import ReferenceSchedule
from vtol_companion.telemetry import Attitude, LocalPosition

RATE = 250.0
DT_NS = 4_000_000


@pytest.fixture(scope="module")
def f450():
    return load_airframe("f450")


@pytest.fixture(scope="module")
def lqr_factory(f450):
    from vtol_companion.control.config import ControllerConfig
    from vtol_companion.control.factory import build_rate_model

    model = build_rate_model(f450, RATE, ControllerConfig())
    return lambda: build_controllers(f450, RATE, primary="lqr", model=model)


def level(t_ns=0, p=0.0):
    return Attitude(t_ns, 0.0, 0.0, 0.0, p, 0.0, 0.0)


def make_core(f450, lqr_factory, spec="", **kw):
    kw.setdefault("failsafe", FailsafeSection(telemetry_timeout_s=0.1, hold_s=0.5, disarm=True))
    return ControlCore(f450, RATE, lqr_factory(), ReferenceSchedule.from_spec(spec), controller_name="lqr", **kw)


def test_stale_telemetry_holds_hover_then_idles_disarms_once_and_resumes(f450, lqr_factory):
    core = make_core(f450, lqr_factory)
    t = 0
    for _ in range(10):
        out = core.tick(t, [level(t)])
        t += DT_NS
    assert out.mode == "lqr"
    last_att = t - DT_NS
    outs = []
    while t - last_att <= 1_000_000_000:
        outs.append(core.tick(t, []))
        t += DT_NS
    ages = [o.tick_ns - last_att for o in outs]
    first_fs = next(i for i, o in enumerate(outs) if o.mode != "lqr")
    # failsafe exactly when the age first exceeds the timeout (100 ms), not a tick earlier
    assert ages[first_fs] > 100_000_000 >= ages[first_fs - 1]
    fs = outs[first_fs]
    assert fs.mode == MODE_FAILSAFE and fs.mode_changed and "telemetry_stale" in fs.reason
    c_hover = f450.hover_omega_radps / f450.omega_max_radps
    assert fs.motor_cmd_norm == pytest.approx(np.full(4, c_hover))
    assert any(topic == "/ctrl/mode" for topic, _ in fs.records)
    idle = [o for o in outs if o.mode == MODE_IDLE]
    assert idle and idle[0].tick_ns - fs.tick_ns >= 500_000_000
    assert np.all(idle[0].motor_cmd_norm == 0.0)
    assert [o.request_disarm for o in outs].count(True) == 1 and idle[0].request_disarm
    back = core.tick(t, [level(t)])
    assert back.mode == "lqr" and back.reason == "telemetry_resumed" and back.mode_changed


def test_no_attitude_yet_is_failsafe_from_the_first_tick(f450, lqr_factory):
    out = make_core(f450, lqr_factory).tick(0, [])
    assert out.mode == MODE_FAILSAFE and "no ATTITUDE yet" in out.reason and out.state is None


def _frames(*msgs, sysid=1, compid=1):
    mav = mavlink2.MAVLink(None, sysid, compid)
    dec = FrameDecoder()
    out = []
    for build in msgs:
        out += dec.feed(bytes(build(mav).pack(mav)))
    return out


def test_non_finite_and_foreign_frames_never_reach_the_controller(f450, lqr_factory):
    core = make_core(f450, lqr_factory)
    hb = _frames(lambda m: m.heartbeat_encode(2, 12, 0, 0, 4))
    good = _frames(lambda m: m.attitude_encode(0, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0))
    nan = _frames(lambda m: m.attitude_encode(4, 0.0, float("nan"), 0.0, 0.2, 0.0, 0.0))
    foreign = _frames(lambda m: m.attitude_encode(4, 0.5, 0.0, 0.0, 3.0, 0.0, 0.0), sysid=2)
    out = core.tick(0, hb + good)
    assert out.state is not None and out.state.p_radps == pytest.approx(0.2)
    t = DT_NS
    while t <= 200_000_000:
        out = core.tick(t, nan + foreign)
        assert out.state is None or out.state.p_radps == pytest.approx(0.2)
        t += DT_NS
    assert out.mode == MODE_FAILSAFE  # neither the NaN frame nor another vehicle refreshed the telemetry
    assert core.counters["rejected_frames"] > 0 and core.counters["foreign_frames"] > 0


def test_altitude_hold_pushes_thrust_towards_the_setpoint(f450, lqr_factory):
    core = make_core(f450, lqr_factory, altitude_hold=AltitudeHoldSection(natural_frequency_radps=1.0, damping=1.0))
    out = core.tick(0, [level(), LocalPosition(0, 0, 0, -10.0, 0, 0, 0)])  # setpoint captured at 10 m
    assert out.reference.thrust_frac == pytest.approx(1.0)
    out = core.tick(DT_NS, [level(), LocalPosition(0, 0, 0, -9.0, 0, 0, 0)])  # 1 m low
    assert out.reference.thrust_frac == pytest.approx(1.0 + 1.0 / 9.80665)
    out = core.tick(2 * DT_NS, [level(), LocalPosition(0, 0, 0, -10.0, 0, 0, -1.0)])  # climbing 1 m/s
    assert out.reference.thrust_frac == pytest.approx(1.0 - 2.0 / 9.80665)
    tilted = Attitude(0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0)
    out = core.tick(3 * DT_NS, [tilted, LocalPosition(0, 0, 0, -10.0, 0, 0, 0)])
    assert out.reference.thrust_frac == pytest.approx(1.0 / np.cos(0.3))  # tilt compensation


def test_thrust_reference_off_hover_disables_the_hold(f450, lqr_factory):
    core = make_core(f450, lqr_factory, spec="thrust=1.2@0.008")
    core.tick(0, [level(), LocalPosition(0, 0, 0, -10.0, 0, 0, 0)])
    out = core.tick(2 * DT_NS, [level(), LocalPosition(0, 0, 0, -8.0, 0, 0, 0)])
    assert out.reference.thrust_frac == pytest.approx(1.2)
    assert core.altitude_setpoint_m is None


def test_same_inputs_same_commands(f450, lqr_factory):
    """Replay relies on it: the core is a function of (tick instants, frames)."""
    rng = np.random.default_rng(3)
    seq = []
    for k in range(300):
        tel = [] if 100 <= k < 140 else [Attitude(k, *rng.normal(0, 0.05, 3), *rng.normal(0, 0.3, 3))]
        seq.append(((k + 3 * (k >= 200)) * DT_NS, tel))  # a stall of 3 ticks at k = 200
    runs = []
    for _ in range(2):
        core = make_core(f450, lqr_factory, spec="roll_rate=0.5@0.2,roll_rate=0@0.7,yaw_rate=0.3@0.9")
        runs.append(np.array([core.tick(t, tel).motor_cmd_norm for t, tel in seq]))
    assert np.array_equal(runs[0], runs[1])


def test_settling_after_the_send_gives_the_same_commands_and_estimates(f450, lqr_factory):
    """The loop calls ``settle()`` right after each send (the rotor estimate and the filter's input history take
    the command there, off the rx -> tx path); replay and the evaluation never call it. Both must fly the same
    commands, through a telemetry gap (failsafe, then the estimate restarted) and a stall (catch-up), and a
    reader of the estimates between a tick and its settle sees them settled."""
    rng = np.random.default_rng(5)
    seq = []
    for k in range(300):
        tel = [] if 100 <= k < 160 else [Attitude(k, *rng.normal(0, 0.05, 3), *rng.normal(0, 0.3, 3))]
        seq.append(((k + 3 * (k >= 200)) * DT_NS, tel))
    runs, rotors, histories = [], [], []
    for settle in (False, True):
        core = make_core(f450, lqr_factory, spec="roll_rate=0.5@0.2,roll_rate=0@0.7,yaw_rate=0.3@0.9")
        cmds = []
        for t, tel in seq:
            cmds.append(core.tick(t, tel).motor_cmd_norm)
            if settle:
                core.settle()
        runs.append(np.array(cmds))
        rotors.append(core.estimator.omega_radps)  # (the property settles a run that never did)
        histories.append(core.controller.estimator.history.copy())
    assert np.array_equal(runs[0], runs[1])
    assert np.array_equal(rotors[0], rotors[1])
    assert np.array_equal(histories[0], histories[1])
    assert np.any(histories[1])  # the filter ran and recorded commands


def test_rotor_estimate_catches_up_over_skipped_ticks(f450, lqr_factory):
    a = make_core(f450, lqr_factory)
    b = make_core(f450, lqr_factory)
    a.tick(0, [level()])
    b.tick(0, [level()])
    u_last = b._last_u.copy()
    b.tick(10 * DT_NS, [level()])  # the loop stalled for 9 ticks
    assert b.counters["skipped_ticks"] == 9
    for _ in range(9):
        a.estimator.update(u_last)
    a.tick(10 * DT_NS, [level()])
    assert a.estimator.omega_radps == pytest.approx(b.estimator.omega_radps)


def test_closed_loop_roll_rate_step_settles_on_the_sitl_dynamics(f450):
    """The core with the MPC flies a 0.5 rad/s roll-rate step on the plant's own equations (in-process)."""
    from sitl_plant.dynamics import Plant, PlantConfig

    core = ControlCore(
        f450, RATE, build_controllers(f450, RATE, primary="mpc"), ReferenceSchedule.from_spec("roll_rate=0.5@0.2")
    )
    plant = Plant(f450, PlantConfig())
    plant.reset_hover(10.0)
    p = []
    for k in range(int(0.8 * RATE)):
        s = plant.state
        roll, pitch, yaw = s.euler_zyx_rad
        tel = [Attitude(s.t_ns, roll, pitch, yaw, *s.omega_body_radps)]
        tel.append(LocalPosition(s.t_ns, *s.position_ned_m, *s.velocity_ned_mps))
        out = core.tick(k * DT_NS, tel)
        assert out.mode in ("mpc", "lqr")
        plant.step(out.motor_cmd_norm, DT_NS)
        p.append(s.omega_body_radps[0])
    p = np.array(p)
    t = np.arange(len(p)) / RATE
    assert np.all(np.abs(p[t < 0.2]) < 1e-6)  # hover holds before the step
    assert np.abs(p[(t > 0.5) & (t < 0.8)] - 0.5).max() < 0.02  # settled within 4 % of the step


def _tilted(t_ns, roll_deg):
    import math

    return Attitude(t_ns, math.radians(roll_deg), 0.0, 0.0, 0.0, 0.0, 0.0)


def test_an_attitude_beyond_the_envelope_for_its_time_hands_back_and_a_glitch_does_not(f450, lqr_factory):
    """failsafe.attitude_limit_deg (60) for attitude_limit_s (0.1 s = 25 ticks): the hand-back, with the
    attitude in its reason; a shorter excursion (a glitch, a gust) does not; without a hand-back there is nobody
    else to fly the vehicle, so the run goes on (counted)."""
    fs = FailsafeSection(telemetry_timeout_s=0.1, hold_s=0.5, attitude_limit_deg=60.0, attitude_limit_s=0.1)
    core = make_core(f450, lqr_factory, failsafe=fs, hand_back_on_expiry=True)
    t = 0
    for roll in [0.0] * 5 + [70.0] * 24 + [0.0] * 5:  # 24 ticks beyond: 92 ms, short of 0.1 s
        out = core.tick(t, [_tilted(t, roll)])
        assert not out.hand_back, (t, roll)
        t += DT_NS
    assert core.counters["attitude_limit_entries"] == 1
    outs = []
    for _ in range(26):
        outs.append(core.tick(t, [_tilted(t, -75.0)]))
        t += DT_NS
    first = next(i for i, o in enumerate(outs) if o.hand_back)
    assert first == 25  # 100 ms after the first tick beyond, not a tick earlier
    assert outs[first].hand_back_reason == "failsafe: attitude beyond 60 deg for 0.1 s (roll -75, pitch 0 deg)"
    alone = make_core(f450, lqr_factory, failsafe=fs, hand_back_on_expiry=False)
    for k in range(40):
        assert not alone.tick(k * DT_NS, [_tilted(k * DT_NS, 80.0)]).hand_back
    assert alone.counters["attitude_limit_entries"] == 1  # counted, not handed back
    off = make_core(f450, lqr_factory, failsafe=replace(fs, attitude_limit_deg=0.0), hand_back_on_expiry=True)
    for k in range(40):
        assert not off.tick(k * DT_NS, [_tilted(k * DT_NS, 80.0)]).hand_back


@pytest.mark.parametrize(
    ("fields", "needle"),
    [
        ({"attitude_limit_deg": 30.0}, "above the airframe's attitude limit (35 deg), got 30.0"),
        ({"attitude_limit_deg": -1.0}, "failsafe.attitude_limit_deg: must be in [0, 180) (0: off), got -1.0"),
        ({"attitude_limit_deg": float("nan")}, "failsafe.attitude_limit_deg: must be in [0, 180)"),
        ({"attitude_limit_s": -0.1}, "failsafe.attitude_limit_s: must be >= 0, got -0.1"),
    ],
)
def test_a_bad_attitude_limit_is_an_error_naming_the_field(f450, lqr_factory, fields, needle):
    from vtol_companion.errors import ConfigError

    with pytest.raises(ConfigError) as exc:
        make_core(f450, lqr_factory, failsafe=FailsafeSection(**fields), hand_back_on_expiry=True)
    assert needle in str(exc.value)


def _descent(core, alt_of, seconds: float, t0_ns: int = 0, climb_of=lambda _t: 0.0):
    """Tick ``core`` with a level attitude and LOCAL_POSITION_NED altitude ``alt_of(t_s)``; the ticks' outputs."""
    outs = []
    for k in range(round(seconds * RATE)):
        t_ns = t0_ns + k * DT_NS
        t_s = k / RATE
        pos = LocalPosition(t_ns, 0.0, 0.0, -alt_of(t_s), 0.0, 0.0, -climb_of(t_s))
        outs.append(core.tick(t_ns, [level(t_ns), pos]))
    return outs


def test_a_landing_whose_altitude_estimate_reads_high_on_the_ground_ends_on_the_low_collective(f450, lqr_factory):
    # PX4 SITL's EKF2 read 0.8-1.3 m with the vehicle on the ground (24 s of descent on the ground before it
    # drifted back): the ground holds the vehicle up, the altitude hold asks for ever less thrust, as in PX4's own
    # land detector (low thrust, a commanded descent, no vertical movement) that is the touchdown
    from vtol_companion.runtime.config import TakeoffSection
    from vtol_companion.runtime.phases import FlightPhases

    core = make_core(f450, lqr_factory, phases=FlightPhases(TakeoffSection(land=True, descent_rate_mps=0.5)))
    _descent(core, lambda _t: 3.0, 2.0)  # level flight at 3 m: the hold's correction there is 0
    core.phases.begin_landing()
    # the vehicle follows the setpoint down and stops where its estimate reads 1.0 m (0.3 m is "at the ground")
    outs = _descent(core, lambda t: max(1.0, 3.0 - 0.5 * t), 12.0, t0_ns=round(2.0 * 1e9),
                    climb_of=lambda t: -0.5 if 3.0 - 0.5 * t > 1.0 else 0.0)  # fmt: skip
    phases = [o.phase for o in outs]
    assert "landed" in phases, phases[-1]
    t_landed = phases.index("landed") / RATE
    # on the ground from 4 s; the correction reaches 70 % of its floor once the setpoint is ~2 m below (~2 s),
    # then the 0.5 s of touchdown
    assert 6.0 <= t_landed <= 7.5, t_landed
    assert outs[phases.index("landed")].motor_cmd_norm.max() == 0.0  # idle


@pytest.mark.parametrize("begun_in", ["fly", "climb"])
def test_a_vehicle_lighter_than_its_file_that_stalls_in_the_air_is_not_taken_for_landed(f450, lqr_factory, begun_in):
    # 25 % lighter than the file: level flight takes a correction of -0.25, so the hold's floor (-0.3) is no low
    # collective for it; stuck in the air 2.45 m above the setpoint (it cannot descend on the floor), it must not
    # idle, whether the landing begins in the fly phase or in the climb's settle (a Ctrl-C before the reference)
    from vtol_companion.runtime.config import TakeoffSection
    from vtol_companion.runtime.phases import FlightPhases

    if begun_in == "fly":
        core = make_core(f450, lqr_factory, phases=FlightPhases(TakeoffSection(land=True, descent_rate_mps=0.5)))
        core.tick(0, [level(0), LocalPosition(0, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0)])  # the setpoint: 10 m
        floating_m = 12.45
    else:  # a take-off to 2 m (0 s spool-up, 2 s ramp), then 8 s of the climb's settle at the target
        s = TakeoffSection(altitude_m=2.0, land=True, spool_up_s=0.0, settle_s=8.0, descent_rate_mps=0.5)
        core = make_core(f450, lqr_factory, phases=FlightPhases(s))
        _descent(core, lambda t: min(t, 2.0), 2.0, climb_of=lambda _t: 1.0)
        floating_m = 4.45
    # it floats 2.45 m above: the PD's correction -2.45 wn^2 / g = -0.25 holds it (6 s: three averaging times)
    _descent(core, lambda _t: floating_m, 6.0, t0_ns=round(2.0 * 1e9))
    assert core.phases.phase == begun_in
    core.phases.begin_landing()
    outs = _descent(core, lambda _t: floating_m, 10.0, t0_ns=round(8.0 * 1e9))
    assert all(o.phase == "descend" for o in outs)
    assert min(o.reference.thrust_frac for o in outs) == pytest.approx(0.7)  # the hold at its floor all along


@pytest.mark.parametrize(
    ("mass_scale", "begin"), [(0.8, "fly"), (0.8, "climb"), (1.0, "fly"), (1.2, "fly")], ids=str
)
def test_takeoff_and_an_early_landing_touch_down_on_the_ground_whatever_the_vehicle_weighs(f450, lqr_factory,
                                                                                              mass_scale, begin):
    # against the SITL's physics with the vehicle lighter or heavier than its file, the landing begun as soon as
    # the fly phase starts or by a Ctrl-C in the climb (3.5 s): the low-collective touchdown, with too little level
    # flight to know the vehicle's hover, must not take a light vehicle's apex for the ground (it idled a 20 %-light
    # F450 4-5 m up before the level-flight samples were required)
    import dataclasses

    from sitl_plant.dynamics import Plant, PlantConfig
    from vtol_companion.runtime.config import TakeoffSection
    from vtol_companion.runtime.phases import FlightPhases

    plant = Plant(dataclasses.replace(f450, mass_kg=f450.mass_kg * mass_scale), PlantConfig())
    plant.reset_ground()
    core = make_core(f450, lqr_factory, phases=FlightPhases(TakeoffSection(altitude_m=2.0, land=True)))
    landing = False
    for k in range(round(25.0 * RATE)):
        st = plant.state
        telemetry = [Attitude(k * DT_NS, *st.euler_zyx_rad, *st.omega_body_radps),
                     LocalPosition(k * DT_NS, *st.position_ned_m, *st.velocity_ned_mps)]  # fmt: skip
        out = core.tick(k * DT_NS, telemetry)
        if not landing and ((begin == "fly" and out.phase == "fly") or (begin == "climb" and k >= 3.5 * RATE)):
            core.phases.begin_landing()
            landing = True
        if out.phase == "landed":
            assert -st.position_ned_m[2] < 0.15, (k / RATE, -st.position_ned_m[2])  # on the ground, not 4 m up
            return
        plant.step(out.motor_cmd_norm, DT_NS)
    pytest.fail(f"no touchdown in 25 s (altitude {-plant.state.position_ned_m[2]:.2f} m)")


def test_a_stale_telemetry_failsafe_during_a_descent_is_never_taken_for_a_touchdown(f450, lqr_factory):
    # ATTITUDE stops at the start of the descent (LOCAL_POSITION still fresh): the failsafe flies the level hover,
    # so the altitude hold's ever lower correction is not flown and the vehicle, held where it is, is not landed
    from vtol_companion.runtime.config import TakeoffSection
    from vtol_companion.runtime.phases import FlightPhases

    core = make_core(f450, lqr_factory, phases=FlightPhases(TakeoffSection(land=True, descent_rate_mps=0.5)),
                     failsafe=FailsafeSection(telemetry_timeout_s=0.1, hold_s=5.0, disarm=True))  # fmt: skip
    _descent(core, lambda _t: 5.0, 3.0)  # level flight at 5 m: the hover correction learnt
    core.phases.begin_landing()
    t0 = round(3.0 * 1e9)
    outs = [core.tick(t0 + k * DT_NS, [LocalPosition(t0 + k * DT_NS, 0.0, 0.0, -5.0, 0.0, 0.0, 0.0)])
            for k in range(round(4.0 * RATE))]  # fmt: skip
    assert all(o.phase == "descend" for o in outs), next(o.tick for o in outs if o.phase != "descend")
    assert outs[-1].mode == MODE_FAILSAFE
