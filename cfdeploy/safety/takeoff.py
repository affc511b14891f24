"""The take-off: LIFTOFF's thrust ramp from the floor, and TAKEOFF's reference ramp to the profile's first level.

LIFTOFF ramps the thrust until the vehicle lifts off (``LiftoffState``: the
ramp, and what the take-off's search found of this flight's hover). TAKEOFF
then ramps the reference from where the vehicle lifted off to the first level
at ``SafetyLimits.takeoff_rate_m_s`` (the machine's ``reference_m`` and the
``takeoff_done`` row; docs/safety.md, "The take-off"). The realistic dry run
(``cfdeploy sim --vehicle realistic``) flies the same, by the same machine,
before its profile (``Takeoff``), so that the two begin their profile alike.
Whether each of the take-off's rows holds is ``takeoff_conditions.py``'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from cfdeploy.safety.hover import HoverSearch
from cfdeploy.safety.limits import SafetyLimits

TIME_SLACK_S = 1e-9  # the phase clocks' comparison slack (takeoff_conditions.takeoff_done)


@dataclass
class LiftoffState:
    """LIFTOFF's ramp and the take-off's search for this flight's hover (``hover.py``).

    The ramp: ``start_n`` at ``t0_s``, rising ``rate_n_s``, held at ``limit_n``
    (the calibration's maximum) from ``at_limit_s``. ``rising_since_s``: since
    when the lift-off conditions have held. ``found_n``: the hover as measured
    so far (None before the lift-off); ``frozen`` once the profile begins, from
    when ``flying_n`` follows the vehicle (where ``hover_track_s`` is not 0).
    """

    t0_s: float
    floor_z_m: float
    start_n: float
    rate_n_s: float
    limit_n: float
    calibration_hover_n: float
    search: HoverSearch
    spool_s: float = 0.0  # the ramp holds at its start this long (an autopilot spooling up keeps the vehicle down)
    rising_since_s: float | None = None
    liftoff_t_s: float | None = None
    liftoff_thrust_n: float | None = None  # the ramp's command when the lift-off was seen
    liftoff_estimate_n: float | None = None  # the hover the lift-off told (the climb refines it into found_n)
    found_n: float | None = None
    envelope_hover_n: float | None = None
    frozen: bool = False
    flying_n: float | None = None  # the hover flown on in FLYING, following the vehicle (SafetyLimits.hover_track_s)
    flying_range_n: tuple[float, float] | None = None  # its lowest and highest over the flight

    @property
    def at_limit_s(self) -> float:
        return self.t0_s + self.spool_s + max(self.limit_n - self.start_n, 0.0) / self.rate_n_s

    def spooling(self, t_s: float) -> bool:
        return t_s - self.t0_s < self.spool_s

    def ramp_n(self, t_s: float) -> float:
        return min(self.start_n + self.rate_n_s * max(t_s - self.t0_s - self.spool_s, 0.0), self.limit_n)

    def height_m(self, z_m: float) -> float:
        return z_m - self.floor_z_m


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
