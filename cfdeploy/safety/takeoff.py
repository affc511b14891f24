"""The take-off's reference ramp, from where the vehicle lifted off to the profile's first level.

A flight flies it in its TAKEOFF phase (the machine's ``reference_m`` and the
``takeoff_done`` row), after LIFTOFF has lifted the vehicle off the floor
(docs/safety.md, "The take-off"), and the realistic dry run
(``cfdeploy sim --vehicle realistic``) flies the same, by the same machine,
before its profile (``Takeoff``), so that the two begin their profile alike:
the reference ramps from the lift-off's altitude to the first level at
``SafetyLimits.takeoff_rate_m_s``.
"""

from __future__ import annotations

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


@dataclass(frozen=True)
class Takeoff:
    """A flight's take-off from ``floor_z_m`` to ``level_m``: what the realistic dry run flies before its profile.

    The flight's safety machine flies it (``cfdeploy.session.dry_run_takeoff``): LIFTOFF's thrust ramp until the
    vehicle lifts off, then TAKEOFF's reference ramp at ``limits.takeoff_rate_m_s`` until it is at the level.
    ``limits``: the flight's (their defaults: ``SafetyLimits()``).
    """

    floor_z_m: float
    level_m: float
    limits: SafetyLimits = field(default_factory=SafetyLimits)

    def describe(self) -> dict[str, Any]:
        return {"from_z_m": self.floor_z_m, "to_m": self.level_m, "rate_m_s": self.limits.takeoff_rate_m_s,
                "liftoff_z_m": self.limits.liftoff_z_m}
