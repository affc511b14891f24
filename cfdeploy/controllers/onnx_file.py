"""An ONNX file read without the ``onnx`` package: its bytes, its metadata (the card) and its weights' finiteness.

Running a controller needs onnxruntime alone; the ``onnx`` package (most of
a second to import, for ml_dtypes) is for building and writing graphs
(``onnx_io``, training, export). What a run must check before onnxruntime
takes the graph is read here straight from the protobuf wire format: the
model's ``metadata_props`` (the card) and the float initialisers of its
graph (a NaN or an infinity among the weights is refused in one line).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cfdeploy.runtime.card import ModelCard, card_from_dict
from cfdeploy.runtime.errors import BadInput

CARD_KEY = "cfdeploy.card"  # the metadata key the card is stored under: one JSON string
# Field numbers of onnx.proto (ModelProto, GraphProto, TensorProto, StringStringEntryProto).
_MODEL_GRAPH, _MODEL_METADATA = 7, 14
_GRAPH_INITIALIZER = 5
_TENSOR_DATA_TYPE, _TENSOR_FLOAT_DATA, _TENSOR_INT32_DATA, _TENSOR_NAME = 2, 4, 5, 8
_TENSOR_RAW_DATA, _TENSOR_DOUBLE_DATA, _TENSOR_DATA_LOCATION = 9, 10, 14
_FLOAT, _FLOAT16, _DOUBLE = 1, 10, 11
_RAW_DTYPES = {_FLOAT: np.dtype("<f4"), _FLOAT16: np.dtype("<f2"), _DOUBLE: np.dtype("<f8")}


class NotOnnx(ValueError):
    """The bytes are not a protobuf message of the shape an ONNX model has."""


def _varint(data: bytes, i: int) -> tuple[int, int]:
    value, shift = 0, 0
    while True:
        if i >= len(data) or shift > 63:
            raise NotOnnx("truncated varint")
        byte = data[i]
        i += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, i
        shift += 7


def _fields(data: bytes) -> list[tuple[int, int, int | bytes]]:
    """(field number, wire type, value) of every field of one message: an int for varints, bytes otherwise."""
    fields, i, end = [], 0, len(data)
    while i < end:
        key, i = _varint(data, i)
        number, wire = key >> 3, key & 7
        if number == 0:
            raise NotOnnx("field number 0")
        if wire == 0:
            value, i = _varint(data, i)
        elif wire == 1 or wire == 5:
            size = 8 if wire == 1 else 4
            value, i = data[i:i + size], i + size
        elif wire == 2:
            size, i = _varint(data, i)
            value, i = data[i:i + size], i + size
        else:
            raise NotOnnx(f"wire type {wire}")
        if i > end:
            raise NotOnnx("truncated field")
        fields.append((number, wire, value))
    return fields


def _tensor_values(fields: list[tuple[int, int, int | bytes]]) -> np.ndarray | None:
    """A float initialiser's values (None for any other type, or for data kept outside the file)."""
    data_type = next((v for n, w, v in fields if n == _TENSOR_DATA_TYPE and w == 0), 0)
    if data_type not in _RAW_DTYPES or any(n == _TENSOR_DATA_LOCATION and v == 1 for n, w, v in fields):
        return None
    dtype = _RAW_DTYPES[data_type]
    raw = b"".join(v for n, w, v in fields if n == _TENSOR_RAW_DATA and w == 2)
    if raw:
        return np.frombuffer(raw, dtype=dtype)
    if data_type == _FLOAT16:  # float16 outside raw_data: its bit patterns as int32_data varints
        bits = []
        for n, w, v in fields:
            if n != _TENSOR_INT32_DATA:
                continue
            if w == 0:
                bits.append(v)
            else:
                i = 0
                while i < len(v):
                    value, i = _varint(v, i)
                    bits.append(value)
        return np.array(bits, dtype=np.uint16).view(np.float16)
    number = _TENSOR_FLOAT_DATA if data_type == _FLOAT else _TENSOR_DOUBLE_DATA
    return np.frombuffer(b"".join(v for n, w, v in fields if n == number and w != 0), dtype=dtype)


@dataclass(frozen=True)
class OnnxFile:
    """An ONNX file as onnxruntime will take it, with what must be checked first.

    ``data``: the file's bytes; ``metadata``: its ``metadata_props``;
    ``non_finite``: the names of float initialisers holding NaN or infinity;
    ``external``: whether any weight lives in a file beside it (onnxruntime
    then loads the model from its path).
    """

    path: Path
    data: bytes
    metadata: dict[str, str]
    non_finite: tuple[str, ...]
    external: bool


def read_onnx(path: str | Path) -> OnnxFile:
    """Read an ONNX file; ``BadInput`` for a missing file or one that is not a model."""
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"no model file at {path}")
    data = path.read_bytes()
    try:
        metadata: dict[str, str] = {}
        non_finite: list[str] = []
        external = False
        graphs = []
        for number, wire, value in _fields(data):
            if wire != 2:
                continue
            if number == _MODEL_METADATA:
                entry = {n: v for n, w, v in _fields(value) if w == 2}
                metadata[entry.get(1, b"").decode()] = entry.get(2, b"").decode()
            elif number == _MODEL_GRAPH:
                graphs.append(value)
        if not graphs:
            raise NotOnnx("no graph")
        for graph in graphs:
            for number, wire, value in _fields(graph):
                if number != _GRAPH_INITIALIZER or wire != 2:
                    continue
                fields = _fields(value)
                external = external or any(n == _TENSOR_DATA_LOCATION and v == 1 for n, w, v in fields)
                values = _tensor_values(fields)
                if values is not None and not np.all(np.isfinite(values)):
                    non_finite.append(next((v for n, w, v in fields if n == _TENSOR_NAME and w == 2), b"").decode())
    except (NotOnnx, UnicodeDecodeError, ValueError):
        raise BadInput(f"{path.name} is not a readable ONNX model") from None
    return OnnxFile(path, data, metadata, tuple(non_finite), external)


def card_from_metadata(metadata: dict[str, str], name: str = "model") -> ModelCard:
    """The card among a model's metadata, structurally checked; ``BadInput`` naming what is wrong with it."""
    raw = metadata.get(CARD_KEY)
    if raw is None:
        raise BadInput(f"{name} has no model card (metadata key {CARD_KEY!r}); cfdeploy runs only models exported with one")
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise BadInput(f"{name}: the model card is not valid JSON ({exc.msg} at char {exc.pos})") from None
    return card_from_dict(data)
