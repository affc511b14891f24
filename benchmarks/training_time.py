"""Training throughput per algorithm: the study's settings against stable-baselines3's defaults.

Times a short training (``--steps``, after the warm-up of learning_starts) of
each algorithm on one plant, with the settings cfdeploy ships (docs/study.md) and
with stable-baselines3's defaults, and projects the wall time of 200k steps.
The shipped models' own wall times are in their cards (trained_models/README.md).

    python benchmarks/training_time.py [--plant nmp] [--steps 4000]
"""

from __future__ import annotations

import argparse
import time

from rich.console import Console
from rich.table import Table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", default="nmp")
    parser.add_argument("--steps", type=int, default=4000)
    args = parser.parse_args()
    import torch
    from stable_baselines3 import DDPG, PPO, TD3

    from cfdeploy.training.envs import PlantEnv
    from cfdeploy.training.train import TrainSettings, _make_model

    torch.set_num_threads(1)
    table = Table(title=f"training throughput on {args.plant}, {args.steps} steps each")
    for column in ("algorithm", "settings", "steps/s", "projected 200k [min]"):
        table.add_column(column, justify="right")
    defaults = {"ddpg": DDPG, "td3": TD3, "ppo": PPO}
    for algo in ("ddpg", "td3", "ppo"):
        for label in ("cfdeploy (docs/study.md)", "stable-baselines3 defaults"):
            env = PlantEnv(args.plant)
            if label.startswith("cfdeploy"):
                model = _make_model(TrainSettings(plant=args.plant, algo=algo, learning_starts=100), env)
            else:
                if algo == "ppo":
                    model = PPO("MlpPolicy", env, device="cpu", seed=0)
                else:
                    model = defaults[algo]("MlpPolicy", env, device="cpu", seed=0, learning_starts=100)
            t0 = time.perf_counter()
            model.learn(total_timesteps=args.steps)
            rate = args.steps / (time.perf_counter() - t0)
            table.add_row(algo, label, f"{rate:,.0f}", f"{200_000 / rate / 60:.1f}")
    Console(width=160).print(table)


if __name__ == "__main__":
    main()
