"""A policy trained elsewhere, given a cfdeploy card: the declaration, its checks, and the graph built around it.

A foreign ONNX policy sees whatever its author fed it and returns whatever
its last layer computes. The declaration says both: the observation entries
in order (each one the runtime's ``ObservationBuilder`` can compute, with an
optional ``offset`` and ``scale`` where the author normalised outside the
network: the network sees ``(value - offset) / scale``), the map from the
network's output to the physical command (``identity``, ``tanh`` times a
bound, ``linear``: gain times output plus offset) and the clip. From it a NEW
graph is built (the input file is never changed)::

    obs (1, n) -> (obs - offset) / scale -> the foreign graph -> map -> clip -> action (1, 1)

so the carded graph's output is the physical command, as every cfdeploy
controller's is. Everything wrong with a declaration is a ``BadInput``
naming the entry; whether the declaration is *right* (the states in the
order the policy was trained on) only a closed loop can tell: the plant's
acceptance test, which ``cfdeploy models card`` runs at once.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from cfdeploy.controllers.onnx_io import attach_card, load_model
from cfdeploy.runtime.card import ActionSpec, ModelCard, ObservationSpec, check_card
from cfdeploy.runtime.errors import BadInput
from sim.plants.base import PlantSpec

MAPS = ("identity", "tanh", "linear")
# The one accumulation rule the runtime computes (cfdeploy.runtime.observation): integral += e * dt with each
# tick's actual time step (the first tick one nominal period), the running integral clipped to +-clip.
INTEGRAL_RULES = ("euler",)
MIN_OPSET = 13  # Clip with min/max inputs, Reshape with a shape input
_KIND_ALIASES = {"error": "error", "e": "error", "integral_error": "integral_error", "integral": "integral_error",
                 "reference": "reference", "r": "reference"}


@dataclass(frozen=True)
class EntryDeclaration:
    """One observation entry as the foreign policy saw it."""

    kind: str  # signal, error, integral_error, reference
    signal: str | None = None
    clip: float | None = None
    accumulate: str = "euler"
    offset: float = 0.0
    scale: float = 1.0
    name: str | None = None


@dataclass(frozen=True)
class ActionDeclaration:
    """The map from the network's output to the physical command, and its clip."""

    map: str = "identity"
    bound: float | None = None  # tanh: u = bound * tanh(output)
    gain: float = 1.0  # linear: u = gain * output + offset
    offset: float = 0.0
    clip: tuple[float, float] | None = None


@dataclass(frozen=True)
class Declaration:
    plant: str
    observations: tuple[EntryDeclaration, ...]
    action: ActionDeclaration
    period_s: float | None = None  # None: the plant's
    algorithm: str = "foreign"
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data.pop("extra")
        return data


