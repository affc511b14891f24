"""A policy trained elsewhere, given a cfdeploy card: the graph built around it by its declaration, and the card.

From the declaration (``cfdeploy.controllers.foreign_declaration``) a NEW
graph is built (the input file is never changed)::

    obs (1, n) -> (obs - offset) / scale -> the foreign graph -> map -> clip -> action (1, 1)

so the carded graph's output is the physical command, as every cfdeploy
controller's is. A graph that does not fit its declaration is a ``BadInput``;
whether the declaration is *right* (the states in the order the policy was
trained on) only a closed loop can tell: the plant's acceptance test, which
``cfdeploy models card`` runs at once.
"""

from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from cfdeploy.controllers.foreign_declaration import ActionDeclaration, Declaration, EntryDeclaration
from cfdeploy.controllers.onnx_io import attach_card, load_model
from cfdeploy.runtime.card import ActionSpec, ModelCard, ObservationSpec, check_card
from cfdeploy.runtime.errors import BadInput
from sim.plants.base import PlantSpec

MIN_OPSET = 13  # Clip with min/max inputs, Reshape with a shape input


def _entry_spec(entry: EntryDeclaration, spec: PlantSpec) -> ObservationSpec:
    out = spec.output_unit
    if entry.kind == "signal":
        unit = spec.units.get(entry.signal, "-") if entry.signal else "-"
        return ObservationSpec(entry.name or entry.signal, "signal", unit, entry.signal)
    if entry.kind == "error":
        return ObservationSpec(entry.name or "e", "error", out)
    if entry.kind == "integral_error":
        return ObservationSpec(entry.name or "integral_e", "integral_error", f"{out} s", clip=entry.clip)
    return ObservationSpec(entry.name or "r", "reference", out)

def action_range(action: ActionDeclaration, spec: PlantSpec) -> tuple[float, float]:
    """The command's bounds after the map and the clip; a map that can leave the plant's bounds needs a clip."""
    if action.clip is not None:
        return action.clip
    low, high = spec.u_bounds
    if action.map == "tanh" and low <= -action.bound and action.bound <= high:
        return -action.bound, action.bound
    reach = f"+-{action.bound:g}" if action.map == "tanh" else "any value"
    raise BadInput(f"declaration: the action map ({action.map}) reaches {reach}, beyond the {spec.name} plant's input "
                   f"bounds [{low:g}, {high:g}], and no clip is declared (action.clip = [low, high])")

def card_for(decl: Declaration, spec: PlantSpec, source: Path, source_sha256: str) -> ModelCard:
    """The card of the carded graph, checked against the plant."""
    if decl.plant != spec.name:
        raise BadInput(f"declaration: made for plant {decl.plant!r}, not {spec.name!r}")
    low, high = action_range(decl.action, spec)
    period = spec.period_s if decl.period_s is None else decl.period_s
    observations = tuple(_entry_spec(e, spec) for e in decl.observations)
    seen: dict[str, int] = {}
    for i, o in enumerate(observations):
        if o.name in seen:  # the log's obs.<name> columns must tell the entries apart
            raise BadInput(f"declaration: observations[{i}] is named {o.name!r} as observations[{seen[o.name]}] is; "
                           f"give one a name (name = ...)")
        seen[o.name] = i
    card = ModelCard(
        plant=spec.name,
        algorithm=decl.algorithm,
        period_s=period,
        observations=observations,
        action=ActionSpec(spec.input_name, spec.input_unit, low, high),
        cost={"Q": list(spec.Q), "R": spec.R},
        training={"trained": "outside cfdeploy", "source": source.name, "source_sha256": source_sha256},
        export={"exporter": "cfdeploy models card (onnx.helper around the foreign graph)",
                "inside_graph": _inside(decl), "declaration": decl.to_dict()},
    )
    return check_card(card, spec)

def _inside(decl: Declaration) -> str:
    parts = []
    if any(e.offset != 0.0 or e.scale != 1.0 for e in decl.observations):
        parts.append("(obs - offset) / scale")
    parts.append("the foreign graph")
    a = decl.action
    if a.map == "tanh":
        parts.append(f"{a.bound:g} * tanh")
    elif a.map == "linear":
        parts.append(f"{a.gain:g} * output + {a.offset:g}")
    parts.append("clip")
    return " -> ".join(parts)

def _dims(value: onnx.ValueInfoProto) -> list[int | None]:
    shape = value.type.tensor_type.shape
    return [d.dim_value if d.HasField("dim_value") else None for d in shape.dim]

def _const(name: str, values, dtype=np.float32) -> onnx.TensorProto:
    return numpy_helper.from_array(np.asarray(values, dtype=dtype), name)

