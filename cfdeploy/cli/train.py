"""``cfdeploy train``: a stable-baselines3 training, exported to ONNX with its model card (the train extra)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from cfdeploy.cli.app import app, err, error_line
from cfdeploy.runtime.errors import BadInput


@app.command()
def train(
    plant: str = typer.Option(..., help="crazyflie, nmp, tms or auv"),
    algo: str = typer.Option(..., help="ddpg, td3, ppo or tdmpc2"),
    steps: int = typer.Option(200_000, help="environment steps"),
    seed: int = typer.Option(0, help="seed of the environment, the networks and the exploration"),
    out_dir: Path = typer.Option(Path("training"), "--out", help="where <algo>.onnx, its learning curve and config go"),
    fixed_reference: bool = typer.Option(False, "--fixed-reference", help="train on the benchmark step only (no random references)"),
) -> None:
    """Train a controller with stable-baselines3 and export it to ONNX with its model card (needs the train extra)."""
    try:
        from cfdeploy.training.train import TrainSettings
        from cfdeploy.training.train import train as run_training
    except ImportError as exc:
        raise BadInput(f"training needs the train extra (pip install -e '.[train]'): {exc.name} is missing") from None
    settings = TrainSettings(plant=plant, algo=algo, steps=steps, seed=seed,
                             env={"random_references": not fixed_reference})
    from cfdeploy.training.train import TrainingFailed

    with Progress(TextColumn(f"training {plant}/{algo}"), BarColumn(), TextColumn("{task.completed:,.0f}/{task.total:,.0f} steps"),
                  TimeRemainingColumn(), console=err) as bar:
        task = bar.add_task("train", total=steps)
        try:
            result = run_training(settings, out_dir, progress=lambda done, total: bar.update(task, completed=done))
        except TrainingFailed as exc:
            error_line(str(exc))
            raise typer.Exit(1) from None
    err.print(f"trained in {result.wall_time_s:.0f} s; ONNX parity error {result.parity_error:.2g}")
    err.print(f"model: {result.onnx_path}  curve: {result.curve_path}  config: {result.config_path}")
