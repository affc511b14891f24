"""The take-off: the reference ramp from the floor to the profile's first level, and when the vehicle has left the floor.

A flight flies it in its TAKEOFF phase (the machine's ``reference_m`` and the
``takeoff_done`` row; ``cfdeploy.session.flight_loop.SafetySupervisor`` holds
the policy's integral until lift-off), and the realistic dry run
(``cfdeploy sim --vehicle realistic``) flies the same take-off before its
profile (``Takeoff``), so that the two begin their profile alike:

- the reference ramps from where the take-off began to the profile's first
  level at ``SafetyLimits.takeoff_rate_m_s``; the take-off lasts while less
  than ``|level - z0| / rate`` has passed since it began (``takeoff_ticks``:
  the ticks of it at a fixed rate);
- the policy's integral is held until the vehicle has left the floor:
  ``liftoff_z_m`` over the first altitude the take-off saw (``LiftoffWatch``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from cfdeploy.safety.limits import SafetyLimits

TIME_SLACK_S = 1e-9  # the phase clocks' comparison slack (conditions.takeoff_done)


def takeoff_duration_s(z0_m: float, level_m: float, limits: SafetyLimits) -> float:
    """How long the ramp from ``z0_m`` to ``level_m`` takes at the limits' take-off rate."""
    return abs(level_m - z0_m) / limits.takeoff_rate_m_s


def ramp_reference(z0_m: float, level_m: float, duration_s: float, elapsed_s: float) -> float:
    """The take-off's reference ``elapsed_s`` after it began: from ``z0_m`` to ``level_m`` over ``duration_s``."""
    if duration_s <= 0:
        return level_m
    return z0_m + (level_m - z0_m) * min(max(elapsed_s / duration_s, 0.0), 1.0)


def takeoff_over(elapsed_s: float, duration_s: float) -> bool:
    """The ramp has reached the first level: the profile begins (the ``takeoff_done`` row)."""
    return elapsed_s >= duration_s - TIME_SLACK_S


class LiftoffWatch:
    """Whether the vehicle is still on the floor, tick by tick: the rule that holds the policy's integral.

    The first finite altitude it is given is the floor; the vehicle has left it
    once an altitude is more than ``liftoff_z_m`` over, and from then on it is
    never on the floor again (a bounce does not hold the integral anew). A
    non-finite altitude (no estimate) is not the floor: nothing to tell it by.
    """

    def __init__(self, liftoff_z_m: float):
        self.liftoff_z_m = liftoff_z_m
        self.floor_z_m: float | None = None
        self.left_floor = False

    def on_the_floor(self, z_m: float) -> bool:
        if self.left_floor or not math.isfinite(z_m):
            return False
        if self.floor_z_m is None:
            self.floor_z_m = z_m
        self.left_floor = z_m > self.floor_z_m + self.liftoff_z_m
        return not self.left_floor


@dataclass(frozen=True)
class Takeoff:
    """A flight's take-off from ``floor_z_m`` to ``level_m`` at a fixed rate: what the realistic dry run flies first.

    ``limits``: the flight's (their defaults: ``SafetyLimits()``), whose
    ``takeoff_rate_m_s`` sets the ramp and ``liftoff_z_m`` the integral's hold.
    """

    floor_z_m: float
    level_m: float
    limits: SafetyLimits = field(default_factory=SafetyLimits)

    @property
    def duration_s(self) -> float:
        return takeoff_duration_s(self.floor_z_m, self.level_m, self.limits)

    def reference(self, elapsed_s: float) -> float:
        return ramp_reference(self.floor_z_m, self.level_m, self.duration_s, elapsed_s)

    def ticks(self, rate_hz: float) -> int:
        """How many ticks at ``rate_hz`` (the first at the take-off's start) fly it before the profile's first."""
        dt, duration = 1.0 / rate_hz, self.duration_s
        n = max(0, math.ceil(duration * rate_hz) - 1)
        while not takeoff_over(n * dt, duration):
            n += 1
        while n > 0 and takeoff_over((n - 1) * dt, duration):
            n -= 1
        return n

    def references(self, rate_hz: float) -> tuple[float, ...]:
        """The reference of each of its ticks at ``rate_hz``."""
        return tuple(self.reference(k / rate_hz) for k in range(self.ticks(rate_hz)))

    def liftoff_watch(self) -> LiftoffWatch:
        return LiftoffWatch(self.limits.liftoff_z_m)

    def describe(self, rate_hz: float | None = None) -> dict[str, Any]:
        out: dict[str, Any] = {
            "from_z_m": self.floor_z_m, "to_m": self.level_m, "rate_m_s": self.limits.takeoff_rate_m_s,
            "duration_s": self.duration_s, "liftoff_z_m": self.limits.liftoff_z_m,
            "integral": f"held until the vehicle is liftoff_z_m ({self.limits.liftoff_z_m:g} m) over where the take-off began",
        }
        if rate_hz is not None:
            out["ticks"] = self.ticks(rate_hz)
        return out
