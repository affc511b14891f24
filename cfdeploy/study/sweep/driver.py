"""The sweep on Ray Tune: one trial in a worker, the experiments, their schedulers and searcher, and the driver's loop.

Ray, Tune and Optuna are imported inside these functions only: the sweep extra.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Callable

from cfdeploy.record import write_json
from cfdeploy.study.ray_engine import cluster_cpus, missing_extra, ray_session
from cfdeploy.study.sweep.config import SweepConfig, total_trials
from cfdeploy.study.sweep.score import score_policy
from cfdeploy.study.sweep.space import hyperparameters
from cfdeploy.study.sweep.trials import config_record, export_best, trial_name, trial_record
from cfdeploy.training.selection import Selection
from cfdeploy.training.settings import FAST, TrainSettings
from cfdeploy.training.train import train

MIN_TRIALS_TO_STOP = 3  # trials of one plant and algorithm before any is stopped early


def run_trial(config: dict[str, Any]) -> None:
    """One trial: train, export, score on the bench's tests; reports to Tune as it goes (a Tune function trainable)."""
    import ray
    from ray import tune

    trial_dir = Path(config["out"]) / "trials" / trial_name(config, tune.get_context().get_trial_id())
    steps = config["steps"]
    hyper = {k: (tuple(v) if k == "hidden" else v) for k, v in config["hyper"].items()}
    settings = TrainSettings(plant=config["plant"], algo=config["algo"], steps=steps, seed=config["seed"],
                             env={"random_references": True}, **hyper)
    if config.get("fast"):
        settings = FAST.apply(settings, steps)
    selection = None
    if config.get("select_by"):
        selection = Selection(config["select_by"], config["select_every"])

    def episodes(done: int, mean_return: float) -> None:
        if done < steps:  # the last report is the score's: no scheduler stops a trial at its end
            tune.report({"timesteps": done, "mean_return": mean_return, "score": math.nan})

    started = time.perf_counter()
    result = train(settings, trial_dir, episodes=episodes, selection=selection)
    record = json.loads(result.config_path.read_text())
    scored = score_policy(result.onnx_path, config["plant"], config["algo"], config["metric"], config["eval_seeds"])
    if selection is not None and (best := selection.best()) is not None:
        scored["selection"] = {"criterion": selection.criterion, "step": best.step, "shortfall": best.shortfall,
                               "meets": best.meets, "summary": best.summary}
    summary = {"trial_dir": str(trial_dir), "onnx": str(result.onnx_path), "final_mean_return": record.get("final_mean_return"),
               "train_wall_s": result.wall_time_s, "wall_s": time.perf_counter() - started,
               "ray": {"cluster": ray.get_runtime_context().gcs_address, "node": ray.get_runtime_context().get_node_id()}, **scored}
    (trial_dir / "score.json").write_text(json.dumps(summary, indent=1) + "\n")
    score = scored["score"] if scored["score"] is not None else -math.inf
    tune.report({"score": score, "final_mean_return": record.get("final_mean_return") or math.nan, "scored": 1})

def _per_group_scheduler(config: SweepConfig):
    """A scheduler that stops hopeless trials, each (plant, algorithm) judged against its own kind only.

    None is stopped where a plant and algorithm have fewer than ``MIN_TRIALS_TO_STOP`` trials: halving a pair
    stops whichever seed starts slower, which says nothing of its hopes.
    """
    from ray.tune.schedulers import ASHAScheduler, FIFOScheduler, MedianStoppingRule

    def make():
        if config.early_stop == "asha":
            return ASHAScheduler(time_attr="timesteps", metric="mean_return", mode="max", max_t=config.steps,
                                 grace_period=config.grace(), reduction_factor=2)
        return MedianStoppingRule(time_attr="timesteps", metric="mean_return", mode="max", grace_period=config.grace(),
                                  min_samples_required=3)

    class PerGroup(FIFOScheduler):
        def __init__(self):
            super().__init__()
            self.groups: dict[tuple[str, str], Any] = {}

        def _of(self, trial):
            key = (trial.config["plant"], trial.config["algo"])
            return self.groups.setdefault(key, make())

        def set_search_properties(self, metric, mode, **spec) -> bool:
            return True

        def on_trial_add(self, tune_controller, trial):
            self._of(trial).on_trial_add(tune_controller, trial)

        def on_trial_error(self, tune_controller, trial):
            self._of(trial).on_trial_error(tune_controller, trial)

        def on_trial_result(self, tune_controller, trial, result):
            return self._of(trial).on_trial_result(tune_controller, trial, result)

        def on_trial_complete(self, tune_controller, trial, result):
            self._of(trial).on_trial_complete(tune_controller, trial, result)

        def on_trial_remove(self, tune_controller, trial):
            self._of(trial).on_trial_remove(tune_controller, trial)

        def debug_string(self) -> str:
            return "; ".join(f"{p}/{a}: {s.debug_string()}" for (p, a), s in self.groups.items())

    per_group = total_trials(config) // (len(config.plants) * len(config.algos))
    return FIFOScheduler() if config.early_stop == "none" or per_group < MIN_TRIALS_TO_STOP else PerGroup()

