"""Closed loops of a prepared simulation: one pass of the loop, and the margin tests that run it again and again.

``closed_loop`` runs a ``SimRun``'s controller on a given plant and profile
(the run itself, an acceptance test, a margin probe). ``margin_tests`` makes
the loops the margin tests run (the run's plant with a gain and an input
delay put in, ``loop_with(gain, delay_s)``) and hands them to
``cfdeploy.analysis.margin_search``, which searches them: linear margins where
the controller is linear (or its Jacobian at the operating point), empirical
always, by bisection (docs/metrics.md).
"""

from __future__ import annotations

import contextlib
from dataclasses import replace
from typing import Any, Callable

from cfdeploy.analysis import margin_search
from cfdeploy.assurance.setup import assure
from cfdeploy.assurance.switch import Assurance
from cfdeploy.runtime.clock import RealTimeClock, SimulatedClock, realtime_thread
from cfdeploy.runtime.columns import loop_columns, loop_units
from cfdeploy.runtime.events import in_time_order
from cfdeploy.runtime.loop import DivergenceMonitor, LeadIn, LoopResult, run_loop
from cfdeploy.runtime.observation import ObservationBuilder
from cfdeploy.runtime.profiles import Profile, builtin_profile
from cfdeploy.safety import SafetyLimits, crazyflie_thrust_calibration
from cfdeploy.session.dry_run_takeoff import MachineTakeoff
from cfdeploy.session.sim_run import SimRun
from cfdeploy.vehicles.plant import PlantBackend
from sim.perturbations import ActuatorLimits, InputDelay, InputDynamics, InputGain, compose
from sim.plants import make_plant
from sim.plants.base import Plant, PlantSpec
from sim.plants.crazyflie_calibration import default_calibration
from sim.plants.realistic_vehicle import RealisticVehicle, noise_free
from sim.scenarios import Perturbation

STRUCTURAL = (InputDelay, ActuatorLimits, InputDynamics)  # change the loop; disturbances and noise do not


def closed_loop(run: SimRun, plant: Plant, profile: Profile, sink=None, progress=None, realtime: bool = False,
                takeoff: bool = True, lead_in: LeadIn | None = None, assured: bool = False) -> LoopResult:
    """One pass of the loop: the plant backend, the run's controller, the given profile.

    On the realistic vehicle the flight's take-off comes first (``takeoff_lead_in``: the flight's safety machine
    flies it; its rows have a ``phase`` column, as a flight's log); ``takeoff`` False leaves it out (the margin
    tests' step from the floor). ``lead_in``: that take-off, made beforehand (to read what it found afterwards).
    ``assured``: the run's policy under run-time assurance (``run.recovery``; the margin tests probe the policy alone).
    """
    controller = run.controller
    builder = ObservationBuilder(controller.card.observations, "y", 1.0 / run.rate_hz)
    clock = RealTimeClock.for_rate(run.rate_hz) if realtime else SimulatedClock()
    if lead_in is None and takeoff:
        lead_in = takeoff_lead_in(run, profile)
    assurance = run_assurance(run, builder) if assured and run.recovery is not None else None
    with PlantBackend(plant) as backend, (realtime_thread() if realtime else contextlib.nullcontext()):
        result = run_loop(
            backend, controller, builder, profile, clock, run.rate_hz, "y",
            monitor=DivergenceMonitor(run.spec.divergence_bound), sink=sink, progress=progress, lead_in=lead_in,
            assured=assurance,
        )
    if assurance is not None:
        result.events = in_time_order(result.events, assurance.stats.events)
        result.assurance = assurance.summary()
    return result


def run_assurance(run: SimRun, builder: ObservationBuilder) -> Assurance:
    """The run's policy under run-time assurance, its recovery ready: on the realistic vehicle with its calibration
    and the flight's safety limits (the dry run of a flight under it)."""
    cal = run.vehicle_calibration
    return assure(run.controller, builder, run.recovery, run.spec, 1.0 / run.rate_hz, calibration=cal, limits=SafetyLimits(),
                  latch=run.config.latch, thrust=crazyflie_thrust_calibration(cal) if cal is not None else None,
                  floor_z_m=run.floor_z_m)


def takeoff_lead_in(run: SimRun, profile: Profile | None = None) -> MachineTakeoff | None:
    """The flight's take-off before ``profile`` (default: the run's), flown by the flight's safety machine, or None
    where the run flies none (``SimRun.takeoff``: the realistic vehicle, a first level above the floor)."""
    takeoff = run.takeoff(profile)
    if takeoff is None:
        return None
    return MachineTakeoff(run.vehicle_calibration, takeoff.level_m, run.rate_hz, takeoff.limits)


