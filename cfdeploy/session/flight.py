"""A flight, start to finish: check everything, connect, fly the profile under the safety machine, write the run directory.

One loop for every vehicle: the URI picks the kind of vehicle
(``cfdeploy.vehicles.vehicle.vehicle_for_uri``: ``radio://`` and ``udp://``, a
Crazyflie through cflib; ``mavlink:<connection>``, a PX4 or ArduPilot
multirotor through pymavlink), which supplies its calibration, thrust law,
backend and manifest sections; this module has no switch on the kind, and the
loop (``cfdeploy.session.flight_loop``) sees only the ``FlightBackend`` protocol.

``prepare_flight`` turns a ``FlightConfig`` into a ``Flight`` (controller,
profile, vehicle calibration, URI) and raises ``BadInput`` before anything is
opened. ``fly`` takes the host's lock on the vehicle's URI (one vehicle, one
pilot: ``vehicle_lock``), connects, runs preflight, runs the flight loop, and writes the
run directory through ``RunSession``: manifest.json before the first tick and
again at the end; every tick one row of log.csv, flushed as it goes (a SIGKILL
loses at most 0.1 s); metrics.json and plot.png at the end. The backend's safe
stop and close run on every path out.

The process exits with the machine's exit code: 0 after a normal flight, 1
after any failsafe, 2 for a refused preflight (and any other BadInput).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from cfdeploy.assurance.setup import assure, recovery_controller
from cfdeploy.assurance.switch import Assurance
from cfdeploy.controllers.load import load_policy, resolve_policy
from cfdeploy.controllers.onnx_policy import OnnxController
from cfdeploy.controllers.planner import PlannerController
from cfdeploy.record import Manifest, Metrics, check_out_dir
from cfdeploy.reporting.figures import plot_run
from cfdeploy.runtime.clock import RealTimeClock, realtime_thread
from cfdeploy.runtime.controller import Controller
from cfdeploy.runtime.errors import BadInput
from cfdeploy.runtime.events import in_time_order
from cfdeploy.runtime.loop import OVERRUN_POLICY
from cfdeploy.runtime.observation import ObservationBuilder
from cfdeploy.runtime.profiles import Profile, load_profile
from cfdeploy.safety import DeadManEnvelope, SafetyLimits, SafetyMachine, ThrustCalibration
from cfdeploy.session.flight_loop import (
    PHASE_CODES,
    PHASE_MARGIN,
    StopRequests,
    flight_columns,
    flight_units,
    link_and_timing_figures,
    profile_metrics,
    run_flight_loop,
)
from cfdeploy.session.run_session import RunSession
from cfdeploy.vehicles.crazyflie import DEFAULT_URI
from cfdeploy.vehicles.vehicle import FlightBackend, VehicleKind, vehicle_for_uri
from cfdeploy.vehicles.vehicle_lock import VehicleLock
from sim.plants import PLANTS
from sim.plants.crazyflie import CrazyflieParams

PLANT = "crazyflie"
__all__ = ["PHASE_CODES", "Flight", "FlightConfig", "FlightOutcome", "fly", "prepare_flight", "trained_mass_kg"]


@dataclass
class FlightConfig:
    policy: str  # an ONNX model: a path, or a bare name in trained_models/crazyflie/
    profile: str = "multistep"  # a built-in profile or a CSV file (time_s,reference)
    duration_s: float | None = None  # the profile's length (default: the profile's own)
    uri: str = DEFAULT_URI  # radio:// or udp:// (a Crazyflie), or mavlink:<pymavlink connection string>
    calibration: Path | None = None  # vehicle calibration JSON (default: the Crazyflie 2.1+'s, or for mavlink: the virtual quad's)
    out: Path | None = None
    runs_root: Path = Path("runs")
    connect_timeout_s: float = VehicleKind.default_connect_timeout_s  # a MAVLink vehicle: cfdeploy fly gives its kind's (60 s)
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    keepalive: bool = True  # a Crazyflie: feed the firmware's emergency-stop watchdog once armed
    reboot: bool = True  # reboot a vehicle found locked at connect, and one the flight leaves locked (a Crazyflie's keepalive)
    plan: bool = True  # a TD-MPC2 model: fly its MPPI planner (False: the policy prior alone)
    max_ticks: int | None = None  # a cap on the loop (tests); None: until the machine is done
    recovery: str | None = None  # run-time assurance: the recovery controller (lqi or a file); None: none
    latch: bool = False  # the recovery, once in control, keeps it


@dataclass
class Flight:
    config: FlightConfig
    controller: OnnxController | PlannerController
    profile: Profile
    kind: VehicleKind  # what the URI picked: its calibration, thrust law and backend
    vehicle: Any  # the kind's calibration (a CrazyflieCalibration, a MavlinkCalibration)
    calibration_path: Path
    thrust: ThrustCalibration
    rate_hz: float
    thrust_scale: float  # the policy's thrust is multiplied by this: vehicle mass / trained mass (1 for the vehicle it was trained for)
    limits: SafetyLimits  # the limits the machine runs (the thrust-rate limit scaled with the thrust)
    envelope: DeadManEnvelope | None = None  # the kind's dead-man envelope (what its firmware does once the host is gone)
    recovery: Controller | None = None  # run-time assurance's recovery controller (cfdeploy.assurance), None: none

    @property
    def safety_limits(self) -> SafetyLimits:
        return self.limits


def trained_mass_kg() -> float:
    """The mass the shipped Crazyflie policies were trained for (the reduced plant's)."""
    return float(CrazyflieParams().m)


def prepare_flight(config: FlightConfig) -> Flight:
    """Resolve and check a flight; raises BadInput naming the first problem, before anything is opened."""
    kind = vehicle_for_uri(config.uri)
    uri = kind.check_uri(config.uri)
    spec = PLANTS[PLANT].spec
    controller = load_policy(resolve_policy(config.policy, PLANT), spec, plan=config.plan)
    card = controller.card
    if card.action.unit != "N":
        raise BadInput(f"{controller.path.name}: a flight needs a thrust action in N (the deviation from hover), not {card.action.unit!r}")
    kind.check_controller(card, controller.path.name)
    profile = load_profile(config.profile, spec, config.duration_s)
    fence_m = config.limits.max_z_m
    above = [(t, r) for t, r in zip(profile.times_s, profile.references) if r > fence_m]
    if above:  # on the ground, before connecting: in the air it would only end in a failsafe landing
        t, r = above[0]
        raise BadInput(f"profile {profile.name}: reference {r:g} m at t = {t:g} s is above the geofence "
                       f"(max_z_m = {fence_m:g} m of the safety limits); the flight would end in a failsafe landing")
    if config.out is not None:
        check_out_dir(Path(config.out))  # raises the one-line reason
    calibration_path = Path(config.calibration) if config.calibration is not None else Path(kind.default_calibration)
    try:
        vehicle = kind.load_calibration(calibration_path)
    except ValueError as exc:
        raise BadInput(f"--calibration: {exc}") from None
    thrust = kind.thrust_calibration(vehicle)
    problems = thrust.problems()
    if problems:
        raise BadInput(f"--calibration {calibration_path.name}: {'; '.join(problems)}")
    scale = kind.thrust_scale(vehicle, trained_mass_kg())
    # Every newton of the policy's becomes `scale` newtons of this vehicle's, and the thrust-rate limit (N/s) with it.
    # The take-off's ramp waits for what the vehicle's own firmware holds it down for (a MAVLink autopilot's spool-up).
    limits = replace(config.limits, max_thrust_rate_n_s=config.limits.max_thrust_rate_n_s * scale,
                     liftoff_spool_s=max(config.limits.liftoff_spool_s, kind.liftoff_spool_s))
    recovery = recovery_controller(config.recovery, spec) if config.recovery is not None else None
    if recovery is None and config.latch:
        raise BadInput("--latch goes with --recovery")
    return Flight(replace(config, uri=uri), controller, profile, kind, vehicle, calibration_path, thrust, 1.0 / card.period_s,
                  thrust_scale=scale, limits=limits, envelope=kind.dead_man_envelope(vehicle, config, limits, 1.0 / card.period_s),
                  recovery=recovery)


def _manifest(flight: Flight, backend: FlightBackend, t0_unix: float) -> Manifest:
    ctrl, limits = flight.controller, flight.limits
    return Manifest(
        kind="flight", status="flying", plant={"name": PLANT, "vehicle": flight.vehicle.name},
        controller={**ctrl.describe(), "card": ctrl.card.to_dict()},
        profile=flight.profile.describe(),
        loop={"rate_hz": flight.rate_hz, "period_s": 1.0 / flight.rate_hz, "clock": "realtime", "paced_by": "telemetry",
              "phase_margin_s": PHASE_MARGIN / flight.rate_hz, "overrun_policy": OVERRUN_POLICY},
        sections={
            "uri": flight.config.uri,
            **flight.kind.manifest_sections(flight.vehicle, flight.calibration_path, flight.thrust_scale, trained_mass_kg()),
            "thrust_calibration": {"hover_thrust_n": flight.thrust.hover_thrust_n, "max_thrust_n": flight.thrust.max_thrust_n,
                                   "newtons_per_unit": flight.thrust.newtons_per_unit},
            "limits": {name: getattr(limits, name) for name in limits.__dataclass_fields__},
            "dead_man_envelope": flight.envelope.describe() if flight.envelope is not None else None,
            "phase_codes": PHASE_CODES,
            **({} if flight.recovery is None else {"assurance": {"recovery": {**flight.recovery.describe(),
                                                                             "card": flight.recovery.card.to_dict()},
                                                                "latch": flight.config.latch}}),
            "backend": backend.describe(),
            # log.csv's t and every event's t_s are on the loop's clock; t0_unix is that clock's zero in wall time.
            "t0_unix": t0_unix,
        },
    )


@dataclass
class FlightOutcome:
    path: Path
    exit_code: int
    record: Metrics  # what metrics.json holds
    not_restored: list[str] = field(default_factory=list)  # what was changed on the vehicle and not put back

    @property
    def metrics(self) -> dict[str, Any]:
        """metrics.json's content, as written (``record.to_dict()``)."""
        return self.record.to_dict()


def connect(flight: Flight, clock: RealTimeClock, reboots: list[dict[str, Any]]) -> FlightBackend:
    """The backend the URI picked, opened (BadInput when nothing usable answers). A vehicle whose firmware says it is
    locked is rebooted and connected to again (``reboots`` gets the record), or, with ``reboot`` off, refused."""
    def opened() -> FlightBackend:
        backend = flight.kind.backend(flight.config.uri, flight.vehicle, clock, flight.config, flight.limits, flight.rate_hz)
        backend.open()
        return backend

    backend = opened()
    locked = flight.kind.locked_at_connect(backend)
    if locked is None:
        return backend
    backend.close()
    uri = flight.config.uri
    if not flight.config.reboot:
        raise BadInput(f"{uri}: the vehicle is locked ({locked}); power-cycle it, or fly without --no-reboot to reboot it over the link")
    record = flight.kind.reboot(uri, f"locked at connect: {locked}", clock.now())
    reboots.append(record)
    if not record["done"]:
        raise BadInput(f"{uri}: the vehicle is locked ({locked}) and its reboot failed: {record.get('error')}; power-cycle it")
    deadline = time.monotonic() + flight.config.connect_timeout_s
    while True:  # the firmware boots: connect again until it answers, within the connect timeout
        try:
            backend = opened()
            break
        except BadInput:
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.2)
    if (still := flight.kind.locked_at_connect(backend)) is not None:
        backend.close()
        raise BadInput(f"{uri}: the vehicle is still locked after its reboot ({still}); power-cycle it")
    return backend


