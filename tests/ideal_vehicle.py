"""An ideal vehicle through the take-off, for the tests that drive the safety machine tick by tick.

Before the policy is in control the machine's own thrust ramp (LIFTOFF) flies
the vehicle: a test's ideal vehicle, which otherwise sits where the reference
says, must then rise once that thrust passes its weight, or the machine never
sees it lift off (and ends the flight as no lift-off).
"""

from __future__ import annotations

from cfdeploy.safety import Command, Phase

LIFT_RATE_M_S = 0.2  # how fast the ideal vehicle rises once its thrust passes its weight


def through_liftoff(z_m: float, command: Command | None, weight_n: float, dt_s: float) -> tuple[float, float]:
    """The ideal vehicle's (z, vz) the tick after ``command`` in LIFTOFF: rising once its thrust passes ``weight_n``."""
    if command is not None and command.phase is Phase.LIFTOFF and command.thrust_n >= weight_n:
        return z_m + LIFT_RATE_M_S * dt_s, LIFT_RATE_M_S
    return z_m, 0.0
