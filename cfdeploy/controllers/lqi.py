"""The LQI baseline: state feedback plus integral action, designed with python-control.

The design model is the plant's linearisation (for the AUV: about
straight-line motion) augmented with the integral of the error,

    d/dt [x; xi] = [[A, 0], [-C, 0]] [x; xi] + [B; 0] u,   xi = integral of (r - y),

and ``control.lqr`` gives u = -K [x; xi] for the plant's cost weights (Q, R).
The command is clipped to the plant's actuator bounds and nothing more: no
anti-windup, as in the study.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cfdeploy.runtime.card import ActionSpec, ModelCard, ObservationSpec
from cfdeploy.runtime.errors import BadInput
from sim.plants.base import Plant


class LqiController:
    def __init__(self, K: np.ndarray, card: ModelCard):
        self.K = np.asarray(K, dtype=float).ravel()
        self.card = card
        self._neg_K = -self.K
        self._gains = self._neg_K.tolist()
        self._low = card.action.low
        self._high = card.action.high

    def reset(self) -> None:
        pass

    def act(self, obs) -> float:
        u = sum([g * o for g, o in zip(self._gains, obs)])
        if u < self._low:
            return self._low
        if u > self._high:
            return self._high
        return u

    def linear_gain(self) -> np.ndarray:
        return self._neg_K.copy()

    def describe(self) -> dict[str, Any]:
        return {"algorithm": "lqi", "K": self.K.tolist(), "card_sha256": self.card.sha256()}


def design_lqi(plant: Plant, Q: list[float] | None = None, R: float | None = None, period_s: float | None = None,
               weights: str | None = None) -> LqiController:
    """Design the LQI for ``plant`` from its cost weights (or the overrides given).

    ``weights`` names the weights in the card's cost: "study" for the plant's own (the study's), "custom" for
    overrides, unless told (the Crazyflie's flight LQI: "flight").
    """
    spec = plant.spec
    if weights is None:
        weights = "study" if Q is None and R is None else "custom"
    Q = list(spec.Q) if Q is None else [float(q) for q in Q]
    R = spec.R if R is None else float(R)
    n = len(spec.states)
    if len(Q) != n + 1:
        raise BadInput(
            f"Q needs {n + 1} weights for the {spec.name} plant ({', '.join(spec.states)}, integral of e), got {len(Q)}"
        )
    if any(q < 0 for q in Q) or not R > 0:
        raise BadInput("LQI weights must have Q >= 0 and R > 0")
    model = plant.unwrapped.linearize()
    A, B, C = model.A, model.B.reshape(-1, 1), model.C
    Aa = np.block([[A, np.zeros((n, 1))], [-C, np.zeros((1, 1))]])
    Ba = np.vstack([B, [[0.0]]])
    import control  # a second of import (scipy.signal, pyplot): paid by the runs that design an LQI, no others

    try:
        K, _, poles = control.lqr(Aa, Ba, np.diag(Q), np.array([[R]]))
    except Exception as exc:  # python-control raises several types for a bad design
        raise BadInput(f"LQI design failed for Q = {Q}, R = {R}: {exc}") from None
    observations = tuple(ObservationSpec(name=s, kind="signal", unit=spec.units[s], signal=s) for s in spec.states) + (
        ObservationSpec(name="integral_e", kind="integral_error", unit=f"{spec.output_unit} s"),
    )
    card = ModelCard(
        plant=spec.name,
        algorithm="lqi",
        period_s=period_s or spec.period_s,
        observations=observations,
        action=ActionSpec(spec.input_name, spec.input_unit, spec.u_bounds[0], spec.u_bounds[1]),
        cost={"Q": Q, "R": R, "weights": weights},
        training={
            "method": "control.lqr on the integrator-augmented linear model",
            "K": np.asarray(K).ravel().tolist(),
            "closed_loop_poles": [[float(p.real), float(p.imag)] for p in np.atleast_1d(poles)],
            "control_version": control.__version__,
        },
    )
    return LqiController(np.asarray(K).ravel(), card)
