"""The flight loop: the one loop, in phase with a vehicle's telemetry, under the safety machine; and what it measured.

- in phase with telemetry: each tick acts on the sample that just arrived. It
  waits for a sample newer than the last one until the tick's deadline plus
  ``PHASE_MARGIN`` of a period; a sample re-phases the deadline onto its
  arrival, and when none comes the tick runs on the absolute deadline grid of
  the monotonic clock (tick k+1 due one period after tick k's deadline), so a
  silent link still gets a decision every period and the watchdog sees it.
- the safety machine decides every tick (``cfdeploy.safety``): preflight, the
  unlock setpoints, the takeoff ramp, the profile with the policy in control
  (observations from the card through ``ObservationBuilder``), landing, motors
  off, disarm. SIGINT and SIGTERM are counted, never raised (``StopRequests``):
  the machine lands on the first, and cuts on the second during a failsafe landing.
- ``profile_metrics`` and ``link_and_timing_figures`` measure a finished
  flight the way a simulation is measured, over its FLYING phase, its first
  step from the floor where the take-off began.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from cfdeploy.analysis.metrics import profile_phase_metrics
from cfdeploy.analysis.timing import finite_max, loop_timing, percentile
from cfdeploy.runtime.clock import RealTimeClock
from cfdeploy.runtime.columns import CONTROL_COLUMN, FLIGHT_COLUMNS, FLIGHT_UNITS, loop_columns, loop_units
from cfdeploy.runtime.controller import Controller
from cfdeploy.runtime.loop import OVERRUN_POLICY, Assured, Decision, LoopResult, TelemetrySchedule, Tick, run_ticks
from cfdeploy.runtime.observation import ObservationBuilder
from cfdeploy.runtime.telemetry import Telemetry
from cfdeploy.safety import AIRBORNE, BLIND, Phase, SafetyMachine
from cfdeploy.safety.phases import PHASE_CODES, TAKEOFF_CODES  # log.csv's "phase" column; the take-off's rows
from cfdeploy.vehicles.vehicle import FlightBackend

PHASE_MARGIN = 0.3  # of a period: how long past its deadline a tick waits for a late sample


class StopRequests:
    """Counts SIGINT and SIGTERM while installed (main thread only); the safety machine reads the count."""

    def __init__(self) -> None:
        self.count = 0
        self.source = "SIGINT (Ctrl-C)"
        self.times: list[float] = []
        self._previous: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        self.count += 1
        self.source = "SIGINT (Ctrl-C)" if signum == signal.SIGINT else "SIGTERM"
        self.times.append(time.monotonic())

    def __enter__(self) -> "StopRequests":
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()


# -- the flight loop ---------------------------------------------------------------------------------------------


@dataclass
class FlightResult(LoopResult):
    machine: SafetyMachine | None = None
    fly_t_s: float | None = None  # when the profile began (on the loop's clock, like every row's t)
    assurance_events: list = field(default_factory=list)  # under run-time assurance: its hand-overs


def flight_columns(obs_names: list[str], assured: bool = False) -> list[str]:
    """A flight's row: the loop's columns, then ``FLIGHT_COLUMNS`` (``cfdeploy.runtime.columns``), then under run-time
    assurance who was in control (``CONTROL_COLUMN``)."""
    return [*loop_columns(obs_names), *FLIGHT_COLUMNS, *([CONTROL_COLUMN] if assured else [])]


def flight_units(controller: Controller, command_unit: str, vbat_unit: str) -> dict[str, str]:
    """The unit of each of a flight's columns: the loop's (altitude in m, thrust in N), the flight's, and the vehicle's
    command and battery units."""
    return {**loop_units("m", "N", controller.card.observations), **FLIGHT_UNITS, "cmd": command_unit, "vbat": vbat_unit}


class SafetySupervisor:
    """A vehicle's supervisor for the loop: the safety machine decides every tick's reference and command.

    The policy is in control while the machine has a reference (the take-off's
    ramp, the profile); its action u (N, for the plant it was trained on) asks
    for total thrust ``hover + thrust_scale * hover_ratio * u`` of this vehicle,
    about the hover the take-off found (``SafetyMachine.hover_thrust_n``; the
    ratio to the calibration's scales the deviation: ``Flight.thrust_scale``
    is the calibration's mass over the trained one), which the machine clamps,
    rate-limits or replaces. The command goes to the backend as the machine
    says: thrust, motors off, emergency stop, disarm.

    The vehicle leaves the floor on the machine's own thrust ramp (LIFTOFF),
    before the policy is asked: nothing the policy integrates can wind up while
    a real autopilot's motors spool up and its land detector holds the vehicle
    down, and nothing it holds can keep the vehicle on the floor. The
    observation builder holds the integral where a limit held the policy's
    thrust against its error (``Command.windup``: the dead-man envelope holding
    a climb back, the clamp). Through a telemetry gap (HOLD, BLIND_DESCENT) the
    policy is not asked, and its integral is neither grown over the gap nor
    reset: a hold that resumes hands the policy back the integral it had
    (``ObservationBuilder.skip_gap``).
    """

    def __init__(self, backend: FlightBackend, machine: SafetyMachine, clock: RealTimeClock, stops: StopRequests,
                 thrust_scale: float = 1.0, progress: Callable[[str, float], None] | None = None,
                 builder: ObservationBuilder | None = None):
        self.backend, self.machine, self.clock, self.stops = backend, machine, clock, stops
        self.thrust_scale, self.progress = thrust_scale, progress
        self.builder = builder

    def reference(self, tick: Tick) -> float | None:
        return self.machine.reference_m(tick[1])

    def decide(self, tick: Tick, telemetry: Telemetry | None, r: float | None, u: float, result: FlightResult) -> Decision:
        backend, machine, start = self.backend, self.machine, tick[1]
        hover_n = machine.hover_thrust_n
        thrust_n = hover_n + self.thrust_scale * machine.hover_ratio * u  # about the hover the take-off found
        command = machine.step(start, telemetry, thrust_n=thrust_n, overruns=result.overruns,
                               stop_requests=self.stops.count, stop_source=self.stops.source)
        if command.emergency_stop:
            backend.emergency_stop()
        else:
            backend.apply(0.0 if command.motors_off else command.thrust_n, self.clock.now())
            if command.phase is Phase.DISARMED:
                backend.disarm(self.clock.now())
        if command.phase is Phase.FLYING and result.fly_t_s is None:
            result.fly_t_s = start
        z = telemetry.z_m if telemetry is not None else math.nan
        if self.builder is not None:
            self.builder.hold_integral = command.windup
            if command.phase in BLIND:
                self.builder.skip_gap()  # the policy resumes where it left off: no integral over the gap
        if telemetry is None:
            vz = vbat = acc_z = heard_ms = math.nan
            link = 0.0
        else:
            vz = telemetry.vz_m_s
            vbat = telemetry.vbat_v if telemetry.vbat_v is not None else math.nan
            acc_z = telemetry.acc_z_g if telemetry.acc_z_g is not None else math.nan
            link = 1.0 if telemetry.link_alive else 0.0
            heard_ms = telemetry.uplink_age_s * 1e3 if telemetry.uplink_age_s is not None else math.nan
        extras = (PHASE_CODES[command.phase.value], vz, vbat, acc_z, command.thrust_n,
                  backend.last_cmd if not command.emergency_stop else 0, link, heard_ms, hover_n)
        if self.progress is not None and (tick[0] % 10 == 0 or command.events):
            self.progress(command.phase.value, z)
        return (command.reference_m if command.reference_m is not None else math.nan), z, z, extras, command.done


def run_flight_loop(
    backend: FlightBackend,
    controller: Controller,
    machine: SafetyMachine,
    clock: RealTimeClock,
    rate_hz: float,
    stops: StopRequests,
    sink: Any = None,
    max_ticks: int | None = None,
    progress: Callable[[str, float], None] | None = None,
    thrust_scale: float = 1.0,
    assure: Callable[[ObservationBuilder], Assured] | None = None,
) -> FlightResult:
    """Fly until the machine is done (armed by preflight before this is called). Every tick is one row.

    The loop is the simulation's (``cfdeploy.runtime.loop.run_ticks``), in phase with
    the vehicle's telemetry, under the safety machine. ``assure``: puts the policy, given its observation builder,
    under run-time assurance (``cfdeploy.assurance``), as a simulation does; the safety machine stays under it.
    """
    card = controller.card
    builder = ObservationBuilder(card.observations, "y", 1.0 / rate_hz)
    assurance = assure(builder) if assure is not None else None
    result = FlightResult(flight_columns([o.name for o in card.observations], assured=assurance is not None), [], machine=machine)
    backend.arm(clock.now())
    schedule = TelemetrySchedule(backend, clock, rate_hz, PHASE_MARGIN, max_ticks)
    supervisor = SafetySupervisor(backend, machine, clock, stops, thrust_scale, progress, builder)
    try:
        run_ticks(backend, controller, builder, schedule, supervisor, result, sink, assurance)
    finally:
        if assurance is not None:
            result.assurance, result.assurance_events = assurance.summary(), list(assurance.stats.events)
    return result


# -- what it measured --------------------------------------------------------------------------------------------


def link_and_timing_figures(result: FlightResult, backend: FlightBackend, rate_hz: float) -> dict[str, Any]:
    """metrics.json's "timing" and "link" of a flight: the loop's timing, the telemetry's age, the backend's link figures."""
    t, age, late, compute = (result.array(c) for c in ("t", "meas_age", "late", "compute"))
    airborne = np.isin(result.array("phase"), [PHASE_CODES[p.value] for p in AIRBORNE])
    timing = loop_timing(t, late, compute, result.overruns, OVERRUN_POLICY, rate_hz, late_max=False)
    return {
        "timing": {"ticks": timing.pop("ticks"), "rate_hz": rate_hz, **timing},
        "link": {
            "telemetry_age_ms_p50": percentile(age, 50), "telemetry_age_ms_p99": percentile(age, 99),
            "telemetry_age_ms_max_airborne": finite_max(age[airborne]) if airborne.any() else None,
            "telemetry_age_note": "host side: tick start minus the sample's arrival (the vehicle's own estimate delay is not in it)",
            **backend.link_figures(),
        },
    }


def profile_metrics(result: FlightResult, rate_hz: float) -> dict[str, Any] | None:
    """The sim metrics (run_metrics) over the FLYING phase, time from the profile's start, step 1 from the floor.

    The take-off hands the profile a vehicle already most of the way to its
    first level, so step 1 is measured from where the take-off began (the
    estimate's z at LIFTOFF's first row with one: ``takeoff_floor``), as a
    simulation measures it from rest; its times still count from the
    profile's start, when the reference reached the level. A flight with no
    such row measures it from the profile's first sample
    (``profile_phase_metrics``, which measures the realistic dry run too).
    """
    if result.fly_t_s is None:
        return None
    return profile_phase_metrics(result.array("t"), result.array("phase"), result.array("r"), result.array("y"), result.array("u"),
                                 PHASE_CODES[Phase.FLYING.value], TAKEOFF_CODES, period_s=1.0 / rate_hz,
                                 t0_s=result.fly_t_s)