def _searcher(concurrent: int):
    """Optuna over the experiment's ``hyper`` ranges, told each trial's final score only (early stopping is the scheduler's)."""
    import optuna
    from ray.tune.search import ConcurrencyLimiter
    from ray.tune.search.optuna import OptunaSearch

    optuna.logging.set_verbosity(optuna.logging.WARNING)  # the terminal is the sweep's

    class FinalScoreOptuna(OptunaSearch):
        def on_trial_result(self, trial_id, result):  # intermediate results carry no score
            return None

    return ConcurrencyLimiter(FinalScoreOptuna(metric="score", mode="max", seed=0), max_concurrent=concurrent)

def _ranges(config: SweepConfig) -> dict[str, Any]:
    from ray import tune

    space = {}
    for name, (low, high, log) in config.space.items():
        if hyperparameters()[name] == "int":
            space[name] = tune.lograndint(int(low), int(high) + 1) if log else tune.randint(int(low), int(high) + 1)
        else:
            space[name] = tune.loguniform(low, high) if log else tune.uniform(low, high)
    return space

def _fixed(config: SweepConfig) -> dict[str, Any]:
    return {"out": str(config.out), "steps": config.steps, "metric": config.metric, "eval_seeds": config.eval_seeds,
            "fast": config.fast, "select_by": config.select_by, "select_every": config.select_every}

def experiments(config: SweepConfig) -> list[tuple[dict[str, Any], int]]:
    """The Tune experiments of the sweep: (param_space, samples); a grid is one, a search one per plant, algorithm and seed."""
    from ray import tune

    if config.search is None:
        combos = [dict(zip(config.grid, values)) for values in itertools.product(*config.grid.values())] or [{}]
        space = {**_fixed(config), "plant": tune.grid_search(config.plants), "algo": tune.grid_search(config.algos),
                 "seed": tune.grid_search(list(range(config.seeds))), "hyper": tune.grid_search(combos)}
        return [(space, 1)]
    return [({**_fixed(config), "plant": plant, "algo": algo, "seed": seed, "hyper": _ranges(config)}, config.trials)
            for plant in config.plants for algo in config.algos for seed in range(config.seeds)]

def run_sweep(config: SweepConfig, watch: Callable[[str, dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run the sweep; returns sweep.json's content (also written to ``<out>/sweep.json``), the best trials copied.

    ``watch(event, info)``: "start", "result" (a scored trial), "stopped" (early), "error", "done", from the driver.
    """
    config.check()
    config.out = Path(config.out).resolve()
    config.out.mkdir(parents=True, exist_ok=True)
    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"  # Tune's older reporter, silent at verbose 0: the terminal is the CLI's
    started = time.perf_counter()
    # Tune's own records, without its TensorBoard logger (which complains of every NaN score of a report in progress).
    os.environ["TUNE_DISABLE_AUTO_CALLBACK_LOGGERS"] = "1"
    with ray_session(config.address, cpus=config.jobs) as ray:
        try:
            from ray import tune
            from ray.tune.logger import CSVLoggerCallback, JsonLoggerCallback
        except ImportError as exc:  # ray without its tune extra's packages
            raise missing_extra(f"ray[tune] ({exc.name or exc})") from None

        concurrent = config.jobs if config.address is None else min(config.jobs, cluster_cpus(ray))
        callbacks = [JsonLoggerCallback(), CSVLoggerCallback(), *([_watch_callback(watch)] if watch is not None else [])]
        grids = []
        for i, (space, samples) in enumerate(experiments(config)):
            tuner = tune.Tuner(
                tune.with_resources(run_trial, {"cpu": 1}), param_space=space,
                tune_config=tune.TuneConfig(num_samples=samples, scheduler=_per_group_scheduler(config),
                                            search_alg=_searcher(concurrent) if config.search else None,
                                            max_concurrent_trials=concurrent if config.search is None else None),
                run_config=tune.RunConfig(name=f"experiment{i}", storage_path=str(config.out / "tune"), verbose=0,
                                          callbacks=callbacks),
            )
            grids.append(tuner.fit())
        trials = [trial_record(result) for grid in grids for result in grid]
    record = {"config": config_record(config), "wall_s": time.perf_counter() - started, "trials": trials,
              "best": export_best(trials, config.out / "best")}
    write_json(config.out / "sweep.json", record)
    return record

def _watch_callback(watch: Callable[[str, dict[str, Any]], None]) -> Any:
    """A Tune callback (in the driver) that tells ``watch`` what happens to each trial.

    Tune pickles its run configuration (to resume an experiment); the terminal
    behind ``watch`` does not pickle, and a resumed sweep has a terminal of its
    own, so a pickled one watches nothing.
    """
    from ray.tune import Callback

    def name(trial) -> str:
        return trial_name(trial.config, trial.trial_id)

    def nothing(event: str, info: dict[str, Any]) -> None:
        return None

    class Watch(Callback):
        def __init__(self, watch):
            self.watch = watch

        def __getstate__(self):
            return {}

        def __setstate__(self, state):
            self.watch = nothing

        def on_trial_start(self, iteration, trials, trial, **info):
            self.watch("start", {"trial": name(trial)})

        def on_trial_result(self, iteration, trials, trial, result, **info):
            if result.get("scored"):
                score = result.get("score")
                self.watch("result", {"trial": name(trial), "plant": trial.config["plant"], "algo": trial.config["algo"],
                                      "score": score if score is not None and math.isfinite(score) else None})

        def on_trial_complete(self, iteration, trials, trial, **info):
            self.watch("done" if (trial.last_result or {}).get("scored") else "stopped", {"trial": name(trial)})

        def on_trial_error(self, iteration, trials, trial, **info):
            self.watch("error", {"trial": name(trial)})

    return Watch(watch)
