"""Link faults end to end: controller -> tools/lossy_proxy.py -> vtol-sitl over UDP loopback.

1. 10 % loss and 5 +- 5 ms delay (each direction): the 0.5 rad/s roll-rate step stays stable; settling time
   and overshoot (vtol_companion.metrics) are reported beside the same flight over a clean proxy.
2. 100 % loss (the proxy's SIGUSR1 cut) mid-flight: the stale-telemetry failsafe fires within its timeout
   (measured on the controller's own tick clock from the last ATTITUDE it received), and control resumes
   when the link comes back.
"""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest
from conftest import start_sitl
from proc_helpers import run_exit_code_for
from test_hardening_harness import controller, lossy_proxy, read_flight, wait_for_line

pytestmark = [pytest.mark.realtime, pytest.mark.e2e, pytest.mark.slow]

RATE_HZ = 250.0
PERIOD_S = 1.0 / RATE_HZ
STEP_T0, STEP_T1, STEP = 1.0, 2.0, 0.5
TIMEOUT_S = 0.1  # [failsafe] telemetry_timeout_s of the default config
CUT_AT_S, CUT_FOR_S = 3.0, 0.6  # after the step; shorter than the 2 s level-hover hold
DURATION_S = 5.0


def _step_metrics(flight) -> dict:
    from vtol_companion import metrics

    m = metrics.step_metrics(flight.t_s, flight.rates[:, 0], STEP, STEP_T0, t_end_s=STEP_T1 - PERIOD_S)
    return m.to_dict()


def _fly(tmp_path, name: str, proxy_args: tuple[str, ...], cut: bool):
    log = tmp_path / f"{name}.mcap"
    ref = f"roll_rate={STEP}@{STEP_T0},roll_rate=0@{STEP_T1}"
    with (
        start_sitl(initial="hover", altitude=20, seed=1) as (sitl_port, _sitl),
        lossy_proxy(sitl_port, "--seed", "7", *proxy_args) as (proxy, proxy_port),
        controller(f"udpout:127.0.0.1:{proxy_port}", log, "--rate", str(RATE_HZ), "--reference", ref,
                   "--duration", str(DURATION_S)) as ctl,
    ):
        cut_unix_ns = restore_unix_ns = None
        if cut:
            assert wait_for_line(ctl.stderr_path, "control started", 60), ctl.stderr_path.read_text()
            t_control = time.monotonic()
            time.sleep(max(0.0, CUT_AT_S - (time.monotonic() - t_control)))
            proxy.send_signal(signal.SIGUSR1)
            cut_unix_ns = time.time_ns()
            time.sleep(CUT_FOR_S)
            proxy.send_signal(signal.SIGUSR1)
            restore_unix_ns = time.time_ns()
        rc = ctl.wait(timeout_s=90)
        assert rc == run_exit_code_for(log), ctl.stderr[-3000:]
    return read_flight(log), cut_unix_ns, restore_unix_ns


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("link")
    clean, _, _ = _fly(tmp, "clean", (), cut=False)
    lossy, cut_ns, restore_ns = _fly(tmp, "lossy", ("--loss", "0.1", "--delay-ms", "5", "--jitter-ms", "5"), cut=True)
    m_clean, m_lossy = _step_metrics(clean), _step_metrics(lossy)
    hold2 = (lossy.t_s >= (STEP_T0 + STEP_T1) / 2) & (lossy.t_s < STEP_T1)  # second half of the hold
    window = (lossy.t_s >= STEP_T0) & (lossy.t_s < CUT_AT_S)
    extra = {
        "rms_hold_error_radps": float(np.sqrt(np.mean((lossy.rates[hold2, 0] - STEP) ** 2))),
        "max_abs_rate_radps": float(np.max(np.abs(lossy.rates[window]))),
    }
    print(f"\nroll-rate step {STEP} rad/s held {STEP_T1 - STEP_T0:g} s (vtol_companion.metrics):")
    for name, m in (("clean link", m_clean), ("10 % loss, 5+-5 ms", m_lossy)):
        print(f"  {name:>20}: settling 2 % {m['settling_time_s']} s, 5 % {m['settling_time_5pct_s']} s, "
              f"rise {m['rise_time_s']} s, overshoot {m['overshoot']}, steady-state error {m['steady_state_error']}")
    print(f"  lossy link: {extra}")
    return {"clean": clean, "lossy": lossy, "cut_ns": cut_ns, "restore_ns": restore_ns, "m_clean": m_clean,
            "m_lossy": m_lossy, **extra}


