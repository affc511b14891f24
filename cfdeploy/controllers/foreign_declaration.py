"""The declaration of a policy trained elsewhere: what its network sees and what its output means, parsed and checked.

A foreign ONNX policy sees whatever its author fed it and returns whatever
its last layer computes. The declaration says both: the observation entries
in order (each one the runtime's ``ObservationBuilder`` can compute, with an
optional ``offset`` and ``scale`` where the author normalised outside the
network: the network sees ``(value - offset) / scale``), the map from the
network's output to the physical command (``identity``, ``tanh`` times a
bound, ``linear``: gain times output plus offset) and the clip. It is read
from a TOML or JSON file or from the command line's ``--obs`` and
``--action``; everything wrong with it is a ``BadInput`` naming the entry.
``cfdeploy.controllers.foreign`` builds the carded graph from it.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from cfdeploy.runtime.errors import BadInput

MAPS = ("identity", "tanh", "linear")
# The one accumulation rule the runtime computes (cfdeploy.runtime.observation): integral += e * dt with each
# tick's actual time step (the first tick one nominal period), the running integral clipped to +-clip.
INTEGRAL_RULES = ("euler",)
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
