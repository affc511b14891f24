"""What the learned controllers see and how they are trained, per plant: the one source for env and card.

The observation of every learned controller is [e, states..., integral of e
(clipped)], in the plant's interface units; ``obs_scale`` divides each entry
inside the exported graph (and in the environment), so the networks see
numbers of order one while the loop hands over physical values.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from cfdeploy.runtime.card import ObservationSpec
from sim.plants import PLANTS
from sim.plants.base import PlantSpec


@dataclass(frozen=True)
class PlantTraining:
    """Training facts of one plant."""

    integral_clip: float  # |integral of e| <= clip, output unit x s
    state_scale: tuple[float, ...]  # typical size of each state, interface units
    reference_range: tuple[float, float]  # references drawn in training
    episode_s: float
    param_spread: dict[str, float] = field(default_factory=dict)  # parameter -> max relative change
    noise_sigma: float = 0.0  # output units
    max_delay_s: float = 0.0


TRAINING: dict[str, PlantTraining] = {
    # Trained for flight: mass +-20 %, up to 20 ms of delay, estimator noise.
    "crazyflie": PlantTraining(2.0, (1.0, 1.0), (0.2, 1.5), 20.0, {"m": 0.2}, noise_sigma=0.005, max_delay_s=0.02),
    "nmp": PlantTraining(5.0, (0.3, 0.3), (-1.5, 1.5), 25.0),
    "tms": PlantTraining(5.0, (1.0, 1.0, 1.0, 1.0), (-1.5, 1.5), 25.0),
    "auv": PlantTraining(50.0, (0.05, 10.0, 10.0), (-20.0, 20.0), 25.0),
}


def observation_spec(spec: PlantSpec) -> tuple[ObservationSpec, ...]:
    training = TRAINING[spec.name]
    unit = spec.output_unit
    return (
        ObservationSpec(name="e", kind="error", unit=unit),
        *(ObservationSpec(name=s, kind="signal", unit=spec.units[s], signal=s) for s in spec.states),
        ObservationSpec(name="integral_e", kind="integral_error", unit=f"{unit} s", clip=training.integral_clip),
    )


def observation_scale(spec: PlantSpec) -> tuple[float, ...]:
    training = TRAINING[spec.name]
    return (abs(spec.step_reference), *training.state_scale, training.integral_clip)


def plant_training(name: str) -> tuple[PlantSpec, PlantTraining]:
    return PLANTS[name].spec, TRAINING[name]
