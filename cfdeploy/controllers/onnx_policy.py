"""Any controller exported to ONNX with a model card, run by onnxruntime and set for latency.

One thread, no spinning (the default spins and burns the second core), a
preallocated contiguous float32 input. The card is checked against the plant
before the first tick: a missing or malformed card, another plant, a wrong
observation or action size, a non-finite weight each end in one line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
import onnxruntime as ort

from cfdeploy.card import ModelCard, check_card
from cfdeploy.errors import BadInput
from cfdeploy.onnx_io import card_of, load_model, non_finite_weights
from sim.plants.base import PlantSpec


def latency_session_options() -> ort.SessionOptions:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return options


def latency_session(model, name: str) -> ort.InferenceSession:
    """A session set for latency on a checked graph: non-finite weights and graphs onnxruntime refuses are one line."""
    bad = non_finite_weights(model)
    if bad:
        raise BadInput(f"{name}: weight {bad[0]!r} holds NaN or infinity")
    try:
        return ort.InferenceSession(model.SerializeToString(), latency_session_options(), providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime's errors for an invalid graph
        raise BadInput(f"{name}: onnxruntime cannot load the graph ({str(exc).splitlines()[0][:200]})") from None


def direct_run(session: ort.InferenceSession):
    """``run(outputs, feed)`` without the public wrapper's per-call validation (about 4 us).

    For callers whose inputs are fixed and checked once, before the first call.
    """
    inner = getattr(session, "_sess", None)
    if inner is not None and hasattr(inner, "run"):
        run_options = ort.RunOptions()
        return lambda outputs, feed: inner.run(outputs, feed, run_options)
    return session.run


def read_card(path: Path) -> ModelCard:
    """The card of an ONNX file, structurally checked (not yet against a plant)."""
    return card_of(load_model(path), Path(path).name)


class OnnxController:
    def __init__(self, path: Path, spec: PlantSpec):
        path = Path(path)
        model = load_model(path)
        card = check_card(card_of(model, path.name), spec)
        session = latency_session(model, path.name)
        inputs, outputs = session.get_inputs(), session.get_outputs()
        n_obs = len(card.observations)
        if len(inputs) != 1 or list(inputs[0].shape) != [1, n_obs]:
            shapes = ", ".join(f"{i.name}{list(i.shape)}" for i in inputs)
            raise BadInput(f"{path.name}: the graph takes {shapes}, but its card lists {n_obs} observations (expected input [1, {n_obs}])")
        if len(outputs) != 1 or list(outputs[0].shape) != [1, 1]:
            shapes = ", ".join(f"{o.name}{list(o.shape)}" for o in outputs)
            raise BadInput(f"{path.name}: the graph returns {shapes}, but a controller returns one action (expected [1, 1])")
        if inputs[0].type != "tensor(float)":
            raise BadInput(f"{path.name}: the graph's input is {inputs[0].type}, expected tensor(float)")
        self.path = path
        self.card = card
        self.session = session
        self.runs: str | None = None  # for the manifest, where what runs is a choice (a TD-MPC2 prior without its planner)
        self._input = np.zeros((1, n_obs), dtype=np.float32)
        self._feed = {inputs[0].name: self._input}
        self._outputs = [outputs[0].name]
        self._row = self._input[0]
        self._run = direct_run(session)

    def reset(self) -> None:
        pass

    def act(self, obs: Sequence[float]) -> float:
        self._row[:] = obs
        return float(self._run(self._outputs, self._feed)[0][0, 0])

    def linear_gain(self) -> np.ndarray | None:
        """The gain of an exported LQI, from its card, once the graph is checked to compute it."""
        if self.card.algorithm != "lqi" or "K" not in self.card.training:
            return None
        gain = -np.asarray(self.card.training["K"], dtype=float)
        if gain.shape != (len(self.card.observations),):
            return None
        # Probe the graph inside its bounds: u(h e_i) = h g_i for each observation.
        span = min(abs(self.card.action.low), abs(self.card.action.high))
        for i, g in enumerate(gain):
            h = 0.1 * span / max(abs(g), 1e-12)
            obs = np.zeros(len(gain))
            obs[i] = h
            if abs(self.act(obs) - g * h) > 1e-4 * span:
                return None
        return gain

    def describe(self) -> dict[str, Any]:
        described = {"algorithm": self.card.algorithm, "model": self.path.name, "card_sha256": self.card.sha256(),
                     "runtime": f"onnxruntime {ort.__version__}"}
        if self.runs is not None:
            described["runs"] = self.runs
        return described