def test_commands_stay_valid_on_both_links(flights):
    for f in (flights["clean"], flights["lossy"]):
        assert len(f.motor_cmd) > 500
        assert np.all(np.isfinite(f.motor_cmd)) and np.all((f.motor_cmd >= 0) & (f.motor_cmd <= 1))


def test_clean_link_tracks_the_step(flights):
    m = flights["m_clean"]
    assert m["settling_time_5pct_s"] is not None and m["overshoot"] < 0.5, m


def test_lossy_link_stays_bounded(flights):
    """Bounded, not good: whether the 5 +- 5 ms link oscillates depends on the jitter draw and the machine's
    load, so how well it tracks is reported, and the delay margin itself is checked deterministically below."""
    assert flights["max_abs_rate_radps"] < 4 * STEP, flights["max_abs_rate_radps"]
    assert flights["rms_hold_error_radps"] < 0.5, flights["rms_hold_error_radps"]


def test_full_cut_fails_safe_within_the_timeout_and_control_resumes(flights):
    lossy, cut_ns, restore_ns = flights["lossy"], flights["cut_ns"], flights["restore_ns"]
    entries = [(t, ns, mode, why) for t, ns, mode, why in lossy.modes if mode == "failsafe" and ns >= cut_ns]
    assert entries, lossy.modes
    t_fs, fs_log_ns, _, why = entries[0]
    assert why.startswith("telemetry_stale"), why
    k = int(np.searchsorted(lossy.t_s, t_fs))
    age_s = lossy.attitude_age_ns[k] / 1e9  # age of the newest ATTITUDE at the failsafe tick (tick clock)
    prev_age_s = lossy.attitude_age_ns[k - 1] / 1e9
    # it fired at the first tick that ran with the telemetry older than the timeout (on a loaded machine the
    # loop may have skipped ticks in between: then that tick comes later, and is still the first)
    assert age_s > TIMEOUT_S >= prev_age_s, (prev_age_s, age_s)
    if age_s > TIMEOUT_S + 3 * PERIOD_S:
        print(f"  (the loop skipped ticks around the cut: failsafe tick at telemetry age {age_s * 1e3:.0f} ms)")
    latency_s = (lossy.tick_log_ns[k] - cut_ns) / 1e9  # and on the wall clock, from the cut
    print(f"\nfailsafe: tick age of the last ATTITUDE {age_s * 1e3:.1f} ms; {latency_s * 1e3:.0f} ms after the cut")
    assert latency_s < TIMEOUT_S + 0.25, latency_s  # 0.25 s of slack for a loaded 2-core machine
    before = [m for m in lossy.modes if m[1] < fs_log_ns]
    assert before and before[-1][2] in ("mpc", "lqr"), "the controller was flying when the link was cut"
    resumed = [m for m in lossy.modes if m[1] > fs_log_ns and m[2] in ("mpc", "lqr")]
    assert resumed, lossy.modes
    resume_ns = resumed[0][1]
    assert resume_ns >= restore_ns, "control does not resume before the link is back"
    assert (resume_ns - restore_ns) / 1e9 < 0.5
    print(f"  control resumed {(resume_ns - restore_ns) / 1e6:.0f} ms after the link came back ({resumed[0][3]})")
    assert "idle" not in [m[2] for m in lossy.modes], "the cut was shorter than the hold: no idle/disarm"
    tail = lossy.t_s > lossy.t_s[-1] - 0.5
    assert all(m in ("mpc", "lqr") for m, sel in zip(lossy.tick_modes, tail, strict=True) if sel)


