"""``cfdeploy inspect`` and the ``cfdeploy models`` group: the shipped controllers in trained_models/, and policies trained elsewhere (``card``, ``import``)."""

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


models_app = typer.Typer(help="The shipped controllers in trained_models/, and policies trained elsewhere (card, import).", no_args_is_help=True)
app.add_typer(models_app, name="models")


@models_app.command("lqi")
def models_lqi(
    plant: list[str] = typer.Option([], help="plants to export (default: all)"),
    root: Optional[Path] = typer.Option(None, help="trained_models directory"),
) -> None:
    """Export each plant's LQI baseline as a linear ONNX graph (trained_models/<plant>/lqi.onnx; for the Crazyflie
    lqi.onnx on the flight weights and lqi_study.onnx on the study's)."""
    from cfdeploy.controllers.export_lqi import export_lqi, shipped_lqis
    from cfdeploy.controllers.load import trained_models_dir
    from sim.plants import PLANTS

    for name in plant or list(PLANTS):
        if name not in PLANTS:
            raise BadInput(f"unknown plant {name!r}; choose one of {', '.join(PLANTS)}")
    for name in plant or list(PLANTS):
        for file, weights in shipped_lqis(name).items():
            path = (root or trained_models_dir()) / name / file
            error = export_lqi(name, path, weights=weights)
            err.print(f"{path} ({weights} weights): parity error {error:.2g}", highlight=False, soft_wrap=True)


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
        from cfdeploy.training.provenance import TrainingFailed
        from cfdeploy.training.train import export_saved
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
    from cfdeploy.criteria.acceptance import acceptance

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


@models_app.command("card")
def models_card(
    foreign: Path = typer.Argument(..., help="an ONNX policy trained elsewhere (never changed)"),
    out_path: Path = typer.Option(..., "--out", help="the carded ONNX file to write"),
    declaration: Optional[Path] = typer.Option(None, help="the declaration as a TOML or JSON file (instead of the options below)"),
    plant: Optional[str] = typer.Option(None, help="the plant the policy drives"),
    obs: list[str] = typer.Option([], help="one observation entry, in order (repeatable): e, r, integral_error:clip=5, a plant signal (x1, y), each with optional offset=,scale= (the network sees (value - offset) / scale)"),
    action: str = typer.Option("identity", help="the map from the network's output to the command: identity, tanh:BOUND, linear:GAIN[,OFFSET]"),
    clip: Optional[str] = typer.Option(None, help="the command's clip, LOW,HIGH"),
    period: Optional[float] = typer.Option(None, help="the control period, s (default: the plant's)"),
    algorithm: str = typer.Option("foreign", help="what the card calls the algorithm"),
) -> None:
    """Card a policy trained elsewhere: a new graph around it, in physical units; then the plant's acceptance tests."""
    from cfdeploy.controllers.foreign import write_carded_graph
    from cfdeploy.controllers.foreign_declaration import declaration_from_dict, read_declaration
    from sim.plants import PLANTS

    if declaration is not None:
        if obs or plant:
            raise BadInput("give the declaration either as --declaration FILE or as --plant/--obs, not both")
        data = read_declaration(declaration)
    else:
        data = _declaration_options(plant, obs, action, clip, period, algorithm)
    decl = declaration_from_dict(data)
    if decl.plant not in PLANTS:
        raise BadInput(f"unknown plant {decl.plant!r}; choose one of {', '.join(PLANTS)}")
    card = write_carded_graph(foreign, decl, out_path, PLANTS[decl.plant].spec)
    err.print(f"{out_path}: {foreign.name} carded for the {card.plant} plant ({card.export['inside_graph']})",
              highlight=False, soft_wrap=True)
    if not accept_printed(out_path, card.plant):
        err.print(f"{out_path}: written, but it fails its plant's acceptance: check the declaration (order, clip, scale)",
                  highlight=False, soft_wrap=True)
        raise typer.Exit(1)


