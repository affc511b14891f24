"""Any controller exported to ONNX with a model card, run by onnxruntime and set for latency.

One thread, no spinning (the default spins and burns the second core), a
preallocated contiguous float32 input and output bound in place (IOBinding). The card is checked against the plant
before the first tick: a missing or malformed card, another plant, a wrong
observation or action size, a non-finite weight each end in one line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
import onnxruntime as ort

from cfdeploy.controllers.onnx_file import OnnxFile, card_from_metadata, read_onnx
from cfdeploy.runtime.card import check_card
from cfdeploy.runtime.errors import BadInput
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


def latency_session(model: OnnxFile, name: str) -> ort.InferenceSession:
    """A session set for latency on a checked graph: non-finite weights and graphs onnxruntime refuses are one line."""
    if model.non_finite:
        raise BadInput(f"{name}: weight {model.non_finite[0]!r} holds NaN or infinity")
    try:
        # Weights kept in a file beside the model: onnxruntime finds them from the model's path.
        source = str(model.path) if model.external else model.data
        return ort.InferenceSession(source, latency_session_options(), providers=["CPUExecutionProvider"])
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


_NUMPY_TYPES = {"tensor(float)": np.float32, "tensor(double)": np.float64}


def bound_run(session: ort.InferenceSession, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray]):
    """A call that runs ``session`` reading ``inputs`` and writing ``outputs`` in place: no allocation per call.

    The arrays are bound by address (IOBinding), so they must stay alive and
    keep their shape; the caller writes the inputs and reads the outputs. About
    a quarter faster than ``run`` for a small MLP.
    """
    binding = session.io_binding()
    for name, array in inputs.items():
        binding.bind_input(name, "cpu", 0, array.dtype, list(array.shape), array.ctypes.data)
    for name, array in outputs.items():
        binding.bind_output(name, "cpu", 0, array.dtype, list(array.shape), array.ctypes.data)
    inner, raw = getattr(session, "_sess", None), getattr(binding, "_iobinding", None)
    if inner is not None and raw is not None and hasattr(inner, "run_with_iobinding"):
        run_options = ort.RunOptions()
        return lambda: inner.run_with_iobinding(raw, run_options)
    return lambda: session.run_with_iobinding(binding)


class OnnxController:
    """One ONNX graph as a controller: its card checked against ``spec``, its session set for latency.

    ``model`` is the file already read (``cfdeploy.controllers.load.open_model``); without it the file is read here.
    """

    def __init__(self, path: Path, spec: PlantSpec, model: OnnxFile | None = None):
        path = Path(path)
        if model is None:
            model = read_onnx(path)
        card = check_card(card_from_metadata(model.metadata, path.name), spec)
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
        if outputs[0].type not in _NUMPY_TYPES:
            raise BadInput(f"{path.name}: the graph's output is {outputs[0].type}, expected tensor(float) or tensor(double)")
        self.path = path
        self.card = card
        self.session = session
        self.runs: str | None = None  # for the manifest, where what runs is a choice (a TD-MPC2 prior without its planner)
        self._input = np.zeros((1, n_obs), dtype=np.float32)
        self._output = np.zeros((1, 1), dtype=_NUMPY_TYPES[outputs[0].type])  # float64 where the export computes in float64
        self._row = self._input[0]
        self._run = bound_run(session, {inputs[0].name: self._input}, {outputs[0].name: self._output})

    def reset(self) -> None:
        pass

    def act(self, obs: Sequence[float]) -> float:
        self._row[:] = obs
        self._run()
        return float(self._output[0, 0])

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
