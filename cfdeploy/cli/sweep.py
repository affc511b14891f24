"""``cfdeploy sweep``: trainings over plants x algorithms x seeds x hyperparameters on Ray Tune, the best exported.

Needs the train and sweep extras; a local Ray instance by default, a cluster with ``--address``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from cfdeploy.cli.app import app, err, out


def _names(items: list[str]) -> list[str]:
    return [name.strip() for item in items for name in item.split(",") if name.strip()]


@app.command()
def sweep(
    plant: list[str] = typer.Option(..., help="plants to train on (repeatable, or comma-separated): crazyflie, nmp, tms, auv"),
    algo: list[str] = typer.Option(..., help="algorithms (repeatable, or comma-separated): ddpg, td3, ppo, tdmpc2"),
    seeds: int = typer.Option(1, help="seeds 0..N-1 of every setting"),
    steps: int = typer.Option(200_000, help="environment steps of each trial"),
    grid: list[str] = typer.Option([], help="a hyperparameter's values, NAME=V1,V2 (repeatable; e.g. actor_lr=1e-4,3e-4, hidden=64x64,128x128): every combination is a trial"),
    search: Optional[str] = typer.Option(None, help="optuna: search the --space ranges instead of a grid, --trials settings per plant, algorithm and seed"),
    trials: int = typer.Option(8, help="--search: trials per plant, algorithm and seed"),
    space: list[str] = typer.Option([], help="--search: a hyperparameter's range, NAME=LOW:HIGH or NAME=LOW:HIGH:log (repeatable)"),
    early_stop: str = typer.Option("asha", help="stop hopeless trials on their training return, each (plant, algorithm) against its own: asha, median or none"),
    grace: Optional[int] = typer.Option(None, help="no trial is stopped early before this many steps (default: a quarter of --steps)"),
    select: str = typer.Option("ISE", help="the bench metric that ranks the trials (its mean over the plant's bench tests; lower is better), after their share of stable runs"),
    eval_seeds: int = typer.Option(2, help="seeds of each noisy bench test in a trial's score"),
    address: Optional[str] = typer.Option(None, help="the Ray cluster's head, HOST:PORT (default: a local Ray instance of --jobs CPUs)"),
    jobs: Optional[int] = typer.Option(None, help="trials at once (default: the machine's CPU count; with --address, at most the cluster's CPUs)"),
    fast: bool = typer.Option(False, "--fast", help="every trial on cfdeploy train --fast's settings (docs/training.md); what --grid or --space sets wins"),
    select_by: Optional[str] = typer.Option(None, help="every trial exports its best checkpoint by this criterion (acceptance, study, flight: docs/training.md), and the trials rank by it first"),
    select_every: int = typer.Option(5000, help="--select-by: steps between the checkpoints of a trial"),
    out_dir: Optional[Path] = typer.Option(None, "--out", help="sweep directory (default: runs/<time>-sweep): trials/, best/<plant>/<algo>.onnx, sweep.json"),
) -> None:
    """Train a sweep on Ray Tune; choose the best trial per plant and algorithm by the bench's metrics, and export it."""
    from cfdeploy.cli.train import require_train_extra
    from cfdeploy.record import claim_run_dir, new_run_dir
    from cfdeploy.study.ray_engine import check_address, require_ray
    from cfdeploy.study.sweep.config import SweepConfig, total_trials
    from cfdeploy.study.sweep.driver import run_sweep
    from cfdeploy.study.sweep.space import parse_grid, parse_space

    require_train_extra()
    require_ray(search=search is not None)
    config = SweepConfig(plants=_names(plant), algos=_names(algo), out=Path("."), seeds=seeds, steps=steps, grid=parse_grid(grid),
                         search=search, trials=trials, space=parse_space(space), early_stop=early_stop, grace_steps=grace,
                         metric=select, eval_seeds=eval_seeds, address=address, fast=fast, select_by=select_by,
                         select_every=select_every)
    if jobs is not None:
        config.jobs = jobs
    config.check()
    if address is not None:
        check_address(address)
    config.out = claim_run_dir(out_dir) if out_dir is not None else new_run_dir(Path("runs"), "sweep")
    total = total_trials(config)
    state = {"running": 0, "done": 0, "stopped": 0, "failed": 0}
    best: dict[str, float | None] = {}

    def line() -> str:
        top = ", ".join(f"{k} {v:.4g}" for k, v in best.items() if v is not None) or "none yet"
        return (f"running {state['running']}  done {state['done']}  stopped early {state['stopped']}  failed {state['failed']}"
                f"  best score: {top}")

    bar = Progress(TextColumn("sweep"), BarColumn(), TextColumn("{task.completed}/{task.total} trials"), TextColumn("{task.description}"),
                   TimeElapsedColumn(), console=err, transient=True)

    def watch(event: str, info: dict) -> None:
        if event == "start":
            state["running"] += 1
        elif event == "result":
            key = f"{info['plant']}/{info['algo']}"
            if info["score"] is not None and (best.get(key) is None or info["score"] > best[key]):
                best[key] = info["score"]
            best.setdefault(key, None)
        else:
            state["running"] = max(0, state["running"] - 1)
            state[{"done": "done", "stopped": "stopped", "error": "failed"}[event]] += 1
        finished = state["done"] + state["stopped"] + state["failed"]
        bar.update(task, completed=finished, description=line())

    with bar:
        task = bar.add_task(line(), total=total)
        record = run_sweep(config, watch=watch)
    counts: dict[str, int] = {}
    for item in record["trials"]:
        counts[item["status"]] = counts.get(item["status"], 0) + 1
    out.print(f"sweep: {len(record['trials'])} trials in {record['wall_s']:.0f} s ("
              + ", ".join(f"{n} {status}" for status, n in counts.items()) + f"); selected by {config.metric} on the bench's tests",
              highlight=False, markup=False, soft_wrap=True)
    for plant_name, algos in record["best"].items():
        for algo_name, chosen in algos.items():
            out.print(f"best {plant_name}/{algo_name}: {chosen['trial']} (score {chosen['score']:.4g}, "
                      f"{chosen['stable_fraction']:.0%} of its bench runs stable) -> {chosen['onnx']}",
                      highlight=False, markup=False, soft_wrap=True)
            if "selection" in chosen:
                picked = chosen["selection"]
                out.print(f"  --select-by {picked['criterion']}: step {picked['step']:,}, "
                          f"{'meets it' if picked['meets'] else 'shortfall %.3g' % picked['shortfall']}: {picked['summary']}",
                          highlight=False, markup=False, soft_wrap=True)
    missing = [f"{p}/{a}" for p in config.plants for a in config.algos if a not in record["best"].get(p, {})]
    err.print(f"sweep: {config.out / 'sweep.json'}", highlight=False, markup=False, soft_wrap=True)
    if missing:  # nothing to export for them: every trial failed, was stopped, or did not pass the bench's tests
        err.print(f"no trial of {', '.join(missing)} passed the bench's tests (sweep.json says why)", highlight=False, markup=False)
        raise typer.Exit(1)
