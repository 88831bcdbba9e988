"""The loop's liveness byte to the hand-back watchdog: at most one per tick interval, never rarer."""

from __future__ import annotations

import itertools
import os

import pytest

from vtol_companion.runtime.watchdog import TICK_INTERVAL_NS, Watchdog

pytestmark = pytest.mark.timeout(30)


def _bare(hang_s: float) -> tuple[Watchdog, int]:
    r, w = os.pipe()
    os.set_blocking(r, False)
    wd = Watchdog.__new__(Watchdog)  # the controller side alone (no watchdog process)
    wd._w, wd._ready_r = w, -1
    wd._tick_interval_ns = min(TICK_INTERVAL_NS, round(hang_s * 1e9 / 20))
    wd._next_tick_ns = 0
    return wd, r


@pytest.mark.parametrize("hang_s", [2.0, 0.05])
def test_ticks_at_500_hz_send_one_byte_per_interval(hang_s: float) -> None:
    wd, r = _bare(hang_s)
    try:
        period = 2_000_000
        interval = min(TICK_INTERVAL_NS, round(hang_s * 1e9 / 20))
        sent_at = []
        for k in range(500):  # one second of 500 Hz ticks
            now = 10**12 + k * period
            wd.tick(now)
            try:
                got = os.read(r, 16)
            except BlockingIOError:
                continue
            assert got == b"t"
            sent_at.append(now)
        gaps = {b - a for a, b in itertools.pairwise(sent_at)}
        assert sent_at[0] == 10**12 and gaps and min(gaps) >= interval and max(gaps) < interval + period
        assert (interval + period) * 10 <= hang_s * 1e9  # a healthy loop is never mistaken for a hung one
        wd.tick()  # without a time (start-up, tests): always sent
        assert os.read(r, 16) == b"t"
    finally:
        os.close(r)
        os.close(wd._w)
