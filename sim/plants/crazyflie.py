"""The Crazyflie 2.1+ altitude model of the study: m z'' = T - m g.

Gravity is cancelled by a feed-forward hover thrust, so the input is the
thrust deviation from hover, in newtons. This reduced linear model is the
training and simulation default on purpose; the realistic model (thrust lag,
drag, ground effect, floor) is a separate plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.plants.base import LinearModel, LinearPlant, PlantSpec, signal_rows

# The flight weights: what the flight LQI (trained_models/crazyflie/lqi.onnx, the realistic vehicle's LQI and its dry
# run) is designed on. The study's weights (SPEC.Q, SPEC.R) make an LQI that saturates its thrust on every step and is
# unfit to fly: on the realistic vehicle it overshoots by 100 to 360 % and never settles (docs/study.md).
FLIGHT_Q = (5.0, 0.5, 10.0)
FLIGHT_R = 20.0

SPEC = PlantSpec(
    name="crazyflie",
    title="Crazyflie 2.1+ altitude (reduced linear model, m z'' = dT)",
    states=("z", "vz"),
    output="z",
    input_name="thrust",
    input_unit="N",
    units={"z": "m", "vz": "m/s", "y": "m", "thrust": "N"},
    u_bounds=(-0.2, 0.2),
    period_s=0.01,
    episode_s=15.0,
    step_reference=1.0,
    reference_range=(0.0, 2.5),
    # The study's weights, identified from its LQI row (python -m cfdeploy.study.study_weights --plant crazyflie).
    Q=(13.85, 0.0001142, 909.9),
    R=1.0,
    divergence_bound=10.0,
    multistep_levels=(0.5, 1.0, 0.5),
    multistep_hold_s=10.0,
)


@dataclass(frozen=True)
class CrazyflieParams:
    m: float = 0.027  # kg, the study's value
    gain: float = 1.0  # thrust effectiveness (1 = the commanded deviation is what the rotors make)


class Crazyflie(LinearPlant):
    spec = SPEC

    def __init__(self, params: CrazyflieParams | None = None, step_s: float = 0.005):
        super().__init__(params or CrazyflieParams(), step_s)

    def linearize(self) -> LinearModel:
        p = self.params
        A = np.array([[0.0, 1.0], [0.0, 0.0]])
        E = np.array([0.0, 1.0 / p.m])  # an external force in newtons
        return LinearModel(A=A, B=E * p.gain, E=E, signals=signal_rows(SPEC.states, output="z"))
