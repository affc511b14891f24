"""Training sweeps on Ray Tune: plants x algorithms x seeds x hyperparameters, the best chosen by the bench.

Each trial is one ``cfdeploy train`` run (``cfdeploy.training.train.train``, TD-MPC2
through the same entry) in its own directory, ``<out>/trials/<plant>-<algo>-seed<seed>-<id>/``:
its ONNX model with its card, its ``.train.json`` and its learning curve. The
trial then measures its exported policy on its plant's benchmark tests with
the bench's own code (``cfdeploy.study.bench``: ``bench_tests`` and ``run_job``,
the nominal and perturbed tests, the AUV's operational one, the Crazyflie's
realistic vehicle; a noisy test over ``eval_seeds`` seeds) and reports its
score: minus the mean, over those tests, of the selection metric (ISE by
default; lower is better), and the fraction of its runs the bench calls
stable. A trial with a run the loop stopped (diverged, faulted), or without
the metric on some run (a step that never settled has no t_s), is rejected.
The bench's tests rank controllers by what they do in closed loop, which the
training return (a discounted, clipped reward on random references) does not.

The best trial per plant and algorithm is the one with the most stable runs,
and among those the highest score; its files are copied to ``<out>/best/<plant>/``; ``<out>/sweep.json`` holds every
trial's settings, status and figures.

A grid (``grid``: a list of values per hyperparameter) runs as one Tune
experiment over every combination. A search (``search="optuna"``) runs one
experiment per plant, algorithm and seed, in which Optuna proposes ``trials``
settings from ``space`` (ranges per hyperparameter), told each trial's score.
Hopeless trials are stopped early (``early_stop``): ASHA, or the median
stopping rule, on the mean return of the last ten episodes, reported at every
episode's end, each (plant, algorithm) compared only with its own kind (returns
of different plants do not compare), and only where it has three trials or more. Ray is imported inside these functions only.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from cfdeploy.record import write_json
from cfdeploy.runtime.errors import BadInput
from cfdeploy.study.bench import Job, bench_tests, run_job
from cfdeploy.study.ray_engine import cluster_cpus, cpu_count, missing_extra, ray_session
from cfdeploy.training.config import TRAINING
from cfdeploy.training.selection import Selection
from cfdeploy.training.train import ALGORITHMS, FAST, TrainSettings, train

LOWER_IS_BETTER = ("ISE", "ITAE", "IACE", "IACER", "t_s", "t_r", "e_ss", "M_p", "M_u")
EARLY_STOPS = ("asha", "median", "none")
SEARCHES = ("optuna",)
MIN_TRIALS_TO_STOP = 3  # trials of one plant and algorithm before any is stopped early
NOT_HYPERPARAMETERS = ("plant", "algo", "steps", "seed", "env")


def hyperparameters() -> dict[str, str]:
    """The settings of ``TrainSettings`` a sweep may vary: name -> "int", "float" or "hidden"."""
    kinds = {}
    for f in dataclasses.fields(TrainSettings):
        if f.name in NOT_HYPERPARAMETERS:
            continue
        kinds[f.name] = "hidden" if "tuple" in str(f.type) else ("int" if str(f.type).startswith("int") else "float")
    return kinds


def _value(name: str, kind: str, text: str) -> Any:
    try:
        if kind == "hidden":
            value: Any = [int(n) for n in text.split("x")]
            ok = all(n > 0 for n in value)
        else:
            value = int(text) if kind == "int" else float(text)
            ok = math.isfinite(value) and value > 0 or (value == 0 and name in ("policy_noise", "noise_clip"))
    except ValueError:
        ok = False
    if not ok:
        what = "layer sizes like 64x64" if kind == "hidden" else ("a positive whole number" if kind == "int" else "a positive number")
        raise BadInput(f"--grid/--space {name}: {text!r} is not {what}")
    return value


def _known(name: str) -> str:
    kinds = hyperparameters()
    if name not in kinds:
        raise BadInput(f"unknown hyperparameter {name!r}; choose from {', '.join(kinds)}")
    return kinds[name]


def parse_grid(items: list[str]) -> dict[str, list[Any]]:
    """``["actor_lr=1e-4,3e-4", "hidden=64x64,128x128"]`` -> {name: [values]}; BadInput for a bad item."""
    grid: dict[str, list[Any]] = {}
    for item in items:
        name, sep, values = item.partition("=")
        name = name.strip()
        if not sep or not values.strip():
            raise BadInput(f"--grid {item!r}: write NAME=V1,V2 (e.g. actor_lr=1e-4,3e-4)")
        kind = _known(name)
        if name in grid:
            raise BadInput(f"--grid {name} is given twice")
        grid[name] = [_value(name, kind, v.strip()) for v in values.split(",") if v.strip()]
    return grid


def parse_space(items: list[str]) -> dict[str, tuple[float, float, bool]]:
    """``["actor_lr=1e-5:1e-3:log", "tau=0.001:0.02"]`` -> {name: (low, high, log)}; BadInput for a bad item."""
    space: dict[str, tuple[float, float, bool]] = {}
    for item in items:
        name, sep, spec = item.partition("=")
        name, parts = name.strip(), spec.split(":")
        if not sep or len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != "log"):
            raise BadInput(f"--space {item!r}: write NAME=LOW:HIGH or NAME=LOW:HIGH:log (e.g. actor_lr=1e-5:1e-3:log)")
        kind = _known(name)
        if kind == "hidden":
            raise BadInput(f"--space {name}: layer sizes are searched with --grid, not a range")
        low, high = (_value(name, kind, p.strip()) for p in parts[:2])
        if not low < high:
            raise BadInput(f"--space {name}: LOW {low:g} must be under HIGH {high:g}")
        space[name] = (low, high, len(parts) == 3)
    return space


@dataclass
class SweepConfig:
    plants: list[str]
    algos: list[str]
    out: Path
    seeds: int = 1
    steps: int = 200_000
    grid: dict[str, list[Any]] = field(default_factory=dict)
    search: str | None = None  # "optuna": a search over ``space`` instead of a grid
    trials: int = 8  # a search's trials per plant, algorithm and seed
    space: dict[str, tuple[float, float, bool]] = field(default_factory=dict)
    early_stop: str = "asha"
    grace_steps: int | None = None  # no trial is stopped before this many steps (default: a quarter of steps)
    metric: str = "ISE"
    eval_seeds: int = 2  # seeds of each noisy bench test in a trial's score
    address: str | None = None
    jobs: int = field(default_factory=cpu_count)  # trials at once (a local instance's CPUs)
    fast: bool = False  # every trial on cfdeploy train --fast's settings (what the grid or space sets wins)
    select_by: str | None = None  # every trial exports its best checkpoint by this criterion, which then ranks the trials
    select_every: int = 5000

    def check(self) -> None:
        """BadInput for anything a sweep cannot run, before Ray starts."""
        if not self.plants or not self.algos:
            raise BadInput("give at least one --plant and one --algo")
        for plant in self.plants:
            if plant not in TRAINING:
                raise BadInput(f"unknown plant {plant!r}; choose one of {', '.join(TRAINING)}")
        for algo in self.algos:
            if algo not in ALGORITHMS:
                raise BadInput(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGORITHMS)}")
        for name, value, least in (("--seeds", self.seeds, 1), ("--steps", self.steps, 1), ("--trials", self.trials, 1),
                                   ("--jobs", self.jobs, 1), ("--eval-seeds", self.eval_seeds, 1)):
            if value < least:
                raise BadInput(f"{name} must be {least} or more, not {value}")
        if self.metric not in LOWER_IS_BETTER:
            raise BadInput(f"--select {self.metric!r}: choose one of {', '.join(LOWER_IS_BETTER)} (lower is better)")
        if self.early_stop not in EARLY_STOPS:
            raise BadInput(f"--early-stop {self.early_stop!r}: choose one of {', '.join(EARLY_STOPS)}")
        if self.search is not None and self.search not in SEARCHES:
            raise BadInput(f"--search {self.search!r}: choose one of {', '.join(SEARCHES)}")
        if self.search is not None and not self.space:
            raise BadInput("--search needs at least one --space NAME=LOW:HIGH[:log]")
        if self.search is None and self.space:
            raise BadInput("--space is a search's: give --search optuna with it")
        if self.search is not None and self.grid:
            raise BadInput("--grid and --search: choose one (a search samples its --space)")
        if self.select_by is not None:
            for plant in self.plants:
                for algo in self.algos:
                    Selection(self.select_by, self.select_every).check(plant, algo)
        if self.grace_steps is not None and not 0 < self.grace_steps <= self.steps:
            raise BadInput(f"--grace must be between 1 and --steps ({self.steps}), not {self.grace_steps}")

    def grace(self) -> int:
        return self.grace_steps or max(1, self.steps // 4)


# -- one trial (in a Ray worker) ----------------------------------------------------------------------


def score_policy(onnx: Path, plant: str, algo: str, metric: str, eval_seeds: int) -> dict[str, Any]:
    """The exported policy on its plant's bench tests: per test the mean of ``metric`` and the stable runs; the score.

    Rejected: a run the loop stopped (the output diverged, the policy faulted) or one without the metric.
    A run that completed but that the bench calls not stable (its error's oscillation grows in the last
    segment) is counted in ``stable_fraction``, which ranks before the score.
    """
    figures: dict[str, dict[str, Any]] = {}
    rejected = None
    stable_runs = runs = 0
    for test in bench_tests(plant):
        values, stable = [], 0
        seeds = range(eval_seeds) if test.noisy else range(1)
        for seed in seeds:
            run = run_job(Job("run", test, algo, str(onnx), seed))
            value = (run.get("overall") or {}).get(metric)
            stable += bool(run.get("stable"))
            if run.get("status") != "complete":
                rejected = rejected or f"{test.key} seed {seed}: the run stopped ({run.get('status')})"
            elif value is None or not math.isfinite(value):
                rejected = rejected or f"{test.key} seed {seed}: no {metric}"
            else:
                values.append(float(value))
        figures[test.key] = {metric: (sum(values) / len(values)) if values else None, "stable": [stable, len(seeds)]}
        stable_runs, runs = stable_runs + stable, runs + len(seeds)
    score = None if rejected else -sum(f[metric] for f in figures.values()) / len(figures)
    return {"score": score, "stable_fraction": stable_runs / runs, "rejected": rejected, "tests": figures}


def trial_name(config: dict[str, Any], trial_id: str) -> str:
    return f"{config['plant']}-{config['algo']}-seed{config['seed']}-{trial_id}"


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


# -- the experiments (in the driver) ------------------------------------------------------------------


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


def total_trials(config: SweepConfig) -> int:
    if config.search is not None:
        return len(config.plants) * len(config.algos) * config.seeds * config.trials
    return len(config.plants) * len(config.algos) * config.seeds * max(1, math.prod(len(v) for v in config.grid.values()))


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
        trials = [_trial_record(result) for grid in grids for result in grid]
    record = {"config": _config_record(config), "wall_s": time.perf_counter() - started, "trials": trials,
              "best": _export_best(trials, config.out / "best")}
    write_json(config.out / "sweep.json", record)
    return record


def _trial_record(result: Any) -> dict[str, Any]:
    trial_config = result.config
    metrics = result.metrics or {}
    trial_id = metrics.get("trial_id", "")
    trial_dir = Path(trial_config["out"]) / "trials" / trial_name(trial_config, trial_id)
    scored = json.loads((trial_dir / "score.json").read_text()) if (trial_dir / "score.json").is_file() else None
    if result.error is not None:
        status = "failed"
    elif scored is None:
        status = "stopped early"
    else:
        status = "rejected" if scored["score"] is None else "done"
    item = {"trial": trial_dir.name, "status": status, "plant": trial_config["plant"], "algo": trial_config["algo"],
            "seed": trial_config["seed"], "steps": trial_config["steps"], "hyperparameters": trial_config["hyper"],
            "timesteps_reached": trial_config["steps"] if scored else metrics.get("timesteps"), "dir": str(trial_dir)}
    if scored is None:
        item["last_mean_return"] = metrics.get("mean_return")  # what it was stopped on
    if result.error is not None:
        item["error"] = " ".join(str(result.error).split())[-500:]
    if scored is not None:
        item.update({k: scored[k] for k in ("score", "stable_fraction", "rejected", "tests", "final_mean_return", "train_wall_s",
                                            "wall_s", "ray")})
        if "selection" in scored:
            item["selection"] = scored["selection"]
    return item


def _export_best(trials: list[dict[str, Any]], best_dir: Path) -> dict[str, dict[str, Any]]:
    """Per plant and algorithm (after the --select-by shortfall, where given) the most stable runs, then the highest score
    (then the lowest seed); copied to best/<plant>/."""
    best: dict[str, dict[str, Any]] = {}
    # With --select-by, the criterion's shortfall of each trial's exported checkpoint ranks first.
    ranked = sorted((t for t in trials if t["status"] == "done"),
                    key=lambda t: ((t.get("selection") or {}).get("shortfall", 0.0), -t["stable_fraction"], -t["score"], t["seed"], t["trial"]))
    for item in ranked:
        if item["algo"] in best.get(item["plant"], {}):
            continue
        target = best_dir / item["plant"]
        target.mkdir(parents=True, exist_ok=True)
        for path in Path(item["dir"]).glob(f"{item['algo']}.*"):
            shutil.copy2(path, target / path.name)
        best.setdefault(item["plant"], {})[item["algo"]] = {"trial": item["trial"], "score": item["score"],
                                                          "stable_fraction": item["stable_fraction"],
                                                          **({"selection": item["selection"]} if "selection" in item else {}),
                                                          "onnx": str(target / f"{item['algo']}.onnx")}
    return best


def _config_record(config: SweepConfig) -> dict[str, Any]:
    data = dataclasses.asdict(config)
    data["out"] = str(config.out)
    data["space"] = {k: {"low": lo, "high": hi, "log": log} for k, (lo, hi, log) in config.space.items()}
    data["selection"] = ((f"the lowest --select-by {config.select_by} shortfall of the trial's exported checkpoint, then " if config.select_by else "")
                         + f"the most stable bench runs, then the highest score = -(mean over the plant's bench tests of {config.metric}); "
                         "a trial with a run that diverged or faulted is rejected")
    return data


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
