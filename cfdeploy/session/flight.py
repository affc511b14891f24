"""A flight, start to finish: check everything, connect, fly the profile under the safety machine, write the run directory.

One loop for every vehicle: the URI picks the backend (``radio://`` and
``udp://``: a Crazyflie through cflib; ``mavlink:<connection>``: a PX4 or
ArduPilot multirotor through pymavlink), and the loop sees only the
``FlightBackend`` protocol (``cfdeploy.vehicles.vehicle``).

``prepare_flight`` turns a ``FlightConfig`` into a ``Flight`` (controller,
profile, vehicle calibration, URI) and raises ``BadInput`` before anything is
opened. ``fly`` connects, runs preflight, and runs the flight loop:

- in phase with telemetry: each tick acts on the sample that just arrived. It
  waits for a sample newer than the last one until the tick's deadline plus
  ``PHASE_MARGIN`` of a period; a sample re-phases the deadline onto its
  arrival, and when none comes the tick runs on the absolute deadline grid of
  the monotonic clock (tick k+1 due one period after tick k's deadline), so a
  silent link still gets a decision every period and the watchdog sees it.
- the safety machine decides every tick (``cfdeploy.safety``): preflight, the
  unlock setpoints, the takeoff ramp, the profile with the policy in control
  (observations from the card through ``ObservationBuilder``), landing, motors
  off, disarm; then the backend's safe stop and close. SIGINT and SIGTERM are counted, never
  raised: the machine lands on the first, and cuts on the second during a
  failsafe landing.
- every tick is one row of log.csv, flushed as it goes (a SIGKILL loses at
  most 0.1 s); manifest.json is written before the first tick and again at
  the end, metrics.json and plot.png at the end.

The process exits with the machine's exit code: 0 after a normal flight, 1
after any failsafe, 2 for a refused preflight (and any other BadInput).
"""

from __future__ import annotations

import datetime as _dt
import math
import signal
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cfdeploy.vehicles.crazyflie import DEFAULT_URI
from cfdeploy.vehicles.vehicle import CRAZYFLIE, MAVLINK, FlightBackend, check_vehicle_uri, vehicle_kind
from cfdeploy.runtime.clock import RealTimeClock, realtime_thread
from cfdeploy.controllers.onnx_policy import OnnxController
from cfdeploy.controllers.planner import PlannerController, load_policy
from cfdeploy.runtime.errors import BadInput
from cfdeploy.runtime.loop import Decision, LoopResult, TelemetrySchedule, Tick, loop_columns, run_ticks
from cfdeploy.analysis.metrics import run_metrics
from cfdeploy.runtime.observation import ObservationBuilder
from cfdeploy.reporting.figures import plot_run
from cfdeploy.runtime.profiles import Profile, load_profile
from cfdeploy.record.runlog import RUN_FORMAT, LogWriter, claim_run_dir, manifest_header, new_run_dir, write_json
from cfdeploy.safety import Phase, SafetyLimits, SafetyMachine, Telemetry, ThrustCalibration, crazyflie_thrust_calibration
from cfdeploy.session.simulate import resolve_policy
from sim.plants import PLANTS
from sim.plants.crazyflie import CrazyflieParams
from sim.plants.crazyflie_realistic import DEFAULT_CALIBRATION, load_calibration

PLANT = "crazyflie"
PHASE_MARGIN = 0.3  # of a period: how long past its deadline a tick waits for a late sample
PHASE_CODES = {phase.value: i for i, phase in enumerate(Phase)}  # log.csv's "phase" column
FLIGHT_COLUMNS = ("phase", "vz", "vbat", "thrust", "cmd", "link")
FLIGHT_UNITS = {"phase": "code", "vz": "m/s", "vbat": "V", "thrust": "N", "cmd": "units", "link": "alive"}
COMMAND_UNITS = {CRAZYFLIE: "units", MAVLINK: "throttle"}  # log.csv's "cmd": firmware thrust units, or normalised throttle
VBAT_UNITS = {CRAZYFLIE: "V", MAVLINK: "V/cell"}
OVERRUN_POLICY = "a tick that starts a whole period or more after its deadline counts each missed period as an overrun"


