"""Closed loops of a prepared simulation: one pass of the loop, and the margin tests that run it again and again.

``closed_loop`` runs a ``SimRun``'s controller on a given plant and profile
(the run itself, an acceptance test, a margin probe). ``margin_tests`` gives
both kinds of margin for the run's loop: linear where the controller is
linear (or its Jacobian at the operating point), empirical always, by
bisection on loops with a gain or an input delay put in (docs/metrics.md).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from cfdeploy.analysis.margins import empirical_margins, linear_margins, observation_steps, policy_jacobian
from cfdeploy.analysis.metrics import SETTLING_BAND, oscillation_growing
from cfdeploy.runtime.clock import RealTimeClock, SimulatedClock, realtime_thread
from cfdeploy.runtime.loop import LEAD_IN_COLUMNS, DivergenceMonitor, LeadIn, LoopResult, loop_columns, run_loop
from cfdeploy.runtime.observation import ObservationBuilder
from cfdeploy.runtime.profiles import Profile, builtin_profile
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
                takeoff: bool = True, lead_in: LeadIn | None = None) -> LoopResult:
    """One pass of the loop: the plant backend, the run's controller, the given profile.

    On the realistic vehicle the flight's take-off comes first (``takeoff_lead_in``: the flight's safety machine
    flies it; its rows have a ``phase`` column, as a flight's log); ``takeoff`` False leaves it out (the margin
    tests' step from the floor). ``lead_in``: that take-off, made beforehand (to read what it found afterwards).
    """
    controller = run.controller
    builder = ObservationBuilder(controller.card.observations, "y", 1.0 / run.rate_hz)
    clock = RealTimeClock.for_rate(run.rate_hz) if realtime else SimulatedClock()
    if lead_in is None and takeoff:
        lead_in = takeoff_lead_in(run, profile)
    with PlantBackend(plant) as backend, (realtime_thread() if realtime else contextlib.nullcontext()):
        return run_loop(
            backend, controller, builder, profile, clock, run.rate_hz, "y",
            monitor=DivergenceMonitor(run.spec.divergence_bound), sink=sink, progress=progress, lead_in=lead_in,
        )


def takeoff_lead_in(run: SimRun, profile: Profile | None = None) -> MachineTakeoff | None:
    """The flight's take-off before ``profile`` (default: the run's), flown by the flight's safety machine, or None
    where the run flies none (``SimRun.takeoff``: the realistic vehicle, a first level above the floor)."""
    takeoff = run.takeoff(profile)
    if takeoff is None:
        return None
    return MachineTakeoff(run.vehicle_calibration, takeoff.level_m, run.rate_hz, takeoff.limits)


def loop_columns_of(run: SimRun, profile: Profile | None = None) -> list[str]:
    """The columns of ``closed_loop``'s rows for ``profile`` (default: the run's): the loop's, and after a take-off
    "phase" and "u_applied" (what the plant got: the take-off's command, or the policy's)."""
    columns = loop_columns([o.name for o in run.controller.card.observations])
    return columns + list(LEAD_IN_COLUMNS) if run.takeoff(profile) is not None else columns


LIMIT_CYCLE_GROWTH = 2.0  # a loop that already oscillates loses stability where its swing passes twice its own


@dataclass(frozen=True)
class Floors:
    """The swings of the error and of the command below which the margin test ignores an oscillation."""

    e: float
    u: float
    e_max: float  # the largest error the last quarter may hold: the step's size (the loop came back to its reference)
    limit_cycle: dict[str, float] | None = None  # the nominal loop's own sustained swings, where it has one


def _default_floors(spec: PlantSpec, size: float) -> Floors:
    return Floors(SETTLING_BAND * size * 0.1, 0.001 * (spec.u_bounds[1] - spec.u_bounds[0]), size)


def _swings(result: LoopResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return result.array("t"), result.array("r") - result.array("y"), result.array("u")


def _holds(result: LoopResult, floors: Floors) -> bool:
    """The empirical margin tests' verdict on one loop: it ran to the end, neither e nor u keeps swinging, and it came back.

    An oscillation the plant filters out of y (a command chattering at the
    Nyquist rate) is still a loss of stability: u is looked at too. A loop
    whose saturated command has lost the reference, wandering with a swing
    that neither grows nor shrinks, is caught by its error: over the last
    quarter it must stay within the step's size.
    """
    if result.status != "complete":
        return False
    t, e, u = _swings(result)
    if float(np.max(np.abs(e[-(len(e) // 4 or 1):]))) > floors.e_max:
        return False
    return not (oscillation_growing(t, e, floors.e) or oscillation_growing(t, u, floors.u))


def _floors_of(nominal: LoopResult, spec: PlantSpec, size: float) -> Floors:
    """The margin test's floors for this loop: raised past a limit cycle the nominal loop already holds.

    A policy that is not smooth at its operating point (a kink, a dead zone)
    can hold a small sustained oscillation at the nominal gain, which no gain
    or delay need have caused: then the loop loses stability where that
    swing grows past ``LIMIT_CYCLE_GROWTH`` times its own, or it diverges.
    """
    floors = _default_floors(spec, size)
    if nominal.status != "complete" or _holds(nominal, floors):
        return floors
    t, e, u = _swings(nominal)
    q = len(t) // 4
    if float(np.max(np.abs(e[-q:]))) > floors.e_max:
        return floors  # not a small cycle about the reference: the loop is lost at the nominal gain already
    e_swing, u_swing = float(np.ptp(e[-q:])), float(np.ptp(u[-q:]))
    return Floors(max(floors.e, LIMIT_CYCLE_GROWTH * e_swing), max(floors.u, LIMIT_CYCLE_GROWTH * u_swing), floors.e_max,
                  {"e_swing": e_swing, "u_swing": u_swing})


def _search(run: SimRun, loop_with: Callable[[float, float], LoopResult], spec: PlantSpec, size: float,
            allow: Callable[[float, float], bool] | None = None) -> dict[str, Any]:
    """The empirical margins of the loop ``loop_with(gain, delay_s)`` runs; its nominal loop is run first."""
    nominal = loop_with(1.0, 0.0)
    floors = _floors_of(nominal, spec, size)

    def stable_with(gain: float, delay_s: float) -> bool:
        if allow is not None and allow(gain, delay_s):
            return True
        return _holds(nominal if (gain, delay_s) == (1.0, 0.0) else loop_with(gain, delay_s), floors)

    margins = empirical_margins(stable_with, period_s=1.0 / run.rate_hz)
    if floors.limit_cycle is not None:
        unit, input_unit = spec.output_unit, spec.input_unit
        margins["limit_cycle"] = floors.limit_cycle
        margins["note"] = (f"the nominal loop already holds a limit cycle of its own (error swing {floors.limit_cycle['e_swing']:.3g} "
                           f"{unit}, command swing {floors.limit_cycle['u_swing']:.3g} {input_unit}, peak to peak): the margins "
                           f"are where that swing grows past {LIMIT_CYCLE_GROWTH:g} times, or the loop diverges")
    return margins


PLANNER_NOT_DEFINED = ("not defined: a sampling planner draws its command anew at every tick, so its loop never comes to "
                       "rest and a gain or delay at which it stops doing so does not exist")


def realistic_margins(run: SimRun) -> dict[str, Any]:
    """The empirical margins of a Crazyflie controller on the noise-free realistic vehicle.

    The same test as ``margin_tests``: a gain, then an input
    delay, bisected at the plant input on the 1 m step from the floor, twice
    its usual length (a step: not the take-off ramp a dry run flies first);
    stable while neither the error's nor the command's swing stops shrinking.
    """
    spec = run.spec
    step = builtin_profile("step", spec)
    test = Profile("margin-test", step.times_s, step.references, 2.0 * step.duration_s)
    size = abs(test.references[0]) or 1.0
    calibration = noise_free(run.vehicle_calibration or default_calibration())

    def loop_with(gain: float, delay_s: float) -> LoopResult:
        extra: list[Any] = [(InputGain, {"gain": gain})]
        if delay_s > 0:
            extra.append((InputDelay, {"delay_s": delay_s}))
        return closed_loop(run, compose(RealisticVehicle(calibration), extra), test, takeoff=False)

    # Below hover thrust the vehicle rests on the floor, which this test cannot tell from a stable loop:
    # the downward gain margin is not searched (every gain under 1 counts as stable, so it ends at its limit).
    margins = _search(run, loop_with, spec, size, allow=lambda gain, delay_s: gain < 1.0)
    margins["GM_low_dB"] = None
    return {"empirical": margins, "GM_dB": margins["GM_dB"], "DM_s": margins["DM_s"], "headline": "empirical",
            "plant": "crazyflie_realistic (noise-free estimate; downward gain margin not searched)"}


def margin_tests(run: SimRun) -> dict[str, Any]:
    """Both kinds of margin for the run's loop: linear where the controller is linear, empirical always.

    On the realistic vehicle: its empirical margins (``realistic_margins``).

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
    step = builtin_profile("step", spec, run.scenario.step_reference)
    test = Profile("margin-test", step.times_s, step.references, 2.0 * step.duration_s)
    size = abs(test.references[0]) or 1.0

    plant_with = _plant_with(run, spec, structural, base_delay)
    prior_policy = getattr(run.controller, "smooth_policy", None)  # a sampling planner: its policy prior
    if prior_policy is not None:
        # Not defined for the planner; the prior's (a smooth policy, the planner's starting point) are given beside.
        prior = replace(run, controller=prior_policy)
        empirical = {"method": "empirical", "stable": None, "GM_dB": None, "DM_s": None, "GM_low_dB": None,
                     "not_defined": PLANNER_NOT_DEFINED,
                     "prior": _search(prior, lambda gain, delay_s: closed_loop(prior, plant_with(gain, delay_s), test), spec, size)}
    else:
        empirical = _search(run, lambda gain, delay_s: closed_loop(run, plant_with(gain, delay_s), test), spec, size)
    margins: dict[str, Any] = {"empirical": empirical, "linear": None}
    gain = run.controller.linear_gain()
    note = "of the linear model; input delay, actuator limits and dynamics are not in it"
    if gain is None:
        # Any other controller: its Jacobian at the operating point the nominal step settles at.
        nominal = closed_loop(run, compose(make_plant(spec.name, scale=run.config.perturb.scale), structural), test)
        if nominal.status == "complete":
            names = [f"obs.{o.name}" for o in run.controller.card.observations]
            point = np.array([nominal.array(name)[-1] for name in names])
            smooth = getattr(run.controller, "smooth_policy", run.controller)  # a sampling planner: its policy prior
            gain = policy_jacobian(smooth.act, point, observation_steps(run.controller.card.observations, size))
            what = "the policy" if smooth is run.controller else "the policy prior (the planner samples; its Jacobian is not defined)"
            note = (f"Jacobian of {what} at the operating point where the nominal step settles (obs = "
                    f"{np.round(point, 6).tolist()}); " + note)
    if gain is not None:
        model = make_plant(spec.name, scale=run.config.perturb.scale).linearize()
        margins["linear"] = linear_margins(model, run.controller.card.observations, gain, 1.0 / run.rate_hz)
        margins["linear"]["note"] = note
    margins["GM_dB"] = margins["empirical"]["GM_dB"]
    margins["DM_s"] = margins["empirical"]["DM_s"]
    margins["headline"] = "empirical"
    if "not_defined" in empirical:
        margins["not_defined"] = empirical["not_defined"]
    return margins


def _plant_with(run: SimRun, spec: PlantSpec, structural: list[Perturbation], base_delay: float) -> Callable[[float, float], Plant]:
    """The margin test's plant with a gain and an added input delay at its input."""
    def plant_with(gain: float, delay_s: float) -> Plant:
        extra: list[Perturbation] = [(InputGain, {"gain": gain})]
        if base_delay + delay_s > 0:
            extra.append((InputDelay, {"delay_s": base_delay + delay_s}))
        return compose(make_plant(spec.name, scale=run.config.perturb.scale), structural + extra)
    return plant_with
