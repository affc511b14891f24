"""Policies the tests make: ONNX files with a card, that behave as a test needs (the shipped LQI until a condition, then NaN)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper
from repo_paths import MODELS

from cfdeploy.controllers.load import read_card
from cfdeploy.controllers.onnx_io import OPSET, attach_card

CRAZYFLIE_MODELS = MODELS / "crazyflie"


def nan_above(z_m: float, path: Path) -> Path:
    """The shipped LQI, plus 0 * sqrt(z_m - z): exact until z passes z_m, then NaN."""
    card = replace(read_card(CRAZYFLIE_MODELS / "lqi.onnx"), algorithm="nan-test", training={})
    gain = -np.asarray(read_card(CRAZYFLIE_MODELS / "lqi.onnx").training["K"], dtype=np.float32).reshape(3, 1)
    select = np.array([[-1.0], [0.0], [0.0]], dtype=np.float32)
    f32 = lambda v: np.array(v, dtype=np.float32)  # noqa: E731
    graph = helper.make_graph(
        [
            helper.make_node("MatMul", ["obs", "gain"], ["raw"]),
            helper.make_node("Clip", ["raw", "low", "high"], ["lqi"]),
            helper.make_node("MatMul", ["obs", "select"], ["minus_z"]),
            helper.make_node("Add", ["minus_z", "threshold"], ["room"]),
            helper.make_node("Sqrt", ["room"], ["root"]),
            helper.make_node("Mul", ["root", "zero"], ["nothing_or_nan"]),
            helper.make_node("Add", ["lqi", "nothing_or_nan"], ["action"]),
        ],
        "nan_above",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, 3])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, 1])],
        initializer=[
            numpy_helper.from_array(gain, "gain"), numpy_helper.from_array(f32(card.action.low), "low"),
            numpy_helper.from_array(f32(card.action.high), "high"), numpy_helper.from_array(select, "select"),
            numpy_helper.from_array(f32(z_m), "threshold"), numpy_helper.from_array(f32(0.0), "zero"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    onnx.checker.check_model(model)
    onnx.save(attach_card(model, card), str(path))
    return path