def _declaration_options(plant: str | None, obs: list[str], action: str, clip: str | None, period: float | None,
                         algorithm: str) -> dict:
    """The declaration given as ``--plant``, ``--obs``..., as the dict a declaration file parses to."""
    from cfdeploy.cli.parsing import parse_floats
    from cfdeploy.controllers.foreign_declaration import parse_action_option, parse_entry_option

    if not obs:
        raise BadInput("declare the observation entries (--obs, in order) or give --declaration FILE")
    act = parse_action_option(action)
    bounds = parse_floats(clip, "--clip")
    if bounds is not None:
        if len(bounds) != 2:
            raise BadInput(f"--clip {clip!r}: expected LOW,HIGH")
        act["clip"] = list(bounds)
    data = {"plant": plant, "observations": [parse_entry_option(o) for o in obs], "action": act, "algorithm": algorithm}
    if period is not None:
        data["period_s"] = period
    return data


_FIGURES = ("t_r", "M_p", "t_s", "e_ss", "u_max")  # what a wrong declaration shows up in


def accept_printed(model: Path, plant: str) -> bool:
    """The plant's acceptance tests, each on one line with its metrics; True when every one passes."""
    from cfdeploy.criteria.acceptance import acceptance
    from cfdeploy.reporting.format import fmt

    passed = True
    for check in acceptance(model, plant):
        passed &= check.passed
        segments = check.metrics.segments
        figures = "; ".join(
            f"step {i + 1}: " + ", ".join(f"{k} {fmt(seg.get(k))}" for k in _FIGURES)
            for i, seg in enumerate(segments) if seg["r_to"] != seg["r_from"]
        )
        mark = "[green]pass[/]" if check.passed else "[bold red]FAIL[/]"
        reason = "" if check.passed else f" {check.reason}"
        out.print(f"{model} ({plant}) {check.name}: {mark}{reason} (status {check.metrics.status}"
                  f"{'; ' + figures if figures else ''})", highlight=False, soft_wrap=True)
    return passed


@models_app.command("import")
def models_import(
    actor: Path = typer.Argument(..., help="a torch actor: TorchScript, or a module saved whole (torch.save)"),
    card_path: Path = typer.Option(..., "--card", help="its declaration, TOML or JSON (as for cfdeploy models card)"),
    out_path: Path = typer.Option(..., "--out", help="the carded ONNX file to write"),
) -> None:
    """Export a torch actor to ONNX through the parity gate, card it, and run its plant's acceptance (the train extra)."""
    import tempfile

    import onnx

    from cfdeploy.controllers.foreign import action_range, write_carded_graph
    from cfdeploy.controllers.foreign_declaration import declaration_from_dict, read_declaration
    from sim.plants import PLANTS

    decl = declaration_from_dict(read_declaration(card_path))
    if decl.plant not in PLANTS:
        raise BadInput(f"unknown plant {decl.plant!r}; choose one of {', '.join(PLANTS)}")
    spec = PLANTS[decl.plant].spec
    low, high = action_range(decl.action, spec)
    try:
        import torch  # noqa: F401  # the train extra; imported here so its absence is one line, not a traceback later

        from cfdeploy.training.import_torch import export_actor
    except ImportError as exc:
        raise BadInput(f"importing a torch actor needs the train extra (pip install -e '.[train]'): {exc.name} is missing") from None
    a = decl.action  # the gate's rounding allowance is a share of the network output's range
    span = 2.0 if a.map == "tanh" else (high - low) / abs(a.gain if a.map == "linear" else 1.0)
    graph, parity = export_actor(actor, len(decl.observations), span)
    with tempfile.TemporaryDirectory() as tmp:
        exported = Path(tmp) / f"{actor.stem}.onnx"
        onnx.save(graph, str(exported))
        card = write_carded_graph(exported, decl, out_path, spec, export_extra={"torch_source": actor.name, **parity})
    err.print(f"{out_path}: {actor.name} exported (ONNX parity error {parity['parity_max_abs_error']:.2g}, "
              f"{parity['precision']}) and carded for the {card.plant} plant", highlight=False, soft_wrap=True)
    if not accept_printed(out_path, card.plant):
        err.print(f"{out_path}: written, but it fails its plant's acceptance: check the declaration (order, clip, scale)",
                  highlight=False, soft_wrap=True)
        raise typer.Exit(1)