@dataclass
class FlightConfig:
    policy: str  # an ONNX model: a path, or a bare name in trained_models/crazyflie/
    profile: str = "multistep"  # a built-in profile or a CSV file (time_s,reference)
    duration_s: float | None = None  # the profile's length (default: the profile's own)
    uri: str = DEFAULT_URI  # radio:// or udp:// (a Crazyflie), or mavlink:<pymavlink connection string>
    calibration: Path | None = None  # vehicle calibration JSON (default: the Crazyflie 2.1+'s, or for mavlink: the virtual quad's)
    out: Path | None = None
    runs_root: Path = Path("runs")
    connect_timeout_s: float = 5.0
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    keepalive: bool = True  # a Crazyflie: feed the firmware's emergency-stop watchdog once armed
    plan: bool = True  # a TD-MPC2 model: fly its MPPI planner (False: the policy prior alone)
    max_ticks: int | None = None  # a cap on the loop (tests); None: until the machine is done


@dataclass
class Flight:
    config: FlightConfig
    controller: OnnxController | PlannerController
    profile: Profile
    vehicle: Any  # CrazyflieCalibration, or MavlinkCalibration for a MAVLink vehicle
    calibration_path: Path
    thrust: ThrustCalibration
    rate_hz: float
    kind: str = CRAZYFLIE  # which backend the URI picked
    thrust_scale: float = 1.0  # the policy's thrust is multiplied by this: vehicle mass / trained mass (MAVLink), 1 (Crazyflie)
    limits: SafetyLimits | None = None  # the limits the machine runs (a MAVLink vehicle's thrust-rate limit is scaled too)

    @property
    def safety_limits(self) -> SafetyLimits:
        return self.limits if self.limits is not None else self.config.limits


def trained_mass_kg() -> float:
    """The mass the shipped Crazyflie policies were trained for (the reduced plant's)."""
    return float(CrazyflieParams().m)


def prepare_flight(config: FlightConfig) -> Flight:
    """Resolve and check a flight; raises BadInput naming the first problem, before anything is opened."""
    kind = vehicle_kind(config.uri)
    uri = check_vehicle_uri(config.uri)
    spec = PLANTS[PLANT].spec
    controller = load_policy(resolve_policy(config.policy, PLANT), spec, plan=config.plan)
    card = controller.card
    if card.action.unit != "N":
        raise BadInput(f"{controller.path.name}: a flight needs a thrust action in N (the deviation from hover), not {card.action.unit!r}")
    period_ms = card.period_s * 1000.0
    if kind == CRAZYFLIE and (abs(period_ms - round(period_ms / 10) * 10) > 1e-6 or round(period_ms) < 10):
        raise BadInput(f"{controller.path.name}: its control period {card.period_s:g} s is not a multiple of the Crazyflie's 10 ms log period")
    profile = load_profile(config.profile, spec, config.duration_s)
    if config.out is not None and Path(config.out).exists() and (not Path(config.out).is_dir() or any(Path(config.out).iterdir())):
        claim_run_dir(Path(config.out))  # raises the one-line reason
    if kind == MAVLINK:
        return _prepare_mavlink(replace(config, uri=uri), controller, profile)
    calibration_path = Path(config.calibration) if config.calibration is not None else DEFAULT_CALIBRATION
    try:
        vehicle = load_calibration(calibration_path)
    except ValueError as exc:
        raise BadInput(f"--calibration: {exc}") from None
    thrust = crazyflie_thrust_calibration(vehicle)
    problems = thrust.problems()
    if problems:
        raise BadInput(f"--calibration {calibration_path.name}: {'; '.join(problems)}")
    return Flight(replace(config, uri=uri), controller, profile, vehicle, calibration_path, thrust, 1.0 / card.period_s)


