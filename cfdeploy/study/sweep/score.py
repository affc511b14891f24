"""A trial's score: its exported policy on its plant's bench tests, measured with the bench's own code."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from cfdeploy.study.bench import Job, bench_tests, run_job

LOWER_IS_BETTER = ("ISE", "ITAE", "IACE", "IACER", "t_s", "t_r", "e_ss", "M_p", "M_u")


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
