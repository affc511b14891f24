"""Mechanism: the safety machine, which evaluates the table (table.py) tick by tick and forms the command.

What it owns: the phase, the precedence of the rows (preflight runs every
check and refuses with all that hold; a tick takes at most one phase change,
the first row in table order that holds from the phase; the command limits
act after, in table order), what each phase sends (zero thrust to unlock,
the policy's thrust, the landing controller's, motors off, the emergency
stop, the hold and the blind descent on the dead-reckoned state: ``dead_reckoning.py``),
the phase clocks the conditions read, and the exit code. Which
condition triggers what is the table's; whether a condition holds is
conditions.py's (and takeoff_conditions.py's); the hover it flies on, found
by the take-off and followed in FLYING, is flight_hover.py's. The package
docstring (``cfdeploy.safety``) shows how to drive it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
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
from cfdeploy.safety.flight_hover import FlightHover
from cfdeploy.safety.inputs import HasPlant, PreflightInputs, ReferenceProfile, Telemetry, TickInputs
from cfdeploy.safety.landing import LandingController
from cfdeploy.safety.limits import SafetyLimits, ThrustCalibration
from cfdeploy.safety.phases import AIRBORNE, BLIND, LANDING_PHASES, POLICY_PHASES, TERMINAL, Action, Phase
from cfdeploy.safety.table import COMMAND, PREFLIGHT, TICK, TRANSITIONS, Transition, row_for
from cfdeploy.safety.takeoff import ramp_reference, takeoff_duration_s
from cfdeploy.safety.takeoff_conditions import track_liftoff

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
        self._hover = FlightHover(self._state, calibration, envelope)  # the take-off's hover replaces the calibration's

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
        return self._hover.hover_thrust_n

    @property
    def hover_ratio(self) -> float:
        """The hover flown on over the calibration's: the policy's thrust deviation is scaled by it (a vehicle that
        needs 35 % more thrust to hover needs 35 % more to accelerate as the policy asks)."""
        return self._hover.ratio

    def hover_record(self) -> dict[str, Any] | None:
        """What the take-off found, for the manifest and metrics.json: None before a lift-off was tried."""
        return self._hover.record()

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
        self._hover.sent(self.phase, t_s, command.thrust_n)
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
            self._hover.start_liftoff(t_s, z)
        elif self.phase is Phase.TAKEOFF:
            r1 = float(self.profile.reference(0.0))
            s.takeoff = (t_s, z, r1, takeoff_duration_s(z, r1, self.limits))
            self._hover.lifted_off(t_s, z)
        elif self.phase is Phase.FLYING:
            s.fly_t_s = t_s
            self._hover.profile_begins()  # on the hover the take-off found; it follows the vehicle from here
        elif self.phase in LANDING_PHASES and previous not in LANDING_PHASES:
            lim = self.limits
            self._landing = LandingController(self.calibration.hover_thrust_n, lim.landing_rate_m_s, lim.landing_omega_rad_s,
                                              lim.max_touchdown_m_s, lim.landing_brake_m_s2, lim.flare_z_m)
            self._landing.start(t_s, z)
            self._landing.sent(s.last_t_s if s.last_t_s is not None else t_s, s.last_thrust_n)  # what the rotors have now
            s.landing_deadline_s = t_s + max(z, 0.0) / lim.landing_rate_m_s + lim.landing_timeout_margin_s
        return event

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
            self._state.reckoning.ground_effect_margin_m = lim.blind_error_m if phase is Phase.BLIND_DESCENT else 0.0
            requested = self._state.reckoning.thrust_n(hold_at, vz_ref, lim.landing_omega_rad_s, lim.landing_brake_m_s2)
            if phase is Phase.BLIND_DESCENT and self._state.last_t_s is not None:  # let down slowly (blind_letdown_per_s)
                s = self._state
                letdown_n = lim.blind_letdown_per_s * self.hover_thrust_n * max(tick.t_s - s.last_t_s, 0.0)
                requested = max(requested, s.last_thrust_n - letdown_n)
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
