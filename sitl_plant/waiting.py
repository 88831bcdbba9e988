"""Waiting for the other side of a lockstep exchange: a short polite spin, then sleep.

In lockstep each side sleeps while the other computes its half of the round trip, and on a virtual machine a
CPU that goes idle halts: waking it again (an interrupt from the other CPU, then the hypervisor scheduling it)
costs tens of microseconds and returns it with cold caches. A reply that is due within microseconds is
cheaper to wait for awake. :class:`ReadableWait` polls the socket for up to ``spin_ns``, giving the CPU to any
other runnable task between polls (``sched_yield``), and sleeps in ``poll`` after that. It spins only while
the other side has been answering within ``spin_ns`` (the previous wait was that short): a client paced by
its own clock, answering every few milliseconds, never makes it spin.
"""

from __future__ import annotations

import contextlib
import os
import select
import time


class ReadableWait:
    """Waits until a file descriptor is readable; see the module docstring. ``spin_ns`` 0: always sleeps."""

    def __init__(self, fd: int, spin_ns: int) -> None:
        self._poller = select.poll()
        self._poller.register(fd, select.POLLIN)
        self.spin_ns = int(spin_ns)
        self.spinning = False  # whether the next wait starts with a spin (the last one was short)
        self.spins = 0  # waits that ended within their spin (no sleep)

    def wait(self, timeout_s: float) -> bool:
        """Whether the descriptor became readable within ``timeout_s``, the spin included (False also after a
        signal)."""
        poll = self._poller.poll
        t0 = time.monotonic_ns()
        ready = False
        if self.spinning:
            deadline = t0 + self.spin_ns
            while not ready:
                ready = bool(poll(0))
                if not ready:
                    if time.monotonic_ns() >= deadline:
                        break
                    os.sched_yield()
            self.spins += ready
        if not ready:
            left_ms = timeout_s * 1e3 - (time.monotonic_ns() - t0) / 1e6 if self.spinning else timeout_s * 1e3
            # PEP 475 retries poll() after a signal; suppress covers a handler that lands mid-call anyway
            with contextlib.suppress(InterruptedError):
                ready = bool(poll(max(0.0, left_ms)))
        self.spinning = self.spin_ns > 0 and time.monotonic_ns() - t0 < self.spin_ns
        return ready
