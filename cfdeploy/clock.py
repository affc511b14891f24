"""Two clocks with the same semantics: real time, and simulated time as fast as the machine goes.

The loop asks a clock for ``now()`` and to ``sleep_until(t)`` an absolute
deadline; it never sleeps for a duration, so no drift accumulates.
"""

from __future__ import annotations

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
    ``spin_s``, because the OS wakes a sleeping thread up to a few hundred
    microseconds late.
    """

    realtime = True

    def __init__(self, spin_s: float = 0.0006) -> None:
        self._origin = time.perf_counter()
        self.spin_s = spin_s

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
