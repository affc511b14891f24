"""The margin tests of a closed loop handed over as one function: ``loop_with(gain, delay_s) -> LoopResult``.

The run driver (``cfdeploy.session.closed_loop.margin_tests``) builds the
loops (the plant with a gain and an added input delay at its input, the
run's controller, the test's step); this module decides what they say:

- ``search_margins``: the empirical margins of ``loop_with``, its nominal
  loop first. A loop holds where it ran to the end, neither its error nor its
  command keeps swinging, and it came back to its reference (``holds``); a
  nominal loop that already holds a small limit cycle of its own raises the
  floors past that cycle (``floors_of``), and the margins are where it grows
  past ``LIMIT_CYCLE_GROWTH`` times, or the loop diverges.
- ``margin_tests``: both kinds of margin for a run's loop, linear where the
  controller is linear (or its Jacobian at the operating point), empirical
  always; a sampling planner's are not defined (``PLANNER_NOT_DEFINED``), its
  policy prior's are given beside.
- ``realistic_margins``: the empirical margins on the realistic Crazyflie,
  whose downward gain margin is not searched.

The bisection itself is ``cfdeploy.analysis.margins.empirical_margins``
(docs/metrics.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from cfdeploy.analysis.margins import empirical_margins, linear_margins, observation_steps, policy_jacobian
from cfdeploy.analysis.metrics import SETTLING_BAND, oscillation_growing
from cfdeploy.runtime.controller import Controller
from cfdeploy.runtime.loop import LoopResult
from sim.plants.base import LinearModel, PlantSpec

LoopWith = Callable[[float, float], LoopResult]  # the closed loop with a gain and an added input delay (s) at the plant input

LIMIT_CYCLE_GROWTH = 2.0  # a loop that already oscillates loses stability where its swing passes twice its own

PLANNER_NOT_DEFINED = ("not defined: a sampling planner draws its command anew at every tick, so its loop never comes to "
                       "rest and a gain or delay at which it stops doing so does not exist")


@dataclass(frozen=True)
class Floors:
    """The swings of the error and of the command below which the margin test ignores an oscillation."""

    e: float
    u: float
    e_max: float  # the largest error the last quarter may hold: the step's size (the loop came back to its reference)
    limit_cycle: dict[str, float] | None = None  # the nominal loop's own sustained swings, where it has one


def default_floors(spec: PlantSpec, size: float) -> Floors:
    return Floors(SETTLING_BAND * size * 0.1, 0.001 * (spec.u_bounds[1] - spec.u_bounds[0]), size)


def _swings(result: LoopResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return result.array("t"), result.array("r") - result.array("y"), result.array("u")


def holds(result: LoopResult, floors: Floors) -> bool:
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


def floors_of(nominal: LoopResult, spec: PlantSpec, size: float) -> Floors:
    """The margin test's floors for this loop: raised past a limit cycle the nominal loop already holds.

    A policy that is not smooth at its operating point (a kink, a dead zone)
    can hold a small sustained oscillation at the nominal gain, which no gain
    or delay need have caused: then the loop loses stability where that
    swing grows past ``LIMIT_CYCLE_GROWTH`` times its own, or it diverges.
    """
    floors = default_floors(spec, size)
    if nominal.status != "complete" or holds(nominal, floors):
        return floors
    t, e, u = _swings(nominal)
    q = len(t) // 4
    if float(np.max(np.abs(e[-q:]))) > floors.e_max:
        return floors  # not a small cycle about the reference: the loop is lost at the nominal gain already
    e_swing, u_swing = float(np.ptp(e[-q:])), float(np.ptp(u[-q:]))
    return Floors(max(floors.e, LIMIT_CYCLE_GROWTH * e_swing), max(floors.u, LIMIT_CYCLE_GROWTH * u_swing), floors.e_max,
                  {"e_swing": e_swing, "u_swing": u_swing})


def search_margins(loop_with: LoopWith, spec: PlantSpec, size: float, period_s: float,
                   allow: Callable[[float, float], bool] | None = None) -> dict[str, Any]:
    """The empirical margins of the loop ``loop_with(gain, delay_s)`` runs, on a step of ``size``; its nominal loop
    is run first. ``allow(gain, delay_s)`` True: count that loop stable without running it."""
    nominal = loop_with(1.0, 0.0)
    floors = floors_of(nominal, spec, size)

    def stable_with(gain: float, delay_s: float) -> bool:
        if allow is not None and allow(gain, delay_s):
            return True
        return holds(nominal if (gain, delay_s) == (1.0, 0.0) else loop_with(gain, delay_s), floors)

    margins = empirical_margins(stable_with, period_s=period_s)
    if floors.limit_cycle is not None:
        unit, input_unit = spec.output_unit, spec.input_unit
        margins["limit_cycle"] = floors.limit_cycle
        margins["note"] = (f"the nominal loop already holds a limit cycle of its own (error swing {floors.limit_cycle['e_swing']:.3g} "
                           f"{unit}, command swing {floors.limit_cycle['u_swing']:.3g} {input_unit}, peak to peak): the margins "
                           f"are where that swing grows past {LIMIT_CYCLE_GROWTH:g} times, or the loop diverges")
    return margins


def realistic_margins(loop_with: LoopWith, spec: PlantSpec, size: float, period_s: float) -> dict[str, Any]:
    """The empirical margins of a Crazyflie controller on the noise-free realistic vehicle (``loop_with``: on the step
    from the floor, without the take-off).

    Below hover thrust the vehicle rests on the floor, which this test cannot
    tell from a stable loop: the downward gain margin is not searched (every
    gain under 1 counts as stable, so it ends at its limit).
    """
    margins = search_margins(loop_with, spec, size, period_s, allow=lambda gain, delay_s: gain < 1.0)
    margins["GM_low_dB"] = None
    return {"empirical": margins, "GM_dB": margins["GM_dB"], "DM_s": margins["DM_s"], "headline": "empirical",
            "plant": "crazyflie_realistic (noise-free estimate; downward gain margin not searched)"}


def margin_tests(loop_with: LoopWith, controller: Controller, spec: PlantSpec, size: float, period_s: float, *,
                 settle: Callable[[], LoopResult], linear_model: Callable[[], LinearModel],
                 prior_loop_with: LoopWith | None = None) -> dict[str, Any]:
    """Both kinds of margin for ``controller``'s loop: linear where it is linear, empirical always.

    ``loop_with``: the loop under test with a gain and an added input delay;
    ``settle()``: the nominal step's loop on the plant the linear model is
    of, whose end is the operating point a nonlinear controller's Jacobian is
    taken at; ``linear_model()``: that plant's linear model. A sampling
    planner's (a controller with a ``smooth_policy``) are not defined; its
    policy prior's, run by ``prior_loop_with``, are given beside.
    """
    if getattr(controller, "smooth_policy", None) is not None:
        # Not defined for the planner; the prior's (a smooth policy, the planner's starting point) are given beside.
        empirical = {"method": "empirical", "stable": None, "GM_dB": None, "DM_s": None, "GM_low_dB": None,
                     "not_defined": PLANNER_NOT_DEFINED,
                     "prior": search_margins(prior_loop_with, spec, size, period_s)}
    else:
        empirical = search_margins(loop_with, spec, size, period_s)
    margins: dict[str, Any] = {"empirical": empirical, "linear": None}
    gain = controller.linear_gain()
    note = "of the linear model; input delay, actuator limits and dynamics are not in it"
    if gain is None:
        # Any other controller: its Jacobian at the operating point the nominal step settles at.
        nominal = settle()
        if nominal.status == "complete":
            names = [f"obs.{o.name}" for o in controller.card.observations]
            point = np.array([nominal.array(name)[-1] for name in names])
            smooth = getattr(controller, "smooth_policy", controller)  # a sampling planner: its policy prior
            gain = policy_jacobian(smooth.act, point, observation_steps(controller.card.observations, size))
            what = "the policy" if smooth is controller else "the policy prior (the planner samples; its Jacobian is not defined)"
            note = (f"Jacobian of {what} at the operating point where the nominal step settles (obs = "
                    f"{np.round(point, 6).tolist()}); " + note)
    if gain is not None:
        margins["linear"] = linear_margins(linear_model(), controller.card.observations, gain, period_s)
        margins["linear"]["note"] = note
    margins["GM_dB"] = margins["empirical"]["GM_dB"]
    margins["DM_s"] = margins["empirical"]["DM_s"]
    margins["headline"] = "empirical"
    if "not_defined" in empirical:
        margins["not_defined"] = empirical["not_defined"]
    return margins
