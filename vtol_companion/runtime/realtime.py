"""Scheduling knobs of the control-loop thread: timer slack and SCHED_FIFO priority (Linux; no-ops elsewhere).

Both apply to the *calling thread* only (Linux ``prctl(PR_SET_TIMERSLACK)`` and ``sched_setscheduler(0, ...)``
are per thread), so the recorder and everything else in the process keep normal scheduling.

* Timer slack: Linux lets a normal thread's sleep end up to 50 us late (the default slack) so that wake-ups
  can be merged. Measured on the project's 2-core VM, ``time.sleep(1.5 ms)`` overshot p50/p90 96/208 us with
  the default and 43/105 us with a slack of 1 ns. The loop sleeps until ``spin_margin`` before each deadline
  and spins the rest, so a smaller overshoot means fewer late wake-ups.
* SCHED_FIFO: the loop thread then preempts every normal task of the machine (the SITL, a ground-station
  bridge, a compiler...). It needs CAP_SYS_NICE (root, or ``CPUSchedulingPolicy=fifo`` in the systemd unit,
  docs/deploy.md). A refusal is reported, not fatal: the loop flies at normal priority.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import os
import sys
from dataclasses import dataclass

PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30


@functools.cache
def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None


def get_timer_slack_ns() -> int | None:
    libc = _libc()
    if libc is None:
        return None
    value = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    return int(value) if value >= 0 else None


def set_timer_slack_ns(slack_ns: int) -> bool:
    """Set the calling thread's timer slack; False where unsupported (not Linux) or refused."""
    libc = _libc()
    if libc is None or slack_ns <= 0:
        return False
    return libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0) == 0


@dataclass(frozen=True)
class SchedulingState:
    """What :func:`apply` changed, so :func:`restore` can put it back; ``notes`` says what happened."""

    timer_slack_ns: int | None  # the previous slack, None if not changed
    policy: int | None  # the previous policy, None if not changed
    priority: int
    notes: tuple[str, ...]


NOTHING_APPLIED = SchedulingState(None, None, 0, ())


def apply(timer_slack_ns: int, fifo_priority: int) -> SchedulingState:
    """Apply the loop's scheduling settings to the calling thread (0 leaves a setting alone)."""
    notes: list[str] = []
    old_slack = None
    if timer_slack_ns > 0:
        before = get_timer_slack_ns()
        if set_timer_slack_ns(timer_slack_ns):
            old_slack = before
        else:
            notes.append(f"timer_slack_ns={timer_slack_ns} not applied (not supported here)")
    old_policy, old_prio = None, 0
    if fifo_priority > 0:
        if not hasattr(os, "sched_setscheduler"):
            notes.append(f"realtime_priority={fifo_priority} not applied: no sched_setscheduler on this platform")
        else:
            try:
                policy = os.sched_getscheduler(0)
                prio = os.sched_getparam(0).sched_priority
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
                old_policy, old_prio = policy, prio
                notes.append(f"loop thread at SCHED_FIFO priority {fifo_priority}")
            except OSError as exc:
                notes.append(
                    f"warning: realtime_priority={fifo_priority} refused ({exc.strerror or exc}); flying at normal "
                    "priority (needs CAP_SYS_NICE, e.g. CPUSchedulingPolicy=fifo in the systemd unit)"
                )
    return SchedulingState(old_slack, old_policy, old_prio, tuple(notes))


def restore(state: SchedulingState) -> None:
    """Undo :func:`apply` on the calling thread (best effort: nothing here may fail a landing)."""
    if state.timer_slack_ns is not None:
        set_timer_slack_ns(state.timer_slack_ns)
    if state.policy is not None:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, state.policy, os.sched_param(state.priority))
