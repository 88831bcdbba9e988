"""The loop thread's scheduling knobs (runtime/realtime.py): applied to the calling thread, undone after."""

from __future__ import annotations

import os
import sys
import threading

import pytest

from vtol_companion.runtime import realtime

linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl / sched_setscheduler are Linux")


def _in_thread(fn):
    """Run fn in a fresh thread (the settings are per thread: the test runner's thread stays untouched)."""
    out: dict = {}

    def body():
        try:
            out["value"] = fn()
        except BaseException as exc:  # re-raised in the test
            out["error"] = exc

    t = threading.Thread(target=body)
    t.start()
    t.join(10)
    if "error" in out:
        raise out["error"]
    return out["value"]


@linux
def test_timer_slack_is_set_for_the_thread_and_restored():
    def body():
        before = realtime.get_timer_slack_ns()
        state = realtime.apply(timer_slack_ns=1, fifo_priority=0)
        during = realtime.get_timer_slack_ns()
        realtime.restore(state)
        return before, during, realtime.get_timer_slack_ns()

    before, during, after = _in_thread(body)
    assert during == 1
    assert after == before
    assert realtime.get_timer_slack_ns() == before  # this thread never changed


def test_zero_leaves_everything_alone():
    state = realtime.apply(timer_slack_ns=0, fifo_priority=0)
    assert state == realtime.SchedulingState(None, None, 0, ())
    realtime.restore(state)


@linux
def test_fifo_priority_is_applied_and_undone_or_the_refusal_is_reported():
    def body():
        state = realtime.apply(timer_slack_ns=0, fifo_priority=10)
        during = os.sched_getscheduler(0)
        realtime.restore(state)
        return state, during, os.sched_getscheduler(0)

    state, during, after = _in_thread(body)
    if state.policy is None:  # no CAP_SYS_NICE: reported in one note, nothing changed
        assert len(state.notes) == 1 and "refused" in state.notes[0] and "realtime_priority=10" in state.notes[0]
        assert during == after
    else:
        assert during == os.SCHED_FIFO
        assert after == state.policy
    assert os.sched_getscheduler(0) != os.SCHED_FIFO  # the test runner's own thread was not touched
