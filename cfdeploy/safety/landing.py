"""The landing controller: the built-in descent the machine flies in LANDING and FAILSAFE_LANDING.

It needs only the measured z and vz, the hover thrust and the thrust it
sent, never the policy, so a landing still works when the policy is what
failed.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from cfdeploy.safety.limits import G0_M_S2


@dataclass
class LandingController:
    """The built-in descent: a critically damped PD on the predicted z, vz, tracking a ramp, under a speed bound.

    The reference starts at the measured z and falls at ``rate_m_s`` with no
    floor: once the vehicle rests (on the floor, or on the ground cushion a
    few cm above it), the growing error keeps lowering the thrust until it is
    down, where a fixed target would let ground effect hold it in the air.
    Thrust = hover + m (omega^2 (z_ref - z) + 2 omega (-rate - vz)).

    Whatever the link does, three things keep the touchdown under
    ``touchdown_m_s`` (docs/safety.md):

    - the prediction: the PD acts on the state ``lookahead_s`` ahead (how old
      the measurement is when the command reaches the vehicle: the
      estimator's delay, the link's round trip, the telemetry's age on the
      host; the machine passes it every tick), from the measured one under the
      thrust it sent over that time (at rest where that reaches the floor),
      against the reference then. On a slow link the measurement is old and
      the command arrives late; a PD on the measurement alone brakes when the
      vehicle already touches, and the ground cushion throws it back up.
    - the speed bound: the descent never outruns the speed from which braking
      at ``brake_m_s2``, begun ``lookahead_s`` late, still reaches the floor at
      ``touchdown_m_s``; faster than that, the velocity term alone
      (2 omega (-bound - vz)) brakes, and the ramp's pull down is dropped.
    - the flare: under ``flare_z_m`` the ground cushion brakes the last
      centimetres by itself, and a late brake only throws the vehicle back up
      off it, so there the thrust only ever goes down (the least of the PD's
      and the last), until the vehicle is above twice the flare height again.
    """

    hover_thrust_n: float
    rate_m_s: float
    omega_rad_s: float
    touchdown_m_s: float = math.inf
    brake_m_s2: float = 3.0
    flare_z_m: float = 0.0
    t0_s: float = 0.0
    z0_m: float = 0.0
    _flare_thrust_n: float | None = None
    _sent: deque[tuple[float, float]] = field(default_factory=deque)  # (t_s, thrust_n), the last second's

    def start(self, t_s: float, z_m: float) -> None:
        self.t0_s, self.z0_m, self._flare_thrust_n = t_s, z_m, None
        self._sent.clear()

    def reference_m(self, t_s: float) -> float:
        return self.z0_m - self.rate_m_s * (t_s - self.t0_s)

    def descent_bound_m_s(self, z_m: float, lookahead_s: float = 0.0) -> float:
        """The fastest descent allowed at height ``z_m``: braking at brake_m_s2, ``lookahead_s`` late, ends at touchdown_m_s.

        Solves z = v d + (v^2 - v_td^2) / (2 a) for v (d the lookahead, a the brake).
        """
        a, d = self.brake_m_s2, lookahead_s
        return -a * d + math.sqrt(a * a * d * d + self.touchdown_m_s**2 + 2.0 * a * max(z_m, 0.0))

    def sent(self, t_s: float, thrust_n: float) -> None:
        """The thrust the machine sent at ``t_s``, after its limits: what the prediction flies."""
        self._sent.append((t_s, thrust_n))
        while len(self._sent) > 1 and self._sent[0][0] <= t_s - 1.0:
            self._sent.popleft()

    def predict(self, t_s: float, z_m: float, vz_m_s: float, lookahead_s: float) -> tuple[float, float]:
        """(z, vz) ``lookahead_s`` on, under the mean thrust sent over the last ``lookahead_s``; at rest where it reaches the floor."""
        recent = [thrust for t, thrust in self._sent if t > t_s - lookahead_s]
        if lookahead_s <= 0.0 or not recent:
            return z_m, vz_m_s
        d = lookahead_s
        accel = sum(recent) / len(recent) * G0_M_S2 / self.hover_thrust_n - G0_M_S2
        z = z_m + vz_m_s * d + 0.5 * accel * d * d
        return (z, vz_m_s + accel * d) if z > 0.0 else (0.0, 0.0)

    def thrust_n(self, t_s: float, z_m: float, vz_m_s: float, lookahead_s: float = 0.0) -> float:
        z, vz = self.predict(t_s, z_m, vz_m_s, lookahead_s)
        w = self.omega_rad_s
        accel = w * w * (self.reference_m(t_s + lookahead_s) - z) + 2.0 * w * (-self.rate_m_s - vz)
        bound = self.descent_bound_m_s(z, lookahead_s)
        if vz < -bound:
            accel = max(accel, 2.0 * w * (-bound - vz))
        thrust = self.hover_thrust_n + self.hover_thrust_n / G0_M_S2 * accel
        if self._flare_thrust_n is not None and z > 2.0 * self.flare_z_m:
            self._flare_thrust_n = None  # thrown back up out of the cushion: the PD again
        if self._flare_thrust_n is not None:
            thrust = min(thrust, self._flare_thrust_n)
        if z < self.flare_z_m:
            self._flare_thrust_n = thrust
        return thrust