def _prepare_mavlink(config: FlightConfig, controller: OnnxController, profile: Profile) -> Flight:
    """A MAVLink vehicle: its calibration, and the policy's thrust scaled to its mass (docs/mavlink.md, "Thrust")."""
    from cfdeploy.vehicles.mavlink import DEFAULT_CALIBRATION as MAVLINK_CALIBRATION
    from cfdeploy.vehicles.mavlink import load_mavlink_calibration

    calibration_path = Path(config.calibration) if config.calibration is not None else MAVLINK_CALIBRATION
    try:
        vehicle = load_mavlink_calibration(calibration_path)
    except ValueError as exc:
        raise BadInput(f"--calibration: {exc}") from None
    thrust = vehicle.thrust_calibration()
    problems = thrust.problems()
    if problems:
        raise BadInput(f"--calibration {calibration_path.name}: {'; '.join(problems)}")
    scale = vehicle.mass_kg / trained_mass_kg()
    # The same commanded acceleration, so the same policy: every newton of the policy's becomes `scale` newtons,
    # and the thrust-rate limit (a Crazyflie's, in N/s) with it.
    limits = replace(config.limits, max_thrust_rate_n_s=config.limits.max_thrust_rate_n_s * scale)
    return Flight(config, controller, profile, vehicle, calibration_path, thrust, 1.0 / controller.card.period_s,
                  kind=MAVLINK, thrust_scale=scale, limits=limits)


# -- stop requests ------------------------------------------------------------------------------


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


# -- the flight loop ----------------------------------------------------------------------------


@dataclass
class FlightResult(LoopResult):
    machine: SafetyMachine | None = None
    fly_t_s: float | None = None  # when the profile began (on the loop's clock, like every row's t)


def flight_columns(obs_names: list[str]) -> list[str]:
    return [*loop_columns(obs_names), *FLIGHT_COLUMNS]


class SafetySupervisor:
    """A vehicle's supervisor for the loop: the safety machine decides every tick's reference and command.

    The policy is in control while the machine has a reference (takeoff ramp,
    profile, landing); its action u (N, for the plant it was trained on) asks
    for total thrust ``hover + thrust_scale * u`` of this vehicle
    (``Flight.thrust_scale``), which the machine clamps, rate-limits or
    replaces. The command goes to the backend as the machine says: thrust,
    motors off, emergency stop, disarm.
    """

    def __init__(self, backend: FlightBackend, machine: SafetyMachine, clock: RealTimeClock, stops: StopRequests,
                 thrust_scale: float = 1.0, progress: Callable[[str, float], None] | None = None):
        self.backend, self.machine, self.clock, self.stops = backend, machine, clock, stops
        self.hover_n = machine.calibration.hover_thrust_n
        self.thrust_scale, self.progress = thrust_scale, progress

    def reference(self, tick: Tick) -> float | None:
        return self.machine.reference_m(tick[1])

    def decide(self, tick: Tick, measurement: Any, r: float | None, u: float, result: FlightResult) -> Decision:
        backend, machine, start = self.backend, self.machine, tick[1]
        telemetry = Telemetry.from_measurement(measurement) if measurement is not None else None
        link_alive = backend.link_alive(start)
        command = machine.step(
            start, telemetry, link_alive=link_alive, thrust_n=self.hover_n + self.thrust_scale * u, overruns=result.overruns,
            stop_requests=self.stops.count, stop_source=self.stops.source,
            link_lost_reason=None if link_alive else backend.lost_reason,
        )
        if command.emergency_stop:
            backend.emergency_stop()
        else:
            backend.apply(0.0 if command.motors_off else command.thrust_n, self.clock.now())
            if command.phase is Phase.DISARMED:
                backend.disarm(self.clock.now())
        if command.phase is Phase.FLYING and result.fly_t_s is None:
            result.fly_t_s = start
        z = telemetry.z_m if telemetry is not None else math.nan
        extras = (
            PHASE_CODES[command.phase.value], telemetry.vz_m_s if telemetry is not None else math.nan,
            (telemetry.vbat_v if telemetry is not None and telemetry.vbat_v is not None else math.nan),
            command.thrust_n, backend.last_cmd if not command.emergency_stop else 0, 1.0 if link_alive else 0.0,
        )
        if self.progress is not None and (tick[0] % 10 == 0 or command.events):
            self.progress(command.phase.value, z)
        return (command.reference_m if command.reference_m is not None else math.nan), z, z, extras, command.done


