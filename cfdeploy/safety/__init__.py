"""The safety layer: one state machine between the controllers and every real vehicle.

PX4's failsafe framework is the model: the safety logic is its own state
machine, separate from the controllers, and every fault -> action transition
is a row of one written-down table, ``TRANSITIONS``. The code evaluates the
table (each row carries the check that decides it), the docs render it
(docs/safety.md) and the tests run every row (tests/safety/test_safety.py).

As in PX4, mechanism, policy and detection are apart, one module each:

- ``phases.py``: the vocabulary, ``Phase`` and ``Action``;
- ``limits.py``: every threshold with its reason (``SafetyLimits``) and the
  vehicle's ``ThrustCalibration``;
- ``inputs.py``: what the machine is handed (the vehicle's ``Telemetry``, the profile, the card) and one decision's
  inputs (``PreflightInputs``, ``TickInputs``);
- ``conditions.py`` (detection): whether each row holds, with the reason (``FlightState``: what the rows read);
- ``takeoff_conditions.py`` (detection): the take-off's rows, ARMED -> LIFTOFF -> TAKEOFF -> FLYING;
- ``table.py`` (policy): ``TRANSITIONS``, which condition triggers what;
- ``envelope.py``: the dead-man envelope, the bound on what a dying host's last command can do;
- ``landing.py``: the built-in landing controller;
- ``dead_reckoning.py``: dead reckoning, what HOLD and BLIND_DESCENT fly on through a telemetry gap;
- ``takeoff.py``: the take-off's ramps, LIFTOFF's thrust (``LiftoffState``) and TAKEOFF's reference (the realistic
  dry run flies the same take-off);
- ``hover.py``: this flight's hover, measured from the lift-off, the climb and the flight (``HoverSearch``);
- ``flight_hover.py``: the hover the machine flies on (``FlightHover``): found, followed, and the manifest's record of it;
- ``machine.py`` (mechanism): ``SafetyMachine``, which evaluates the table and forms the ``Command``;
- ``docs.py``: the table rendered for docs/safety.md (``python -m cfdeploy.safety`` prints it).

The machine is pure: no I/O, no threads, no clock. Time is passed in (on the
clock the measurements are stamped with) and the caller sends what it says.
It knows nothing of cflib or MAVLink: a backend hands it one record per
sample, ``Telemetry`` (``cfdeploy.runtime.telemetry``: the state and the
link's, its status translated into ``link_alive``), and translates the output
thrust into its own command units (``ThrustCalibration.units``).

Phases (docs/safety.md has the full diagram, generated from the table)::

    PREFLIGHT -> ARMED -> TAKEOFF -> FLYING -> LANDING -> LANDED -> DISARMED       the normal path
    TAKEOFF, FLYING, LANDING --a fault, Ctrl-C--> FAILSAFE_LANDING --touchdown--> LANDED
    TAKEOFF, FLYING --telemetry gap, uplink works--> HOLD --back--> (the phase held)
    HOLD --too long--> BLIND_DESCENT --back--> FAILSAFE_LANDING;  BLIND_DESCENT --estimate on the floor--> LANDED
    ARMED ... FAILSAFE_LANDING --host stalled, link lost, stale telemetry and silent uplink, no estimate--> EMERGENCY_STOP

Driving it, per tick (every time on the measurement's clock)::

    machine = SafetyMachine(profile, calibration, SafetyLimits(), envelope=envelope)  # envelope: None, or the vehicle's
    result = machine.preflight(now, backend.read(now), card=controller.card)  # the Telemetry, the link's state in it
    if not result.ok:
        raise BadInput(result.message())              # exit code 2
    while True:
        r = machine.reference_m(now)                  # None: the policy is not in control
        thrust_n = calibration.hover_thrust_n + policy(obs(r)) if r is not None else math.nan
        command = machine.step(now, backend.read(now), thrust_n=thrust_n,
                               overruns=loop_overruns, stop_requests=signals_received)
        send(command)                                 # thrust, or motors off, or emergency stop
        if command.done:
            break
    sys.exit(machine.exit_code)                       # 0, or 1 after any failsafe
"""

from cfdeploy.runtime.telemetry import Telemetry
from cfdeploy.safety.dead_reckoning import DeadReckoning
from cfdeploy.safety.docs import envelope_table_markdown, limits_table_markdown, state_diagram_mermaid, transition_table_markdown
from cfdeploy.safety.envelope import DeadManEnvelope, WorstCase, crazyflie_dead_man_envelope, worst_case
from cfdeploy.safety.inputs import HasPlant, ReferenceProfile
from cfdeploy.safety.landing import LandingController
from cfdeploy.safety.limits import G0_M_S2, SafetyLimits, ThrustCalibration, crazyflie_thrust_calibration
from cfdeploy.safety.machine import Command, PreflightResult, SafetyMachine, preflight_refusals
from cfdeploy.safety.phases import AIRBORNE, BLIND, LANDING_PHASES, POLICY_PHASES, SEEN, TERMINAL, Action, Phase
from cfdeploy.safety.table import COMMAND, PREFLIGHT, TICK, TRANSITIONS, Transition, row_for

__all__ = [
    "AIRBORNE",
    "BLIND",
    "COMMAND",
    "G0_M_S2",
    "LANDING_PHASES",
    "POLICY_PHASES",
    "PREFLIGHT",
    "SEEN",
    "TERMINAL",
    "TICK",
    "TRANSITIONS",
    "Action",
    "Command",
    "DeadManEnvelope",
    "DeadReckoning",
    "HasPlant",
    "LandingController",
    "Phase",
    "PreflightResult",
    "ReferenceProfile",
    "SafetyLimits",
    "SafetyMachine",
    "Telemetry",
    "ThrustCalibration",
    "Transition",
    "WorstCase",
    "crazyflie_dead_man_envelope",
    "crazyflie_thrust_calibration",
    "envelope_table_markdown",
    "limits_table_markdown",
    "preflight_refusals",
    "row_for",
    "state_diagram_mermaid",
    "transition_table_markdown",
    "worst_case",
]
