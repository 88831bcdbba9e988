"""A live flight through the lossy proxy at 5 ms each way (controller -> tools/lossy_proxy.py -> vtol-sitl in real
time over UDP loopback): the round trip is measured and identified on its own (no hand setting), recorded in
/ctrl/state and /link/status, and the 0.5 rad/s roll-rate step is held. The bound is loose on purpose (a shared
machine's load moves real-time figures); the figures themselves belong to `vtol-companion evaluate --live`."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import start_sitl
from test_hardening_harness import controller, lossy_proxy

from vtol_companion import metrics
from vtol_companion.recorder import open_log

pytestmark = [pytest.mark.realtime, pytest.mark.e2e, pytest.mark.slow, pytest.mark.timeout(180)]
STEP, T0, T1 = 0.5, 2.0, 3.0  # a 1 s hold: 29 deg of roll, inside the 35 deg limit


def test_live_flight_through_a_5ms_proxy_measures_its_delay_and_settles(tmp_path):
    log = tmp_path / "live.mcap"
    ref = f"roll_rate={STEP}@{T0},roll_rate=0@{T1}"
    with (
        start_sitl(initial="hover", altitude=20, seed=3) as (sitl_port, _sitl),
        lossy_proxy(sitl_port, "--seed", "3", "--delay-ms", "5") as (_proxy, proxy_port),
        controller(f"udpout:127.0.0.1:{proxy_port}", log, "--rate", "250", "--reference", ref,
                   "--duration", str(T1 + 0.5)) as ctl,
    ):
        assert ctl.wait(timeout_s=120) == 0, ctl.stderr[-3000:]
    states, status = {}, []
    for topic, _log_ns, _pub_ns, p in open_log(log).messages():
        if topic == "/ctrl/state":
            states[p["tick"]] = p
        elif topic == "/link/status":
            status.append(p)
    ticks = sorted(states)
    t = np.array([states[k]["t_s"] for k in ticks])
    p = np.array([states[k]["p_radps"] for k in ticks])
    delay = np.array([states[k]["delay_s"] for k in ticks])
    hold = (t >= T0) & (t < T1)
    est = float(np.median(delay[hold]))
    print(f"\nround-trip estimate in the hold: {est * 1e3:.1f} ms (proxy: 10 ms + the loop's own)")
    assert 0.008 <= est <= 0.024, est  # 10 ms of proxy plus up to ~3 periods of sampling and scheduling
    assert any(s.get("delay_estimate_s", -1) > 0 for s in status), status[-1:]
    m = metrics.step_metrics(t, p, STEP, T0, t_end_s=T1 - 0.004).to_dict()
    late = (t >= (T0 + T1) / 2) & (t < T1)  # the second half of the hold
    rms = float(np.sqrt(np.mean((p[late] - STEP) ** 2)))
    print(f"  settling 5 % {m['settling_time_5pct_s']} s, overshoot {m['overshoot']:.3f}, late rms {rms:.3f}")
    # settled to within 10 % of the step in rms and no large overshoot: loose on purpose (a loaded machine
    # skips ticks and stretches the 5 % settling; the uncompensated 12 ms loop oscillates at ~0.1 rad/s rms)
    assert m["overshoot"] < 0.5 and rms < 0.05, (m, rms)


def _telemetry_clock_rate(read_ns: np.ndarray, boot_ns: np.ndarray, window_s: float) -> float:
    """The vehicle clock's rate against ours as its own ATTITUDE stream shows it over the last ``window_s``: the
    fastest frame of each 0.2 s (queueing only ever delays one) gives (read time, stamp) pairs on a line."""
    t = (read_ns - read_ns[-1]) / 1e9
    keep = t >= -window_s
    t, lag = t[keep], (read_ns[keep] - read_ns[-1]) / 1e9 - (boot_ns[keep] - boot_ns[-1]) / 1e9
    bins = np.floor(t / 0.2)
    fastest = [np.flatnonzero(bins == b)[np.argmin(lag[bins == b])] for b in np.unique(bins)]
    return 1.0 - float(np.polyfit(t[fastest], lag[fastest], 1)[0])


def test_a_vehicle_clock_that_runs_slow_keeps_the_measured_age_right(tmp_path):
    # PX4 SITL's simulator-driven clock ran at 0.987 of the wall clock: an offset without the rate let each
    # ATTITUDE's age (and so the predictor's delay) sawtooth by up to ~5 ticks. vtol-sitl --clock-rate does the same.
    log = tmp_path / "slow-clock.mcap"
    with (
        start_sitl(initial="hover", altitude=20, seed=4, clock_rate=0.987) as (sitl_port, _sitl),
        controller(f"udpout:127.0.0.1:{sitl_port}", log, "--rate", "250", "--duration", "7") as ctl,
    ):
        assert ctl.wait(timeout_s=120) == 0, ctl.stderr[-3000:]
    ages, rates, read_ns, boot_ns = [], [], [], []
    for topic, log_ns, _pub_ns, p in open_log(log).messages():
        if topic == "/ctrl/state" and p["t_s"] >= 3.0 and p.get("telemetry_age_ticks") is not None:
            ages.append(p["telemetry_age_ticks"])
        elif topic == "/link/status" and p.get("vehicle_clock_rate") is not None:
            rates.append(p["vehicle_clock_rate"])
        elif topic.endswith("/ATTITUDE") and topic.startswith("/mavlink/"):
            read_ns.append(log_ns)
            boot_ns.append(p["message"]["time_boot_ms"] * 1_000_000)
    assert len(ages) > 500 and rates and len(read_ns) > 1000, (len(ages), rates, len(read_ns))
    # the truth: the SITL's clock as its telemetry shows it over the estimate's window (3.2 s of TIMESYNC), so a
    # failure says which side was wrong, the estimate or the SITL's own time-keeping (a process that fell behind)
    truth = _telemetry_clock_rate(np.array(read_ns), np.array(boot_ns), window_s=3.2)
    print(f"\nclock rate {rates[-1]:.4f} (telemetry's own {truth:.4f}); age ticks p50 {np.median(ages):.2f} "
          f"p95 {np.percentile(ages, 95):.2f}")
    assert rates[-1] == pytest.approx(truth, abs=0.002), (rates[-1], truth)
    assert truth == pytest.approx(0.987, abs=0.004), f"the SITL's clock itself ran at {truth:.4f}"
    # a direct loopback link: the age is the sampling and scheduling of ~1 period, never a growing drift
    assert np.percentile(ages, 95) < 2.5 and max(ages) < 4.0, (np.median(ages), np.percentile(ages, 95), max(ages))
