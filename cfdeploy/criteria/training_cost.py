"""J, the cost a learned controller was trained to minimise, measured on a run: what tells a training that is
behind from a target that the cost does not reward.

The environments' reward (``cfdeploy.training.envs``) is the plant's quadratic cost taken in deviations
from the equilibrium of the reference, the integral of the error as it is:

    J = sum over ticks of (x~' Q_p x~ + Q_i (integral of e)^2 + R u~^2) dt,   x~ = x_p - x_ss(r), u~ = u - u_ss(r)

Because the integral of the error is weighted as it is, the cost grows without bound unless that integral
returns to zero, and after a step it returns to zero only if the output crosses the reference by as much
area as it lagged it: under this cost an overshoot is part of the optimum, and a response that never
overshoots pays its lag's area squared for every second that remains (``integral_e_end``).
The LQI is designed on the same (Q, R) but for the deviation of the integral from its own equilibrium
(the one its gain sets), so it does not return the integral to zero and its J here is large by design.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cfdeploy.runtime.loop import LoopResult
from sim.plants import PLANTS
from sim.plants.equilibrium import equilibrium


@dataclass(frozen=True)
class TrainingCost:
    J: float  # the training cost over the run (the environments' reward summed, unnormalised, sign turned)
    integral_e_end: float  # the integral of the error at the run's end (output unit x s)


def training_cost(plant: str, result: LoopResult) -> TrainingCost | None:
    """J of a simulated run of ``plant`` (its log's r, y, u and states); None where the log lacks a state."""
    spec = PLANTS[plant].spec
    if not all(f"obs.{name}" in result.columns for name in spec.states) or not result.rows:
        return None
    Q, R = np.asarray(spec.Q, dtype=float), float(spec.R)
    r, y, u = result.array("r"), result.array("y"), result.array("u")
    dt = spec.period_s
    integral = np.cumsum(r - y) * dt
    x_ss, u_ss = equilibrium(plant, 1.0)  # linear in the reference
    cost = Q[-1] * integral**2 + R * (u - u_ss * r) ** 2
    for i, name in enumerate(spec.states):
        cost += Q[i] * (result.array(f"obs.{name}") - x_ss[i] * r) ** 2
    return TrainingCost(float(np.sum(cost) * dt), float(integral[-1]))
