"""The hover a flight flies on, as the machine keeps it: the calibration's, then the take-off's, then the vehicle's.

Until the lift-off the flight flies on the calibration's hover. LIFTOFF
starts the take-off's search (``hover.py``: what the commands sent and the
samples seen imply); the lift-off bounds the hover between the thrust the
vehicle sat on the floor with and the one that lifted it; TAKEOFF refines it
from the climb; in FLYING it follows the vehicle (a sagging battery) with
the time constant ``SafetyLimits.hover_track_s``. Each hover set is flown on
at once (the policy's thrust about it, the landings and holds on it), and
bounds the dead-man envelope as far as ``envelope_hover_n`` trusts it.
``FlightHover.record()`` is the manifest's and metrics.json's hover section.
The machine (``machine.py``) says when: it calls these as it takes the rows.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

from cfdeploy.safety.conditions import FlightState
from cfdeploy.safety.envelope import DeadManEnvelope
from cfdeploy.safety.hover import HoverSearch, envelope_hover_n
from cfdeploy.safety.limits import ThrustCalibration
from cfdeploy.safety.phases import Phase
from cfdeploy.safety.takeoff import LiftoffState

# The hover's refinement in TAKEOFF: over the last second of the climb, at least this high (the ground effect a few
# percent at most there) and at least this long (vz's noise then weighs 0.3 % against g).
HOVER_WINDOW_S, HOVER_MIN_HEIGHT_M, HOVER_MIN_SPAN_S = 1.0, 0.1, 0.3
# In FLYING: measured over the last 2 s (1 s at least), then followed with SafetyLimits.hover_track_s.
TRACK_WINDOW_S, TRACK_MIN_SPAN_S = 2.0, 1.0
MAX_HOVER_OF_MAX = 0.95  # a hover found is at most this share of the vehicle's thrust: the policy keeps some room above


class FlightHover:
    """This flight's hover, kept in ``state`` (its ``liftoff``, and the hover of its ``calibration`` and ``envelope``).

    calibration : the vehicle's calibration as given (the flight's, in ``state``, carries the hover found);
    envelope : the vehicle's dead-man envelope as given, or None (``state.envelope`` is bounded by the hover found).
    """

    def __init__(self, state: FlightState, calibration: ThrustCalibration | None, envelope: DeadManEnvelope | None):
        self._state = state
        self._calibration = calibration
        self._envelope = envelope

    @property
    def hover_thrust_n(self) -> float:
        """The hover this flight flies on: the calibration's until the take-off has found the vehicle's own."""
        return self._state.calibration.hover_thrust_n

    @property
    def ratio(self) -> float:
        """The hover flown on over the calibration's."""
        return self.hover_thrust_n / self._calibration.hover_thrust_n

    def record(self) -> dict[str, Any] | None:
        """What the take-off found, for the manifest and metrics.json: None before a lift-off was tried."""
        lo = self._state.liftoff
        if lo is None:
            return None
        cal = self._calibration
        found = lo.found_n

        def units(n: float | None) -> float | None:
            return None if n is None else cal.units(n)

        return {
            "calibration_hover_n": lo.calibration_hover_n, "calibration_hover_units": units(lo.calibration_hover_n),
            "found_hover_n": found, "found_hover_units": units(found),
            "difference_pct": None if found is None else 100.0 * (found / lo.calibration_hover_n - 1.0),
            "liftoff": lo.liftoff_t_s is not None,
            "liftoff_t_s": lo.liftoff_t_s, "liftoff_after_s": None if lo.liftoff_t_s is None else lo.liftoff_t_s - lo.t0_s,
            "liftoff_thrust_n": lo.liftoff_thrust_n, "liftoff_thrust_units": units(lo.liftoff_thrust_n),
            "liftoff_hover_n": lo.liftoff_estimate_n,
            "floor_bound_n": lo.search.floor_bound_n, "envelope_hover_n": lo.envelope_hover_n,
            "flying_hover_n": lo.flying_n, "flying_hover_range_n": list(lo.flying_range_n) if lo.flying_range_n else None,
            "track_s": self._state.limits.hover_track_s,
            "ramp": {"start_n": lo.start_n, "rate_n_s": lo.rate_n_s, "limit_n": lo.limit_n},
            "method": "the lift-off and the climb's vertical dynamics (cfdeploy.safety.hover): H = g (integral of the rotor "
                      "thrust x (1 + ground effect) dt - drag dz) / (dvz + g dt) over the samples off the floor",
        }

    # -- as the machine takes the take-off's rows ------------------------------------------------
    def start_liftoff(self, t_s: float, z: float) -> None:
        """LIFTOFF begins at ``t_s`` from ``z``: the thrust ramp, and the search for the hover."""
        s, lim, cal, env = self._state, self._state.limits, self._calibration, self._envelope
        hover = cal.hover_thrust_n
        search = HoverSearch(
            lag_s=env.lag_s if env is not None else 0.0, shift_s=cal.state_delay_s + cal.command_delay_s,
            ground_effect=env.ground_effect if env is not None else (lambda height: 0.0),
            drag_n_per_mps=env.drag_n_per_mps if env is not None else 0.0,
        )
        s.liftoff = LiftoffState(t_s, z if math.isfinite(z) else 0.0, lim.liftoff_thrust_start * hover, lim.liftoff_thrust_rate * hover,
                                 cal.max_thrust_n, hover, search, spool_s=lim.liftoff_spool_s)

    def lifted_off(self, t_s: float, z: float) -> None:
        """The vehicle lifted off at ``t_s``, at ``z`` (TAKEOFF begins): fly on what the lift-off tells of the hover."""
        lo = self._state.liftoff
        lo.liftoff_t_s, lo.liftoff_thrust_n = t_s, lo.ramp_n(t_s)
        # What the lift-off tells of the hover: no less than the thrust the vehicle sat on the floor with, no more than
        # what lifted it (with the ground cushion under it, where the vehicle's model has one); within those, the
        # calibration's. The climb refines it (sent).
        env = self._envelope
        ceiling_n = lo.liftoff_thrust_n * (1.0 + env.ground_effect(max(lo.height_m(z), 0.0))) if env is not None else math.inf
        lo.liftoff_estimate_n = min(max(lo.calibration_hover_n, lo.search.floor_bound_n), ceiling_n)
        self._set(lo.liftoff_estimate_n)

    def profile_begins(self) -> None:
        """FLYING begins on the hover the take-off found; from here it follows the vehicle."""
        lo = self._state.liftoff
        if lo is not None:
            lo.frozen = True
            lo.flying_n = lo.found_n

    def sent(self, phase: Phase, t_s: float, thrust_n: float) -> None:
        """Feed the hover search the command just formed; in TAKEOFF, refine the hover from the climb so far; in FLYING,
        let it follow the vehicle (a sagging battery) with the time constant ``hover_track_s``."""
        lo, lim = self._state.liftoff, self._state.limits
        if lo is None or phase not in (Phase.LIFTOFF, Phase.TAKEOFF, Phase.FLYING):
            return
        if phase is Phase.FLYING and not lim.hover_track_s > 0:
            return
        dt = t_s - lo.search.last_sent_s if lo.search.last_sent_s is not None else 0.0
        lo.search.sent(t_s, thrust_n)
        if phase is Phase.LIFTOFF:
            self._bound_envelope(max(lo.calibration_hover_n, lo.search.floor_bound_n))
        elif phase is Phase.TAKEOFF:
            refined = lo.search.estimate(since_s=t_s - HOVER_WINDOW_S, min_height_m=HOVER_MIN_HEIGHT_M, min_span_s=HOVER_MIN_SPAN_S)
            if refined is not None:
                self._set(refined)
        else:
            lo.search.forget_before(t_s - 2.0 * TRACK_WINDOW_S)
            measured = lo.search.estimate(since_s=t_s - TRACK_WINDOW_S, min_height_m=HOVER_MIN_HEIGHT_M, min_span_s=TRACK_MIN_SPAN_S)
            if measured is not None and lo.flying_n is not None:
                self._set(lo.flying_n + min(max(dt, 0.0) / lim.hover_track_s, 1.0) * (measured - lo.flying_n))

    # -- internals ----------------------------------------------------------------------------
    def _set(self, found_n: float) -> None:
        """Fly on ``found_n`` from now on (the policy's thrust about it, the landings and holds on it), bounded by the
        vehicle's thrust; the envelope counts with it as far as ``envelope_hover_n`` trusts it."""
        s, lo, cal = self._state, self._state.liftoff, self._calibration
        found = min(max(found_n, cal.min_thrust_n + 1e-6), MAX_HOVER_OF_MAX * cal.max_thrust_n)
        if lo.frozen:  # FLYING: the take-off's hover stays on record; the one flown on follows the vehicle
            lo.flying_n = found
            low, high = lo.flying_range_n or (found, found)
            lo.flying_range_n = (min(low, found), max(high, found))
        else:
            lo.found_n = found
        s.calibration = replace(s.calibration, hover_thrust_n=found)
        if s.reckoning is not None:
            s.reckoning.hover_n = found
        self._bound_envelope(envelope_hover_n(found, lo.calibration_hover_n, lo.search.floor_bound_n, s.limits.max_hover_error))

    def _bound_envelope(self, hover_n: float) -> None:
        """The dead-man envelope of a vehicle that hovers at ``hover_n`` (its mass in the calibration's newtons)."""
        s, lo, env = self._state, self._state.liftoff, self._envelope
        lo.envelope_hover_n = hover_n
        if env is not None:
            s.envelope = replace(env, mass_kg=env.mass_kg * hover_n / lo.calibration_hover_n)
