"""The controller contract: one model card that says everything needed to run a controller.

A card names the plant, the algorithm, the control period, the ordered
observations and how each is computed, the action (name, unit, bounds), the
cost weights it was designed or trained with, and how it came to be. The
loop builds observations from the card, so design, training, simulation and
flight cannot disagree about them.

``check_card`` is the checker: it tells in one line what is wrong with a card
a user hands in, naming the field.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any

from cfdeploy.runtime.errors import BadInput
from sim.plants.base import PlantSpec

CARD_FORMAT = 1
OBSERVATION_KINDS = ("signal", "error", "integral_error", "reference")


@dataclass(frozen=True)
class ObservationSpec:
    """One entry of the observation vector.

    kind:
      ``signal``          a measured signal by name (``signal`` field), as measured;
      ``error``           r - y, with y the measured output;
      ``integral_error``  the integral of r - y over the ticks' actual time steps,
                          clipped to +-``clip`` when ``clip`` is set;
      ``reference``       r.
    """

    name: str
    kind: str
    unit: str
    signal: str | None = None
    clip: float | None = None


@dataclass(frozen=True)
class ActionSpec:
    name: str
    unit: str
    low: float
    high: float


@dataclass(frozen=True)
class ModelCard:
    plant: str
    algorithm: str
    period_s: float
    observations: tuple[ObservationSpec, ...]
    action: ActionSpec
    cost: dict[str, Any]
    training: dict[str, Any] = field(default_factory=dict)
    export: dict[str, Any] = field(default_factory=dict)
    format: int = CARD_FORMAT

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["observations"] = [asdict(o) for o in self.observations]
        return data

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def sha256(self) -> str:
        return hashlib.sha256(self.to_json().encode()).hexdigest()


def _field(data: dict, key: str, kind: type | tuple[type, ...], where: str = "card") -> Any:
    if key not in data:
        raise BadInput(f"model card: {where} has no field {key!r}")
    value = data[key]
    if isinstance(value, bool) or not isinstance(value, kind):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise BadInput(f"model card: {where}.{key} must be {names}, not {type(value).__name__}")
    return value


def _finite(value: Any, label: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise BadInput(f"model card: {label} must be a finite number, not {value!r}")
    return float(value)


def card_from_dict(data: Any) -> ModelCard:
    """Parse and check a card's structure (not yet against a plant)."""
    if not isinstance(data, dict):
        raise BadInput("model card: not a JSON object")
    fmt = data.get("format", CARD_FORMAT)
    if fmt != CARD_FORMAT:
        raise BadInput(f"model card: format {fmt!r} is not supported (this cfdeploy reads format {CARD_FORMAT})")
    plant = _field(data, "plant", str)
    algorithm = _field(data, "algorithm", str)
    period_s = _finite(_field(data, "period_s", (int, float)), "period_s")
    if period_s <= 0:
        raise BadInput(f"model card: period_s must be > 0, not {period_s}")
    raw_obs = _field(data, "observations", list)
    if not raw_obs:
        raise BadInput("model card: observations is empty")
    observations = []
    for i, entry in enumerate(raw_obs):
        where = f"observations[{i}]"
        if not isinstance(entry, dict):
            raise BadInput(f"model card: {where} must be an object")
        kind = _field(entry, "kind", str, where)
        if kind not in OBSERVATION_KINDS:
            raise BadInput(f"model card: {where}.kind {kind!r} is not one of {', '.join(OBSERVATION_KINDS)}")
        signal = entry.get("signal")
        if kind == "signal" and not isinstance(signal, str):
            raise BadInput(f"model card: {where} is a signal but names no 'signal'")
        clip = entry.get("clip")
        if clip is not None:
            clip = _finite(clip, f"{where}.clip")
            if clip <= 0:
                raise BadInput(f"model card: {where}.clip must be > 0")
        observations.append(
            ObservationSpec(name=_field(entry, "name", str, where), kind=kind, unit=str(entry.get("unit", "-")), signal=signal, clip=clip)
        )
    raw_action = _field(data, "action", dict)
    low = _finite(_field(raw_action, "low", (int, float), "action"), "action.low")
    high = _finite(_field(raw_action, "high", (int, float), "action"), "action.high")
    if not low < high:
        raise BadInput(f"model card: action bounds must satisfy low < high, got [{low}, {high}]")
    action = ActionSpec(_field(raw_action, "name", str, "action"), str(raw_action.get("unit", "-")), low, high)
    cost = _field(data, "cost", dict)
    Q = _field(cost, "Q", list, "cost")
    for i, q in enumerate(Q):
        _finite(q, f"cost.Q[{i}]")
    _finite(_field(cost, "R", (int, float), "cost"), "cost.R")
    for key in ("training", "export"):
        if not isinstance(data.get(key) or {}, dict):
            raise BadInput(f"model card: {key} must be an object, not {type(data[key]).__name__}")
    return ModelCard(
        plant=plant,
        algorithm=algorithm,
        period_s=period_s,
        observations=tuple(observations),
        action=action,
        cost=dict(cost),
        training=dict(data.get("training") or {}),
        export=dict(data.get("export") or {}),
        format=fmt,
    )


def check_card(card: ModelCard, spec: PlantSpec) -> ModelCard:
    """Check that a card was made for this plant and can be run on it."""
    if card.plant != spec.name:
        raise BadInput(f"model card: made for plant {card.plant!r}, not {spec.name!r}")
    signals = set(spec.states) | {"y"}
    for i, obs in enumerate(card.observations):
        if obs.kind == "signal" and obs.signal not in signals:
            raise BadInput(
                f"model card: observations[{i}] reads signal {obs.signal!r}, which the {spec.name} plant does not measure "
                f"(it measures {', '.join(sorted(signals))})"
            )
    if card.action.unit != spec.input_unit:
        raise BadInput(f"model card: action unit {card.action.unit!r} does not match the plant's input unit {spec.input_unit!r}")
    return card