def reboot_after(flight: Flight, backend: FlightBackend, machine: SafetyMachine, clock: RealTimeClock,
                 reboots: list[dict[str, Any]]) -> None:
    """Reboot a vehicle the flight left locked (a Crazyflie 1 s after its last keepalive), so that the next flight
    finds it ready; the record goes to the manifest and an event to metrics.json. ``reboot`` off: say it stays locked."""
    if not flight.kind.locks_after_flight(backend, flight.config):
        return
    now = clock.now()
    if not flight.config.reboot:
        machine.note(now, "vehicle_locked", "the vehicle is left locked (--no-reboot): power-cycle it before the next flight", "none")
        return
    record = flight.kind.reboot(flight.config.uri, "after the flight: its keepalive watchdog (or an emergency stop) locks it", now)
    reboots.append(record)
    if record["done"]:
        machine.note(now, "reboot", f"rebooted over the link ({record['how']}) in {record['took_s']:.1f} s: ready for the next flight",
                     "reboot")
    else:
        machine.note(now, "reboot", f"the reboot failed ({record.get('error')}): the vehicle stays locked; power-cycle it", "none")


def flight_assurance(flight: Flight, machine: SafetyMachine) -> Callable[[ObservationBuilder], Assurance] | None:
    """How ``run_flight_loop`` puts the policy under run-time assurance (None: it does not): with the vehicle's
    calibration, thrust and dead-man envelope, and the limits unscaled (the monitor predicts in the policy's units)."""
    if flight.recovery is None:
        return None
    return lambda builder: assure(flight.controller, builder, flight.recovery, PLANTS[PLANT].spec, 1.0 / flight.rate_hz,
                                  calibration=flight.vehicle, limits=flight.config.limits, latch=flight.config.latch,
                                  thrust=flight.thrust, thrust_scale=flight.thrust_scale, envelope=machine.envelope)


