"""TD-MPC2 planning latency through the runtime the loop uses (PlannerController.act: noise drawn, graph run).

At the shipped sizes (cfdeploy.training.tdmpc2.TdMpc2Sizes) and at the paper's
default sizes, each exported from an untrained model of that size (latency
does not depend on the weights), plus every shipped tdmpc2 model. Target: p99
under 5 ms at the shipped sizes on a 2-core machine, so the planner fits a
100 Hz loop with room to spare.

    python benchmarks/planner_latency.py [--calls 2000] [--paper-calls 20]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from cfdeploy.controllers.load import load_policy
from cfdeploy.controllers.planner import PlannerController
from cfdeploy.study.model_table import shipped_models
from sim.plants import PLANTS


def untrained(sizes, plant: str, out: Path) -> Path:
    """An untrained TD-MPC2 of ``sizes`` for ``plant``, exported as the shipped ones are."""
    import torch

    from cfdeploy.training.envs import PlantEnv
    from cfdeploy.training.tdmpc2 import Agent, TdMpc2Training, settings_record
    from cfdeploy.training.tdmpc2.export import export_tdmpc2

    torch.manual_seed(0)
    env = PlantEnv(plant)
    agent = Agent(env.observation_space.shape[0], 1, sizes, TdMpc2Training())
    path = out / "tdmpc2.onnx"
    import cfdeploy.training.tdmpc2.export as tt

    tt.PRIOR_PARITY_SAMPLES, tt.PLANNER_PARITY_SAMPLES = 200, 5  # timing, not parity, is measured here
    export_tdmpc2(agent, env, path, {"algorithm": "tdmpc2", "settings": settings_record(sizes, TdMpc2Training())})
    return path


def time_planner(controller: PlannerController, calls: int, rng: np.random.Generator) -> np.ndarray:
    n = len(controller.card.observations)
    observations = (rng.normal(size=(calls + 20, n)) * 0.3).tolist()
    for obs in observations[:20]:
        controller.act(obs)
    times = np.empty(calls)
    clock = time.perf_counter_ns
    for i, obs in enumerate(observations[20:]):
        t0 = clock()
        controller.act(obs)
        times[i] = clock() - t0
    return times / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--paper-calls", type=int, default=20)
    args = parser.parse_args()
    from cfdeploy.training.tdmpc2 import PAPER_SIZES, TdMpc2Sizes

    rng = np.random.default_rng(0)
    table = Table(title="TD-MPC2 planning step latency (PlannerController.act)")
    for column in ("model", "latent/hidden", "samples x iterations", "calls", "p50 (ms)", "p99 (ms)", "max (ms)"):
        table.add_column(column, justify="right")

    def row(label: str, controller: PlannerController, calls: int) -> None:
        sizes = controller.describe()["planner_sizes"]
        t = time_planner(controller, calls, rng)
        table.add_row(label, f"{sizes.get('latent_dim')}/{sizes.get('hidden_dim')}", f"{sizes.get('num_samples')} x {sizes.get('iterations')}",
                      str(calls), f"{np.percentile(t, 50):.2f}", f"{np.percentile(t, 99):.2f}", f"{t.max():.2f}")

    spec = PLANTS["crazyflie"].spec
    with tempfile.TemporaryDirectory() as tmp:
        for label, sizes, calls in (("shipped sizes (untrained)", TdMpc2Sizes(), args.calls), ("paper sizes (untrained)", PAPER_SIZES, args.paper_calls)):
            out = Path(tmp) / label.split()[0]
            out.mkdir()
            row(label, load_policy(untrained(sizes, "crazyflie", out), spec), calls)
    for plant, paths in shipped_models().items():
        for path in paths:
            if path.stem == "tdmpc2":
                row(f"{plant}/{path.name}", load_policy(path, PLANTS[plant].spec), args.calls)
    Console(width=160).print(table)


if __name__ == "__main__":
    main()
