"""Dead reckoning: the vehicle's altitude and vertical speed carried on from the last sample, for a telemetry gap.

While the telemetry is missing and the uplink still works (HOLD, BLIND_DESCENT),
the machine still commands the vehicle, and it needs a state to command it
from. ``DeadReckoning`` keeps one: every sample resets it (dated back by the
estimator's own delay), and between samples it integrates the thrust the
machine sent through the vehicle's model, the same one the dead-man envelope
bounds (``DeadManEnvelope``: mass, the rotors' lag, ground effect, drag), or,
for a vehicle without one, the thrust calibration alone (mass = hover / g).

The commands it gives come from that state, with the landing controller's
gains (omega^2, 2 omega), with the model's ground effect and drag
taken out of the thrust, and the acceleration asked for bounded by the landing's
brake (``landing_brake_m_s2``):

- the hold: back to the altitude where the hold began, at vz 0: the hover
  thrust, corrected by the last known vertical speed;
- the blind descent: the landing's rate (``landing_rate_m_s``), on the velocity
  term alone: nothing is measured, so there is no altitude to catch up with, and
  a PD on a ramp started from rest would overshoot the rate (0.34 m/s for 0.3)
  catching up with it. Its ground effect is counted ``blind_error_m`` higher
  than the estimate (``ground_effect_margin_m``): taken out at the estimate, a
  vehicle that lags its estimate by 10 cm would get, still 10 cm up, the half
  hover thrust made for the cushion at the floor, and drop (0.8 m/s); taken
  out higher, the cushion slows the vehicle wherever it really is, and the
  descent follows the estimate down to the floor. And its thrust falls no
  faster than ``blind_letdown_per_s`` of the hover per second (the machine
  bounds it): a vehicle that reached its cushion before its estimate floats
  there, an undamped spring, and a thrust made for the estimate sinking through
  the cushion at 0.3 m/s would let it down from rest at up to twice that;
  slowly, it follows its float height down.

Open loop, its error grows with the square of the time (a thrust error of
1 % of hover is 5 cm after a second), which is why a hold is short
(``gap_hold_s``) and a blind descent ends on the floor with a margin
(``blind_error_m`` and ``blind_overshoot_m``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cfdeploy.safety.envelope import DeadManEnvelope
from cfdeploy.safety.limits import G0_M_S2

_STEP_S = 0.002  # the integration step: a fifth of a control period, a fortieth of the rotors' lag


@dataclass
class DeadReckoning:
    """The dead-reckoned (z, vz) of the vehicle, and the rotor thrust it has, on the machine's clock.

    hover_n : the calibration's hover thrust (the weight the model holds up).
    envelope : the vehicle's model (mass, lag, ground effect, drag), or None: the mass alone.
    """

    hover_n: float
    envelope: DeadManEnvelope | None = None
    t_s: float | None = None
    z_m: float = math.nan
    vz_m_s: float = math.nan
    rotor_n: float = 0.0
    sample_t_s: float | None = None  # the time stamp of the sample it was last reset by
    ground_effect_margin_m: float = 0.0  # ground effect counted this much higher (a blind descent: blind_error_m)

    @property
    def mass_kg(self) -> float:
        return self.envelope.mass_kg if self.envelope is not None else self.hover_n / G0_M_S2

    def ground_effect(self, z_m: float) -> float:
        """The model's ground effect at ``z_m``, taken ``ground_effect_margin_m`` higher (the model and the command
        alike, so the two agree)."""
        return self.envelope.ground_effect(z_m + self.ground_effect_margin_m) if self.envelope is not None else 0.0

    def drag_n_per_mps(self) -> float:
        return self.envelope.drag_n_per_mps if self.envelope is not None else 0.0

    def observe(self, t_s: float, z_m: float, vz_m_s: float, rotor_n: float) -> None:
        """A sample: the state as measured at ``t_s`` (already dated back by the estimator's delay)."""
        self.t_s, self.z_m, self.vz_m_s, self.rotor_n = t_s, z_m, vz_m_s, rotor_n

    def advance(self, t_s: float, command_n: float) -> None:
        """Carry the state on to ``t_s`` under ``command_n`` (held since the state's time), through the rotors' lag."""
        if self.t_s is None or not (math.isfinite(self.z_m) and math.isfinite(self.vz_m_s)):
            return
        lag = self.envelope.lag_s if self.envelope is not None else 0.0
        m, drag = self.mass_kg, self.drag_n_per_mps()
        remaining = t_s - self.t_s
        while remaining > 1e-12:
            dt = min(_STEP_S, remaining)
            self.rotor_n = command_n + (self.rotor_n - command_n) * math.exp(-dt / lag) if lag > 0 else command_n
            accel = (self.rotor_n * (1.0 + self.ground_effect(self.z_m)) - self.hover_n - drag * self.vz_m_s) / m
            self.z_m += self.vz_m_s * dt + 0.5 * accel * dt * dt
            self.vz_m_s += accel * dt
            remaining -= dt
        self.t_s = t_s

    def thrust_n(self, z_ref_m: float | None, vz_ref_m_s: float, omega_rad_s: float, max_accel_m_s2: float) -> float:
        """The thrust that brings the dead-reckoned state onto (z_ref, vz_ref): a critically damped PD (without a
        z_ref, its velocity term alone), the model's ground effect and drag taken out, the acceleration bounded by
        ``max_accel_m_s2``."""
        w = omega_rad_s
        accel = 2.0 * w * (vz_ref_m_s - self.vz_m_s)
        if z_ref_m is not None:
            accel += w * w * (z_ref_m - self.z_m)
        accel = min(max(accel, -max_accel_m_s2), max_accel_m_s2)
        force = self.hover_n + self.drag_n_per_mps() * self.vz_m_s + self.mass_kg * accel
        return force / (1.0 + self.ground_effect(self.z_m))
