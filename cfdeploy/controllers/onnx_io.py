"""ONNX files and their model cards: write a card into a graph's metadata, read it back, build linear graphs.

The card is one JSON string under the metadata key ``cfdeploy.card``. Reading
never trusts the file: a missing, malformed or unparsable card is a
``BadInput`` naming the problem.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from cfdeploy.controllers.onnx_file import CARD_KEY, card_from_metadata
from cfdeploy.runtime.card import ModelCard
from cfdeploy.runtime.errors import BadInput

OPSET = 18


def attach_card(model: onnx.ModelProto, card: ModelCard) -> onnx.ModelProto:
    for prop in list(model.metadata_props):
        if prop.key == CARD_KEY:
            model.metadata_props.remove(prop)
    entry = model.metadata_props.add()
    entry.key = CARD_KEY
    entry.value = card.to_json()
    return model


def strip_provenance(model: onnx.ModelProto) -> onnx.ModelProto:
    """Drop what an exporter records about the machine it ran on (source paths and stack traces on each node)."""
    for node in model.graph.node:
        del node.metadata_props[:]
        node.doc_string = ""
    for value in list(model.graph.value_info) + list(model.graph.input) + list(model.graph.output):
        del value.metadata_props[:]
        value.doc_string = ""
    for init in model.graph.initializer:
        del init.metadata_props[:]
    model.graph.doc_string = ""
    return model


def load_model(path: Path) -> onnx.ModelProto:
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"no model file at {path}")
    try:
        return onnx.load(str(path))
    except Exception:  # onnx raises DecodeError, ValueError... for a file that is not a model
        raise BadInput(f"{path.name} is not a readable ONNX model") from None


def card_of(model: onnx.ModelProto, name: str = "model") -> ModelCard:
    return card_from_metadata({p.key: p.value for p in model.metadata_props}, name)


def linear_policy_graph(gain: np.ndarray, low: float, high: float, card: ModelCard) -> onnx.ModelProto:
    """u = clip(gain . obs, low, high) as an ONNX graph with input ``obs`` (1, n) and output ``action`` (1, 1)."""
    gain = np.asarray(gain, dtype=np.float32).reshape(-1, 1)
    n = gain.shape[0]
    nodes = [
        helper.make_node("MatMul", ["obs", "gain"], ["raw"]),
        helper.make_node("Clip", ["raw", "low", "high"], ["action"]),
    ]
    graph = helper.make_graph(
        nodes,
        f"{card.plant}_{card.algorithm}",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, n])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, 1])],
        initializer=[
            numpy_helper.from_array(gain, "gain"),
            numpy_helper.from_array(np.array(low, dtype=np.float32), "low"),
            numpy_helper.from_array(np.array(high, dtype=np.float32), "high"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="cfdeploy")
    onnx.checker.check_model(model)
    return attach_card(model, card)
