"""The safety layer: one state machine between the controllers and every real vehicle.

PX4's failsafe framework is the model: the safety logic is its own state
machine, separate from the controllers, and every fault -> action transition
is a row of one written-down table, ``TRANSITIONS``. The code evaluates the
table (each row's kind names the check that decides it), the docs render it
(docs/safety.md) and the tests run every row (tests/test_safety.py).

The machine is pure: no I/O, no threads, no clock. Time is passed in (on the
clock the measurements are stamped with) and the caller sends what it says.
It knows nothing of cflib or MAVLink: a backend translates its link status
into ``link_alive`` and the output thrust into its own command units
(``ThrustCalibration.units``).

Phases (docs/safety.md has the full diagram, generated from the table)::

    PREFLIGHT -> ARMED -> TAKEOFF -> FLYING -> LANDING -> LANDED -> DISARMED       the normal path
    TAKEOFF, FLYING, LANDING --a fault, Ctrl-C--> FAILSAFE_LANDING --touchdown--> LANDED
    ARMED ... FAILSAFE_LANDING --link lost, stale telemetry, no estimate--> EMERGENCY_STOP

Driving it, per tick (every time on the measurement's clock)::

    machine = SafetyMachine(profile, calibration, SafetyLimits())
    result = machine.preflight(now, telemetry, link_alive=True, card=controller.card)
    if not result.ok:
        raise BadInput(result.message())              # exit code 2
    while True:
        r = machine.reference_m(now)                  # None: the policy is not in control
        thrust_n = calibration.hover_thrust_n + policy(obs(r)) if r is not None else math.nan
        command = machine.step(now, telemetry, link_alive=..., thrust_n=thrust_n,
                               overruns=loop_overruns, stop_requests=signals_received)
        send(command)                                 # thrust, or motors off, or emergency stop
        if command.done:
            break
    sys.exit(machine.exit_code)                       # 0, or 1 after any failsafe
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, fields
from enum import Enum
from typing import Any, Callable, Protocol

from cfdeploy.runtime.backend import Measurement
from cfdeploy.runtime.errors import BadInput
from cfdeploy.runtime.events import Event

G0_M_S2 = 9.81  # the mass the landing controller uses is hover_thrust_n / G0_M_S2


class Phase(str, Enum):
    PREFLIGHT = "preflight"
    ARMED = "armed"
    TAKEOFF = "takeoff"
    FLYING = "flying"
    LANDING = "landing"
    LANDED = "landed"
    DISARMED = "disarmed"
    FAILSAFE_LANDING = "failsafe_landing"
    EMERGENCY_STOP = "emergency_stop"


class Action(str, Enum):
    """What a row of the table does; the value is the Event's ``action``."""

    REFUSE = "refuse"  # preflight: do not start; the caller exits with code 2
    ARM = "arm"
    TAKE_OFF = "take_off"  # ramp the reference from the measured z to the first reference
    FLY_PROFILE = "fly_profile"
    LAND = "land"  # the normal, controlled landing
    MOTORS_OFF = "motors_off"  # on the floor: thrust 0
    DISARM = "disarm"
    FAILSAFE_LAND = "failsafe_landing"  # the controlled landing, after a fault: the link still works
    EMERGENCY_STOP = "emergency_stop"  # motors off now and the vehicle's emergency stop: the link does not
    CLAMP = "clamp"
    RATE_LIMIT = "rate_limit"


AIRBORNE = (Phase.TAKEOFF, Phase.FLYING, Phase.LANDING, Phase.FAILSAFE_LANDING)
POLICY_PHASES = (Phase.TAKEOFF, Phase.FLYING)
LANDING_PHASES = (Phase.LANDING, Phase.FAILSAFE_LANDING)
TERMINAL = (Phase.DISARMED, Phase.EMERGENCY_STOP)


# -- the limits ------------------------------------------------------------------------------


def _limit(default: float | int, why: str) -> Any:
    return field(default=default, metadata={"why": why})


