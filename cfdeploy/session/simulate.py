"""A simulated run, start to finish: resolve and check everything, run the loop, write the run directory.

``prepare`` turns a ``SimConfig`` into a ``SimRun`` (plant with its
perturbations, controller, profile) and raises ``BadInput`` before anything
is written. ``execute`` runs it through the one loop and writes log.csv,
manifest.json, metrics.json and plot.png.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cfdeploy.analysis.metrics import profile_phase_metrics, run_metrics
from cfdeploy.analysis.timing import loop_timing
from cfdeploy.assurance.setup import recovery_controller
from cfdeploy.controllers.load import load_policy, open_model, resolve_policy
from cfdeploy.controllers.lqi import design_lqi
from cfdeploy.controllers.planner import PLANNER_ACTIONS
from cfdeploy.record import Manifest, Metrics
from cfdeploy.reporting.figures import plot_run
from cfdeploy.runtime.columns import PHASE_COLUMN
from cfdeploy.runtime.controller import Controller
from cfdeploy.runtime.errors import BadInput
from cfdeploy.runtime.loop import OVERRUN_POLICY, LoopResult
from cfdeploy.runtime.profiles import default_profile, load_profile
from cfdeploy.safety.phases import PHASE_CODES, TAKEOFF_CODES, Phase
from cfdeploy.session.closed_loop import closed_loop, loop_columns_of, margin_tests, takeoff_lead_in
from cfdeploy.session.run_session import RunSession
from cfdeploy.session.sim_run import PerturbationOptions, SimConfig, SimRun
from cfdeploy.vehicles.plant import PlantBackend
from sim.perturbations import (
    ActuatorLimits,
    InputDelay,
    InputDynamics,
    MeasurementNoise,
    PlantWrapper,
    StepDisturbance,
    compose,
)
from sim.plants import PLANTS, make_plant
from sim.plants.base import Plant, PlantSpec
from sim.plants.crazyflie import FLIGHT_Q, FLIGHT_R
from sim.plants.crazyflie_calibration import DEFAULT_CALIBRATION, CrazyflieCalibration, load_calibration
from sim.plants.realistic_vehicle import VEHICLES, RealisticVehicle
from sim.scenarios import SCENARIOS, Perturbation, Scenario

CONTROLLERS = ("lqi",)

# The most ticks one run may have. A run holds every tick's row in memory until it is measured (the metrics and
# the plot read the whole run): measured on a 2-core, 24 GB machine, a million ticks of the TD3 on the Crazyflie
# peak at 1.0 GB (0.8 kB a tick over the interpreter's 0.2 GB) in 26 s. Ten million (about 28 h at 100 Hz, some
# 4 min) is then about 9 GB at the peak, room left for other work beside it. A longer run is refused before
# anything is written.
MAX_TICKS = 10_000_000


def controller_label(config: SimConfig, policy_path: Path | None) -> str:
    return policy_path.stem if policy_path is not None else (config.controller or "lqi")


def _check_perturbation_numbers(options: PerturbationOptions) -> None:
    """Every number a perturbation option was given is finite and in its range; BadInput naming the option."""
    checks = (  # option, value, its bound (None: any finite number; ">=": 0 or more; ">": more than 0), what it must be
        ("--disturbance", options.disturbance, None, "a finite number (plant input or output units)"),
        ("--disturbance-time", options.disturbance_time_s, None, "a finite number of seconds"),
        ("--noise", options.noise_sigma, ">=", "a finite sigma >= 0 (output units)"),
        ("--noise-time", options.noise_time_s, None, "a finite number of seconds"),
        ("--delay", options.delay_s, ">=", "a finite number of seconds >= 0"),
        ("--saturation", options.saturation, ">", "a finite amplitude > 0 (plant input units)"),
        ("--rate-limit", options.rate_limit, ">", "a finite rate > 0 (plant input units per second)"),
    )
    for option, value, bound, what in checks:
        if value is None:
            continue
        if not math.isfinite(value) or (bound == ">=" and value < 0) or (bound == ">" and value <= 0):
            raise BadInput(f"{option} must be {what}, not {value:g}")
    for name, factor in options.scale.items():
        if not (factor > 0 and math.isfinite(factor)):
            raise BadInput(f"--scale {name}={factor:g}: a factor must be a finite number > 0")


def _perturbations(spec: PlantSpec, scenario: Scenario, options: PerturbationOptions, seed: int) -> list[Perturbation]:
    """The scenario's perturbations with the command line's put over them, kind by kind."""
    items: list[Perturbation] = [(cls, dict(kwargs)) for cls, kwargs in scenario.perturbations]

    def replace(cls: type[PlantWrapper], kwargs: dict[str, Any] | None) -> None:
        nonlocal items
        items = [item for item in items if item[0] is not cls]
        if kwargs is not None:
            items.append((cls, kwargs))

    def existing(cls: type[PlantWrapper]) -> dict[str, Any]:
        return next((dict(kwargs) for c, kwargs in items if c is cls), {})

    if options.disturbance is not None:
        replace(StepDisturbance, {"size": options.disturbance, "t_on_s": options.disturbance_time_s or 0.0, "entry": options.disturbance_entry})
    elif options.disturbance_time_s is not None:
        raise BadInput("--disturbance-time needs --disturbance SIZE")
    if options.noise_sigma is not None:
        replace(MeasurementNoise, {"sigma": options.noise_sigma, "t_on_s": options.noise_time_s or 0.0})
    elif options.noise_time_s is not None:
        noise = existing(MeasurementNoise)
        if not noise:
            raise BadInput("--noise-time needs --noise SIGMA")
        replace(MeasurementNoise, {**noise, "t_on_s": options.noise_time_s})
    if options.delay_s is not None:
        replace(InputDelay, {"delay_s": options.delay_s} if options.delay_s > 0 else None)
    if options.saturation is not None or options.rate_limit is not None:
        limits = existing(ActuatorLimits)
        if options.saturation is not None:
            limits["amplitude"] = options.saturation
        if options.rate_limit is not None:
            limits["rate_per_s"] = options.rate_limit
        replace(ActuatorLimits, limits)
    if options.unmodelled:
        replace(InputDynamics, {})
    for cls, kwargs in items:
        if cls is MeasurementNoise:
            kwargs["seed"] = seed
    return items


def _build_plant(spec: PlantSpec, scale: dict[str, float], perturbations: list[Perturbation]) -> Plant:
    try:
        plant = make_plant(spec.name, scale=scale)
    except KeyError as exc:
        raise BadInput(f"--scale: {exc.args[0]}") from None
    try:
        return compose(plant, perturbations)
    except ValueError as exc:
        raise BadInput(str(exc)) from None


def prepare(config: SimConfig) -> SimRun:
    """Resolve and check a simulated run; raises BadInput naming the first problem."""
    for option, value in (("--plant", config.plant), ("--controller", config.controller), ("--policy", config.policy),
                          ("--profile", config.profile)):
        if value is not None and not value.strip():  # an empty name is a mistake (an unset shell variable), not the default
            raise BadInput(f"{option} is empty; leave it out for the default")
    policy_path = None
    model_file = None
    plant_name = config.plant
    if config.policy is not None:
        if config.controller is not None:
            raise BadInput("give either --controller or --policy, not both")
        policy_path = resolve_policy(config.policy, config.plant)
        model_file = open_model(policy_path)  # the one parse of the file: its card names the plant, then it is run
        card = model_file.card
        plant_name = plant_name or card.plant
        if card.plant not in PLANTS:
            raise BadInput(f"{policy_path.name}: its card names an unknown plant {card.plant!r}")
    plant_name = plant_name or "crazyflie"
    if plant_name not in PLANTS:
        raise BadInput(f"unknown plant {plant_name!r}; choose one of {', '.join(PLANTS)}")
    config = replace(config, plant=plant_name)
    spec = PLANTS[plant_name].spec
    scenarios = SCENARIOS[plant_name]
    if config.scenario not in scenarios:
        raise BadInput(f"the {plant_name} plant has no scenario {config.scenario!r}; it has {', '.join(scenarios)}")
    scenario = scenarios[config.scenario]
    if config.planner_action not in PLANNER_ACTIONS:
        raise BadInput(f"--planner-action must be one of {', '.join(PLANNER_ACTIONS)}, not {config.planner_action!r}")
    controller_name = config.controller or "lqi"
    if policy_path is None and controller_name not in CONTROLLERS:
        raise BadInput(f"unknown controller {controller_name!r}; choose one of {', '.join(CONTROLLERS)}, or give --policy MODEL.onnx")
    controller: Controller | None = None
    if model_file is not None:
        controller = load_policy(model_file, spec, plan=config.plan, seed=config.seed, planner_action=config.planner_action)
    if controller is not None:
        model_rate = 1.0 / controller.card.period_s
        if config.rate_hz is not None and abs(config.rate_hz - model_rate) > 1e-6 * model_rate:
            raise BadInput(
                f"--rate {config.rate_hz:g} Hz does not match {policy_path.name}'s control period "
                f"{controller.card.period_s:g} s ({model_rate:g} Hz)"
            )
        config = replace(config, rate_hz=model_rate)
    rate_hz = config.rate_hz if config.rate_hz is not None else 1.0 / spec.period_s
    if not (rate_hz > 0 and math.isfinite(rate_hz)) or rate_hz > 10000:
        raise BadInput(f"--rate must be a number of Hz in (0, 10000], not {rate_hz:g}")
    _check_perturbation_numbers(config.perturb)
    if config.perturb.disturbance_entry not in StepDisturbance.ENTRIES:
        raise BadInput(f"--disturbance-at must be one of {', '.join(StepDisturbance.ENTRIES)}, not {config.perturb.disturbance_entry!r}")
    profile = load_profile(config.profile or default_profile(config.plant), spec, config.duration_s, scenario.step_reference)
    if profile.duration_s * rate_hz < 2:
        raise BadInput(f"a run of {profile.duration_s:g} s at {rate_hz:g} Hz has fewer than two ticks")
    if profile.duration_s * rate_hz > MAX_TICKS:
        raise BadInput(
            f"--duration: a run of {profile.duration_s:g} s at {rate_hz:g} Hz is {profile.duration_s * rate_hz:.3g} ticks; a run "
            f"holds at most {MAX_TICKS:,} ticks in memory ({MAX_TICKS / rate_hz:g} s at {rate_hz:g} Hz)"
        )
    perturbations = _perturbations(spec, scenario, config.perturb, config.seed)
    calibration = _vehicle_calibration(config)
    floor_z_m = None
    if calibration is not None:
        vehicle = RealisticVehicle(calibration, seed=config.seed)
        vehicle.reset()
        floor_z_m = float(vehicle.output)  # where it rests at the start: its take-off's floor
        try:
            plant = compose(vehicle, perturbations)
        except ValueError as exc:
            raise BadInput(str(exc)) from None
    else:
        plant = _build_plant(spec, config.perturb.scale, perturbations)
    if config.Q is not None and not all(math.isfinite(w) for w in config.Q):
        raise BadInput(f"--Q must be finite weights, not {','.join(f'{w:g}' for w in config.Q)}")
    if config.R is not None and not math.isfinite(config.R):
        raise BadInput(f"--R must be a finite weight > 0, not {config.R:g}")
    if controller is None:
        # Designed on the nominal model: parameter scaling is a perturbation it does not know of. The realistic vehicle
        # (the dry run of a flight) gets the flight LQI, on the flight weights (the study's are unfit to fly).
        flight = calibration is not None and config.Q is None and config.R is None
        Q, R = (list(FLIGHT_Q), FLIGHT_R) if flight else (config.Q, config.R)
        controller = design_lqi(make_plant(spec.name), Q, R, period_s=1.0 / rate_hz, weights="flight" if flight else None)
    elif config.Q is not None or config.R is not None:
        raise BadInput("--Q and --R design the LQI; a --policy model carries its own weights")
    recovery = None
    if config.recovery is not None:
        if model_file is None:
            raise BadInput("--recovery guards a learned --policy; give one")
        recovery = recovery_controller(config.recovery, spec)
    elif config.latch:
        raise BadInput("--latch goes with --recovery")
    return SimRun(config, spec, scenario, profile, perturbations, plant, controller, rate_hz, controller_label(config, policy_path),
                  vehicle_calibration=calibration, floor_z_m=floor_z_m, recovery=recovery)


def _vehicle_calibration(config: SimConfig) -> CrazyflieCalibration | None:
    """The realistic vehicle's calibration where the run asks for it (None: the plant's own model)."""
    if config.vehicle not in VEHICLES:
        raise BadInput(f"--vehicle must be one of {', '.join(VEHICLES)}, not {config.vehicle!r}")
    if config.vehicle == "reduced":
        if config.calibration is not None:
            raise BadInput("--calibration is the realistic vehicle's: give it with --vehicle realistic")
        return None
    if config.plant != "crazyflie":
        raise BadInput(f"--vehicle realistic is the Crazyflie's; the {config.plant} plant has one model")
    if config.perturb.scale:
        raise BadInput("--scale changes the reduced model; the realistic vehicle's parameters are its --calibration (e.g. mass_kg)")
    path = Path(config.calibration) if config.calibration is not None else DEFAULT_CALIBRATION
    try:
        return load_calibration(path)
    except ValueError as exc:
        raise BadInput(f"--calibration: {exc}") from None


def _plant_record(run: SimRun) -> dict[str, Any]:
    """The manifest's plant: the realistic Crazyflie is the same plant as the reduced one, with a vehicle model and a
    calibration (so a dry run and a flight of it are runs of one plant, and report side by side)."""
    described = run.plant.describe()
    if run.vehicle_calibration is None:
        return described
    return {**described, "name": run.spec.name, "model": described.get("name"), "vehicle": run.vehicle_calibration.name}


def _manifest(run: SimRun, backend_info: dict[str, Any]) -> Manifest:
    cfg = run.config
    takeoff = run.takeoff()
    flown_first = {} if takeoff is None else {"takeoff": takeoff.describe(), "phase_codes": PHASE_CODES}
    return Manifest(
        kind="sim", status="running", plant=_plant_record(run),
        controller={**run.controller.describe(), "card": run.controller.card.to_dict()},
        profile=run.profile.describe(),
        loop={"rate_hz": run.rate_hz, "period_s": 1.0 / run.rate_hz, "clock": "realtime" if cfg.realtime else "simulated",
              "overrun_policy": OVERRUN_POLICY},
        sections={
            "scenario": {"name": run.scenario.name, "description": run.scenario.description, "trained_for": run.scenario.trained_for},
            "backend": backend_info, "seed": cfg.seed, **flown_first,
            **({} if run.recovery is None else {"assurance": assurance_manifest(run)}),
        },
    )


def assurance_manifest(run: SimRun) -> dict[str, Any]:
    """What the manifest records of the run-time assurance: the recovery controller and the monitor's settings."""
    return {"recovery": {**run.recovery.describe(), "card": run.recovery.card.to_dict()}, "latch": run.config.latch}


