"""The safety layer: every row of its table, and what a pilot would see happen.

``test_every_row_of_the_table`` runs over ``cfdeploy.safety.TRANSITIONS``
(each row, from each phase it leaves): a row added without a trigger here
fails. The physical claims (the landing descends at its rate and switches the
motors off only on the floor) are checked on a double integrator integrated
here (m = 0.029 kg, thrust minus weight, a floor at z = 0) and, for ground
effect, on the realistic plant.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from repo_paths import ROOT

from cfdeploy.runtime.backend import Measurement
from cfdeploy.runtime.card import ActionSpec, ModelCard, ObservationSpec
from cfdeploy.runtime.errors import BadInput
from cfdeploy.runtime.profiles import Profile
from cfdeploy.safety import (
    AIRBORNE,
    BLIND,
    COMMAND,
    PREFLIGHT,
    TICK,
    TRANSITIONS,
    Action,
    DeadManEnvelope,
    Phase,
    SafetyLimits,
    SafetyMachine,
    Telemetry,
    ThrustCalibration,
    crazyflie_thrust_calibration,
    envelope_table_markdown,
    limits_table_markdown,
    row_for,
    state_diagram_mermaid,
    transition_table_markdown,
)

DT = 0.01
MASS_KG = 0.029
G = 9.81
HOVER_N = MASS_KG * G
CAL = ThrustCalibration(hover_thrust_n=HOVER_N, max_thrust_n=0.44, newtons_per_unit=0.48 / 65535, name="test vehicle")
PROFILE = Profile("test", (0.0, 1.0), (0.5, 0.7), 2.0)
LIMITS = SafetyLimits()
OBS = (ObservationSpec("z", "signal", "m", signal="z"), ObservationSpec("e", "error", "m"))
CARD = ModelCard("crazyflie", "test", DT, OBS, ActionSpec("thrust", "N", -0.2, 0.2), {"Q": [1.0, 1.0], "R": 1.0})
# The test vehicle's dead-man envelope: a firmware that keeps the last thrust for 3 s, a tight envelope, so that
# the table's rows hold beside it at the profile's heights and its own trigger need not fly high.
ENVELOPE = DeadManEnvelope(mass_kg=MASS_KG, gravity_mps2=G, hold_s=3.0, lag_s=0.08, delay_s=0.05, name="test vehicle")


class Flight:
    """A machine driven tick by tick with nominal inputs (fresh telemetry, hover thrust) a test overrides.

    The vehicle is ideal: it sits where the phase says (at the reference in
    flight, on the landing's reference, clipped at the floor, when landing).
    """

    def __init__(self, limits: SafetyLimits = LIMITS, calibration: ThrustCalibration | None = CAL, profile=PROFILE,
                 envelope: DeadManEnvelope | None = None):
        self.m = SafetyMachine(profile, calibration, limits, envelope=envelope)
        self.t = 100.0
        self.z, self.vz, self.vbat, self.var = 0.0, 0.0, 3.9, 1e-5
        self.stops = 0
        self.last = None
        self.frozen: Telemetry | None = None  # a telemetry gap: the newest sample stays this one
        self.heavy = False  # True: the vehicle's thrust never lifts it (it stays where it is)
        self.stuck = False  # True: the vehicle stays where it is whatever the reference
        self.uplink_age_s: float | None = None  # how long since the vehicle answered (None: the backend cannot tell)

    def telemetry(self, age_s: float = 0.004, **over) -> Telemetry:
        values = dict(t_s=self.t - age_s, z_m=self.z, vz_m_s=self.vz, vbat_v=self.vbat, var_z_m2=self.var)
        values.update(over)
        return Telemetry(**values)

    def preflight(self, link_alive: bool = True, card=CARD, telemetry="nominal", round_trip_s=0.002, **over):
        if telemetry == "nominal":
            telemetry = self.telemetry(**over)
        if telemetry is not None:  # the newest sample with the link's state, as a backend reads it
            telemetry = telemetry.with_link(link_alive, round_trip_s=round_trip_s)
        return self.m.preflight(self.t, telemetry, card=card)

    def tick(self, *, link_alive=True, thrust_n=None, overruns=0, stop=False, telemetry="nominal", uplink_age_s="nominal", **over):
        self.t += DT
        if stop:
            self.stops += 1
        if thrust_n is None:
            thrust_n = HOVER_N if self.m.reference_m(self.t) is not None else math.nan
        if telemetry == "nominal":
            telemetry = self.frozen if self.frozen is not None and not over else self.telemetry(**over)
        uplink = self.uplink_age_s if uplink_age_s == "nominal" else uplink_age_s
        if telemetry is not None:  # the newest sample with the link's state, as a backend reads it
            telemetry = telemetry.with_link(link_alive, uplink_age_s=uplink)
        self.last = self.m.step(self.t, telemetry, thrust_n=thrust_n, overruns=overruns, stop_requests=self.stops)
        self._follow(self.last)
        return self.last

    def _follow(self, command) -> None:
        if self.frozen is not None or self.stuck:
            return  # a gap: the vehicle flies on, but nothing of it is seen (the dead reckoning is the machine's)
        if command.phase is Phase.LIFTOFF:  # a point mass on the floor under the ramp's thrust
            accel = 0.0 if self.heavy else command.thrust_n / MASS_KG - G
            self.z, self.vz = self.z + self.vz * DT + 0.5 * accel * DT * DT, self.vz + accel * DT
            if self.z <= 0.0:
                self.z, self.vz = 0.0, max(self.vz, 0.0)
        elif command.phase in (Phase.TAKEOFF, Phase.FLYING):
            self.z, self.vz = self.m.reference_m(self.t + DT), 0.0
        elif command.phase in (Phase.LANDING, Phase.FAILSAFE_LANDING):
            self.z = max(command.reference_m, 0.0)

    def until(self, kind: str, max_ticks: int = 2000, **over):
        """Tick until an event of ``kind``; return that tick's command."""
        for _ in range(max_ticks):
            command = self.tick(**over)
            if any(e.kind == kind for e in command.events):
                return command
        raise AssertionError(f"no {kind} event in {max_ticks} ticks (phase {self.m.phase.value})")

    def to(self, phase: Phase) -> "Flight":
        """Fly the normal path (or a stop request, for FAILSAFE_LANDING) to ``phase``."""
        path = {
            Phase.PREFLIGHT: [],
            Phase.ARMED: ["preflight"],
            Phase.LIFTOFF: ["preflight", "spool_up"],
            Phase.TAKEOFF: ["preflight", "spool_up", "liftoff"],
            Phase.FLYING: ["preflight", "spool_up", "liftoff", "takeoff_done"],
            Phase.LANDING: ["preflight", "spool_up", "liftoff", "takeoff_done", "profile_done"],
            Phase.FAILSAFE_LANDING: ["preflight", "spool_up", "liftoff", "takeoff_done", "stop"],
            Phase.LANDED: ["preflight", "spool_up", "liftoff", "takeoff_done", "profile_done", "touchdown"],
            Phase.HOLD: ["preflight", "spool_up", "liftoff", "takeoff_done", "gap"],
            Phase.BLIND_DESCENT: ["preflight", "spool_up", "liftoff", "takeoff_done", "gap", "gap_too_long"],
        }[phase]
        for step in path:
            if step == "preflight":
                assert self.preflight().ok
            elif step == "stop":
                self.tick(stop=True)
            elif step == "gap":
                self.gap()
                self.until("telemetry_gap")
            else:
                self.until(step)
        assert self.m.phase is phase
        return self

    def gap(self, uplink_age_s: float = 0.002) -> None:
        """From now on the telemetry stops (the newest sample stays), and the vehicle answers ``uplink_age_s`` late."""
        self.frozen, self.uplink_age_s = self.telemetry(), uplink_age_s

    def back(self) -> None:
        """The telemetry is back."""
        self.frozen = None


# -- the table, row by row ------------------------------------------------------------------------

# How to make a preflight check refuse: overrides of Flight.preflight.
PREFLIGHT_BREAKS = {
    "preflight_link": dict(link_alive=False),
    "preflight_round_trip": dict(round_trip_s=0.05),  # over 3 periods of 10 ms
    "preflight_telemetry": dict(age_s=0.5),
    "preflight_battery": dict(vbat_v=3.5),
    "preflight_estimator": dict(z_m=0.5),
    "preflight_card": dict(card=ModelCard("nmp", "test", DT, OBS, ActionSpec("q", "-", -1, 1), {"Q": [1.0], "R": 1.0})),
    "preflight_calibration": dict(calibration=None),
}


def _landing_overload(f: Flight):
    """A landing asked for far more thrust than it may have, at once: falling fast, well under its reference."""
    return f.tick(z_m=0.3, vz_m_s=-1.4)


# How to make each tick and command row hold, from a flight in one of its source phases.
def _after_a_stall(f: Flight):
    """A tick, then the host comes back after 2 s in which it did not run (SIGSTOP), to fresh telemetry."""
    f.tick()
    f.t += 2.0
    return f.tick()


def _blind_climb(f: Flight) -> None:
    """Make the dead reckoning say the vehicle falls fast, so the blind command asks for its most thrust."""
    f.m._state.reckoning.vz_m_s = -1.0


def _blind_limit(f: Flight, kind: str, ticks: int = 10):
    """In HOLD or BLIND_DESCENT: the dead-reckoned vehicle falling, until ``kind`` limits the blind command (for the
    clamp, the calibration's maximum just over hover: a heavy vehicle)."""
    if kind == "thrust_clamp":
        f.m._state.calibration = replace(CAL, max_thrust_n=HOVER_N * 1.05)
    for _ in range(ticks):
        _blind_climb(f)
        command = f.tick()
        if kind in command.limited:
            break
    return command


TRIGGERS = {
    "host_stalled": _after_a_stall,
    "link_lost": lambda f: f.tick(link_alive=False),
    "stale_telemetry": lambda f: f.tick(age_s=0.15),
    "telemetry_gap": lambda f: f.tick(age_s=0.15, uplink_age_s=0.002),
    "link_silent": lambda f: f.tick(uplink_age_s=0.06),
    "telemetry_back": lambda f: (f.back(), f.tick())[1],
    "gap_too_long": lambda f: f.until("gap_too_long"),
    "blind_touchdown": lambda f: f.until("blind_touchdown"),
    "estimate_not_finite": lambda f: f.tick(z_m=math.nan),
    "geofence_floor": lambda f: f.tick(z_m=-0.2),
    "ceiling": lambda f: f.tick(z_m=2.6),
    "stop_requested": lambda f: f.tick(stop=True),
    "non_finite_action": lambda f: f.tick(thrust_n=math.nan),
    "geofence_z": lambda f: f.tick(z_m=2.1),
    "geofence_vz": lambda f: f.tick(vz_m_s=-2.1),
    "low_battery": lambda f: f.until("low_battery", vbat_v=3.2),
    "overruns": lambda f: f.tick(overruns=LIMITS.max_overruns + 1),
    "spool_up": lambda f: f.until("spool_up"),
    "liftoff": lambda f: f.until("liftoff"),
    "no_liftoff": lambda f: (setattr(f, "heavy", True), f.until("no_liftoff"))[1],
    "takeoff_done": lambda f: f.until("takeoff_done"),
    "takeoff_not_reached": lambda f: (setattr(f, "stuck", True), f.until("takeoff_not_reached"))[1],
    "not_following": lambda f: _off_the_profile(f),
    "profile_done": lambda f: f.until("profile_done"),
    "touchdown": lambda f: f.until("touchdown", max_ticks=20, z_m=0.01, vz_m_s=0.0),  # held for touchdown_hold_s
    "disarm": lambda f: f.tick(),
    "thrust_clamp": lambda f: (
        f.tick(thrust_n=10.0) if f.m.phase in (Phase.TAKEOFF, Phase.FLYING)
        else _ramp_over_a_weak_vehicle(f) if f.m.phase is Phase.LIFTOFF
        else _blind_limit(f, "thrust_clamp") if f.m.phase in BLIND else _landing_overload(f)
    ),
    "thrust_rate_limit": lambda f: (
        f.tick(thrust_n=f.last.thrust_n + 0.1) if f.m.phase in (Phase.TAKEOFF, Phase.FLYING)
        else (setattr(f.m._state, "last_thrust_n", 0.0), f.tick())[1] if f.m.phase is Phase.LIFTOFF
        else _blind_limit(f, "thrust_rate_limit") if f.m.phase in BLIND else _landing_overload(f)
    ),
    "dead_man_envelope": lambda f: _held_back(f),
}


def _off_the_profile(f: Flight):
    """FLYING with the vehicle stuck where it is while the profile's reference moves on (the tracking limit shortened:
    the test profile is over before the default's 5 s)."""
    f.stuck, f.z = True, f.z - 0.5
    f.m._state.limits = replace(LIMITS, max_tracking_error_s=0.5)
    return f.until("not_following")


def _ramp_over_a_weak_vehicle(f: Flight):
    """LIFTOFF with a calibration whose maximum is under the ramp's start: the clamp holds the ramp there."""
    f.m._state.calibration = replace(CAL, max_thrust_n=0.5 * LIMITS.liftoff_thrust_start * HOVER_N)
    return f.tick()


def _held_back(f: Flight):
    """Ask for a climb (the policy, or a landing under its reference) until the envelope holds it back: the rate
    limit lets the thrust rise 0.05 N a tick, and the envelope's 3 s hold allows only a few mN over hover. In LIFTOFF:
    a vehicle that does not lift, under the ramp, which passes the hover and rises ahead of the rotors' lag."""
    if f.m.phase in BLIND:
        return _blind_limit(f, "dead_man_envelope", ticks=30)
    if f.m.phase is Phase.LIFTOFF:
        f.heavy = True
        for _ in range(400):
            command = f.tick()
            if "dead_man_envelope" in command.limited:
                return command
        return command
    for _ in range(10):
        if f.m.phase in (Phase.TAKEOFF, Phase.FLYING):
            command = f.tick(thrust_n=HOVER_N + 0.05)
        else:
            command = f.tick(z_m=f.z - 0.3)
        if "dead_man_envelope" in command.limited:
            break
    return command

CASES = [(row, phase) for row in TRANSITIONS for phase in row.sources]


def test_every_row_has_a_trigger_and_every_trigger_a_row():
    kinds = {row.kind for row in TRANSITIONS}
    assert {row.kind for row in TRANSITIONS if row.when in (TICK, COMMAND)} == set(TRIGGERS)
    assert {row.kind for row in TRANSITIONS if row.action is Action.REFUSE} == set(PREFLIGHT_BREAKS)
    assert "armed" in kinds


@pytest.mark.parametrize("row,phase", CASES, ids=[f"{row.kind}-from-{phase.value}" for row, phase in CASES])
def test_every_row_of_the_table(row, phase):
    if row.when == PREFLIGHT:
        over = dict(PREFLIGHT_BREAKS.get(row.kind, {}))
        f = Flight(calibration=over.pop("calibration")) if "calibration" in over else Flight()
        result = f.preflight(**over)
        if row.action is Action.REFUSE:
            assert [e.kind for e in result.refusals] == [row.kind]
            assert result.refusals[0].action == "refuse" and result.refusals[0].reason
            assert f.m.phase is Phase.PREFLIGHT and f.m.exit_code == 2
        else:
            assert result.ok and f.m.phase is row.target
            assert [e.kind for e in f.m.events] == [row.kind]
        return
    f = Flight(envelope=ENVELOPE).to(phase)  # a vehicle with an envelope: every row holds beside it
    command = TRIGGERS[row.kind](f)
    if row.when == TICK:
        assert [(e.kind, e.action) for e in command.events] == [(row.kind, row.action.value)]
        assert command.events[0].reason and command.events[0].t_s == pytest.approx(f.t)
        assert command.phase is row.target and f.m.phase is row.target
    else:
        assert row.kind in command.limited
        assert command.phase is phase and not command.events
    assert math.isfinite(command.thrust_n)
    if row.failsafe:
        assert f.m.failsafe and f.m.exit_code == 1 and f.m.must_exit_nonzero
        assert command.events[0] in f.m.failsafe_events()
    if row.target is Phase.EMERGENCY_STOP:
        assert command.emergency_stop and command.motors_off and command.thrust_n == 0.0


def test_the_doc_holds_the_table_the_code_runs():
    doc = (ROOT / "docs" / "safety.md").read_text()
    for block, name in ((transition_table_markdown(), "transition table"), (limits_table_markdown(), "limits table"),
                        (state_diagram_mermaid(), "state diagram"), (envelope_table_markdown(), "dead-man envelope table")):
        assert block in doc, f"docs/safety.md: the {name} differs from cfdeploy.safety; paste `python -m cfdeploy.safety`"


# -- preflight ---------------------------------------------------------------------------------------


def test_a_good_vehicle_arms():
    f = Flight()
    result = f.preflight()
    assert result.ok and result.message() == "preflight passed"
    assert f.m.phase is Phase.ARMED


def test_preflight_names_every_reason_it_refuses():
    f = Flight(calibration=None)
    other = ModelCard("tms", "x", DT, OBS, ActionSpec("F", "N", -1, 1), {"Q": [1.0], "R": 1.0})
    result = f.preflight(link_alive=False, card=other, age_s=1.0, vbat_v=3.41, z_m=0.5)
    assert [e.kind for e in result.refusals] == [
        "preflight_link", "preflight_telemetry", "preflight_battery", "preflight_estimator", "preflight_card", "preflight_calibration",
    ]
    message = result.message()
    for words in ("link is not up", "1000 ms old", "3.41 V", "z = 0.500 m", "'tms', not 'crazyflie'", "no vehicle calibration"):
        assert words in message
    assert f.m.phase is Phase.PREFLIGHT and f.m.exit_code == 2


@pytest.mark.parametrize(
    "over,words",
    [
        (dict(telemetry=None), "no telemetry"),
        (dict(vbat_v=None), "no battery voltage"),
        (dict(z_m=-0.06), "z = -0.060 m"),
        (dict(z_m=math.nan), "not finite"),
        (dict(vz_m_s=0.2), "|vz| = 0.200"),
        (dict(var_z_m2=0.01), "variance"),
        (dict(card=None), "no model card"),
    ],
)
def test_each_refusal_says_what_is_wrong(over, words):
    result = Flight().preflight(**over)
    assert not result.ok and words in result.message()


def test_a_calibration_without_its_figures_is_refused():
    bad = ThrustCalibration(hover_thrust_n=0.3, max_thrust_n=0.2, newtons_per_unit=0.0)
    result = Flight(calibration=bad).preflight()
    assert [e.kind for e in result.refusals] == ["preflight_calibration"]
    assert "newtons_per_unit" in result.message()


def test_no_variance_reported_is_not_a_refusal():
    assert Flight().preflight(var_z_m2=None).ok


# -- the faults a pilot cares about ---------------------------------------------------------------------


@pytest.mark.parametrize("offset_s", [0.0, 0.003, 0.0099])
def test_stale_telemetry_at_100_ms_stops_within_one_tick(offset_s):
    f = Flight().to(Phase.FLYING)
    last_sample_t = f.t - offset_s
    frozen = Telemetry(last_sample_t, f.z, 0.0, 3.9)
    for _ in range(30):
        command = f.tick(telemetry=frozen)
        age = f.t - last_sample_t
        if command.events:
            break
        assert f.m.phase is Phase.FLYING
    assert [e.kind for e in command.events] == ["stale_telemetry"]
    assert LIMITS.stale_telemetry_s - 1e-9 <= age <= LIMITS.stale_telemetry_s + DT + 1e-9
    assert age < 0.150  # the emergency stop comes within 150 ms of the last packet (docs/safety.md)
    assert command.phase is Phase.EMERGENCY_STOP and command.thrust_n == 0.0 and command.emergency_stop


@pytest.mark.parametrize("phase", AIRBORNE)
def test_a_dead_link_goes_straight_to_emergency_stop(phase):
    f = Flight().to(phase)
    command = f.tick(link_alive=False)  # the cached telemetry still looks fresh: no matter
    assert command.phase is Phase.EMERGENCY_STOP and command.emergency_stop and command.thrust_n == 0.0
    for _ in range(50):  # and it stays there: never a landing that needs the link
        command = f.tick(link_alive=True, stop=True)
        assert command.phase is Phase.EMERGENCY_STOP and command.thrust_n == 0.0 and command.motors_off
        assert not command.events and command.done
    assert f.m.events[-1].kind == "link_lost" and f.m.exit_code == 1


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("phase", [Phase.TAKEOFF, Phase.FLYING])
def test_a_non_finite_command_never_reaches_the_output(phase, bad):
    f = Flight().to(phase)
    before = f.last.thrust_n
    command = f.tick(thrust_n=bad)
    assert math.isfinite(command.thrust_n) and command.source == "landing"
    assert abs(command.thrust_n - before) <= LIMITS.max_thrust_rate_n_s * DT + 1e-12
    assert command.phase is Phase.FAILSAFE_LANDING
    for _ in range(20):  # the policy keeps returning garbage: it is no longer asked
        command = f.tick(thrust_n=bad)
        assert math.isfinite(command.thrust_n) and not command.policy_in_control


def test_the_thrust_clamp_and_rate_limit_hold_against_a_bang_bang_policy():
    f = Flight().to(Phase.FLYING)
    out = [f.last.thrust_n]
    for k in range(100):
        command = f.tick(thrust_n=10.0 if k % 2 else -10.0)
        out.append(command.thrust_n)
    out = np.array(out)
    assert out.min() >= CAL.min_thrust_n and out.max() <= CAL.max_thrust_n
    assert np.abs(np.diff(out)).max() <= LIMITS.max_thrust_rate_n_s * DT + 1e-12
    assert f.m.limit_ticks["thrust_clamp"] == 100 and f.m.limit_ticks["thrust_rate_limit"] >= 99
    assert f.m.summary()["limits"]["thrust_clamp"]["ticks"] == 100


def test_an_over_range_command_is_clamped_to_the_calibration():
    f = Flight().to(Phase.FLYING)
    for _ in range(30):
        command = f.tick(thrust_n=1.0)
    assert command.thrust_n == CAL.max_thrust_n and command.limited == ("thrust_clamp",)
    assert command.requested_thrust_n == 1.0


def test_no_command_out_of_range_or_non_finite_whatever_comes_in():
    rng = np.random.default_rng(5)
    phases = [Phase.ARMED, Phase.TAKEOFF, Phase.FLYING, Phase.LANDING]
    for trial in range(20):
        f = Flight().to(phases[trial % len(phases)])
        f.last = f.last or f.tick()
        for _ in range(200):
            thrust = float(rng.choice([math.nan, math.inf, rng.normal(HOVER_N, 0.3)]))
            z = float(rng.choice([math.nan, f.z, rng.uniform(-0.3, 3.0)]))
            before, previous_phase = f.last.thrust_n, f.m.phase
            command = f.tick(thrust_n=thrust, z_m=z, vz_m_s=float(rng.normal(0, 1.0)),
                             link_alive=bool(rng.random() > 0.01), age_s=float(rng.choice([0.004, 0.004, 0.2])))
            assert math.isfinite(command.thrust_n) and CAL.min_thrust_n <= command.thrust_n <= CAL.max_thrust_n
            if not command.motors_off:
                assert abs(command.thrust_n - before) <= LIMITS.max_thrust_rate_n_s * DT + 1e-12
            if command.motors_off and previous_phase in (Phase.LANDING, Phase.FAILSAFE_LANDING) and command.phase is Phase.LANDED:
                assert z < LIMITS.touchdown_z_m
            if command.done:
                break


def test_low_battery_must_persist_before_it_triggers():
    f = Flight().to(Phase.FLYING)
    assert not f.tick(vbat_v=3.0).events  # one sag sample
    for _ in range(40):  # 0.4 s of sag, then it recovers: a transient
        assert not f.tick(vbat_v=3.2).events
    assert not f.tick(vbat_v=3.6).events
    first_low_t = f.t + DT
    command = f.until("low_battery", vbat_v=3.2)
    held = f.t - first_low_t
    assert LIMITS.low_battery_hold_s - 1e-9 <= held <= LIMITS.low_battery_hold_s + DT + 1e-9
    assert command.phase is Phase.FAILSAFE_LANDING and f.m.exit_code == 1


def test_overruns_up_to_the_limit_are_tolerated():
    f = Flight().to(Phase.FLYING)
    assert not f.tick(overruns=LIMITS.max_overruns).events
    assert [e.kind for e in f.tick(overruns=LIMITS.max_overruns + 1).events] == ["overruns"]


def test_overruns_count_over_the_last_second_not_the_whole_flight():
    f = Flight().to(Phase.FLYING)
    missed = 0
    for i in range(int(1.8 / DT)):  # a short stall every 0.25 s, until just before the profile ends
        missed += 2 if i % 25 == 0 else 0  # 2 every 0.25 s: 16 in the flight, at most 10 within any second
        assert not f.tick(overruns=missed).events
    assert f.m.phase is Phase.FLYING
    burst = missed + LIMITS.max_overruns + 1
    [event] = f.tick(overruns=burst).events  # then eleven at once: a tenth of a second's decisions lost
    assert event.kind == "overruns" and "loop overruns within 1 s" in event.reason


def test_a_second_stop_during_a_landing_is_the_operators_kill():
    f = Flight().to(Phase.LANDING)
    assert f.tick(stop=True).phase is Phase.FAILSAFE_LANDING  # the first: keep landing
    assert f.tick().phase is Phase.FAILSAFE_LANDING
    assert f.tick(stop=True).phase is Phase.EMERGENCY_STOP  # the second: cut now


def test_passing_the_same_stop_count_every_tick_counts_once():
    f = Flight().to(Phase.FLYING)
    f.tick(stop=True)
    for _ in range(20):
        assert f.tick().phase is Phase.FAILSAFE_LANDING  # f.stops stays 1 and is passed every tick


def test_stop_before_takeoff_disarms_and_exits_nonzero():
    f = Flight().to(Phase.ARMED)
    command = f.tick(stop=True)
    assert command.phase is Phase.DISARMED and command.motors_off and f.m.exit_code == 1


# -- flying it: the double integrator ---------------------------------------------------------------------


class DoubleIntegrator:
    """m z'' = T - m g on a floor at z = 0 (an inelastic contact), thrust held over each tick; exact telemetry."""

    def __init__(self, z: float = 0.0, mass_kg: float = MASS_KG):
        self.z, self.vz, self.mass_kg = z, 0.0, mass_kg

    def telemetry(self, t: float) -> Telemetry:
        return Telemetry(t, self.z, self.vz, 3.9, link_alive=True)

    @property
    def true_z(self) -> float:
        return self.z

    def advance(self, thrust_n: float, duration_s: float, substeps: int = 10) -> None:
        h = duration_s / substeps
        a = thrust_n / self.mass_kg - G
        for _ in range(substeps):
            self.z += self.vz * h + 0.5 * a * h * h
            self.vz += a * h
            if self.z <= 0.0:
                self.z, self.vz = 0.0, max(self.vz, 0.0)


class RealisticVehicle:
    """The realistic plant (lag, drag, ground effect, a delayed noisy estimate) behind the firmware's thrust map."""

    def __init__(self, seed: int = 3):
        from sim.plants.crazyflie_calibration import default_calibration
        from sim.plants.crazyflie_realistic import CrazyflieRealistic

        self.vehicle_cal = default_calibration()
        self.cal = crazyflie_thrust_calibration(self.vehicle_cal)
        self.plant = CrazyflieRealistic(self.vehicle_cal, step_s=0.002, seed=seed)

    def telemetry(self, t: float) -> Telemetry:
        s = self.plant.signals()
        return Telemetry(t, s["z"], s["vz"], s["vbat"], link_alive=True)

    @property
    def true_z(self) -> float:
        return self.plant.output

    def advance(self, thrust_n: float, duration_s: float) -> None:
        cmd = self.cal.units(thrust_n)
        self.plant.advance(0.0 if cmd < 1000 else min(cmd, 60000.0), duration_s)  # the firmware's low-thrust cut and clip


def pd_policy(r: float, tel: Telemetry) -> float:
    """A stand-in for the learned policy: the thrust deviation from hover of a well-damped PD, in N."""
    return MASS_KG * (4.0 * (r - tel.z_m) - 4.0 * tel.vz_m_s)


def fly(profile: Profile, vehicle=None, calibration: ThrustCalibration = CAL, stop_at_s: float | None = None, max_s: float = 60.0):
    """A whole flight; every tick's (t, command, true z, telemetry)."""
    vehicle = vehicle or DoubleIntegrator()
    machine = SafetyMachine(profile, calibration, LIMITS)
    t = 0.0
    assert machine.preflight(t, vehicle.telemetry(t), card=CARD).ok
    rows, stops = [], 0
    while t < max_s:
        t = round(t + DT, 9)
        if stop_at_s is not None and t >= stop_at_s:
            stops = 1
        tel = vehicle.telemetry(t)
        r = machine.reference_m(t)
        # As the flight loop asks: about the hover the take-off found, the deviation scaled with it.
        thrust = machine.hover_thrust_n + machine.hover_ratio * pd_policy(r, tel) if r is not None else math.nan
        command = machine.step(t, tel, thrust_n=thrust, stop_requests=stops)
        rows.append((t, command, vehicle.true_z, tel))
        if command.done:
            break
        vehicle.advance(command.thrust_n, DT)
    return machine, rows


def test_a_normal_flight_lifts_off_on_a_thrust_ramp_takes_off_on_a_reference_ramp_flies_lands_and_exits_zero():
    profile = Profile("hold", (0.0, 3.0), (1.0, 0.8), 6.0)
    machine, rows = fly(profile)
    order = list(dict.fromkeys(c.phase for _, c, *_ in rows))
    assert order == [Phase.ARMED, Phase.LIFTOFF, Phase.TAKEOFF, Phase.FLYING, Phase.LANDING, Phase.LANDED, Phase.DISARMED]
    # LIFTOFF: the machine's own thrust ramp, from liftoff_thrust_start hovers, no faster than its rate, no policy asked.
    ramp = [c for _, c, *_ in rows if c.phase is Phase.LIFTOFF]
    assert all(c.source == "takeoff" and c.reference_m is None for c in ramp)
    thrusts = np.array([c.thrust_n for c in ramp])
    assert np.all(np.diff(thrusts) >= -1e-12) and np.diff(thrusts[3:]).max() <= LIMITS.liftoff_thrust_rate * HOVER_N * DT + 1e-9
    # The point mass rises as the thrust passes its weight; seen rising liftoff_z_m up a third of a second later.
    assert HOVER_N < thrusts[-1] < 1.25 * HOVER_N
    refs = [c.reference_m for _, c, *_ in rows if c.phase is Phase.TAKEOFF]
    z_liftoff = next(tel.z_m for _, c, _, tel in rows if c.phase is Phase.TAKEOFF)
    assert refs[0] == pytest.approx(z_liftoff, abs=1e-9) and LIMITS.liftoff_z_m < refs[0] < 0.1  # from where it lifted off
    steps = np.diff(refs)
    assert steps.min() >= 0 and steps.max() <= LIMITS.takeoff_rate_m_s * DT + 1e-9
    assert refs[-1] == pytest.approx(1.0, abs=LIMITS.takeoff_rate_m_s * DT + 1e-9)
    flying = [t for t, c, *_ in rows if c.phase is Phase.FLYING]
    assert flying[-1] - flying[0] == pytest.approx(profile.duration_s, abs=DT + 1e-9)
    assert [e.kind for e in machine.events] == ["armed", "spool_up", "liftoff", "takeoff_done", "profile_done", "touchdown", "disarm"]
    assert not machine.failsafe and machine.exit_code == 0 and not machine.must_exit_nonzero
    assert machine.summary()["exit_code"] == 0 and not machine.failsafe_events()
    assert rows[-1][1].motors_off and not rows[-1][1].emergency_stop
    assert all(math.isfinite(c.thrust_n) for _, c, *_ in rows)
    hover = machine.summary()["hover"]
    assert hover["liftoff"] and hover["found_hover_n"] == pytest.approx(HOVER_N, rel=0.01)  # the point mass's weight
    assert abs(hover["difference_pct"]) < 1.0 and machine.hover_ratio == pytest.approx(1.0, abs=0.01)


@pytest.mark.parametrize("weight", [0.7, 1.35])
def test_the_take_off_finds_a_hover_that_is_not_the_calibrations_and_flies_on_it(weight):
    """A vehicle 30 % lighter or 35 % heavier than its calibration lifts off on the ramp, and the flight flies on the
    hover it measured: the landing and the policy's thrust about it, the dead-man envelope counting with it."""
    machine, rows = fly(Profile("hold", (0.0,), (0.5,), 3.0), vehicle=DoubleIntegrator(mass_kg=MASS_KG * weight))
    assert [e.kind for e in machine.events] == ["armed", "spool_up", "liftoff", "takeoff_done", "profile_done", "touchdown", "disarm"]
    hover = machine.summary()["hover"]
    assert hover["found_hover_n"] == pytest.approx(HOVER_N * weight, rel=0.02)
    assert hover["difference_pct"] == pytest.approx(100 * (weight - 1), abs=2.0)
    assert machine.hover_thrust_n == pytest.approx(HOVER_N * weight, rel=0.02) and machine.hover_ratio == pytest.approx(weight, rel=0.02)
    assert machine.envelope is None  # (this flight has none; the envelope's bound is tested below)
    landing = [c for _, c, *_ in rows if c.phase is Phase.LANDING]
    assert abs(np.median([c.thrust_n for c in landing]) - HOVER_N * weight) < 0.1 * HOVER_N * weight  # the landing holds it up


def test_a_hover_found_wrong_high_cannot_make_the_envelope_think_the_vehicle_weaker_than_the_floor_says():
    from cfdeploy.safety.hover import envelope_hover_n

    assert envelope_hover_n(0.30, calibration_hover_n=0.28, floor_bound_n=0.20, max_error=0.1) == pytest.approx(0.28)
    assert envelope_hover_n(0.90, calibration_hover_n=0.28, floor_bound_n=0.37, max_error=0.1) == pytest.approx(0.407)
    assert envelope_hover_n(0.20, calibration_hover_n=0.28, floor_bound_n=0.15, max_error=0.1) == pytest.approx(0.20)


def test_a_vehicle_that_never_lifts_off_is_no_flight_motors_off_and_exit_1():
    f = Flight().to(Phase.LIFTOFF)
    f.heavy = True
    command = f.until("no_liftoff", max_ticks=1000)
    event = command.events[0]
    ramp_s = (1.0 - LIMITS.liftoff_thrust_start) * HOVER_N / (LIMITS.liftoff_thrust_rate * HOVER_N)
    assert event.t_s - 100.0 == pytest.approx(0.1 + (CAL.max_thrust_n / HOVER_N - LIMITS.liftoff_thrust_start)
                                               / LIMITS.liftoff_thrust_rate + LIMITS.liftoff_timeout_s, abs=0.05)
    assert ramp_s > 0 and "did not lift off at thrust 0.440 N" in event.reason and "the calibration's hover is 0.284 N" in event.reason
    assert "calibrate" in event.reason and command.motors_off and f.m.phase is Phase.LANDED
    assert f.tick().phase is Phase.DISARMED and f.m.exit_code == 1
    assert not any(e.kind in ("takeoff_done", "profile_done") for e in f.m.events)
    assert f.m.summary()["hover"]["liftoff"] is False and f.m.summary()["hover"]["found_hover_n"] is None


def test_a_take_off_that_never_reaches_the_first_level_is_landed_not_called_done():
    f = Flight().to(Phase.TAKEOFF)
    f.stuck = True  # lifted, then held at a few cm whatever it is asked
    command = f.until("takeoff_not_reached", max_ticks=2000)
    t0, _, r1, duration = f.m._state.takeoff
    assert command.events[0].t_s == pytest.approx(t0 + duration + LIMITS.takeoff_reach_timeout_s, abs=DT + 1e-9)
    assert f.m.phase is Phase.FAILSAFE_LANDING and f.m.failsafe and not any(e.kind == "takeoff_done" for e in f.m.events)


def test_flying_off_the_profile_for_long_is_landed_as_not_following():
    long_profile = Profile("long", (0.0, 3.0), (0.7, 0.2), 20.0)
    f = Flight(profile=long_profile).to(Phase.FLYING)
    f.stuck = True
    command = f.until("not_following", max_ticks=2000)
    assert "has not followed the profile for 5.0 s" in command.events[0].reason
    assert f.m.phase is Phase.FAILSAFE_LANDING and f.m.exit_code == 1 and not any(e.kind == "profile_done" for e in f.m.events)


def test_the_takeoff_ramp_starts_at_the_altitude_of_the_lift_off():
    f = Flight()
    f.z = 0.02  # a low stand: the floor is where LIFTOFF began
    assert f.preflight().ok
    f.until("spool_up")
    command = f.until("liftoff")
    assert command.reference_m == pytest.approx(f.m._state.takeoff[1]) and command.reference_m > 0.02 + LIMITS.liftoff_z_m
    assert command.source == "takeoff" and command.thrust_n == pytest.approx(f.m.hover_thrust_n, rel=0.2)  # the policy from the next tick
    refs = [f.tick().reference_m for _ in range(int(0.48 / LIMITS.takeoff_rate_m_s / DT) + 5)]
    assert np.all(np.diff(refs) >= -1e-12) and np.diff(refs).max() <= LIMITS.takeoff_rate_m_s * DT + 1e-9
    assert f.m.phase is Phase.FLYING and refs[-1] == pytest.approx(PROFILE.reference(0.0))


def _landing(rows):
    return [row for row in rows if row[1].phase in (Phase.LANDING, Phase.FAILSAFE_LANDING)]


def test_the_landing_descends_monotonically_at_its_rate_and_cuts_only_on_the_floor():
    machine, rows = fly(Profile("hold", (0.0,), (1.0,), 5.0))
    landing = _landing(rows)
    t = np.array([row[0] for row in landing])
    z = np.array([row[2] for row in landing])
    assert z[0] == pytest.approx(1.0, abs=0.01)
    assert np.all(np.diff(z) <= 1e-9), "the landing climbed"
    middle = (z < 0.8) & (z > 0.2)
    rate = -np.polyfit(t[middle], z[middle], 1)[0]
    assert rate == pytest.approx(LIMITS.landing_rate_m_s, rel=0.05)
    # in the air the thrust stays near hover: no cut, no free fall
    assert all(c.thrust_n > 0.7 * HOVER_N for _, c, zz, _ in landing if zz >= LIMITS.touchdown_z_m)
    # motors off only on the floor
    off = [(c, zz) for _, c, zz, _ in rows if c.motors_off]
    assert off and all(zz < LIMITS.touchdown_z_m for _, zz in off)
    landed = next(c for _, c, *_ in rows if c.phase is Phase.LANDED)
    assert landed.motors_off and landed.thrust_n == 0.0
    assert rows[-1][1].phase is Phase.DISARMED and rows[-1][2] == pytest.approx(0.0, abs=1e-9)
    assert landed.t_s - t[0] == pytest.approx(1.0 / LIMITS.landing_rate_m_s, abs=0.5)


def test_ctrl_c_mid_flight_lands_under_control_and_exits_nonzero():
    machine, rows = fly(Profile("hold", (0.0,), (1.0,), 30.0), stop_at_s=12.0)
    assert [e.kind for e in machine.events] == ["armed", "spool_up", "liftoff", "takeoff_done", "stop_requested", "touchdown", "disarm"]
    stop = machine.events[4]
    assert stop.action == "failsafe_landing" and "Ctrl-C" in stop.reason and stop.t_s == pytest.approx(12.0)
    landing = _landing(rows)
    assert landing[0][1].phase is Phase.FAILSAFE_LANDING
    assert np.all(np.diff([row[2] for row in landing]) <= 1e-9)
    assert all(zz < LIMITS.touchdown_z_m for _, c, zz, _ in rows if c.motors_off)
    assert rows[-1][1].phase is Phase.DISARMED
    assert machine.exit_code == 1 and machine.must_exit_nonzero


def test_the_landing_gets_through_the_ground_cushion_of_the_realistic_plant():
    vehicle = RealisticVehicle()
    assert vehicle.cal.hover_thrust_n == pytest.approx(0.029 * 9.81)
    machine, rows = fly(Profile("hold", (0.0,), (0.6,), 1.0), vehicle=vehicle, calibration=vehicle.cal, max_s=20.0)
    assert machine.phase is Phase.DISARMED and machine.exit_code == 0, [e.to_dict() for e in machine.events]
    off = [zz for _, c, zz, _ in rows if c.motors_off]
    assert off and max(off) < LIMITS.touchdown_z_m  # the true height, not the estimate
    landing = _landing(rows)
    assert landing[-1][0] - landing[0][0] < 0.6 / LIMITS.landing_rate_m_s + LIMITS.landing_timeout_margin_s


def test_a_geofence_breach_is_landed_from_not_cut():
    f = Flight().to(Phase.FLYING)
    command = f.tick(z_m=2.05, vz_m_s=1.2)
    assert command.phase is Phase.FAILSAFE_LANDING and command.source == "landing" and command.thrust_n > 0
    assert command.reference_m == pytest.approx(2.05)


# -- the pieces ---------------------------------------------------------------------------------------------


def test_limits_name_the_bad_field():
    with pytest.raises(BadInput, match="max_z_m"):
        SafetyLimits(max_z_m=math.nan)
    with pytest.raises(BadInput, match="ceiling_z_m"):
        SafetyLimits(ceiling_z_m=1.0)


def test_telemetry_from_a_backend_measurement():
    tel = Telemetry.from_measurement(Measurement(1.5, {"y": 0.4, "z": 0.41, "vz": -0.1, "vbat": 3.8, "var_z": 1e-4}))
    assert (tel.t_s, tel.z_m, tel.vz_m_s, tel.vbat_v, tel.var_z_m2) == (1.5, 0.41, -0.1, 3.8, 1e-4)
    assert tel.link_alive and (tel.lost_reason, tel.uplink_age_s, tel.round_trip_s) == (None, None, None)
    assert Telemetry.from_measurement(Measurement(0.0, {"y": 0.2})).z_m == 0.2


def test_every_row_is_found_from_each_of_its_phases():
    for row in TRANSITIONS:
        for phase in row.sources:
            assert row_for(row.kind, phase) is row