@dataclass(frozen=True)
class SafetyLimits:
    """Every threshold of the safety layer, units in the names. ``why`` of each is in its metadata.

    Defaults are for a Crazyflie 2.1+ (29 g, docs/crazyflie.md)
    flying the study's profiles (references 0 to 1 m) indoors.
    """

    # preflight
    stale_telemetry_s: float = _limit(
        0.1,
        "Telemetry streams at 100 Hz: 100 ms is ten missed samples, never jitter; the issue asks for the "
        "failsafe within 150 ms of the last packet, which this leaves one 10 ms tick and the link's latency.",
    )
    min_preflight_battery_v: float = _limit(
        3.7,
        "Unloaded LiPo: 4.2 V full, about 3.7 V nominal. The default calibration sags about 0.3 V at hover, "
        "so a start under 3.7 V would meet the in-flight limit (3.3 V loaded) within a few minutes.",
    )
    min_rest_z_m: float = _limit(-0.05, "At rest the estimate reads about 0; 5 cm under the floor is more than its noise (2 mm).")
    max_rest_z_m: float = _limit(0.3, "Allows a low stand; higher at rest means the estimator has not converged or the vehicle is elsewhere.")
    max_rest_abs_vz_m_s: float = _limit(0.1, "A vehicle at rest; ten times the estimate's vz noise (10 mm/s).")
    max_var_z_m2: float = _limit(
        1e-3, "Bitcraze's wait-for-the-estimator examples call a Kalman variance within 0.001 converged."
    )
    # in flight
    max_z_m: float = _limit(2.0, "The geofence: above the profiles' 1 m top level with room for overshoot, under an indoor ceiling.")
    min_z_m: float = _limit(
        -0.1,
        "An estimate this far under the floor is a broken estimator: no landing can tell when it touches down, and "
        "the policy would climb chasing the error.",
    )
    ceiling_z_m: float = _limit(
        2.5,
        "A landing that cannot stop a climb is a flyaway: cut. 0.5 m over max_z_m is more than a 1.5 m/s climb "
        "coasts after thrust goes to zero (v^2 / 2g = 0.11 m).",
    )
    max_abs_vz_m_s: float = _limit(1.5, "The profiles never need 1 m/s; from 1.5 m/s the landing controller stops within about 0.15 m.")
    max_thrust_rate_n_s: float = _limit(
        5.0,
        "About the rotors' own fastest change (0.44 N over a 0.08 s lag): it costs the vehicle nothing, "
        "but stops a chattering command from slamming the motors tick to tick.",
    )
    max_overruns: int = _limit(
        10, "More than ten missed 10 ms ticks within overrun_window_s: 0.1 s without a decision, the budget of stale telemetry."
    )
    overrun_window_s: float = _limit(
        1.0, "Overruns count over the last second, not the whole flight: a host that stalls now and then over a long "
        "flight is not failing; one that misses a tenth of its decisions within a second is."
    )
    min_battery_v: float = _limit(3.3, "A Crazyflie lands near 3.3 V loaded (docs/crazyflie.md).")
    low_battery_hold_s: float = _limit(
        0.5, "Thrust transients sag the loaded voltage for tens of ms; a flat battery stays low. 0.5 s tells them apart."
    )
    # phases
    arm_s: float = _limit(
        0.1,
        "The legacy setpoint stays locked until a zero-thrust setpoint arrives: ten of them at 100 Hz, so one lost "
        "packet does not leave it locked.",
    )
    takeoff_rate_m_s: float = _limit(
        0.25, "The reference ramps to the first level (0.5 m in 2 s) instead of stepping a policy trained near hover from the floor."
    )
    landing_rate_m_s: float = _limit(0.3, "1 m in about 3.3 s; touching down at 0.3 m/s is gentle for the frame.")
    landing_omega_rad_s: float = _limit(
        3.0,
        "The landing controller is a critically damped PD on z (gains omega^2 and 2 omega), well under the rotor "
        "lag (1 / 0.08 s = 12.5 rad/s) and the estimate's 15 to 40 ms delay, so neither costs it much phase.",
    )
    touchdown_z_m: float = _limit(0.03, "On the floor the estimate reads about 0; motors go off only under 3 cm, never in the air.")
    touchdown_vz_m_s: float = _limit(0.1, "At rest |vz| is noise (10 mm/s); descending it is the landing rate (0.3 m/s).")
    landing_timeout_margin_s: float = _limit(
        3.0,
        "After the expected descent (start height / landing rate) plus this margin, touchdown needs z under "
        "touchdown_z_m only: noise or the ground cushion can keep |vz| up while the vehicle sits on the floor. "
        "The z condition is never dropped.",
    )

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise BadInput(f"safety limits: {f.name} must be a finite number, not {value!r}")
            if f.name not in ("min_rest_z_m", "min_z_m") and value < 0:
                raise BadInput(f"safety limits: {f.name} must be >= 0, not {value!r}")
        for name in ("takeoff_rate_m_s", "landing_rate_m_s", "landing_omega_rad_s", "stale_telemetry_s", "touchdown_z_m"):
            if getattr(self, name) <= 0:
                raise BadInput(f"safety limits: {name} must be > 0")
        if not self.min_z_m < self.touchdown_z_m < self.max_z_m < self.ceiling_z_m:
            raise BadInput("safety limits: need min_z_m < touchdown_z_m < max_z_m < ceiling_z_m")
        if not self.min_rest_z_m < self.max_rest_z_m:
            raise BadInput("safety limits: need min_rest_z_m < max_rest_z_m")


# -- the calibration and the inputs -----------------------------------------------------------