def run_flight_loop(
    backend: FlightBackend,
    controller: OnnxController,
    machine: SafetyMachine,
    clock: RealTimeClock,
    rate_hz: float,
    stops: StopRequests,
    sink: Any = None,
    max_ticks: int | None = None,
    progress: Callable[[str, float], None] | None = None,
    thrust_scale: float = 1.0,
) -> FlightResult:
    """Fly until the machine is done (armed by preflight before this is called). Every tick is one row.

    The loop is the simulation's (``cfdeploy.runtime.loop.run_ticks``), in phase with
    the vehicle's telemetry, under the safety machine.
    """
    card = controller.card
    builder = ObservationBuilder(card.observations, "y", 1.0 / rate_hz)
    result = FlightResult(flight_columns([o.name for o in card.observations]), [], machine=machine)
    backend.arm(clock.now())
    schedule = TelemetrySchedule(backend, clock, rate_hz, PHASE_MARGIN, max_ticks)
    supervisor = SafetySupervisor(backend, machine, clock, stops, thrust_scale, progress)
    run_ticks(backend, controller, builder, schedule, supervisor, result, sink)
    return result


# -- the run directory --------------------------------------------------------------------------


def _pct(values: np.ndarray, q: float) -> float | None:
    values = values[np.isfinite(values)]
    return float(np.percentile(values, q)) if len(values) else None


def link_and_timing_figures(result: FlightResult, backend: FlightBackend, rate_hz: float) -> dict[str, Any]:
    t, age, late, compute = (result.array(c) for c in ("t", "meas_age", "late", "compute"))
    period_ms = np.diff(t) * 1e3 if len(t) > 1 else np.array([])
    airborne = np.isin(result.array("phase"), [PHASE_CODES[p.value] for p in (Phase.TAKEOFF, Phase.FLYING, Phase.LANDING, Phase.FAILSAFE_LANDING)])
    return {
        "timing": {
            "ticks": len(result.rows),
            "rate_hz": rate_hz,
            "period_ms_p50": _pct(period_ms, 50), "period_ms_p99": _pct(period_ms, 99),
            "late_ms_p50": _pct(late, 50), "late_ms_p99": _pct(late, 99),
            "compute_ms_p50": _pct(compute, 50), "compute_ms_p99": _pct(compute, 99),
            "overruns": result.overruns, "overrun_policy": OVERRUN_POLICY,
        },
        "link": {
            "telemetry_age_ms_p50": _pct(age, 50), "telemetry_age_ms_p99": _pct(age, 99),
            "telemetry_age_ms_max_airborne": float(np.nanmax(age[airborne])) if airborne.any() and np.isfinite(age[airborne]).any() else None,
            "telemetry_age_note": "host side: tick start minus the sample's arrival (the vehicle's own estimate delay is not in it)",
            **backend.link_figures(),
        },
    }


def profile_metrics(result: FlightResult, rate_hz: float) -> dict[str, Any] | None:
    """The sim metrics (run_metrics) over the FLYING phase, time from the profile's start."""
    phase = result.array("phase")
    flying = phase == PHASE_CODES[Phase.FLYING.value]
    if flying.sum() < 2 or result.fly_t_s is None:
        return None
    t = result.array("t")[flying] - result.fly_t_s
    r, y, u = (result.array(c)[flying] for c in ("r", "y", "u"))
    keep = np.isfinite(r) & np.isfinite(y) & np.isfinite(u)
    if keep.sum() < 2:
        return None
    measured = run_metrics(t[keep], r[keep], y[keep], u[keep], period_s=1.0 / rate_hz)
    measured["scope"] = "the profile phase (FLYING) only; t from the profile's start; u is the policy's thrust deviation (N)"
    return measured


