"""Inference latency of every shipped controller through the runtime the loop uses (OnnxController.act).

Prints p50, p99 and max per model over many calls with a realistic observation.
Target: p99 under 20 microseconds for the MLPs on a 2-core machine.

    python benchmarks/inference_latency.py [--calls 20000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from rich.console import Console
from rich.table import Table

from cfdeploy.controllers.onnx_policy import OnnxController
from cfdeploy.study.model_table import shipped_models
from sim.plants import PLANTS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=20000)
    args = parser.parse_args()
    table = Table(title=f"OnnxController.act latency, {args.calls} calls per model")
    for column in ("plant", "model", "p50 [us]", "p99 [us]", "max [us]"):
        table.add_column(column, justify="right")
    rng = np.random.default_rng(0)
    for plant, paths in shipped_models().items():
        spec = PLANTS[plant].spec
        for path in paths:
            controller = OnnxController(path, spec)
            n = len(controller.card.observations)
            observations = (rng.normal(size=(args.calls, n)) * abs(spec.step_reference)).tolist()
            for obs in observations[:1000]:
                controller.act(obs)
            times = np.empty(args.calls)
            clock = time.perf_counter_ns
            for i, obs in enumerate(observations):
                t0 = clock()
                controller.act(obs)
                times[i] = clock() - t0
            times /= 1e3
            table.add_row(plant, path.stem, f"{np.percentile(times, 50):.1f}", f"{np.percentile(times, 99):.1f}", f"{times.max():.0f}")
    Console(width=160).print(table)


if __name__ == "__main__":
    main()