@dataclass(frozen=True)
class ThrustCalibration:
    """What the safety layer needs from the vehicle's calibration (total thrust, newtons).

    ``newtons_per_unit`` is the slope of the backend's command unit (a
    Crazyflie: N per thrust cmd; MAVLink: N per normalised thrust 1.0); the
    machine never uses it, the backend does (``units``), and preflight checks
    that it is there.
    """

    hover_thrust_n: float  # holds the vehicle out of ground effect
    max_thrust_n: float  # the most the vehicle may be commanded (a Crazyflie: the firmware's 60000 clip)
    newtons_per_unit: float
    min_thrust_n: float = 0.0
    name: str = ""

    def problems(self) -> list[str]:
        """What is missing or wrong, in words (empty when usable)."""
        out = []
        for name in ("hover_thrust_n", "max_thrust_n", "newtons_per_unit"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                out.append(f"{name} must be a positive number, not {value!r}")
        if not out and not 0.0 <= self.min_thrust_n < self.hover_thrust_n < self.max_thrust_n:
            out.append(
                f"need 0 <= min_thrust_n < hover_thrust_n < max_thrust_n, got {self.min_thrust_n:g}, "
                f"{self.hover_thrust_n:g}, {self.max_thrust_n:g} N"
            )
        return out

    @property
    def mass_kg(self) -> float:
        return self.hover_thrust_n / G0_M_S2

    def units(self, thrust_n: float) -> float:
        """``thrust_n`` in the backend's command unit."""
        return thrust_n / self.newtons_per_unit


def crazyflie_thrust_calibration(vehicle: Any, max_cmd: float = 60000.0) -> ThrustCalibration:
    """From a vehicle calibration with ``weight_n``, ``newtons_per_cmd`` and ``name``
    (``sim.plants.crazyflie_realistic.CrazyflieCalibration``); ``max_cmd`` is the firmware's clip."""
    per_cmd = float(vehicle.newtons_per_cmd)
    return ThrustCalibration(
        hover_thrust_n=float(vehicle.weight_n), max_thrust_n=max_cmd * per_cmd, newtons_per_unit=per_cmd, name=str(vehicle.name)
    )


@dataclass(frozen=True)
class Telemetry:
    """The newest sample from the vehicle, stamped on the loop's clock."""

    t_s: float  # when it was sampled (received), on the clock passed to step()
    z_m: float
    vz_m_s: float
    vbat_v: float | None = None
    var_z_m2: float | None = None  # the estimator's variance on z, where the vehicle reports it

    @classmethod
    def from_measurement(cls, measurement: Measurement) -> "Telemetry":
        """Signals "z" (or "y"), "vz", and where present "vbat" and "var_z"."""
        s = measurement.signals
        z = s.get("z", s.get("y", math.nan))
        return cls(measurement.t_s, float(z), float(s.get("vz", math.nan)), s.get("vbat"), s.get("var_z"))


class ReferenceProfile(Protocol):
    """What the machine needs of a profile (``cfdeploy.runtime.profiles.Profile`` is one)."""

    duration_s: float

    def reference(self, t: float) -> float: ...


class HasPlant(Protocol):
    plant: str


# -- the table ---------------------------------------------------------------------------------

# When a row is decided: by preflight(), by step() before the command is formed
# (phase changes, one per tick, first row in table order wins), or on the command.
PREFLIGHT, TICK, COMMAND = "preflight", "tick", "command"


@dataclass(frozen=True)
class Transition:
    """One written-down fault -> action (or normal) transition.

    ``condition`` is in words; ``{field}`` placeholders are SafetyLimits fields,
    filled in when rendered. ``target`` None: the phase does not change (a
    limit on the command). ``failsafe``: taking it makes the process exit 1.
    """

    kind: str
    when: str
    sources: tuple[Phase, ...]
    condition: str
    action: Action
    target: Phase | None
    failsafe: bool = False


P = Phase
_EMERGENCY_FROM = (P.ARMED, *AIRBORNE)

#: The table. Order is priority: within a tick, the first row that holds for the phase wins.
TRANSITIONS: tuple[Transition, ...] = (
    # preflight: every check runs, each refusal names its reason
    Transition("preflight_link", PREFLIGHT, (P.PREFLIGHT,), "the link is not up", Action.REFUSE, P.PREFLIGHT),
    Transition("preflight_telemetry", PREFLIGHT, (P.PREFLIGHT,),
               "no telemetry yet, or the newest sample is older than {stale_telemetry_s:g} s", Action.REFUSE, P.PREFLIGHT),
    Transition("preflight_battery", PREFLIGHT, (P.PREFLIGHT,),
               "vbat missing, or under {min_preflight_battery_v:g} V (unloaded)", Action.REFUSE, P.PREFLIGHT),
    Transition("preflight_estimator", PREFLIGHT, (P.PREFLIGHT,),
               "z not finite or outside [{min_rest_z_m:g}, {max_rest_z_m:g}] m, |vz| over {max_rest_abs_vz_m_s:g} m/s, "
               "or var_z over {max_var_z_m2:g} m^2 (where reported)", Action.REFUSE, P.PREFLIGHT),
    Transition("preflight_card", PREFLIGHT, (P.PREFLIGHT,),
               "no model card, or one made for another plant than the vehicle's", Action.REFUSE, P.PREFLIGHT),
    Transition("preflight_calibration", PREFLIGHT, (P.PREFLIGHT,),
               "no vehicle calibration, or hover_thrust_n, max_thrust_n, newtons_per_unit not given (positive, "
               "min < hover < max)", Action.REFUSE, P.PREFLIGHT),
    Transition("armed", PREFLIGHT, (P.PREFLIGHT,), "every preflight check passes", Action.ARM, P.ARMED),
    # emergency stop: the link is gone, or nothing a landing needs can be trusted
    Transition("link_lost", TICK, _EMERGENCY_FROM, "the backend reports the link lost", Action.EMERGENCY_STOP,
               P.EMERGENCY_STOP, True),
    Transition("stale_telemetry", TICK, _EMERGENCY_FROM, "no telemetry, or the newest sample older than {stale_telemetry_s:g} s",
               Action.EMERGENCY_STOP, P.EMERGENCY_STOP, True),
    Transition("estimate_not_finite", TICK, _EMERGENCY_FROM, "z or vz not finite", Action.EMERGENCY_STOP, P.EMERGENCY_STOP, True),
    Transition("geofence_floor", TICK, POLICY_PHASES, "z under {min_z_m:g} m (an estimate below the floor)",
               Action.EMERGENCY_STOP, P.EMERGENCY_STOP, True),
    Transition("ceiling", TICK, AIRBORNE, "z over {ceiling_z_m:g} m (the landing did not stop the climb)",
               Action.EMERGENCY_STOP, P.EMERGENCY_STOP, True),
    Transition("stop_requested", TICK, (P.FAILSAFE_LANDING,), "Ctrl-C or SIGTERM again during a failsafe landing (the operator's kill)",
               Action.EMERGENCY_STOP, P.EMERGENCY_STOP, True),
    # failsafe landing: the link lives, so land under control
    Transition("non_finite_action", TICK, POLICY_PHASES, "the controller's thrust is not finite (replaced by the landing's)",
               Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("geofence_z", TICK, POLICY_PHASES, "z over {max_z_m:g} m", Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("geofence_vz", TICK, POLICY_PHASES, "|vz| over {max_abs_vz_m_s:g} m/s", Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("low_battery", TICK, POLICY_PHASES, "vbat under {min_battery_v:g} V in every sample for {low_battery_hold_s:g} s",
               Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("overruns", TICK, POLICY_PHASES, "more than {max_overruns} loop overruns within {overrun_window_s} s", Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("stop_requested", TICK, (P.TAKEOFF, P.FLYING, P.LANDING), "Ctrl-C or SIGTERM",
               Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("stop_requested", TICK, (P.PREFLIGHT, P.ARMED), "Ctrl-C or SIGTERM before takeoff", Action.DISARM, P.DISARMED, True),
    # the normal path
    Transition("takeoff", TICK, (P.ARMED,), "zero thrust (the unlock setpoint) sent for {arm_s:g} s", Action.TAKE_OFF, P.TAKEOFF),
    Transition("takeoff_done", TICK, (P.TAKEOFF,),
               "the reference ramp (from the measured z at {takeoff_rate_m_s:g} m/s) reached the profile's first reference",
               Action.FLY_PROFILE, P.FLYING),
    Transition("profile_done", TICK, (P.FLYING,), "the profile's duration has elapsed", Action.LAND, P.LANDING),
    Transition("touchdown", TICK, LANDING_PHASES,
               "z under {touchdown_z_m:g} m and |vz| under {touchdown_vz_m_s:g} m/s (after the expected descent + "
               "{landing_timeout_margin_s:g} s: z under {touchdown_z_m:g} m alone)", Action.MOTORS_OFF, P.LANDED),
    Transition("disarm", TICK, (P.LANDED,), "one tick of motors off on the floor", Action.DISARM, P.DISARMED),
    # limits on the command, every tick that makes thrust (policy or landing)
    Transition("thrust_clamp", COMMAND, AIRBORNE, "the thrust outside [min_thrust_n, max_thrust_n] of the calibration",
               Action.CLAMP, None),
    Transition("thrust_rate_limit", COMMAND, AIRBORNE, "the thrust changes faster than {max_thrust_rate_n_s:g} N/s",
               Action.RATE_LIMIT, None),
)


def row_for(kind: str, phase: Phase) -> Transition:
    """The row that ``kind`` takes from ``phase`` (KeyError if none)."""
    for row in TRANSITIONS:
        if row.kind == kind and phase in row.sources:
            return row
    raise KeyError((kind, phase))


# -- preflight --------------------------------------------------------------------------------


def _age_s(t_s: float, telemetry: Telemetry | None) -> float:
    return math.inf if telemetry is None else t_s - telemetry.t_s


def _pf_link(t_s, telemetry, link_alive, card, calibration, limits, plant) -> str | None:
    return None if link_alive else "the link is not up"


def _pf_telemetry(t_s, telemetry, link_alive, card, calibration, limits, plant) -> str | None:
    if telemetry is None:
        return "no telemetry received yet"
    age = _age_s(t_s, telemetry)
    if not age <= limits.stale_telemetry_s:
        return f"the newest telemetry is {age * 1e3:.0f} ms old (limit {limits.stale_telemetry_s * 1e3:.0f} ms)"
    return None


def _pf_battery(t_s, telemetry, link_alive, card, calibration, limits, plant) -> str | None:
    vbat = None if telemetry is None else telemetry.vbat_v
    if vbat is None or not math.isfinite(vbat):
        return "no battery voltage in the telemetry"
    if vbat < limits.min_preflight_battery_v:
        return f"battery {vbat:.2f} V is under {limits.min_preflight_battery_v:g} V: charge or swap it"
    return None


def _pf_estimator(t_s, telemetry, link_alive, card, calibration, limits, plant) -> str | None:
    if telemetry is None:
        return "no state estimate received yet"
    z, vz, var = telemetry.z_m, telemetry.vz_m_s, telemetry.var_z_m2
    if not (math.isfinite(z) and math.isfinite(vz)):
        return f"the state estimate is not finite (z = {z!r}, vz = {vz!r})"
    if not limits.min_rest_z_m <= z <= limits.max_rest_z_m:
        return f"estimated z = {z:.3f} m at rest, outside [{limits.min_rest_z_m:g}, {limits.max_rest_z_m:g}] m"
    if abs(vz) > limits.max_rest_abs_vz_m_s:
        return f"estimated |vz| = {abs(vz):.3f} m/s at rest, over {limits.max_rest_abs_vz_m_s:g} m/s"
    if var is not None and not var <= limits.max_var_z_m2:
        return f"the estimator's z variance {var:.3g} m^2 is over {limits.max_var_z_m2:g} m^2 (not converged)"
    return None


def _pf_card(t_s, telemetry, link_alive, card, calibration, limits, plant) -> str | None:
    if card is None:
        return "no model card"
    if getattr(card, "plant", None) != plant:
        return f"the model card was made for plant {getattr(card, 'plant', None)!r}, not {plant!r}"
    return None


def _pf_calibration(t_s, telemetry, link_alive, card, calibration, limits, plant) -> str | None:
    if calibration is None:
        return "no vehicle calibration (hover thrust, newtons per unit)"
    problems = calibration.problems()
    return f"vehicle calibration {calibration.name or '(unnamed)'}: {'; '.join(problems)}" if problems else None


_PREFLIGHT_CHECKS: dict[str, Callable[..., str | None]] = {
    "preflight_link": _pf_link,
    "preflight_telemetry": _pf_telemetry,
    "preflight_battery": _pf_battery,
    "preflight_estimator": _pf_estimator,
    "preflight_card": _pf_card,
    "preflight_calibration": _pf_calibration,
}


def preflight_refusals(
    t_s: float,
    telemetry: Telemetry | None,
    link_alive: bool,
    card: HasPlant | None,
    calibration: ThrustCalibration | None,
    limits: SafetyLimits,
    plant: str = "crazyflie",
) -> tuple[Event, ...]:
    """Every preflight refusal, in table order (empty: the vehicle may arm). Pure: poll it freely."""
    out = []
    for row in TRANSITIONS:
        if row.when == PREFLIGHT and row.action is Action.REFUSE:
            reason = _PREFLIGHT_CHECKS[row.kind](t_s, telemetry, link_alive, card, calibration, limits, plant)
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


# -- the landing controller ---------------------------------------------------------------------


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


# -- the machine --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Command:
    """What to send this tick, and why.

    ``thrust_n`` is what to send (total thrust, N; 0 when ``motors_off``).
    ``emergency_stop``: send the vehicle's emergency stop (and stop any
    keepalive), best effort, since the link may be gone. ``source``: "policy",
    "landing" or "none". ``requested_thrust_n``: what the source asked for,
    before the limits (NaN where it is not finite, or none). ``limited``: the
    limit rows that changed it.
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

    @property
    def done(self) -> bool:
        """The flight is over: stop the loop (after a normal end, send notify-stop and close)."""
        return self.phase in TERMINAL

    @property
    def policy_in_control(self) -> bool:
        return self.source == "policy"


@dataclass(frozen=True)
class _Tick:
    t_s: float
    telemetry: Telemetry | None
    link_alive: bool
    thrust_n: float
    overruns: int
    new_stop: bool
    stop_source: str
    policy_asked: bool  # the phase was the policy's when the caller asked reference_m()
    link_lost_reason: str | None = None

    @property
    def age_s(self) -> float:
        return _age_s(self.t_s, self.telemetry)

    @property
    def z(self) -> float:
        return math.nan if self.telemetry is None else float(self.telemetry.z_m)

    @property
    def vz(self) -> float:
        return math.nan if self.telemetry is None else float(self.telemetry.vz_m_s)


class SafetyMachine:
    """The safety layer of one flight. See the module docstring for how to drive it.

    Parameters
    ----------
    profile : the reference profile (``reference(t)``, ``duration_s``); its
        time starts when the takeoff ramp ends.
    calibration : the vehicle's thrust calibration, or None (preflight refuses).
    limits : the thresholds (default ``SafetyLimits()``).
    plant : the plant the model card must be made for.
    """

    def __init__(
        self,
        profile: ReferenceProfile,
        calibration: ThrustCalibration | None,
        limits: SafetyLimits | None = None,
        plant: str = "crazyflie",
    ):
        self.profile = profile
        self.calibration = calibration
        self.limits = limits or SafetyLimits()
        self.plant = plant
        self.phase = Phase.PREFLIGHT
        self.events: list[Event] = []
        self.failsafe = False
        self.refused = False
        self.limit_ticks = {row.kind: 0 for row in TRANSITIONS if row.when == COMMAND}
        self.limit_first_t_s: dict[str, float] = {}
        self._stops_seen = 0
        self._last_t_s: float | None = None
        self._last_thrust_n = 0.0
        self._low_battery_since_s: float | None = None
        self._overrun_history: deque[tuple[float, int]] = deque()  # (t_s, the loop's overrun count then)
        self._overruns_before_window = 0
        self._armed_t_s: float | None = None
        self._takeoff: tuple[float, float, float, float] | None = None  # t0, z0, r1, duration
        self._fly_t_s: float | None = None
        self._landing: LandingController | None = None
        self._landing_deadline_s = math.inf

    # -- preflight ----------------------------------------------------------------------------
    def preflight(self, t_s: float, telemetry: Telemetry | None, *, link_alive: bool, card: HasPlant | None) -> PreflightResult:
        """Run every preflight check; arm if all pass. Refusals are recorded (exit code 2)."""
        if self.phase is not Phase.PREFLIGHT:
            raise RuntimeError(f"preflight() in phase {self.phase.value}: it runs once, before arming")
        refusals = preflight_refusals(t_s, telemetry, link_alive, card, self.calibration, self.limits, self.plant)
        self.events.extend(refusals)
        self.refused = bool(refusals)
        if not refusals:
            self._take(row_for("armed", Phase.PREFLIGHT), t_s, math.nan, "every preflight check passed")
        return PreflightResult(refusals)

    # -- the tick -----------------------------------------------------------------------------
    def reference_m(self, t_s: float) -> float | None:
        """The reference for the policy this tick, or None when the policy is not in control."""
        if self.phase is Phase.TAKEOFF and self._takeoff is not None:
            t0, z0, r1, duration = self._takeoff
            if duration <= 0:
                return r1
            return z0 + (r1 - z0) * min(max((t_s - t0) / duration, 0.0), 1.0)
        if self.phase is Phase.FLYING and self._fly_t_s is not None:
            return float(self.profile.reference(t_s - self._fly_t_s))
        return None

    def step(
        self,
        t_s: float,
        telemetry: Telemetry | None,
        *,
        link_alive: bool,
        thrust_n: float = math.nan,
        overruns: int = 0,
        stop_requests: int = 0,
        stop_source: str = "SIGINT (Ctrl-C)",
        link_lost_reason: str | None = None,
    ) -> Command:
        """One tick: take at most one transition of the table, then form the command.

        telemetry : the newest sample (None: none yet); its age is ``t_s - telemetry.t_s``.
        link_alive : the backend's word on its link.
        thrust_n : the controller's total thrust (N), asked with ``reference_m(t_s)``;
            ignored when the policy is not in control, a fault when not finite while it is.
        overruns : the loop's overrun count so far (the machine counts those within ``overrun_window_s``).
        stop_requests : how many Ctrl-C / SIGTERM have arrived so far (a counter, so passing
            it every tick is safe); ``stop_source`` names the latest for the event.
        link_lost_reason : the backend's word on why its link is lost, for the event (optional).
        """
        tick = _Tick(t_s, telemetry, bool(link_alive), float(thrust_n), int(overruns), stop_requests > self._stops_seen, stop_source,
                     policy_asked=self.phase in POLICY_PHASES, link_lost_reason=link_lost_reason)
        self._stops_seen = max(self._stops_seen, stop_requests)
        self._track_battery(tick)
        self._track_overruns(tick)
        raised: list[Event] = []
        for row in _TICK_ROWS[self.phase]:
            reason = _TICK_CONDITIONS[row.kind](self, tick)
            if reason is not None:
                raised.append(self._take(row, t_s, tick.z, reason))
                break
        command = self._command(tick, tuple(raised))
        self._last_t_s, self._last_thrust_n = t_s, command.thrust_n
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
        }

    # -- internals ----------------------------------------------------------------------------
    def _take(self, row: Transition, t_s: float, z: float, reason: str) -> Event:
        event = Event(t_s, row.kind, reason, row.action.value)
        self.events.append(event)
        self.failsafe = self.failsafe or row.failsafe
        previous, self.phase = self.phase, row.target
        if self.phase is Phase.TAKEOFF:
            r1 = float(self.profile.reference(0.0))
            self._takeoff = (t_s, z, r1, abs(r1 - z) / self.limits.takeoff_rate_m_s)
        elif self.phase is Phase.FLYING:
            self._fly_t_s = t_s
        elif self.phase in LANDING_PHASES and previous not in LANDING_PHASES:
            lim = self.limits
            self._landing = LandingController(self.calibration.hover_thrust_n, lim.landing_rate_m_s, lim.landing_omega_rad_s)
            self._landing.start(t_s, z)
            self._landing_deadline_s = t_s + max(z, 0.0) / lim.landing_rate_m_s + lim.landing_timeout_margin_s
        return event

    def _track_battery(self, tick: _Tick) -> None:
        """Low battery must hold in every sample for low_battery_hold_s; a missing sample neither starts nor resets it."""
        if self.phase not in POLICY_PHASES:
            self._low_battery_since_s = None
            return
        vbat = None if tick.telemetry is None else tick.telemetry.vbat_v
        if vbat is None or not math.isfinite(vbat):
            return
        if vbat < self.limits.min_battery_v:
            if self._low_battery_since_s is None:
                self._low_battery_since_s = tick.telemetry.t_s
        else:
            self._low_battery_since_s = None

    def _command(self, tick: _Tick, events: tuple[Event, ...]) -> Command:
        phase = self.phase
        if phase is Phase.ARMED:
            self._armed_t_s = tick.t_s if self._armed_t_s is None else self._armed_t_s
            return Command(tick.t_s, phase, 0.0, False, False, "none", None, math.nan, (), events)
        if phase not in AIRBORNE:
            return Command(tick.t_s, phase, 0.0, True, phase is Phase.EMERGENCY_STOP, "none", None, math.nan, (), events)
        if phase in POLICY_PHASES and not tick.policy_asked:
            # Entered TAKEOFF this tick: the policy was not asked (reference_m was None), so its
            # thrust_n means nothing; one more unlock setpoint, and the policy flies from the next tick.
            return Command(tick.t_s, phase, 0.0, False, False, "none", self.reference_m(tick.t_s), math.nan, (), events)
        if phase in POLICY_PHASES:
            source, requested, reference = "policy", tick.thrust_n, self.reference_m(tick.t_s)
        else:
            source, reference = "landing", self._landing.reference_m(tick.t_s)
            requested = self._landing.thrust_n(tick.t_s, tick.z, tick.vz)
        thrust, limited = requested, []
        for row in _COMMAND_ROWS[phase]:
            thrust, acted = _COMMAND_LIMITS[row.kind](self, tick, thrust)
            if acted:
                limited.append(row.kind)
                self.limit_ticks[row.kind] += 1
                self.limit_first_t_s.setdefault(row.kind, tick.t_s)
        return Command(tick.t_s, phase, thrust, False, False, source, reference, requested, tuple(limited), events)

    # conditions of the tick rows: a reason (the row holds) or None
    def _c_link_lost(self, k: _Tick) -> str | None:
        if k.link_alive:
            return None
        if k.link_lost_reason:
            return f"the link is lost: {k.link_lost_reason}"
        return "the link is lost: motors off (the firmware would keep the last thrust for 2 s)"

    def _c_stale_telemetry(self, k: _Tick) -> str | None:
        if k.telemetry is None:
            return "no telemetry received"
        age = k.age_s
        if not age <= self.limits.stale_telemetry_s:
            return f"the newest telemetry is {age * 1e3:.0f} ms old (limit {self.limits.stale_telemetry_s * 1e3:.0f} ms)"
        return None

    def _c_estimate_not_finite(self, k: _Tick) -> str | None:
        if math.isfinite(k.z) and math.isfinite(k.vz):
            return None
        return f"the state estimate is not finite (z = {k.z!r}, vz = {k.vz!r}): nothing to land on"

    def _c_geofence_floor(self, k: _Tick) -> str | None:
        if k.z < self.limits.min_z_m:
            return f"estimated z = {k.z:.3f} m is under the floor limit {self.limits.min_z_m:g} m: the estimator is wrong"
        return None

    def _c_ceiling(self, k: _Tick) -> str | None:
        if k.z > self.limits.ceiling_z_m:
            return f"z = {k.z:.3f} m is over the ceiling {self.limits.ceiling_z_m:g} m"
        return None

    def _c_stop_requested(self, k: _Tick) -> str | None:
        return f"{k.stop_source} received" if k.new_stop else None

    def _c_non_finite_action(self, k: _Tick) -> str | None:
        return None if math.isfinite(k.thrust_n) else f"the controller returned thrust {k.thrust_n!r}"

    def _c_geofence_z(self, k: _Tick) -> str | None:
        return f"z = {k.z:.3f} m is over the geofence {self.limits.max_z_m:g} m" if k.z > self.limits.max_z_m else None

    def _c_geofence_vz(self, k: _Tick) -> str | None:
        if abs(k.vz) > self.limits.max_abs_vz_m_s:
            return f"|vz| = {abs(k.vz):.3f} m/s is over the limit {self.limits.max_abs_vz_m_s:g} m/s"
        return None

    def _c_low_battery(self, k: _Tick) -> str | None:
        since = self._low_battery_since_s
        if since is None or k.telemetry is None:
            return None
        held = k.telemetry.t_s - since
        if held >= self.limits.low_battery_hold_s - 1e-9:
            return f"battery {k.telemetry.vbat_v:.2f} V under {self.limits.min_battery_v:g} V for {held:.2f} s"
        return None

    def _track_overruns(self, k: _Tick) -> None:
        history = self._overrun_history
        history.append((k.t_s, k.overruns))
        while history and history[0][0] < k.t_s - self.limits.overrun_window_s:
            self._overruns_before_window = history.popleft()[1]

    def _c_overruns(self, k: _Tick) -> str | None:
        recent = k.overruns - self._overruns_before_window
        if recent > self.limits.max_overruns:
            return (f"{recent} loop overruns within {self.limits.overrun_window_s:g} s exceed the limit {self.limits.max_overruns} "
                    f"({k.overruns} in the flight)")
        return None

    def _c_takeoff(self, k: _Tick) -> str | None:
        if self._armed_t_s is not None and k.t_s - self._armed_t_s >= self.limits.arm_s - 1e-9:
            return f"unlocked (zero thrust for {k.t_s - self._armed_t_s:.2f} s); taking off from z = {k.z:.3f} m"
        return None

    def _c_takeoff_done(self, k: _Tick) -> str | None:
        t0, _, r1, duration = self._takeoff
        return f"reached the first reference {r1:g} m" if k.t_s - t0 >= duration - 1e-9 else None

    def _c_profile_done(self, k: _Tick) -> str | None:
        if k.t_s - self._fly_t_s >= self.profile.duration_s - 1e-9:
            return f"the profile ended after {self.profile.duration_s:g} s"
        return None

    def _c_touchdown(self, k: _Tick) -> str | None:
        lim = self.limits
        if not k.z < lim.touchdown_z_m:
            return None
        if abs(k.vz) < lim.touchdown_vz_m_s:
            return f"on the floor (z = {k.z:.3f} m, vz = {k.vz:.3f} m/s)"
        if k.t_s >= self._landing_deadline_s:
            return f"on the floor (z = {k.z:.3f} m) past the landing timeout, |vz| = {abs(k.vz):.3f} m/s"
        return None

    def _c_disarm(self, k: _Tick) -> str | None:
        return "motors off on the floor"

    # limits on the command: (new thrust, whether the limit acted)
    def _l_thrust_clamp(self, k: _Tick, thrust_n: float) -> tuple[float, bool]:
        lo, hi = self.calibration.min_thrust_n, self.calibration.max_thrust_n
        clamped = min(max(thrust_n, lo), hi)
        return clamped, clamped != thrust_n

    def _l_thrust_rate_limit(self, k: _Tick, thrust_n: float) -> tuple[float, bool]:
        dt = 0.0 if self._last_t_s is None else max(k.t_s - self._last_t_s, 0.0)
        max_step = self.limits.max_thrust_rate_n_s * dt
        delta = thrust_n - self._last_thrust_n
        if abs(delta) <= max_step + 1e-12:
            return thrust_n, False
        return self._last_thrust_n + math.copysign(max_step, delta), True


_TICK_CONDITIONS: dict[str, Callable[[SafetyMachine, _Tick], str | None]] = {
    row.kind: getattr(SafetyMachine, f"_c_{row.kind}") for row in TRANSITIONS if row.when == TICK
}
_COMMAND_LIMITS: dict[str, Callable[[SafetyMachine, _Tick, float], tuple[float, bool]]] = {
    row.kind: getattr(SafetyMachine, f"_l_{row.kind}") for row in TRANSITIONS if row.when == COMMAND
}
_TICK_ROWS = {phase: tuple(r for r in TRANSITIONS if r.when == TICK and phase in r.sources) for phase in Phase}
_COMMAND_ROWS = {phase: tuple(r for r in TRANSITIONS if r.when == COMMAND and phase in r.sources) for phase in Phase}


def _check_table() -> None:
    """A row without code, or two rows for one (kind, phase), fails on import."""
    seen = set()
    for row in TRANSITIONS:
        if row.when == PREFLIGHT and row.action is Action.REFUSE and row.kind not in _PREFLIGHT_CHECKS:
            raise RuntimeError(f"safety table: preflight row {row.kind!r} has no check")
        for phase in row.sources:
            if (row.kind, phase) in seen:
                raise RuntimeError(f"safety table: two rows for {row.kind!r} from {phase.value}")
            seen.add((row.kind, phase))
    missing = set(_PREFLIGHT_CHECKS) - {r.kind for r in TRANSITIONS}
    if missing:
        raise RuntimeError(f"safety table: checks without rows: {sorted(missing)}")


_check_table()


# -- rendering (docs/safety.md holds a copy; tests/test_safety.py checks they agree) --------------


def _markdown_row(cells: list[str]) -> str:
    return "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"


def transition_table_markdown(limits: SafetyLimits | None = None) -> str:
    """The table as markdown, conditions filled in with ``limits`` (default: the defaults)."""
    values = {f.name: getattr(limits or SafetyLimits(), f.name) for f in fields(SafetyLimits)}
    lines = [
        "| # | kind | decided by | from | condition | action | to | failsafe |",
        "|---|---|---|---|---|---|---|---|",
    ]
    decided = {PREFLIGHT: "preflight()", TICK: "step()", COMMAND: "step(), on the command"}
    for i, row in enumerate(TRANSITIONS, start=1):
        sources = ", ".join(p.name for p in row.sources)
        target = row.target.name if row.target is not None else "(unchanged)"
        cells = [str(i), f"`{row.kind}`", decided[row.when], sources, row.condition.format(**values),
                 f"`{row.action.value}`", target, "yes" if row.failsafe else ""]
        lines.append(_markdown_row(cells))
    return "\n".join(lines)


def limits_table_markdown() -> str:
    """The defaults of SafetyLimits with why each is what it is."""
    lines = ["| limit | default | why |", "|---|---|---|"]
    for f in fields(SafetyLimits):
        lines.append(_markdown_row([f"`{f.name}`", f"{f.default:g}", f.metadata["why"]]))
    return "\n".join(lines)


def state_diagram_mermaid() -> str:
    """The phase changes of the table as a mermaid state diagram."""
    edges: dict[tuple[str, str], list[str]] = {}
    for row in TRANSITIONS:
        if row.target is None or row.action is Action.REFUSE:
            continue
        for source in row.sources:
            edges.setdefault((source.name, row.target.name), []).append(row.kind)
    lines = ["stateDiagram-v2", "    [*] --> PREFLIGHT"]
    for (a, b), kinds in edges.items():
        lines.append(f"    {a} --> {b}: {', '.join(kinds)}")
    lines += ["    DISARMED --> [*]", "    EMERGENCY_STOP --> [*]"]
    return "\n".join(lines)
