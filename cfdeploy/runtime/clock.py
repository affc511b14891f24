"""Two clocks with the same semantics: real time, and simulated time as fast as the machine goes.

The loop asks a clock for ``now()`` and to ``sleep_until(t)`` an absolute
deadline; it never sleeps for a duration, so no drift accumulates.
"""

from __future__ import annotations

import contextlib
import gc
import os
import sys
import time


class SimulatedClock:
    """Time advances only when the loop sleeps; the controller's work takes no simulated time."""

    realtime = False

    def __init__(self) -> None:
        self._t = 0.0

    def start(self) -> None:
        """Time zero is now."""
        self._t = 0.0

    def now(self) -> float:
        return self._t

    def sleep_until(self, t: float) -> None:
        if t > self._t:
            self._t = t


class RealTimeClock:
    """Monotonic wall time from the moment the clock was made.

    ``sleep_until`` sleeps through most of the wait and spins for the last
    ``spin_s``, because the OS wakes a sleeping thread late: on a 2-core VM
    by 0.1 ms typically, 0.7 ms at the 99th percentile and 1.4 ms at the
    99.9th. :meth:`for_rate` picks the spin for a loop rate.
    """

    realtime = True
    SPIN_MAX_S = 0.0015  # covers the 99.9th percentile of wake-up lateness measured here
    SPIN_SHARE = 0.3  # never spin more than this share of a period

    def __init__(self, spin_s: float = 0.0006) -> None:
        self._origin = time.perf_counter()
        self.spin_s = spin_s

    @classmethod
    def for_rate(cls, rate_hz: float) -> RealTimeClock:
        """A clock that spins 1.5 ms before each deadline, or 30 % of the period where that is less."""
        return cls(spin_s=min(cls.SPIN_MAX_S, cls.SPIN_SHARE / rate_hz))

    def start(self) -> None:
        """Time zero is now."""
        self._origin = time.perf_counter()

    def now(self) -> float:
        return time.perf_counter() - self._origin

    def sleep_until(self, t: float) -> None:
        target = self._origin + t
        remaining = target - time.perf_counter()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.perf_counter() < target:
            pass


@contextlib.contextmanager
def realtime_thread(priority: int = 10, switch_interval_s: float = 0.0005):
    """Run the calling thread ahead of the machine's other work while the vehicle flies.

    SCHED_FIFO where the OS allows it (Linux, with the privilege; otherwise the
    thread keeps its priority, silently), and a shorter GIL switch interval so
    cflib's threads hand the interpreter back within half a millisecond, not 5 ms.
    The loop spins at most ``RealTimeClock.spin_s`` per tick and otherwise
    sleeps or waits, so the priority starves no one.
    Both are restored on the way out.
    """
    previous_interval = sys.getswitchinterval()
    previous_policy = None
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()  # a full collection can stall the loop for milliseconds; collect before and after instead
    sys.setswitchinterval(switch_interval_s)
    try:
        if hasattr(os, "sched_setscheduler"):
            try:
                previous_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            except (OSError, AttributeError):
                previous_policy = None
        yield
    finally:
        if gc_was_enabled:
            gc.enable()
        sys.setswitchinterval(previous_interval)
        if previous_policy is not None:
            try:
                os.sched_setscheduler(0, previous_policy[0], previous_policy[1])
            except OSError:
                pass
