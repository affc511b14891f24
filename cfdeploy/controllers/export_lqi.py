"""The LQI baseline as a shipped ONNX controller: a linear graph (MatMul + Clip) with its model card.

Beside ``lqi.py`` rather than in it: the design needs python-control and
numpy only (``cfdeploy.controllers.lqi`` imports no onnx), the export is an
ONNX concern (``onnx_io``'s graph builder, onnxruntime for the parity check).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from cfdeploy.controllers.lqi import design_lqi
from cfdeploy.controllers.onnx_io import linear_policy_graph
from sim.plants import PLANTS, make_plant
from sim.plants.crazyflie import FLIGHT_Q, FLIGHT_R

# The LQIs a plant ships, file name -> the weights it is designed on: every plant's lqi.onnx on its own (the study's)
# weights, except the Crazyflie's, which is its flight LQI (what ``cfdeploy fly --policy lqi`` flies), with the LQI on
# the study's weights beside it (the bench's and the study tables' LQI: unfit to fly, docs/study.md).
SHIPPED_LQIS = {"crazyflie": {"lqi.onnx": "flight", "lqi_study.onnx": "study"}}


def shipped_lqis(plant: str) -> dict[str, str]:
    """The LQI files ``plant`` ships (in trained_models/<plant>/) and the weights of each: "study" or "flight"."""
    return SHIPPED_LQIS.get(plant, {"lqi.onnx": "study"})


def export_lqi(plant: str, path: Path, samples: int = 10_000, weights: str | None = None) -> float:
    """The plant's LQI as a linear ONNX graph with its card; returns the parity error against the Python LQI.

    ``weights``: "study" (the plant's spec: the study's), or "flight" (the Crazyflie's flight weights,
    ``sim.plants.crazyflie.FLIGHT_Q``, ``FLIGHT_R``); None: what the plant's lqi.onnx is designed on (``shipped_lqis``:
    the Crazyflie's flight weights, every other plant's study weights).
    """
    import onnx
    import onnxruntime as ort

    weights = weights or shipped_lqis(plant)["lqi.onnx"]
    if weights == "flight":
        if plant != "crazyflie":
            raise ValueError(f"the flight weights are the Crazyflie's, not the {plant} plant's")
        controller = design_lqi(make_plant(plant), list(FLIGHT_Q), FLIGHT_R, weights="flight")
    elif weights == "study":
        controller = design_lqi(make_plant(plant))
    else:
        raise ValueError(f"weights must be 'study' or 'flight', not {weights!r}")
    card = controller.card
    graph = linear_policy_graph(controller.linear_gain(), card.action.low, card.action.high, card)
    rng = np.random.default_rng(0)
    spec = PLANTS[plant].spec
    scale = np.array([abs(spec.step_reference)] * len(card.observations))
    obs = (rng.uniform(-2.0, 2.0, size=(samples, len(card.observations))) * scale).astype(np.float32)
    session = ort.InferenceSession(graph.SerializeToString(), providers=["CPUExecutionProvider"])
    got = np.array([session.run(None, {"obs": o[None, :]})[0][0, 0] for o in obs])
    want = np.array([controller.act(o.astype(np.float64).tolist()) for o in obs])
    error = float(np.max(np.abs(got - want)))
    export = {"exporter": "onnx.helper (MatMul + Clip)", "parity_samples": samples, "parity_max_abs_error": error,
              "parity_reference": "the Python LQI (float64)"}
    card = replace(card, export=export)
    graph = linear_policy_graph(controller.linear_gain(), card.action.low, card.action.high, card)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(graph, str(path))
    return error