def _delayed_loop(primary: str, d_meas: int, d_cmd: int, ticks: int = 500, delay_ticks: int | None = None):
    """In-process closed loop (no machine noise): measurements d_meas ticks old, commands d_cmd ticks late.
    Returns the body rates (p, q, r) per tick; the roll-rate step excites yaw through the rotor speeds."""
    from collections import deque

    from sitl_plant.dynamics import Plant, PlantConfig
    from vtol_companion.airframe import load_airframe
    from vtol_companion.control.config import ControllerConfig
    from vtol_companion.control.factory import build_controllers, build_rotor_estimator
    from vtol_companion.control.types import Reference, VehicleState

    af = load_airframe("f450")
    cfg = ControllerConfig() if delay_ticks is None else ControllerConfig(delay_ticks=delay_ticks, estimator=False)
    sup = build_controllers(af, RATE_HZ, cfg, primary=primary)
    est = build_rotor_estimator(af, RATE_HZ)
    plant = Plant(af, PlantConfig(seed=1))
    plant.reset_hover(altitude_m=50.0)
    meas, cmds, rates = deque(), deque(), []
    for k in range(ticks):
        meas.append(plant.measure())
        m = meas.popleft() if len(meas) > d_meas else meas[0]
        ref = Reference(roll_rate_radps=STEP if 100 <= k < 225 else 0.0)
        cmd = sup.update(VehicleState(m.roll_rad, m.pitch_rad, m.yaw_rad, m.p_radps, m.q_radps, m.r_radps,
                                      est.omega_radps), ref)
        est.update(cmd.u_radps2)
        cmds.append(cmd.motor_cmd_norm)
        plant.step(cmds.popleft() if len(cmds) > d_cmd else plant.hover_command(), round(1e9 * PERIOD_S))
        after = plant.measure()
        rates.append((after.p_radps, after.q_radps, after.r_radps))
    return np.array(rates)


def test_rate_loop_tolerates_two_ticks_of_round_trip_delay():
    w = _delayed_loop("mpc", 1, 1)  # 8 ms round trip at 250 Hz
    assert np.sqrt(np.mean(w[400:] ** 2)) < 0.02
    assert np.max(np.abs(w)) < 1.5 * STEP


def test_rate_loop_tolerates_the_round_trip_delay_of_a_5ms_link():
    """With the defaults (``delay_ticks = "auto"``: the round trip identified from the response, no timing from
    the link in this loop) 12 ms of round trip no longer leaves the sustained oscillation it did without."""
    w = _delayed_loop("mpc", 2, 1)  # 12 ms round trip
    assert np.sqrt(np.mean(w[400:] ** 2)) < 0.02, np.sqrt(np.mean(w[400:] ** 2))
    uncompensated = _delayed_loop("mpc", 2, 1, delay_ticks=0)  # raw rates, no prediction: the problem is real
    assert np.sqrt(np.mean(uncompensated[400:] ** 2)) > 0.05


@pytest.mark.parametrize("primary", ["mpc", "lqr"])
def test_delay_compensation_holds_the_round_trip_delay_of_a_5ms_link(primary):
    """The same 12 ms round trip with the supervisor's delay prediction (`[controller] delay_ticks` = 3, the
    measurement age plus the command latency in ticks): the oscillation of the uncompensated loop is gone."""
    w = _delayed_loop(primary, 2, 1, delay_ticks=3)
    assert np.sqrt(np.mean(w[400:] ** 2)) < 0.02, np.sqrt(np.mean(w[400:] ** 2))
    assert np.max(np.abs(w)) < 1.5 * STEP
