"""The named test scenarios of the benchmark, per plant.

A scenario is a list of perturbations (wrapper class and its arguments) and,
where the test needs one, a reference. Values come from the study (docs/study.md); where it
says "choose", the value chosen here is the one documented in docs/plants/.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from sim.perturbations import ActuatorLimits, InputDelay, InputDynamics, MeasurementNoise, PlantWrapper, StepDisturbance

Perturbation = tuple[type[PlantWrapper], dict[str, Any]]


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    perturbations: tuple[Perturbation, ...] = ()
    step_reference: float | None = None  # overrides the plant's step size for this test
    trained_for: bool = True  # False: controllers are not trained for this test
    extra: dict[str, Any] = field(default_factory=dict)


NOMINAL = Scenario("nominal", "the nominal plant, no perturbation")

SCENARIOS: dict[str, dict[str, Scenario]] = {
    "nmp": {
        "nominal": NOMINAL,
        "perturbed": Scenario(
            "perturbed",
            "input step disturbance 0.20 from t = 15 s; measurement noise sigma 0.20 from t = 20 s (the study's)",
            (
                (StepDisturbance, {"size": 0.20, "t_on_s": 15.0, "entry": "input"}),
                (MeasurementNoise, {"sigma": 0.20, "t_on_s": 20.0}),
            ),
        ),
    },
    "tms": {
        "nominal": NOMINAL,
        "perturbed": Scenario(
            "perturbed",
            "disturbance force 0.20 on body 2 from t = 15 s; measurement noise sigma 0.05 from t = 20 s (chosen)",
            (
                (StepDisturbance, {"size": 0.20, "t_on_s": 15.0, "entry": "plant"}),
                (MeasurementNoise, {"sigma": 0.05, "t_on_s": 20.0}),
            ),
        ),
    },
    "auv": {
        "nominal": NOMINAL,
        "perturbed": Scenario(
            "perturbed",
            "rudder step disturbance 2 deg from t = 15 s; heading noise sigma 0.2 deg from t = 20 s (chosen)",
            (
                (StepDisturbance, {"size": 2.0, "t_on_s": 15.0, "entry": "input"}),
                (MeasurementNoise, {"sigma": 0.2, "t_on_s": 20.0}),
            ),
        ),
        "operational": Scenario(
            "operational",
            "reference 10 deg; |rudder| <= 20 deg, rate <= 30 deg/s; Gu(s) = 225/(s^2+12s+225) in series; "
            "step disturbance 2 deg at t = 15 s; noise sigma 0.05 deg from t = 20 s (the study's)",
            (
                (ActuatorLimits, {"amplitude": 20.0, "rate_per_s": 30.0}),
                (InputDynamics, {}),
                (StepDisturbance, {"size": 2.0, "t_on_s": 15.0, "entry": "input"}),
                (MeasurementNoise, {"sigma": 0.05, "t_on_s": 20.0}),
            ),
            step_reference=10.0,
            trained_for=False,
        ),
    },
    "crazyflie": {
        "nominal": NOMINAL,
        "perturbed": Scenario(
            "perturbed",
            "20 ms input delay; thrust step disturbance -0.02 N (a 2 g payload) from t = 5 s; "
            "altitude noise sigma 0.01 m throughout (chosen: the realities of flight)",
            (
                (InputDelay, {"delay_s": 0.02}),
                (StepDisturbance, {"size": -0.02, "t_on_s": 5.0, "entry": "input"}),
                (MeasurementNoise, {"sigma": 0.01, "t_on_s": 0.0}),
            ),
        ),
    },
}


def scenario(plant: str, name: str) -> Scenario:
    try:
        table = SCENARIOS[plant]
    except KeyError:
        raise KeyError(f"unknown plant {plant!r}; choose one of {', '.join(SCENARIOS)}") from None
    try:
        return table[name]
    except KeyError:
        raise KeyError(f"plant {plant!r} has no scenario {name!r}; it has {', '.join(table)}") from None


__all__ = ["SCENARIOS", "Scenario", "scenario"]