def _calibration_manifest(flight: Flight) -> dict[str, Any]:
    if flight.kind == MAVLINK:
        return {
            "calibration": {"file": str(flight.calibration_path), "name": flight.vehicle.name, **flight.vehicle.numbers(),
                            "trained_mass_kg": trained_mass_kg(), "thrust_scale": flight.thrust_scale},
            "thrust_law": (
                "total thrust = hover_thrust_n + thrust_scale x the policy's action (N), thrust_scale = mass_kg / trained_mass_kg "
                "(the same commanded acceleration); throttle linear through (0 N, 0), (hover_thrust_n, hover_throttle), "
                "(max_thrust_n, 1), clipped to [0, 1]"
            ),
        }
    return {
        "calibration": {"file": str(flight.calibration_path), **flight.vehicle.numbers(), "name": flight.vehicle.name,
                        "hover_cmd": flight.vehicle.hover_cmd(), "newtons_per_cmd": flight.vehicle.newtons_per_cmd},
        "thrust_law": "total thrust = hover_thrust_n + the policy's action (N); command = total / newtons_per_cmd, clipped to [0, 60000]",
    }


def _manifest(flight: Flight, backend: FlightBackend | None, status: str, t0_unix: float | None) -> dict[str, Any]:
    ctrl = flight.controller
    limits = flight.safety_limits
    return {
        **manifest_header("flight", status),
        "plant": {"name": PLANT, "vehicle": flight.vehicle.name},
        "uri": flight.config.uri,
        "controller": {**ctrl.describe(), "card": ctrl.card.to_dict()},
        "profile": flight.profile.describe(),
        "loop": {"rate_hz": flight.rate_hz, "period_s": 1.0 / flight.rate_hz, "clock": "realtime", "paced_by": "telemetry",
                 "phase_margin_s": PHASE_MARGIN / flight.rate_hz, "overrun_policy": OVERRUN_POLICY},
        **_calibration_manifest(flight),
        "thrust_calibration": {"hover_thrust_n": flight.thrust.hover_thrust_n, "max_thrust_n": flight.thrust.max_thrust_n,
                               "newtons_per_unit": flight.thrust.newtons_per_unit},
        "limits": {name: getattr(limits, name) for name in limits.__dataclass_fields__},
        "phase_codes": PHASE_CODES,
        "backend": backend.describe() if backend is not None else {"name": flight.kind, "uri": flight.config.uri},
        "t0_unix": t0_unix,
    }


def _units(flight: Flight) -> dict[str, str]:
    units = {"t": "s", "r": "m", "y": "m", "y_meas": "m", "u": "N", "late": "ms", "compute": "ms", "meas_age": "ms", **FLIGHT_UNITS,
             "cmd": COMMAND_UNITS[flight.kind], "vbat": VBAT_UNITS[flight.kind]}
    for obs in flight.controller.card.observations:
        units[f"obs.{obs.name}"] = obs.unit
    return units


@dataclass
class FlightOutcome:
    path: Path
    exit_code: int
    metrics: dict[str, Any]


def connect(flight: Flight, clock: RealTimeClock) -> FlightBackend:
    """The backend the URI picked, opened (BadInput when nothing usable answers)."""
    backend: FlightBackend
    if flight.kind == MAVLINK:
        from cfdeploy.vehicles.mavlink import MavlinkBackend

        backend = MavlinkBackend(
            flight.config.uri, flight.vehicle, clock, connect_timeout_s=flight.config.connect_timeout_s,
            rate_hz=flight.rate_hz, watchdog_s=flight.safety_limits.stale_telemetry_s,
        )
    else:
        from cfdeploy.vehicles.crazyflie import CrazyflieBackend

        backend = CrazyflieBackend(
            flight.config.uri, flight.vehicle.newtons_per_cmd, clock, connect_timeout_s=flight.config.connect_timeout_s,
            log_period_ms=int(round(1000.0 / flight.rate_hz)), watchdog_s=flight.config.limits.stale_telemetry_s,
            keepalive=flight.config.keepalive,
        )
    backend.open()
    return backend