def fly(flight: Flight, progress: Callable[[str, float], None] | None = None, on_connected: Callable[[Path], None] | None = None) -> FlightOutcome:
    """Connect, preflight, fly, land, and write the run directory. BadInput when nothing answers or preflight refuses."""
    cfg = flight.config
    clock = RealTimeClock()
    machine = SafetyMachine(flight.profile, flight.thrust, flight.limits, plant=PLANT, envelope=flight.envelope)
    # realtime_thread before connecting: cflib's threads (receive, incoming, ping) inherit its policy,
    # so none of them holds the interpreter's lock at a lower priority than the loop.
    # The vehicle's lock first: a second flight on the URI refuses before it sends anything.
    reboots: list[dict[str, Any]] = []
    with VehicleLock(cfg.uri) as lock, StopRequests() as stops, realtime_thread():
        backend = connect(flight, clock, reboots)
        try:
            now = clock.now()
            verdict = machine.preflight(now, backend.read(now), card=flight.controller.card)
            if not verdict.ok:
                raise BadInput(verdict.message())
            label = f"flight-{flight.controller.path.stem}-{flight.profile.name}"
            manifest = _manifest(flight, backend, time.time() - clock.now())
            manifest.sections["reboots"] = list(reboots)
            session = RunSession.claim(manifest, cfg.out, cfg.runs_root, label)
            lock.note_run(session.path)
            if on_connected is not None:
                on_connected(session.path)
            columns = flight_columns([o.name for o in flight.controller.card.observations], assured=flight.recovery is not None)
            try:
                with session.log(columns, flight_units(flight.controller, flight.kind.command_unit, flight.kind.vbat_unit)) as log:
                    result = run_flight_loop(backend, flight.controller, machine, clock, flight.rate_hz, stops, sink=log,
                                             max_ticks=cfg.max_ticks, progress=progress, thrust_scale=flight.thrust_scale,
                                             assure=flight_assurance(flight, machine))
                if machine.failsafe and (said := backend.own_failsafe()) is not None:
                    machine.note(clock.now(), "vehicle_failsafe", said, "emergency_stop")  # the vehicle's own, before ours
            except BadInput:  # the vehicle refused to arm: nothing flew
                session.abandon("refused")
                raise
        finally:
            backend.safe_stop()  # leave it safe: a Crazyflie thrust 0 and notify-stop; a MAVLink vehicle disarmed or landing
            backend.close()
        for t_s, text in getattr(getattr(backend, "library_warnings", None), "seen", ()):
            machine.note(t_s, "cflib_warning", text, "none")  # in the record, not in the middle of the terminal's tables
        reboot_after(flight, backend, machine, clock, reboots)
    # A setting left changed on the vehicle (its mode, a parameter) fails the flight, however it flew.
    left = backend.not_restored()
    exit_code = machine.exit_code or (1 if left else 0)
    metrics = Metrics(status=machine.phase.value, exit_code=exit_code, has_margins_key=False)
    measured = profile_metrics(result, flight.rate_hz)
    if measured is not None:
        metrics.stable = measured.pop("stable")
        metrics.with_measurement(measured)
    figures = link_and_timing_figures(result, backend, flight.rate_hz)
    metrics.timing, metrics.link = figures["timing"], figures["link"]
    metrics.safety = machine.summary()
    metrics.events = list(machine.events)
    if result.assurance is not None:
        metrics.events = in_time_order(metrics.events, result.assurance_events)
        metrics.sections["assurance"] = result.assurance

    def plot(path: Path) -> None:
        plot_run(path, result.array("t"), result.array("r"), result.array("y"), result.array("thrust"), "m", "thrust", "N",
                 f"flight / {flight.controller.path.stem} / {flight.profile.name} / {machine.phase.value}",
                 u_bounds=(0.0, flight.thrust.max_thrust_n),
                 events=[e.to_dict() for e in metrics.events if e.t_s is not None and e.action != "arm"])

    # The backend again: what it changed on the vehicle and put back.
    session.finish(metrics, machine.phase.value, plot=plot if result.rows else None, exit_code=exit_code,
                   backend=backend.describe(), reboots=reboots, hover=machine.hover_record())
    return FlightOutcome(session.path, exit_code, metrics, not_restored=left)
