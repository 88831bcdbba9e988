"""The vehicle clock from TIMESYNC: offset and rate, so a sample's age stays right on a vehicle whose clock
runs at another rate (PX4 SITL's ran 1.3 % slow), with jittery round trips, stalls and a reboot."""

from __future__ import annotations

import numpy as np
import pytest

from vtol_companion.runtime.vehicle_clock import VehicleClock

pytestmark = pytest.mark.timeout(30)
T0 = 1_700_000_000_000_000_000  # companion clock: unix ns, as in the loop


def _fly(rate: float, seconds: float, rng: np.random.Generator, boot_offset_ns: int = -T0 + 5_000_000_000,
         clock: VehicleClock | None = None, t_start: int = T0, stall_every: int = 0):  # fmt: skip
    """Exchanges every 0.2 s with one-way delays of 1-4 ms; returns the clock and the vehicle-time function."""
    clk = clock or VehicleClock()

    def vehicle(t_ns: float) -> int:
        return round(boot_offset_ns + T0 + rate * (t_ns - T0))

    t = t_start
    k = 0
    while t < t_start + seconds * 1e9:
        up, down = rng.uniform(1e6, 4e6), rng.uniform(1e6, 4e6)
        if stall_every and k % stall_every == stall_every - 1:
            down += 150e6  # the reply sat in a buffer
        clk.observe(vehicle(t + up), t, round(t + up + down))
        t += 200_000_000
        k += 1
    return clk, vehicle, t


@pytest.mark.parametrize("rate", [1.0, 0.987, 1.01])
def test_age_is_right_when_the_vehicle_clock_runs_at_another_rate(rate):
    rng = np.random.default_rng(1)
    clk, vehicle, t = _fly(rate, 6.0, rng)
    assert clk.drift == pytest.approx(rate - 1.0, abs=1.5e-3)
    # a sample taken 7 ms ago, read out over the next 1.2 s (until the next exchanges would have come)
    for later_ns in (0, 400_000_000, 1_200_000_000):
        now = t + later_ns
        age = clk.age_ns(vehicle(now - 7_000_000), now)
        assert age == pytest.approx(7_000_000, abs=1_500_000), (rate, later_ns, age)


def test_an_offset_without_the_rate_would_drift_13_ms_per_second():
    # the reason for the rate: the same data read with the rate forced to 1 are off by ~13 ms after 1 s
    rng = np.random.default_rng(2)
    clk, vehicle, t = _fly(0.987, 6.0, rng)
    now = t + 1_000_000_000
    right = clk.age_ns(vehicle(now - 7_000_000), now)
    clk.drift = 0.0
    wrong = clk.age_ns(vehicle(now - 7_000_000), now)
    assert abs(right - 7_000_000) < 1_500_000 and abs(wrong - 7_000_000) > 8_000_000


def test_stalled_replies_do_not_move_the_offset_or_the_rate():
    rng = np.random.default_rng(3)
    clk, vehicle, t = _fly(0.987, 8.0, rng, stall_every=4)
    assert clk.drift == pytest.approx(-0.013, abs=2e-3)
    assert clk.age_ns(vehicle(t - 5_000_000), t) == pytest.approx(5_000_000, abs=1_500_000)
    assert clk.rtt_ns is not None and clk.rtt_ns < 10_000_000  # the median outvotes one stall in five


def test_a_reboot_of_the_vehicle_starts_again():
    rng = np.random.default_rng(4)
    clk, _vehicle, t = _fly(0.987, 4.0, rng)
    # the vehicle reboots: its clock restarts near 0 at the same rate-1 as a fresh autopilot
    clk, vehicle, t = _fly(1.0, 3.0, rng, boot_offset_ns=-t, clock=clk, t_start=t)
    assert clk.drift == pytest.approx(0.0, abs=1.5e-3)
    assert clk.age_ns(vehicle(t - 3_000_000), t) == pytest.approx(3_000_000, abs=1_500_000)


def test_nothing_before_the_first_exchange_and_late_answers_ignored():
    clk = VehicleClock()
    assert clk.age_ns(123, T0) is None and clk.offset_at(T0) is None
    clk.observe(5_000_000_000, T0, T0 + 3_000_000_000)  # older than MAX_RTT_NS: not an answer to us
    assert clk.age_ns(123, T0) is None
