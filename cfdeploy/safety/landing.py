"""The landing controller: the built-in descent the machine flies in LANDING and FAILSAFE_LANDING.

It needs only the measured z and vz and the hover thrust, never the
policy, so a landing still works when the policy is what failed.
"""

from __future__ import annotations

from dataclasses import dataclass

from cfdeploy.safety.limits import G0_M_S2


@dataclass
class LandingController:
    """The built-in descent: a critically damped PD on the measured z, vz, tracking a ramp.

    The reference starts at the measured z and falls at ``rate_m_s`` with no
    floor: once the vehicle rests (on the floor, or on the ground cushion a
    few cm above it), the growing error keeps lowering the thrust until it is
    down, where a fixed target would let ground effect hold it in the air.
    Thrust = hover + m (omega^2 (z_ref - z) + 2 omega (-rate - vz)).
    """

    hover_thrust_n: float
    rate_m_s: float
    omega_rad_s: float
    t0_s: float = 0.0
    z0_m: float = 0.0

    def start(self, t_s: float, z_m: float) -> None:
        self.t0_s, self.z0_m = t_s, z_m

    def reference_m(self, t_s: float) -> float:
        return self.z0_m - self.rate_m_s * (t_s - self.t0_s)

    def thrust_n(self, t_s: float, z_m: float, vz_m_s: float) -> float:
        w = self.omega_rad_s
        accel = w * w * (self.reference_m(t_s) - z_m) + 2.0 * w * (-self.rate_m_s - vz_m_s)
        return self.hover_thrust_n + self.hover_thrust_n / G0_M_S2 * accel
