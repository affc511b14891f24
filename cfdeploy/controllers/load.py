"""Loading a controller: the one place a model file is found, parsed (once) and made a controller.

``resolve_policy`` turns what a user typed (``td3``, ``td3.onnx``, a path)
into a file; ``open_model`` parses it once and reads its card;
``load_policy`` makes the controller: an :class:`OnnxController`, or for a
TD-MPC2 model whose card names a planner, its :class:`PlannerController`
(unless ``plan=False``). ``cfdeploy sim``, ``cfdeploy fly``, the bench and
the acceptance tests all load through here, so a model file is opened once
per run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cfdeploy.controllers.onnx_file import OnnxFile, card_from_metadata, read_onnx
from cfdeploy.controllers.onnx_policy import OnnxController
from cfdeploy.controllers.planner import PlannerController
from cfdeploy.runtime.card import ModelCard
from cfdeploy.runtime.errors import BadInput
from sim.plants.base import PlantSpec

DEFAULT_PLANT = "crazyflie"


def trained_models_dir() -> Path:
    """trained_models/ of the source tree this package runs from, else of the working directory."""
    beside = Path(__file__).resolve().parents[2] / "trained_models"
    return beside if beside.is_dir() else Path("trained_models")


def resolve_policy(policy: str | Path, plant: str | None) -> Path:
    """A bare name (``td3`` or ``td3.onnx``) is trained_models/<plant>/td3.onnx; a path is used as is."""
    path = Path(policy)
    if len(path.parts) == 1 and not path.exists():
        name = path.name if path.suffix == ".onnx" else f"{path.name}.onnx"
        path = trained_models_dir() / (plant or DEFAULT_PLANT) / name
        if not path.is_file():
            raise BadInput(f"no shipped model {name!r} for the {plant or DEFAULT_PLANT} plant (looked in {path.parent})")
    elif not path.is_file():
        raise BadInput(f"no model file at {path}")
    return path


@dataclass(frozen=True)
class ModelFile:
    """An ONNX file read once: the file and its card (structurally checked, not yet against a plant)."""

    path: Path
    model: OnnxFile
    card: ModelCard


def open_model(path: str | Path) -> ModelFile:
    """Parse an ONNX controller file and read its card; ``BadInput`` for a missing file, a non-model or a bad card."""
    path = Path(path)
    model = read_onnx(path)
    return ModelFile(path, model, card_from_metadata(model.metadata, path.name))


def read_card(path: str | Path) -> ModelCard:
    """The card of an ONNX file, structurally checked (not yet against a plant)."""
    return open_model(path).card


def load_policy(model: ModelFile | str | Path, spec: PlantSpec, plan: bool = True, seed: int = 0,
                planner_action: str = "mean") -> OnnxController | PlannerController:
    """The controller of a model file; one whose card names a planner runs the planner unless ``plan`` is False."""
    opened = model if isinstance(model, ModelFile) else open_model(model)
    name = opened.path.name
    if opened.card.export.get("role") == "planner":
        raise BadInput(f"{name} is a planner graph, not a controller: give the model it plans for ({name.replace('.planner', '')})")
    prior = OnnxController(opened.path, spec, model=opened.model)
    if "planner" not in prior.card.export:
        return prior
    if not plan:
        prior.runs = "policy prior only (--no-plan)"
        return prior
    return PlannerController(prior, spec, seed=seed, action=planner_action)
