"""``cfdeploy inspect`` and the ``cfdeploy models`` group: the shipped controllers in trained_models/."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from cfdeploy.cli.app import app, err, error_line, out
from cfdeploy.runtime.errors import BadInput


@app.command()
def inspect(model: Path = typer.Argument(..., help="an ONNX controller")) -> None:
    """Print a model's card: plant, algorithm, period, observations, action, cost, training, export."""
    from cfdeploy.controllers.load import read_card

    card = read_card(model)
    out.print_json(json.dumps(card.to_dict()))


models_app = typer.Typer(help="The shipped controllers in trained_models/.", no_args_is_help=True)
app.add_typer(models_app, name="models")


@models_app.command("lqi")
def models_lqi(
    plant: list[str] = typer.Option([], help="plants to export (default: all)"),
    root: Optional[Path] = typer.Option(None, help="trained_models directory"),
) -> None:
    """Export each plant's LQI baseline as a linear ONNX graph (trained_models/<plant>/lqi.onnx)."""
    from cfdeploy.controllers.export_lqi import export_lqi
    from cfdeploy.controllers.load import trained_models_dir
    from sim.plants import PLANTS

    for name in plant or list(PLANTS):
        if name not in PLANTS:
            raise BadInput(f"unknown plant {name!r}; choose one of {', '.join(PLANTS)}")
        path = (root or trained_models_dir()) / name / "lqi.onnx"
        error = export_lqi(name, path)
        err.print(f"{path}: parity error {error:.2g}")


@models_app.command("table")
def models_table(
    root: Optional[Path] = typer.Option(None, help="trained_models directory"),
) -> None:
    """Evaluate every shipped controller and write trained_models/README.md."""
    from cfdeploy.controllers.load import trained_models_dir
    from cfdeploy.study.model_table import catalog_markdown

    root = root or trained_models_dir()
    text = catalog_markdown(root)
    (root / "README.md").write_text(text)
    err.print(f"wrote {root / 'README.md'}")


@models_app.command("export")
def models_export(
    saved: list[Path] = typer.Argument(..., help="saved trainings (<algo>.zip, with <algo>.train.json beside it)"),
) -> None:
    """Export saved stable-baselines3 trainings to ONNX again, through the parity gate (needs the train extra)."""
    try:
        from cfdeploy.training.train import TrainingFailed, export_saved
    except ImportError as exc:
        raise BadInput(f"exporting needs the train extra (pip install -e '.[train]'): {exc.name} is missing") from None
    for path in saved:
        try:
            result = export_saved(path)
        except TrainingFailed as exc:
            error_line(str(exc))
            raise typer.Exit(1) from None
        err.print(f"{result.onnx_path}: ONNX parity error {result.parity_error:.2g}", highlight=False)


@models_app.command("accept")
def models_accept(models: list[Path] = typer.Argument(..., help="ONNX controllers to check")) -> None:
    """Run the acceptance tests of each model's plant; exit 1 if any fails."""
    from cfdeploy.controllers.load import read_card
    from cfdeploy.study.acceptance import acceptance

    failed = False
    for model in models:
        card = read_card(model)
        if card.export.get("role") == "planner":  # a TD-MPC2 planner graph: accepted with the model it plans for
            out.print(f"{model}: the planner of {model.name.replace('.planner', '')}, checked with it", highlight=False)
            continue
        plant = card.plant
        for check in acceptance(model, plant):
            failed |= not check.passed
            mark = "[green]pass[/]" if check.passed else "[bold red]FAIL[/]"
            out.print(f"{model} ({plant}) {check.name}: {mark} {'' if check.passed else check.reason}")
    if failed:
        raise typer.Exit(1)
