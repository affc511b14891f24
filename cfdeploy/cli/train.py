"""``cfdeploy train``: a stable-baselines3 training, exported to ONNX with its model card (the train extra)."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import List, Optional

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from cfdeploy.cli.app import app, err, error_line
from cfdeploy.runtime.errors import BadInput

# What the train extra installs (pyproject.toml), as the modules training imports.
TRAIN_EXTRA_MODULES = ("torch", "stable_baselines3", "gymnasium", "onnxscript")


def _missing_extra(name: str) -> BadInput:
    return BadInput(f"training needs the train extra (pip install -e '.[train]'): {name} is missing")


def require_train_extra() -> None:
    """BadInput naming the first module of the train extra that is not installed (found, not imported: cheap)."""
    for name in TRAIN_EXTRA_MODULES:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):  # a module half there (a spec-less stub): as good as missing
            found = False
        if not found:
            raise _missing_extra(name)


@app.command()
def train(
    plant: str = typer.Option(..., help="crazyflie, nmp, tms or auv"),
    algo: str = typer.Option(..., help="ddpg, td3, ppo or tdmpc2"),
    steps: Optional[int] = typer.Option(None, help="agent steps (default: 200,000, the study's; with --fast 30,000)"),
    fast: bool = typer.Option(False, "--fast", help="train in minutes: a decision every 40 ms, shaping, wide exploration, a gradient step every second decision (docs/training.md)"),
    action_repeat: int = typer.Option(1, help="the agent decides every this many control periods, its action held between (training only)"),
    seed: int = typer.Option(0, min=0, help="seed of the environment, the networks and the exploration"),
    out_dir: Path = typer.Option(Path("training"), "--out", help="where <algo>.onnx, its learning curve and config go"),
    fixed_reference: bool = typer.Option(False, "--fixed-reference", help="train on the benchmark step only (no random references)"),
    shaping: bool = typer.Option(False, "--shaping", help="add potential-based shaping (Phi = -the LQ value of the same cost): the same optimal policy, a denser signal"),
    ppo_initial_std: Optional[float] = typer.Option(None, help="PPO: initial exploration std, fraction of half the action range (default: std 1, stable-baselines3's)"),
    init: Optional[Path] = typer.Option(None, help="go on from a saved training (its <algo>.zip), on this command's environment"),
    exploration_std: Optional[float] = typer.Option(None, help="TD3, DDPG: exploration noise std, fraction of half the action range (default: 0.1 x half the range, in stable-baselines3's scaled space)"),
    vehicle: str = typer.Option("reduced", help="the Crazyflie: the paper's reduced model (reduced), or the realistic vehicle a flight meets (realistic), randomised per episode over its calibration's uncertainty"),
    calibration: Optional[List[Path]] = typer.Option(None, help="--vehicle realistic: its calibration JSON (default: sim/plants/calibrations/cf21plus_default.json); given more than once, each episode flies one of them ('default' names the shipped one)"),
    select_by: Optional[str] = typer.Option(None, help="measure the policy every --select-every steps and export the best: acceptance, study (the study's nominal bound), cost (the lowest training cost J on the nominal test) or flight (the Crazyflie's flight targets on the realistic vehicle of every --calibration)"),
    select_every: int = typer.Option(5000, help="--select-by: steps between the checkpoints measured"),
    until_met: bool = typer.Option(False, "--until-met", help="--select-by: stop at the first checkpoint that meets the criterion"),
    select_calibration: Optional[List[Path]] = typer.Option(None, help="--select-by flight: the calibrations of the vehicles dry-run (repeatable; 'default': the shipped one; default: the --calibration trained on)"),
    envs: int = typer.Option(1, "--envs", help="environments stepped side by side (DDPG, TD3, PPO): n transitions per collection step"),
    train_freq: int = typer.Option(1, help="TD3, DDPG: learn every this many collection steps"),
    gradient_steps: int = typer.Option(1, help="TD3, DDPG: gradient steps each time it learns (the study: 1 per environment step)"),
    warm_start: Optional[str] = typer.Option(None, help="begin where the LQI is (lqi): the actor (TD-MPC2: the policy prior) imitates it on the training environment, the critic learns with the actor held, then the training goes on (docs/training.md)"),
    warm_start_hold: Optional[int] = typer.Option(None, help="--warm-start: agent steps with the actor held (TD-MPC2: the prior still cloned) while the critic learns (default: 3,000)"),
    actor_lr: Optional[float] = typer.Option(None, help="the actor's learning rate (default: 1e-4, the study's)"),
    critic_lr: Optional[float] = typer.Option(None, help="the critic's learning rate (default: 1e-3, the study's)"),
) -> None:
    """Train a controller with stable-baselines3 and export it to ONNX with its model card (needs the train extra)."""
    require_train_extra()
    try:
        from cfdeploy.training.provenance import TrainingFailed
        from cfdeploy.training.settings import TrainSettings
        from cfdeploy.training.train import train as run_training
    except ImportError as exc:
        raise _missing_extra(exc.name or "a module") from None
    if steps is not None and steps < 1:
        raise BadInput(f"--steps must be at least 1, not {steps}")
    if action_repeat < 1:
        raise BadInput(f"--action-repeat must be at least 1, not {action_repeat}")
    env = {"random_references": not fixed_reference}
    if action_repeat != 1:
        env["action_repeat"] = action_repeat
    env.update(_vehicle_options(plant, vehicle, calibration))
    if shaping:
        env["shaping_discount"] = TrainSettings.gamma  # the agents' discount (TD-MPC2's too)
    if ppo_initial_std is not None and not ppo_initial_std > 0:
        raise BadInput(f"--ppo-initial-std must be > 0, not {ppo_initial_std}")
    if init is not None and not init.is_file():
        raise BadInput(f"--init: no saved training at {init}")
    if exploration_std is not None and not exploration_std > 0:
        raise BadInput(f"--exploration-std must be > 0, not {exploration_std}")
    for name, value in (("--actor-lr", actor_lr), ("--critic-lr", critic_lr)):
        if value is not None and not 0 < value < 1:
            raise BadInput(f"{name} must be between 0 and 1, not {value}")
    rates = {k: v for k, v in (("actor_lr", actor_lr), ("critic_lr", critic_lr)) if v is not None}
    settings = TrainSettings(plant=plant, algo=algo, steps=steps or 200_000, seed=seed, env=env, ppo_initial_std=ppo_initial_std,
                             exploration_std=exploration_std, n_envs=envs, train_freq=train_freq, gradient_steps=gradient_steps,
                             warm_start=_warm_start(warm_start, warm_start_hold),
                             **rates)
    if fast:
        from cfdeploy.training.settings import FAST

        settings = FAST.apply(settings, steps)

    # The bar starts with the training's first report: an error before it (an unknown plant) stays one line.
    bar = Progress(TextColumn(f"training {plant}/{algo}"), BarColumn(), TextColumn("{task.completed:,.0f}/{task.total:,.0f} steps"),
                   TimeRemainingColumn(), console=err)
    task = None

    def progress(done: int, total: int) -> None:
        nonlocal task
        if task is None:
            bar.start()
            task = bar.add_task("train", total=settings.steps)
        bar.update(task, completed=done)

    selection = None
    if until_met and select_by is None:
        raise BadInput("--until-met stops at a checkpoint that meets --select-by: give --select-by")
    if select_by is not None:
        from cfdeploy.training.selection import Selection

        if select_calibration and select_by != "flight":
            raise BadInput("--select-calibration is the flight criterion's: give it with --select-by flight")
        flown = _checked_calibrations(select_calibration, "--select-calibration") if select_calibration else _calibrations(calibration)
        selection = Selection(select_by, select_every, until_met=until_met, calibrations=flown)
        selection.check(plant, algo)

    def checkpoint(measured, best) -> None:
        where = "the warm start, not a candidate" if not measured.candidate else f"best so far: {best.step:,}"
        err.print(f"checkpoint {measured.step:,}: {measured.summary}  ({where})", highlight=False)

    try:
        result = run_training(settings, out_dir, progress=progress, selection=selection, checkpoint=checkpoint,
                              **({} if init is None else {"init": init}))
    except TrainingFailed as exc:
        error_line(str(exc))
        raise typer.Exit(1) from None
    except ImportError as exc:  # a package of the extra that is there but does not import
        if (exc.name or "").split(".")[0] not in TRAIN_EXTRA_MODULES:
            raise
        raise _missing_extra(exc.name) from None
    finally:
        if task is not None:
            bar.stop()
    err.print(f"trained in {result.wall_time_s:.0f} s; ONNX parity error {result.parity_error:.2g}")
    if selection is not None and (best := selection.best()) is not None:
        stopped = " (--until-met: stopped there)" if until_met and best.meets else ""
        err.print(f"exported the checkpoint of step {best.step:,}{stopped} ({'meets' if best.meets else 'best of'} --select-by {select_by}): "
                  f"{best.summary}", highlight=False)
    err.print(f"model: {result.onnx_path}  curve: {result.curve_path}  config: {result.config_path}")


def _warm_start(controller: str | None, hold_steps: int | None) -> dict | None:
    """``--warm-start`` and ``--warm-start-hold`` as TrainSettings takes them (WarmStart's fields; its default hold)."""
    if controller is None:
        if hold_steps is not None:
            raise BadInput("--warm-start-hold is the warm start's: give it with --warm-start lqi")
        return None
    return {"controller": controller, **({} if hold_steps is None else {"hold_steps": hold_steps})}


def _calibrations(given: list[Path] | None) -> list[str | None]:
    """``--calibration`` as given: file names, ``default`` (None) for the shipped one; [None] where none is given."""
    return [None if str(p) == "default" else str(p) for p in given] if given else [None]


def _checked_calibrations(given: list[Path] | None, option: str) -> list[str | None]:
    """``_calibrations(given)``, each file read: a bad one is one line naming ``option``."""
    from cfdeploy.training.vehicle_randomisation import read_calibration

    files = _calibrations(given)
    for path in files:
        try:
            read_calibration(path)
        except ValueError as exc:
            raise BadInput(f"{option}: {exc}") from None
    return files


def _vehicle_options(plant: str, vehicle: str, calibration: list[Path] | None) -> dict:
    """The environment's vehicle options, checked before any training starts (nothing for the reduced model)."""
    from cfdeploy.training.vehicle_randomisation import VEHICLES

    if vehicle not in VEHICLES:
        raise BadInput(f"--vehicle: unknown vehicle {vehicle!r}; choose one of {', '.join(VEHICLES)}")
    if vehicle == "reduced":
        if calibration is not None:
            raise BadInput("--calibration is the realistic vehicle's: give it with --vehicle realistic")
        return {}
    if plant != "crazyflie":
        raise BadInput(f"--vehicle realistic is the Crazyflie's; the {plant} plant has one model")
    files = _checked_calibrations(calibration, "--calibration")
    return {"vehicle": vehicle, "calibration": files[0] if len(files) == 1 else files}