def wrap_graph(foreign: onnx.ModelProto, decl: Declaration, card: ModelCard, name: str) -> onnx.ModelProto:
    """A new graph: obs (1, n) float32 -> normalisation -> ``foreign`` -> map -> clip -> action (1, 1), float32 or float64 as ``foreign``'s."""
    graph = foreign.graph
    initialisers = {i.name for i in graph.initializer}
    inputs = [v for v in graph.input if v.name not in initialisers]
    n = len(decl.observations)
    if len(inputs) != 1:
        raise BadInput(f"{name}: the graph takes {len(inputs)} inputs; a policy takes one observation vector")
    if len(graph.output) != 1:
        raise BadInput(f"{name}: the graph returns {len(graph.output)} outputs; a policy returns one action")
    opset = next((o.version for o in foreign.opset_import if o.domain in ("", "ai.onnx")), None)
    if opset is None or opset < MIN_OPSET:
        raise BadInput(f"{name}: the graph's opset {opset} is older than {MIN_OPSET}; export it again with a newer opset")
    in_dims, out_dims = _dims(inputs[0]), _dims(graph.output[0])
    width = in_dims[-1] if in_dims else None
    if len(in_dims) not in (1, 2) or width != n or (len(in_dims) == 2 and in_dims[0] not in (1, None)):
        raise BadInput(f"{name}: the graph takes {inputs[0].name}{in_dims}, but the declaration lists {n} observation "
                       f"entries (expected [1, {n}] or [{n}])")
    if len(out_dims) not in (1, 2) or out_dims[-1] not in (1, None) or (len(out_dims) == 2 and out_dims[0] not in (1, None)):
        raise BadInput(f"{name}: the graph returns {graph.output[0].name}{out_dims}; a policy returns one action ([1, 1] or [1])")
    in_type = inputs[0].type.tensor_type.elem_type
    out_type = graph.output[0].type.tensor_type.elem_type
    if in_type not in (TensorProto.FLOAT, TensorProto.DOUBLE) or out_type not in (TensorProto.FLOAT, TensorProto.DOUBLE):
        raise BadInput(f"{name}: the graph's input and output must be float or double tensors")

    inner = onnx.compose.add_prefix(foreign, "foreign/")
    fin, fout = inner.graph.input[[v.name for v in graph.input].index(inputs[0].name)].name, inner.graph.output[0].name
    nodes, inits = [], [_const("obs_shape", in_dims if len(in_dims) == 1 else [1, n], np.int64)]
    x = "obs"
    offsets = np.array([e.offset for e in decl.observations])
    scales = np.array([e.scale for e in decl.observations])
    if np.any(offsets != 0.0) or np.any(scales != 1.0):
        inits += [_const("obs_offset", offsets.reshape(1, n)), _const("obs_scale", scales.reshape(1, n))]
        nodes += [helper.make_node("Sub", ["obs", "obs_offset"], ["obs_centred"]),
                  helper.make_node("Div", ["obs_centred", "obs_scale"], ["obs_normalised"])]
        x = "obs_normalised"
    nodes.append(helper.make_node("Reshape", [x, "obs_shape"], ["obs_shaped"]))
    x = "obs_shaped"
    if in_type == TensorProto.DOUBLE:
        nodes.append(helper.make_node("Cast", [x], ["obs_double"], to=TensorProto.DOUBLE))
        x = "obs_double"
    nodes.append(helper.make_node("Identity", [x], [fin]))
    nodes.extend(inner.graph.node)
    y = fout
    wide = np.float64 if out_type == TensorProto.DOUBLE else np.float32  # a float64 graph's command stays float64
    inits.append(_const("action_shape", [1, 1], np.int64))
    nodes.append(helper.make_node("Reshape", [y, "action_shape"], ["output"]))
    y = "output"
    a = decl.action
    if a.map == "tanh":
        inits.append(_const("action_bound", a.bound, wide))
        nodes += [helper.make_node("Tanh", [y], ["squashed"]), helper.make_node("Mul", ["squashed", "action_bound"], ["mapped"])]
        y = "mapped"
    elif a.map == "linear":
        inits += [_const("action_gain", a.gain, wide), _const("action_offset", a.offset, wide)]
        nodes += [helper.make_node("Mul", [y, "action_gain"], ["scaled"]), helper.make_node("Add", ["scaled", "action_offset"], ["mapped"])]
        y = "mapped"
    inits += [_const("action_low", card.action.low, wide), _const("action_high", card.action.high, wide)]
    nodes.append(helper.make_node("Clip", [y, "action_low", "action_high"], ["action"]))
    carded = helper.make_graph(
        nodes, f"{card.plant}_{card.algorithm}_carded",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, n])],
        [helper.make_tensor_value_info("action", out_type, [1, 1])],
        initializer=inits + list(inner.graph.initializer),
    )
    model = helper.make_model(carded, opset_imports=list(foreign.opset_import), producer_name="cfdeploy",
                              ir_version=foreign.ir_version)
    model.functions.extend(inner.functions)
    try:
        onnx.checker.check_model(model)
    except onnx.checker.ValidationError as exc:
        raise BadInput(f"{name}: the carded graph does not check ({str(exc).splitlines()[0][:200]})") from None
    return attach_card(model, card)

def write_carded_graph(source: Path, decl: Declaration, out: Path, spec: PlantSpec,
                       export_extra: dict[str, Any] | None = None) -> ModelCard:
    """Write ``out``, ``source`` wrapped and carded by ``decl``, and return its card; ``source`` is read, never written.

    ``export_extra``: more for the card's ``export`` (how a torch actor became ``source``: its parity).
    """
    source, out = Path(source), Path(out)
    if out.resolve() == source.resolve():
        raise BadInput(f"--out {out} is the foreign file itself; the input is never changed: give another path")
    data = source.read_bytes() if source.is_file() else b""
    foreign = load_model(source)
    card = card_for(decl, spec, source, hashlib.sha256(data).hexdigest())
    if export_extra:
        card = replace(card, export={**card.export, **export_extra})
    model = wrap_graph(foreign, decl, card, source.name)
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(out))
    return card