def measure_run(run: SimRun, result: LoopResult, margins: bool = True) -> Metrics:
    """The metrics of a finished loop: metrics, margins, timing and events."""
    status = result.status
    # Diverged, or stopped on a non-finite command: not a loop anyone may call stable.
    metrics = Metrics(status=status, stable=status not in ("unstable", "fault"))
    # A loop stopped for a diverged or non-finite signal has integrals that overflow to inf: the right figure
    # for it, not something for numpy to warn about on stderr.
    stopped = np.errstate(over="ignore", invalid="ignore") if status in ("unstable", "fault") else contextlib.nullcontext()
    if result.rows:
        t, r, y, u = (result.array(c) for c in ("t", "r", "y", "u"))
        metrics.margins = margin_tests(run) if margins and status != "interrupted" else None
        with stopped:
            if PHASE_COLUMN in result.columns:
                # The flight's take-off first (the realistic dry run): measured as a flight is, over the profile's rows.
                measured = profile_phase_metrics(t, result.array(PHASE_COLUMN), r, y, u, PHASE_CODES[Phase.FLYING.value],
                                                 TAKEOFF_CODES, period_s=1.0 / run.rate_hz,
                                                 margins=metrics.margins)
                if measured is not None:
                    measured["scope"] += "; the take-off before it (the flight's) is in the log, not in the metrics"
                    metrics.with_measurement(measured)
            else:
                metrics.with_measurement(run_metrics(t, r, y, u, period_s=1.0 / run.rate_hz, margins=metrics.margins))
    metrics.timing = loop_timing(result.array("t"), result.array("late"), result.array("compute"), result.overruns,
                                 OVERRUN_POLICY, run.rate_hz)
    metrics.events = list(result.events)
    return metrics


