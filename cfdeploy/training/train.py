"""Train DDPG, TD3 or PPO (stable-baselines3) on a plant's environment, then export it to ONNX with its card.

TD-MPC2 goes through the same entry (:mod:`cfdeploy.training.tdmpc2.train`). The settings are
:mod:`cfdeploy.training.settings`'s, the models :mod:`cfdeploy.training.sb3_models`'s; a training here
checks what it is asked, builds its model, optionally warm-starts it, learns (measuring checkpoints where
a selection asks), records, and exports with the parity gate.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cfdeploy.runtime.errors import BadInput
from cfdeploy.training.export import ExportFailed, export_policy
from cfdeploy.training.provenance import TrainingFailed, code_version, plot_curve
from cfdeploy.training.sb3_models import algorithm_class, continued_model, new_model, training_env
from cfdeploy.training.selection import Evaluation, Selection
from cfdeploy.training.settings import ALGORITHMS, TrainSettings
from cfdeploy.training.warm_start import WarmStart, warm_start


@dataclass
class TrainResult:
    onnx_path: Path
    config_path: Path
    curve_path: Path
    wall_time_s: float
    parity_error: float


def train(settings: TrainSettings, out_dir: Path, progress: Callable[[int, int], None] | None = None,
          init: Path | None = None, episodes: Callable[[int, float], None] | None = None,
          selection: Selection | None = None,
          checkpoint: Callable[[Evaluation, Evaluation], None] | None = None) -> TrainResult:
    """Train, save the learning curve and the config, export to ONNX with parity gate; returns the paths.

    ``init``: a training saved by this function (its ``<algo>.zip``) to go on
    from, on this training's environment; the record says so (``continued_from``).
    ``progress(done, total)``: every 500 steps; ``episodes(done, mean_return)``: at
    the end of every episode, with the mean return of the last ten (what a
    sweep's early stopping reads).
    ``selection``: measure the policy every ``selection.every`` steps and at
    the end, and export the best (:mod:`cfdeploy.training.selection`);
    ``checkpoint(measured, best)`` after each.
    """
    settings.check()
    if selection is not None:
        selection.check(settings.plant, settings.algo)
    warm = _warm_start_asked(settings, init, selection)
    if settings.algo == "tdmpc2":
        from cfdeploy.training.tdmpc2.train import train_tdmpc2  # torch, at its top

        result = train_tdmpc2(settings, out_dir, progress=progress, init=init, episodes=episodes)
        return TrainResult(result.onnx_path, result.config_path, result.curve_path, result.wall_time_s, result.parity_error)
    return _train_sb3(settings, Path(out_dir), progress, init, episodes, selection, checkpoint, warm)


def _warm_start_asked(settings: TrainSettings, init: Path | None, selection: Selection | None) -> WarmStart | None:
    """The warm start the settings ask for, checked against the algorithm, ``init`` and the selection; None: none."""
    if settings.warm_start is None:
        return None
    try:
        warm = WarmStart(**settings.warm_start)
    except TypeError as exc:
        raise BadInput(f"--warm-start: {exc}") from None
    warm.check(settings.algo)
    if init is not None:
        raise BadInput("--warm-start begins a training; --init goes on from one: give one of the two")
    if selection is not None and warm.hold_steps >= settings.steps:
        raise BadInput(f"--warm-start-hold {warm.hold_steps} holds the actor for the whole training ({settings.steps} steps): "
                       "--select-by would have no checkpoint of a trained actor to export")
    return warm


@dataclass
class _Curve:
    """The learning curve: the step at each episode's end and the episode's return."""

    steps: list[int] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)

    def mean_return(self) -> float | None:
        """The mean return of the last ten episodes (None before the first)."""
        return float(np.mean(self.returns[-10:])) if self.returns else None


@dataclass
class _Checkpoints:
    """``--select-by``: each checkpoint exported, measured by the selection, and its model kept where it is the best."""

    selection: Selection
    model: Any
    export_env: Any
    out_dir: Path
    algo: str
    plant: str
    warm: WarmStart | None
    checkpoint: Callable[[Evaluation, Evaluation], None] | None

    def measure(self, step: int) -> bool:
        """Export the policy as it is now, measure it, and keep its model where it is the best so far.

        A warm start's policy, before the training has moved its actor (step 0 and the hold), is measured and
        recorded but is not a candidate: what is exported is what the algorithm made of it.
        """
        candidate = self.warm is None or step > self.warm.hold_steps
        folder = self.out_dir / "checkpoints"
        folder.mkdir(exist_ok=True)
        path = folder / f"{self.algo}-{step:07d}.onnx"
        try:
            export_policy(self.model, self.export_env, path, {"algorithm": self.algo, "checkpoint_step": step})
        except ExportFailed:
            return False  # a checkpoint that does not export is not a candidate
        measured = self.selection.measure(path, self.plant, self.algo, step, candidate=candidate)
        best = self.selection.best()
        if best is measured:
            self.model.save(self.out_dir / f"{self.algo}.zip")
        if self.checkpoint is not None:
            self.checkpoint(measured, best)
        return measured.meets

    def best_model(self, steps: int, stopped_at: int | None, training_record: dict[str, Any]) -> Any:
        """After the learning: the last model saved and measured, the selection recorded, the best model loaded."""
        self.model.save(self.out_dir / f"{self.algo}.last.zip")  # the last policy is a candidate as well
        if stopped_at is None:
            self.measure(steps)
        best = self.selection.best()
        if best is None:
            raise TrainingFailed(f"no checkpoint of {self.out_dir} could be exported; the last model is "
                                 f"{self.out_dir / (self.algo + '.last.zip')}")
        training_record["selection"] = {**self.selection.record(), "stopped_at": stopped_at}
        if best.step != (stopped_at if stopped_at is not None else steps):
            return algorithm_class(self.algo).load(str(self.out_dir / f"{self.algo}.zip"), device="cpu")
        return self.model


def _train_sb3(settings: TrainSettings, out_dir: Path, progress: Callable[[int, int], None] | None, init: Path | None,
               episodes: Callable[[int, float], None] | None, selection: Selection | None,
               checkpoint: Callable[[Evaluation, Evaluation], None] | None, warm: WarmStart | None) -> TrainResult:
    """DDPG, TD3 or PPO: the model, its warm start, the learning, the record and the export."""
    import stable_baselines3  # the train extra
    import torch

    from cfdeploy.training.envs import EnvOptions, PlantEnv  # gymnasium: the train extra

    torch.set_num_threads(1)
    out_dir.mkdir(parents=True, exist_ok=True)
    env_options = EnvOptions(**settings.env)
    env = training_env(settings, env_options)
    model = new_model(settings, env) if init is None else continued_model(settings, env, Path(init))
    algo = settings.algo
    export_env = PlantEnv(settings.plant, env_options)  # every export's parity rollouts (each reseeds it)
    checkpoints = None if selection is None else _Checkpoints(selection, model, export_env, out_dir, algo, settings.plant, warm,
                                                              checkpoint)
    warm_record = None
    if warm is not None:
        t_warm = time.perf_counter()
        warm_record = warm_start(model, PlantEnv(settings.plant, env_options), warm, algo, settings.gamma, settings.seed)
        warm_record["pretraining_s"] = round(time.perf_counter() - t_warm, 1)  # not in wall_time_s (the training proper)
        if checkpoints is not None:
            checkpoints.measure(0)  # what the training begins from: recorded, never exported

    curve = _Curve()
    t0 = time.perf_counter()
    stopped_at = _learn(model, settings, curve, progress, episodes, checkpoints)
    wall = time.perf_counter() - t0
    steps = stopped_at if stopped_at is not None else settings.steps
    if progress is not None:
        progress(steps, settings.steps)
    curve_path = out_dir / f"{algo}.curve.png"
    plot_curve(curve_path, curve.steps, curve.returns, f"{settings.plant} / {algo}: learning curve")
    training_record = {
        "algorithm": algo,
        "library": f"stable-baselines3 {stable_baselines3.__version__}",
        "torch": torch.__version__,
        "steps": steps,
        "seed": settings.seed,
        "wall_time_s": round(wall, 1),
        "code_version": code_version(),
        **({} if init is None else {"continued_from": _previous_record(Path(init))}),
        **({} if warm_record is None else {"warm_start": warm_record}),
        "settings": {**asdict(settings), "batch_size": settings.resolved_batch(), "hidden": list(settings.hidden)},
        "episodes": len(curve.returns),
        "final_mean_return": curve.mean_return(),
        **env.envs[0].unwrapped.vehicle_record(),
    }
    if checkpoints is None:
        # Save the trained model first: a failed export must not lose the training.
        model.save(out_dir / f"{algo}.zip")
    else:
        model = checkpoints.best_model(settings.steps, stopped_at, training_record)
    record = {**training_record, "curve": [curve.steps, curve.returns]}
    config_path = out_dir / f"{algo}.train.json"
    config_path.write_text(json.dumps(record, indent=1) + "\n")  # the record before the export, which may fail
    onnx_path, parity = _export_recorded(model, export_env, out_dir / f"{algo}.zip", training_record, record)
    return TrainResult(onnx_path, config_path, curve_path, wall, parity)


def _learn(model: Any, settings: TrainSettings, curve: _Curve, progress: Callable[[int, int], None] | None,
           episodes: Callable[[int, float], None] | None, checkpoints: _Checkpoints | None) -> int | None:
    """``model.learn`` over the settings' steps, keeping the curve and measuring checkpoints on the way.

    Returns the step at which ``--until-met`` stopped it (None: it ran every step).
    """
    from stable_baselines3.common.callbacks import BaseCallback

    stopped_at: list[int] = []
    every = checkpoints.selection.every if checkpoints is not None else None

    class Record(BaseCallback):
        reported = 0
        next_checkpoint = every

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                if "episode" in info:
                    curve.steps.append(self.num_timesteps)
                    curve.returns.append(float(info["episode"]["r"]))
                    if episodes is not None:
                        episodes(self.num_timesteps, float(np.mean(curve.returns[-10:])))
            if progress is not None and self.num_timesteps // 500 > self.reported:
                self.reported = self.num_timesteps // 500
                progress(self.num_timesteps, settings.steps)
            if self.next_checkpoint is not None and self.num_timesteps >= self.next_checkpoint and self.num_timesteps < settings.steps:
                self.next_checkpoint += every
                if checkpoints.measure(self.num_timesteps) and checkpoints.selection.until_met:
                    stopped_at.append(self.num_timesteps)
                    return False  # --until-met: this one will do
            return True

    model.learn(total_timesteps=settings.steps, callback=Record())
    return stopped_at[0] if stopped_at else None


def _export_recorded(model: Any, env: Any, zip_path: Path, training_record: dict[str, Any],
                     record: dict[str, Any]) -> tuple[Path, float]:
    """Export the model saved at ``zip_path`` beside it with its card, and write its record with the parity error.

    Returns the ONNX path and the parity error; a failed export is a ``TrainingFailed`` that names the model it
    leaves (``zip_path``).
    """
    config_path = zip_path.with_suffix(".train.json")
    onnx_path = zip_path.with_suffix(".onnx")
    try:
        parity = export_policy(model, env, onnx_path, training_record)
    except ExportFailed as exc:
        raise TrainingFailed(f"export of {zip_path} failed: {exc}") from None
    record["parity_max_abs_error"] = parity
    config_path.write_text(json.dumps(record, indent=1) + "\n")
    return onnx_path, parity


def _previous_record(zip_path: Path) -> dict[str, Any]:
    """What the model table shows of the training gone on from: its steps, seed and wall time."""
    record_path = zip_path.with_suffix(".train.json")
    record = json.loads(record_path.read_text()) if record_path.is_file() else {}
    return {"checkpoint": zip_path.name, **{k: record.get(k) for k in ("steps", "seed", "wall_time_s", "continued_from")}}


def export_saved(zip_path: Path) -> TrainResult:
    """Export a training saved by :func:`train` again (its ``<algo>.zip`` and ``<algo>.train.json``), beside it.

    A training whose export failed keeps its model; this exports it once the
    cause is mended, with the card the training would have written.
    """
    zip_path = Path(zip_path)
    config_path = zip_path.with_suffix(".train.json")
    if not zip_path.is_file():
        raise BadInput(f"{zip_path}: no such saved training")
    try:
        record = json.loads(config_path.read_text())
        algo, settings = record["algorithm"], record["settings"]
        plant, env = settings["plant"], settings.get("env", {})
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BadInput(f"{config_path}: not the training record of {zip_path.name} ({exc.__class__.__name__}: {exc})") from None
    if algo not in ALGORITHMS or algo == "tdmpc2":
        raise BadInput(f"{config_path}: algorithm {algo!r} is not a stable-baselines3 training")
    from cfdeploy.training.envs import EnvOptions, PlantEnv  # gymnasium: the train extra

    try:
        model = algorithm_class(algo).load(str(zip_path), device="cpu")
    except Exception as exc:  # a zip that stable-baselines3 cannot read: corrupt, or another library's
        raise BadInput(f"{zip_path}: stable-baselines3 cannot load it ({exc.__class__.__name__}: {exc})") from None
    training_record = {k: v for k, v in record.items() if k not in ("curve", "parity_max_abs_error")}
    onnx_path, parity = _export_recorded(model, PlantEnv(plant, EnvOptions(**env)), zip_path, training_record, record)
    curve_path = zip_path.with_suffix(".curve.png")
    return TrainResult(onnx_path, config_path, curve_path, float(record.get("wall_time_s", 0.0)), parity)
