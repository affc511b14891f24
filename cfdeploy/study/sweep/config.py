"""What a sweep is asked to run, checked before Ray starts."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cfdeploy.runtime.errors import BadInput
from cfdeploy.study.ray_engine import cpu_count
from cfdeploy.study.sweep.score import LOWER_IS_BETTER
from cfdeploy.training.config import TRAINING
from cfdeploy.training.selection import Selection
from cfdeploy.training.settings import ALGORITHMS

EARLY_STOPS = ("asha", "median", "none")
SEARCHES = ("optuna",)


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

def total_trials(config: SweepConfig) -> int:
    if config.search is not None:
        return len(config.plants) * len(config.algos) * config.seeds * config.trials
    return len(config.plants) * len(config.algos) * config.seeds * max(1, math.prod(len(v) for v in config.grid.values()))