@dataclass
class RunOutcome:
    path: Path
    status: str
    record: Metrics  # what metrics.json holds

    @property
    def metrics(self) -> dict[str, Any]:
        """metrics.json's content, as written (``record.to_dict()``)."""
        return self.record.to_dict()


def execute(run: SimRun, progress: Callable[[float], None] | None = None) -> RunOutcome:
    """Run the loop and write the run directory (``RunSession``); the log is on disk whatever happens to the run.

    An exception in the loop, the measuring or the plot leaves the manifest
    saying so (status "failed" and the error's line) and comes out as
    ``cfdeploy.session.run_session.RunFailed``.
    """
    cfg = run.config
    plant = f"{run.spec.name}_realistic" if run.vehicle_calibration is not None else run.spec.name
    label = f"{plant}-{run.controller_label}-{run.scenario.name}-{run.profile.name}"
    session = RunSession.claim(_manifest(run, PlantBackend(run.plant).describe()), cfg.out, cfg.runs_root, label)
    with session.guard():  # from here an exception marks the manifest "failed" (RunFailed: one line, exit 1)
        lead_in = takeoff_lead_in(run)  # the flight's take-off first, on the realistic vehicle
        with session.log(*loop_columns_of(run, lead_in)) as log:
            result = closed_loop(run, run.plant, run.profile, sink=log, progress=progress, realtime=cfg.realtime, lead_in=lead_in,
                                 assured=run.recovery is not None)
        metrics = measure_run(run, result, margins=cfg.margins)
        if result.assurance is not None:
            metrics.sections["assurance"] = result.assurance

    def plot(path: Path) -> None:
        t, r, y, u = (result.array(c) for c in ("t", "r", "y", "u"))
        plot_run(path, t, r, y, u, run.spec.output_unit, run.spec.input_name, run.spec.input_unit,
                 run.title + ("" if metrics.stable else "  (UNSTABLE)"), y_meas=result.array("y_meas"),
                 u_bounds=run.spec.u_bounds, events=[e.to_dict() for e in metrics.events])

    flown = {} if lead_in is None else {"takeoff": {**session.manifest.sections["takeoff"], **lead_in.describe()}}
    session.finish(metrics, result.status, plot=plot if result.rows else None, **flown)
    return RunOutcome(session.path, result.status, metrics)
