"""Mechanism: the safety machine, which evaluates the table (table.py) tick by tick and forms the command.

What it owns: the phase, the precedence of the rows (preflight runs every
check and refuses with all that hold; a tick takes at most one phase change,
the first row in table order that holds from the phase; the command limits
act after, in table order), what each phase sends (zero thrust to unlock,
the policy's thrust, the landing controller's, motors off, the emergency
stop, the hold and the blind descent on the dead-reckoned state: ``dead_reckoning.py``),
the phase clocks the conditions read, and the exit code. Which
condition triggers what is the table's; whether a condition holds is
conditions.py's (and takeoff_conditions.py's). The package docstring (``cfdeploy.safety``) shows how to
drive it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

from cfdeploy.runtime.events import Event
from cfdeploy.safety.conditions import (
    FlightState,
    track_battery,
    track_dead_reckoning,
    track_overruns,
    track_rotor_thrust,
    track_touchdown,
    track_tracking,
)
from cfdeploy.safety.envelope import DeadManEnvelope
from cfdeploy.safety.hover import HoverSearch, envelope_hover_n
from cfdeploy.safety.inputs import HasPlant, PreflightInputs, ReferenceProfile, Telemetry, TickInputs
from cfdeploy.safety.landing import LandingController
from cfdeploy.safety.limits import SafetyLimits, ThrustCalibration
from cfdeploy.safety.phases import AIRBORNE, BLIND, LANDING_PHASES, POLICY_PHASES, TERMINAL, Action, Phase
from cfdeploy.safety.table import COMMAND, PREFLIGHT, TICK, TRANSITIONS, Transition, row_for
from cfdeploy.safety.takeoff import LiftoffState, ramp_reference, takeoff_duration_s
from cfdeploy.safety.takeoff_conditions import track_liftoff

# The hover's refinement in TAKEOFF: over the last second of the climb, at least this high (the ground effect a few
# percent at most there) and at least this long (vz's noise then weighs 0.3 % against g).
HOVER_WINDOW_S, HOVER_MIN_HEIGHT_M, HOVER_MIN_SPAN_S = 1.0, 0.1, 0.3
# In FLYING: measured over the last 2 s (1 s at least), then followed with SafetyLimits.hover_track_s.
TRACK_WINDOW_S, TRACK_MIN_SPAN_S = 2.0, 1.0
MAX_HOVER_OF_MAX = 0.95  # a hover found is at most this share of the vehicle's thrust: the policy keeps some room above

# The rows each phase evaluates, in table order (the order is the precedence).
_PREFLIGHT_ROWS = tuple(r for r in TRANSITIONS if r.when == PREFLIGHT and r.action is Action.REFUSE)
_TICK_ROWS = {phase: tuple(r for r in TRANSITIONS if r.when == TICK and phase in r.sources) for phase in Phase}
_COMMAND_ROWS = {phase: tuple(r for r in TRANSITIONS if r.when == COMMAND and phase in r.sources) for phase in Phase}


# -- preflight --------------------------------------------------------------------------------


def preflight_refusals(
    t_s: float,
    telemetry: Telemetry | None,
    card: HasPlant | None,
    calibration: ThrustCalibration | None,
    limits: SafetyLimits,
    plant: str = "crazyflie",
) -> tuple[Event, ...]:
    """Every preflight refusal, in table order (empty: the vehicle may arm). Pure: poll it freely.

    The link's state (alive, round trip) is the telemetry's; with none yet, nothing has been heard.
    """
    inputs = PreflightInputs(t_s, telemetry, card, calibration, limits, plant)
    out = []
    for row in _PREFLIGHT_ROWS:
        reason = row.check(inputs)
        if reason is not None:
            out.append(Event(t_s, row.kind, reason, row.action.value))
    return tuple(out)


@dataclass(frozen=True)
class PreflightResult:
    refusals: tuple[Event, ...]

    @property
    def ok(self) -> bool:
        return not self.refusals

    def message(self) -> str:
        """One line for the user."""
        return "preflight refused: " + "; ".join(e.reason for e in self.refusals) if self.refusals else "preflight passed"


# -- the machine --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Command:
    """What to send this tick, and why.

    ``thrust_n`` is what to send (total thrust, N; 0 when ``motors_off``).
    ``emergency_stop``: send the vehicle's emergency stop (and stop any
    keepalive), best effort, since the link may be gone. ``source``: "policy",
    "landing", "dead_reckoning" (HOLD, BLIND_DESCENT, and the tick a hold resumes
    on, before the policy is asked) or "none". ``requested_thrust_n``: what the source asked for,
    before the limits (NaN where it is not finite, or none). ``limited``: the
    limit rows that changed it. ``windup``: a limit moved the policy's thrust
    against its error (cut it while the reference is above the vehicle, or
    raised it while below), so an integrating policy must not integrate this
    tick's error (anti-windup: the dead-man envelope holds a climb back for
    seconds, and an integral grown meanwhile throws the vehicle past the
    reference once it is let go).
    """

    t_s: float
    phase: Phase
    thrust_n: float
    motors_off: bool
    emergency_stop: bool
    source: str
    reference_m: float | None
    requested_thrust_n: float
    limited: tuple[str, ...] = ()
    events: tuple[Event, ...] = ()
    windup: bool = False

    @property
    def done(self) -> bool:
        """The flight is over: stop the loop (after a normal end, send notify-stop and close)."""
        return self.phase in TERMINAL

    @property
    def policy_in_control(self) -> bool:
        return self.source == "policy"


class SafetyMachine:
    """The safety layer of one flight. See the package docstring (``cfdeploy.safety``) for how to drive it.

    Parameters
    ----------
    profile : the reference profile (``reference(t)``, ``duration_s``); its
        time starts when the takeoff ramp ends.
    calibration : the vehicle's thrust calibration, or None (preflight refuses).
    limits : the thresholds (default ``SafetyLimits()``).
    plant : the plant the model card must be made for.
    envelope : the vehicle's dead-man envelope (``envelope.py``), or None: the
        ``dead_man_envelope`` limit then never acts.
    """

    def __init__(
        self,
        profile: ReferenceProfile,
        calibration: ThrustCalibration | None,
        limits: SafetyLimits | None = None,
        plant: str = "crazyflie",
        envelope: DeadManEnvelope | None = None,
    ):
        self._state = FlightState(profile, calibration, limits or SafetyLimits(), envelope)
        self.plant = plant
        self.phase = Phase.PREFLIGHT
        self.events: list[Event] = []
        self.failsafe = False
        self.refused = False
        self.limit_ticks = {row.kind: 0 for row in TRANSITIONS if row.when == COMMAND}
        self.limit_first_t_s: dict[str, float] = {}
        self._stops_seen = 0
        self._landing: LandingController | None = None
        self._calibration = calibration  # as given: the take-off's hover replaces the one the flight flies on
        self._envelope = envelope

    @property
    def profile(self) -> ReferenceProfile:
        return self._state.profile

    @property
    def calibration(self) -> ThrustCalibration | None:
        return self._state.calibration

    @property
    def limits(self) -> SafetyLimits:
        return self._state.limits

    @property
    def envelope(self) -> DeadManEnvelope | None:
        return self._state.envelope

    @property
    def hover_thrust_n(self) -> float:
        """The hover this flight flies on: the calibration's until the take-off has found the vehicle's own."""
        return self._state.calibration.hover_thrust_n

    @property
    def hover_ratio(self) -> float:
        """The hover flown on over the calibration's: the policy's thrust deviation is scaled by it (a vehicle that
        needs 35 % more thrust to hover needs 35 % more to accelerate as the policy asks)."""
        return self.hover_thrust_n / self._calibration.hover_thrust_n

    def hover_record(self) -> dict[str, Any] | None:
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
            "track_s": self.limits.hover_track_s,
            "ramp": {"start_n": lo.start_n, "rate_n_s": lo.rate_n_s, "limit_n": lo.limit_n},
            "method": "the lift-off and the climb's vertical dynamics (cfdeploy.safety.hover): H = g (integral of the rotor "
                      "thrust x (1 + ground effect) dt - drag dz) / (dvz + g dt) over the samples off the floor",
        }

    # -- preflight ----------------------------------------------------------------------------
    def preflight(self, t_s: float, telemetry: Telemetry | None, *, card: HasPlant | None) -> PreflightResult:
        """Run every preflight check; arm if all pass. Refusals are recorded (exit code 2).

        telemetry : the newest sample with the link's state (alive, and its round trip as the backend
            measured it: None where it cannot); None: nothing heard yet.
        """
        if self.phase is not Phase.PREFLIGHT:
            raise RuntimeError(f"preflight() in phase {self.phase.value}: it runs once, before arming")
        refusals = preflight_refusals(t_s, telemetry, card, self.calibration, self.limits, self.plant)
        self.events.extend(refusals)
        self.refused = bool(refusals)
        if not refusals:
            self._take(row_for("armed", Phase.PREFLIGHT), t_s, math.nan, "every preflight check passed")
        return PreflightResult(refusals)

    # -- the tick -----------------------------------------------------------------------------
    def reference_m(self, t_s: float) -> float | None:
        """The reference for the policy this tick, or None when the policy is not in control."""
        s = self._state
        if self.phase is Phase.TAKEOFF and s.takeoff is not None:
            t0, z0, r1, duration = s.takeoff
            return ramp_reference(z0, r1, duration, t_s - t0)
        if self.phase is Phase.FLYING and s.fly_t_s is not None:
            return float(self.profile.reference(t_s - s.fly_t_s))
        return None

    def _blind_reference(self, t_s: float) -> tuple[float, float]:
        """The dead-reckoned state's reference (z, vz) in HOLD (where the hold began, at rest) and BLIND_DESCENT (the
        landing's rate; z, a ramp down from where the descent began, is only logged)."""
        s = self._state
        if self.phase is Phase.HOLD:
            return s.hold[2], 0.0
        t0, z0 = s.blind
        rate = self.limits.landing_rate_m_s
        return z0 - rate * (t_s - t0), -rate

    def step(
        self,
        t_s: float,
        telemetry: Telemetry | None,
        *,
        thrust_n: float = math.nan,
        overruns: int = 0,
        stop_requests: int = 0,
        stop_source: str = "SIGINT (Ctrl-C)",
    ) -> Command:
        """One tick: take at most one transition of the table, then form the command.

        telemetry : the newest sample with the link's state as the backend read it (None: nothing heard
            yet, the link not alive); the sample's age is ``t_s - telemetry.t_s``. Of the link:
            ``link_alive``, the backend's word on it; ``lost_reason``, why it is lost, for the event;
            ``round_trip_s``, its latest measured round trip (None: not measured): the landing predicts the
            vehicle that far ahead, with the estimator's delay and the telemetry's age; ``uplink_age_s``,
            how long since the vehicle last answered anything (a radio acknowledgement, an echo), on a
            backend that can tell; None: it cannot, and a telemetry gap is then the link's
            (stale_telemetry). Given, a gap while it answers is held (docs/safety.md).
        thrust_n : the controller's total thrust (N), asked with ``reference_m(t_s)``;
            ignored when the policy is not in control, a fault when not finite while it is.
        overruns : the loop's overrun count so far (the machine counts those within ``overrun_window_s``).
        stop_requests : how many Ctrl-C / SIGTERM have arrived so far (a counter, so passing
            it every tick is safe); ``stop_source`` names the latest for the event.
        """
        tick = TickInputs(t_s, telemetry, float(thrust_n), int(overruns), stop_requests > self._stops_seen, stop_source,
                          policy_asked=self.phase in POLICY_PHASES)
        self._stops_seen = max(self._stops_seen, stop_requests)
        track_battery(self._state, self.phase, tick)
        track_overruns(self._state, tick)
        track_rotor_thrust(self._state, tick)
        track_touchdown(self._state, self.phase, tick)
        track_dead_reckoning(self._state, self.phase, tick)
        track_liftoff(self._state, self.phase, tick)
        track_tracking(self._state, self.phase, tick)
        raised: list[Event] = []
        for row in _TICK_ROWS[self.phase]:
            reason = row.check(self._state, tick)
            if reason is not None:
                raised.append(self._take(row, t_s, tick.z, reason))
                break
        command = self._command(tick, tuple(raised))
        self._state.last_t_s, self._state.last_thrust_n = t_s, command.thrust_n
        self._search_hover(t_s, command.thrust_n)
        return command

    # -- results ------------------------------------------------------------------------------
    @property
    def exit_code(self) -> int:
        """0 after a normal flight, 1 after any failsafe (or a flight not finished), 2 after a refused preflight."""
        if self.failsafe:
            return 1
        if self.phase is Phase.DISARMED:
            return 0
        return 2 if self.refused else 1

    @property
    def must_exit_nonzero(self) -> bool:
        return self.exit_code != 0

    def note(self, t_s: float, kind: str, reason: str, action: str) -> Event:
        """Record what the machine did not decide but the flight's record must say (what the vehicle's own failsafe
        did while the host could not see it); no phase changes."""
        event = Event(t_s, kind, reason, action)
        self.events.append(event)
        return event

    def failsafe_events(self) -> list[Event]:
        failsafe_kinds = {(row.kind, row.action.value) for row in TRANSITIONS if row.failsafe}
        return [e for e in self.events if (e.kind, e.action) in failsafe_kinds]

    def summary(self) -> dict[str, Any]:
        """For metrics.json: the end, every event, and how often each limit acted."""
        return {
            "phase": self.phase.value,
            "exit_code": self.exit_code,
            "failsafe": self.failsafe,
            "events": [e.to_dict() for e in self.events],
            "limits": {k: {"ticks": n, "first_t_s": self.limit_first_t_s.get(k)} for k, n in self.limit_ticks.items()},
            "hover": self.hover_record(),
        }

    # -- internals ----------------------------------------------------------------------------
    def _take(self, row: Transition, t_s: float, z: float, reason: str) -> Event:
        event = Event(t_s, row.kind, reason, row.action.value)
        self.events.append(event)
        self.failsafe = self.failsafe or row.failsafe
        s = self._state
        previous = self.phase
        self.phase = s.hold[1] if row.action is Action.RESUME else row.target
        if row.action is Action.RESUME:
            s.hold = None  # back to the phase held: its clocks (the ramp, the profile) ran on through the hold
        elif self.phase in BLIND:
            self._enter_gap(previous, t_s)
        elif self.phase is Phase.LIFTOFF:
            self._start_liftoff(t_s, z)
        elif self.phase is Phase.TAKEOFF:
            r1 = float(self.profile.reference(0.0))
            s.takeoff = (t_s, z, r1, takeoff_duration_s(z, r1, self.limits))
            lo = s.liftoff
            lo.liftoff_t_s, lo.liftoff_thrust_n = t_s, lo.ramp_n(t_s)
            # What the lift-off tells of the hover: no less than the thrust the vehicle sat on the floor with, no more than
            # what lifted it (with the ground cushion under it, where the vehicle's model has one); within those, the
            # calibration's. The climb refines it (_search_hover).
            env = self._envelope
            ceiling_n = lo.liftoff_thrust_n * (1.0 + env.ground_effect(max(lo.height_m(z), 0.0))) if env is not None else math.inf
            lo.liftoff_estimate_n = min(max(lo.calibration_hover_n, lo.search.floor_bound_n), ceiling_n)
            self._set_hover(lo.liftoff_estimate_n)
        elif self.phase is Phase.FLYING:
            s.fly_t_s = t_s
            if s.liftoff is not None:  # the profile starts on the hover the take-off found; it follows the vehicle from here
                s.liftoff.frozen = True
                s.liftoff.flying_n = s.liftoff.found_n
        elif self.phase in LANDING_PHASES and previous not in LANDING_PHASES:
            lim = self.limits
            self._landing = LandingController(self.calibration.hover_thrust_n, lim.landing_rate_m_s, lim.landing_omega_rad_s,
                                              lim.max_touchdown_m_s, lim.landing_brake_m_s2, lim.flare_z_m)
            self._landing.start(t_s, z)
            self._landing.sent(s.last_t_s if s.last_t_s is not None else t_s, s.last_thrust_n)  # what the rotors have now
            s.landing_deadline_s = t_s + max(z, 0.0) / lim.landing_rate_m_s + lim.landing_timeout_margin_s
        return event

    # -- the take-off's hover ------------------------------------------------------------------
    def _start_liftoff(self, t_s: float, z: float) -> None:
        s, lim, cal, env = self._state, self.limits, self._calibration, self._envelope
        hover = cal.hover_thrust_n
        search = HoverSearch(
            lag_s=env.lag_s if env is not None else 0.0, shift_s=cal.state_delay_s + cal.command_delay_s,
            ground_effect=env.ground_effect if env is not None else (lambda height: 0.0),
            drag_n_per_mps=env.drag_n_per_mps if env is not None else 0.0,
        )
        s.liftoff = LiftoffState(t_s, z if math.isfinite(z) else 0.0, lim.liftoff_thrust_start * hover, lim.liftoff_thrust_rate * hover,
                                 cal.max_thrust_n, hover, search, spool_s=lim.liftoff_spool_s)

    def _search_hover(self, t_s: float, thrust_n: float) -> None:
        """Feed the hover search the command just formed; in TAKEOFF, refine the hover from the climb so far; in FLYING,
        let it follow the vehicle (a sagging battery) with the time constant ``hover_track_s``."""
        lo = self._state.liftoff
        if lo is None or self.phase not in (Phase.LIFTOFF, Phase.TAKEOFF, Phase.FLYING):
            return
        if self.phase is Phase.FLYING and not self.limits.hover_track_s > 0:
            return
        dt = t_s - lo.search.last_sent_s if lo.search.last_sent_s is not None else 0.0
        lo.search.sent(t_s, thrust_n)
        if self.phase is Phase.LIFTOFF:
            self._bound_envelope(max(lo.calibration_hover_n, lo.search.floor_bound_n))
        elif self.phase is Phase.TAKEOFF:
            refined = lo.search.estimate(since_s=t_s - HOVER_WINDOW_S, min_height_m=HOVER_MIN_HEIGHT_M, min_span_s=HOVER_MIN_SPAN_S)
            if refined is not None:
                self._set_hover(refined)
        else:
            lo.search.forget_before(t_s - 2.0 * TRACK_WINDOW_S)
            measured = lo.search.estimate(since_s=t_s - TRACK_WINDOW_S, min_height_m=HOVER_MIN_HEIGHT_M, min_span_s=TRACK_MIN_SPAN_S)
            if measured is not None and lo.flying_n is not None:
                self._set_hover(lo.flying_n + min(max(dt, 0.0) / self.limits.hover_track_s, 1.0) * (measured - lo.flying_n))

    def _set_hover(self, found_n: float) -> None:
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
        self._bound_envelope(envelope_hover_n(found, lo.calibration_hover_n, lo.search.floor_bound_n, self.limits.max_hover_error))

    def _bound_envelope(self, hover_n: float) -> None:
        """The dead-man envelope of a vehicle that hovers at ``hover_n`` (its mass in the calibration's newtons)."""
        s, lo, env = self._state, self._state.liftoff, self._envelope
        lo.envelope_hover_n = hover_n
        if env is not None:
            s.envelope = replace(env, mass_kg=env.mass_kg * hover_n / lo.calibration_hover_n)

    def _enter_gap(self, previous: Phase, t_s: float) -> None:
        s = self._state
        if previous not in BLIND:
            s.gap_sample_t_s = s.reckoning.sample_t_s
            s.reckoning_error_m = None
        z = s.reckoning.z_m
        if self.phase is Phase.HOLD:
            s.hold = (t_s, previous, z)
        else:
            s.hold, s.blind = None, (t_s, z)

    def _state_age_s(self, tick: TickInputs) -> float:
        """How old the telemetry's state is when a command based on it reaches the vehicle: the estimator's delay,
        the telemetry's age on the host and the link's round trip (as far as they are known)."""
        age = tick.age_s if math.isfinite(tick.age_s) else 0.0
        return self.calibration.state_delay_s + max(age, 0.0) + (tick.round_trip_s or 0.0)

    def _command(self, tick: TickInputs, events: tuple[Event, ...]) -> Command:
        phase = self.phase
        if phase is Phase.ARMED:
            s = self._state
            s.armed_t_s = tick.t_s if s.armed_t_s is None else s.armed_t_s
            return Command(tick.t_s, phase, 0.0, False, False, "none", None, math.nan, (), events)
        if phase not in AIRBORNE:
            return Command(tick.t_s, phase, 0.0, True, phase is Phase.EMERGENCY_STOP, "none", None, math.nan, (), events)
        blind = phase in BLIND or (phase in POLICY_PHASES and not tick.policy_asked and any(e.action == Action.RESUME.value
                                                                                           for e in events))
        if blind:
            # No telemetry (or back this tick, the policy not yet asked): fly the dead-reckoned state.
            z_ref, vz_ref = self._blind_reference(tick.t_s) if phase in BLIND else (self._state.reckoning.z_m, 0.0)
            lim = self.limits
            source, reference = "dead_reckoning", z_ref
            hold_at = None if phase is Phase.BLIND_DESCENT else z_ref  # a descent: the rate alone (dead_reckoning.py)
            requested = self._state.reckoning.thrust_n(hold_at, vz_ref, lim.landing_omega_rad_s, lim.landing_brake_m_s2)
        elif phase is Phase.LIFTOFF:
            source, requested, reference = "takeoff", self._state.liftoff.ramp_n(tick.t_s), None
        elif phase in POLICY_PHASES and not tick.policy_asked:
            # Lifted off this tick: the policy was not asked (reference_m was None), so its thrust_n
            # means nothing; the hover found, and the policy flies from the next tick.
            source, requested, reference = "takeoff", self.hover_thrust_n, self.reference_m(tick.t_s)
        elif phase in POLICY_PHASES:
            source, requested, reference = "policy", tick.thrust_n, self.reference_m(tick.t_s)
        else:
            source, reference = "landing", self._landing.reference_m(tick.t_s)
            requested = self._landing.thrust_n(tick.t_s, tick.z, tick.vz, self._state_age_s(tick))
        thrust, limited = requested, []
        for row in _COMMAND_ROWS[phase]:
            thrust, acted = row.check(self._state, tick, thrust)
            if acted:
                limited.append(row.kind)
                self.limit_ticks[row.kind] += 1
                self.limit_first_t_s.setdefault(row.kind, tick.t_s)
        if source == "landing":
            self._landing.sent(tick.t_s, thrust)
        windup = source == "policy" and reference is not None and bool(limited) and (
            (thrust < requested and reference > tick.z) or (thrust > requested and reference < tick.z))
        return Command(tick.t_s, phase, thrust, False, False, source, reference, requested, tuple(limited), events, windup)