def loop_columns_of(run: SimRun, lead_in: LeadIn | None) -> tuple[list[str], dict[str, str]]:
    """The columns of ``closed_loop``'s rows with ``lead_in`` (``takeoff_lead_in``'s) and their units, as the loop
    declares them (``cfdeploy.runtime.columns``): after a take-off "phase" and "u_applied" (what the plant got)."""
    observations = run.controller.card.observations
    return (loop_columns([o.name for o in observations], lead_in=lead_in is not None, assured=run.recovery is not None),
            loop_units(run.spec.output_unit, run.spec.input_unit, observations))


def _margin_test_profile(run: SimRun, reference: float | None = None) -> tuple[Profile, float]:
    """The margin tests' step (the plant's, twice its usual length) and its size."""
    step = builtin_profile("step", run.spec, reference)
    test = Profile("margin-test", step.times_s, step.references, 2.0 * step.duration_s)
    return test, abs(test.references[0]) or 1.0


def realistic_margins(run: SimRun) -> dict[str, Any]:
    """The empirical margins of a Crazyflie controller on the noise-free realistic vehicle
    (``cfdeploy.analysis.margin_search.realistic_margins``).

    The same test as ``margin_tests``: a gain, then an input
    delay, bisected at the plant input on the 1 m step from the floor, twice
    its usual length (a step: not the take-off ramp a dry run flies first).
    """
    test, size = _margin_test_profile(run)
    calibration = noise_free(run.vehicle_calibration or default_calibration())

    def loop_with(gain: float, delay_s: float) -> LoopResult:
        extra: list[Any] = [(InputGain, {"gain": gain})]
        if delay_s > 0:
            extra.append((InputDelay, {"delay_s": delay_s}))
        return closed_loop(run, compose(RealisticVehicle(calibration), extra), test, takeoff=False)

    return margin_search.realistic_margins(loop_with, run.spec, size, 1.0 / run.rate_hz)


def margin_tests(run: SimRun) -> dict[str, Any]:
    """Both kinds of margin for the run's loop (``cfdeploy.analysis.margin_search.margin_tests``), on the loops this
    run driver makes for it. On the realistic vehicle: its empirical margins (``realistic_margins``).

    The empirical test runs the plant's step (the scenario's reference) for
    twice its usual length on the plant with the run's structural
    perturbations (delay, actuator limits and dynamics, parameter scaling),
    without its disturbances and noise.
    """
    if run.vehicle_calibration is not None:
        return realistic_margins(run)
    spec = run.spec
    structural = [(cls, kwargs) for cls, kwargs in run.perturbations if cls in STRUCTURAL]
    base_delay = next((kwargs["delay_s"] for cls, kwargs in structural if cls is InputDelay), 0.0)
    structural = [(cls, kwargs) for cls, kwargs in structural if cls is not InputDelay]
    test, size = _margin_test_profile(run, run.scenario.step_reference)
    plant_with = _plant_with(run, spec, structural, base_delay)
    prior_policy = getattr(run.controller, "smooth_policy", None)  # a sampling planner: its policy prior
    prior = replace(run, controller=prior_policy) if prior_policy is not None else None
    return margin_search.margin_tests(
        lambda gain, delay_s: closed_loop(run, plant_with(gain, delay_s), test), run.controller, spec, size, 1.0 / run.rate_hz,
        settle=lambda: closed_loop(run, compose(make_plant(spec.name, scale=run.config.perturb.scale), structural), test),
        linear_model=lambda: make_plant(spec.name, scale=run.config.perturb.scale).linearize(),
        prior_loop_with=None if prior is None else (lambda gain, delay_s: closed_loop(prior, plant_with(gain, delay_s), test)),
    )


def _plant_with(run: SimRun, spec: PlantSpec, structural: list[Perturbation], base_delay: float) -> Callable[[float, float], Plant]:
    """The margin test's plant with a gain and an added input delay at its input."""
    def plant_with(gain: float, delay_s: float) -> Plant:
        extra: list[Perturbation] = [(InputGain, {"gain": gain})]
        if base_delay + delay_s > 0:
            extra.append((InputDelay, {"delay_s": base_delay + delay_s}))
        return compose(make_plant(spec.name, scale=run.config.perturb.scale), structural + extra)
    return plant_with