def fly(flight: Flight, progress: Callable[[str, float], None] | None = None, on_connected: Callable[[Path], None] | None = None) -> FlightOutcome:
    """Connect, preflight, fly, land, and write the run directory. BadInput when nothing answers or preflight refuses."""
    cfg = flight.config
    clock = RealTimeClock()
    machine = SafetyMachine(flight.profile, flight.thrust, flight.safety_limits, plant=PLANT)
    # realtime_thread before connecting: cflib's threads (receive, incoming, ping) inherit its policy,
    # so none of them holds the interpreter's lock at a lower priority than the loop.
    with StopRequests() as stops, realtime_thread():
        backend = connect(flight, clock)
        try:
            now = clock.now()
            measurement = backend.read(now)
            telemetry = Telemetry.from_measurement(measurement) if measurement is not None else None
            verdict = machine.preflight(now, telemetry, link_alive=backend.link_alive(now), card=flight.controller.card)
            if not verdict.ok:
                raise BadInput(verdict.message())
            label = f"flight-{flight.controller.path.stem}-{flight.profile.name}"
            path = claim_run_dir(cfg.out) if cfg.out is not None else new_run_dir(cfg.runs_root, label)
            # log.csv's t and every event's t_s are on the loop's clock; t0_unix is that clock's zero in wall time.
            manifest = _manifest(flight, backend, "flying", time.time() - clock.now())
            write_json(path / "manifest.json", manifest)
            if on_connected is not None:
                on_connected(path)
            columns = flight_columns([o.name for o in flight.controller.card.observations])
            try:
                with LogWriter(path / "log.csv", columns, _units(flight)) as log:
                    result = run_flight_loop(backend, flight.controller, machine, clock, flight.rate_hz, stops, sink=log,
                                             max_ticks=cfg.max_ticks, progress=progress, thrust_scale=flight.thrust_scale)
            except BadInput:  # the vehicle refused to arm: nothing flew
                manifest["status"] = "refused"
                write_json(path / "manifest.json", manifest)
                raise
        finally:
            backend.safe_stop()  # leave it safe: a Crazyflie thrust 0 and notify-stop; a MAVLink vehicle disarmed or landing
            backend.close()
    metrics: dict[str, Any] = {"format": RUN_FORMAT, "status": machine.phase.value, "exit_code": machine.exit_code}
    measured = profile_metrics(result, flight.rate_hz)
    if measured is not None:
        stable = measured.pop("stable")
        metrics.update({"stable": stable, **measured})
    metrics.update(link_and_timing_figures(result, backend, flight.rate_hz))
    metrics["safety"] = machine.summary()
    metrics["events"] = [e.to_dict() for e in machine.events]
    write_json(path / "metrics.json", metrics)
    if result.rows:
        t = result.array("t")
        plot_run(
            path / "plot.png", t, result.array("r"), result.array("y"), result.array("thrust"), "m", "thrust", "N",
            f"flight / {flight.controller.path.stem} / {flight.profile.name} / {machine.phase.value}",
            u_bounds=(0.0, flight.thrust.max_thrust_n), events=[e for e in metrics["events"] if e["t_s"] is not None and e["action"] != "arm"],
        )
    manifest["status"] = machine.phase.value
    manifest["exit_code"] = machine.exit_code
    manifest["backend"] = backend.describe()  # again: what the backend changed on the vehicle and put back
    manifest["finished_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    write_json(path / "manifest.json", manifest)
    return FlightOutcome(path, machine.exit_code, metrics)