def _number(value: Any, label: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise BadInput(f"declaration: {label} must be a finite number, not {value!r}")
    return float(value)


def _entry(raw: Any, i: int) -> EntryDeclaration:
    where = f"observations[{i}]"
    if isinstance(raw, str):
        raw = {"kind": raw}
    if not isinstance(raw, dict):
        raise BadInput(f"declaration: {where} must be a table or a name, not {type(raw).__name__}")
    unknown = set(raw) - {"kind", "signal", "clip", "accumulate", "offset", "scale", "name"}
    if unknown:
        raise BadInput(f"declaration: {where} has unknown field {sorted(unknown)[0]!r}")
    kind = raw.get("kind", "signal" if "signal" in raw else None)
    if not isinstance(kind, str):
        raise BadInput(f"declaration: {where} names no kind (error, integral_error, reference or a plant signal)")
    signal = raw.get("signal")
    if kind in _KIND_ALIASES:
        kind = _KIND_ALIASES[kind]
    elif kind != "signal":  # a bare signal name: x1, y
        kind, signal = "signal", kind
    if kind == "signal" and not isinstance(signal, str):
        raise BadInput(f"declaration: {where} is a signal but names no 'signal'")
    clip = raw.get("clip")
    if clip is not None:
        if kind != "integral_error":
            raise BadInput(f"declaration: {where}: only the integral of the error has a clip in the runtime")
        clip = _number(clip, f"{where}.clip")
        if clip <= 0:
            raise BadInput(f"declaration: {where}.clip must be > 0")
    accumulate = raw.get("accumulate", "euler")
    if kind == "integral_error" and accumulate not in INTEGRAL_RULES:
        raise BadInput(f"declaration: {where}.accumulate {accumulate!r} is not a rule the runtime computes (it computes "
                       f"'euler': integral += e * dt of each tick, the running integral clipped to +-clip)")
    scale = _number(raw.get("scale", 1.0), f"{where}.scale")
    if scale == 0:
        raise BadInput(f"declaration: {where}.scale must not be 0")
    name = raw.get("name")
    return EntryDeclaration(kind, signal, clip, str(accumulate), _number(raw.get("offset", 0.0), f"{where}.offset"),
                            scale, None if name is None else str(name))


def _action(raw: Any) -> ActionDeclaration:
    if isinstance(raw, str):
        raw = {"map": raw}
    if not isinstance(raw, dict):
        raise BadInput(f"declaration: action must be a table, not {type(raw).__name__}")
    unknown = set(raw) - {"map", "bound", "gain", "offset", "clip"}
    if unknown:
        raise BadInput(f"declaration: action has unknown field {sorted(unknown)[0]!r}")
    kind = raw.get("map", "identity")
    if kind not in MAPS:
        raise BadInput(f"declaration: action.map {kind!r} is not one of {', '.join(MAPS)}")
    bound = raw.get("bound")
    if kind == "tanh":
        if bound is None:
            raise BadInput("declaration: action.map tanh needs its bound (u = bound * tanh(output))")
        bound = _number(bound, "action.bound")
        if bound <= 0:
            raise BadInput("declaration: action.bound must be > 0")
    elif bound is not None:
        raise BadInput(f"declaration: action.bound belongs to the tanh map, not {kind}")
    if kind != "linear" and ("gain" in raw or "offset" in raw):
        raise BadInput(f"declaration: action.gain and action.offset belong to the linear map, not {kind}")
    gain = _number(raw.get("gain", 1.0), "action.gain")
    if gain == 0:
        raise BadInput("declaration: action.gain must not be 0")
    clip = raw.get("clip")
    if clip is not None:
        if not isinstance(clip, (list, tuple)) or len(clip) != 2:
            raise BadInput("declaration: action.clip must be [low, high]")
        low, high = _number(clip[0], "action.clip[0]"), _number(clip[1], "action.clip[1]")
        if not low < high:
            raise BadInput(f"declaration: action.clip must satisfy low < high, got [{low:g}, {high:g}]")
        clip = (low, high)
    return ActionDeclaration(kind, bound, gain, _number(raw.get("offset", 0.0), "action.offset"), clip)


def declaration_from_dict(data: Any) -> Declaration:
    """A declaration (parsed JSON or TOML, or built from the command line), checked field by field."""
    if not isinstance(data, dict):
        raise BadInput("declaration: not a table")
    unknown = set(data) - {"plant", "observations", "action", "period_s", "algorithm"}
    if unknown:
        raise BadInput(f"declaration: unknown field {sorted(unknown)[0]!r}")
    plant = data.get("plant")
    if not isinstance(plant, str):
        raise BadInput("declaration: names no plant")
    raw_obs = data.get("observations")
    if not isinstance(raw_obs, list) or not raw_obs:
        raise BadInput("declaration: lists no observations")
    period = data.get("period_s")
    if period is not None:
        period = _number(period, "period_s")
        if period <= 0:
            raise BadInput("declaration: period_s must be > 0")
    algorithm = data.get("algorithm", "foreign")
    if not isinstance(algorithm, str):
        raise BadInput("declaration: algorithm must be a string")
    return Declaration(plant, tuple(_entry(o, i) for i, o in enumerate(raw_obs)), _action(data.get("action", {})), period,
                       algorithm)


def read_declaration(path: Path) -> dict[str, Any]:
    """A declaration file: TOML (``.toml``) or JSON, as a dict (checked by ``declaration_from_dict``)."""
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"no declaration file at {path}")
    text = path.read_text(encoding="utf-8")
    if path.suffix != ".toml":
        try:
            return json.loads(text)
        except json.JSONDecodeError as exc:
            raise BadInput(f"{path.name}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    try:
        import tomllib  # Python 3.11 on
    except ImportError:  # Python 3.10: the same parser as a package, where installed
        try:
            import tomli as tomllib
        except ImportError:
            raise BadInput(f"{path.name}: reading TOML needs Python 3.11 or the tomli package; give the declaration as JSON") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"{path.name}: not valid TOML ({' '.join(str(exc).split())})") from None


def parse_entry_option(text: str) -> dict[str, Any]:
    """``--obs``: ``KIND[:key=value,...]``, e.g. ``integral_error:clip=5``, ``x1:offset=0.1,scale=2``, ``e``."""
    kind, _, rest = text.partition(":")
    entry: dict[str, Any] = {"kind": kind.strip()}
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, sep, value = item.partition("=")
        if not sep:
            raise BadInput(f"--obs {text!r}: {item!r} is not key=value")
        key = key.strip()
        try:
            entry[key] = value.strip() if key in ("accumulate", "name", "signal") else float(value)
        except ValueError:
            raise BadInput(f"--obs {text!r}: {key} must be a number, not {value.strip()!r}") from None
    return entry


def parse_action_option(text: str) -> dict[str, Any]:
    """``--action``: ``identity``, ``tanh:BOUND`` or ``linear:GAIN,OFFSET``."""
    kind, _, rest = text.partition(":")
    try:
        values = [float(v) for v in rest.split(",") if v.strip()]
    except ValueError:
        raise BadInput(f"--action {text!r}: the numbers after ':' do not parse") from None
    kind = kind.strip()
    if kind == "tanh" and len(values) == 1:
        return {"map": "tanh", "bound": values[0]}
    if kind == "linear" and len(values) in (1, 2):
        return {"map": "linear", "gain": values[0], "offset": values[1] if len(values) == 2 else 0.0}
    if kind == "identity" and not values:
        return {"map": "identity"}
    raise BadInput(f"--action {text!r}: expected identity, tanh:BOUND or linear:GAIN[,OFFSET]")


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


def card_foreign(source: Path, decl: Declaration, out: Path, spec: PlantSpec,
                 export_extra: dict[str, Any] | None = None) -> ModelCard:
    """Write ``out``: ``source`` wrapped and carded by ``decl``; ``source`` is read, never written.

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
