"""What TD-MPC2's planner gains over its policy prior alone, per plant and test, on the benchmark metrics.

Runs every shipped tdmpc2 model through `cfdeploy sim` twice per scenario,
with the MPPI planner and with --no-plan, and prints the metrics side by side
with the training wall time from the card.

    python benchmarks/planner_gain.py [--plant nmp] [--seeds 3]
"""

from __future__ import annotations

import argparse

import numpy as np
from rich.console import Console
from rich.table import Table

from cfdeploy.controllers.load import read_card
from cfdeploy.record import Metrics
from cfdeploy.session.closed_loop import closed_loop
from cfdeploy.session.simulate import SimConfig, measure_run, prepare
from cfdeploy.study.model_table import shipped_models
from sim.scenarios import SCENARIOS

KEYS = ("t_r", "M_p", "t_s", "e_ss", "ISE", "ITAE", "IACE", "IACER")


def metrics(path, plant: str, scenario: str, plan: bool, seed: int) -> Metrics:
    run = prepare(SimConfig(plant=plant, policy=str(path), scenario=scenario, plan=plan, seed=seed, margins=False))
    return measure_run(run, closed_loop(run, run.plant, run.profile), margins=False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", default=None)
    parser.add_argument("--seeds", type=int, default=3, help="planner seeds per test (the prior is deterministic)")
    args = parser.parse_args()
    console = Console(width=180)
    for plant, paths in shipped_models().items():
        if args.plant and plant != args.plant:
            continue
        for path in paths:
            if path.stem != "tdmpc2":
                continue
            card = read_card(path)
            table = Table(title=f"{plant}/tdmpc2: planner vs prior (training wall time {card.training.get('wall_time_s')} s, "
                                f"{card.training.get('steps')} steps)")
            for column in ("test", "runs", "stable", *KEYS):
                table.add_column(column, justify="right")
            for scenario in SCENARIOS[plant]:
                planned = [metrics(path, plant, scenario, True, seed) for seed in range(args.seeds)]
                prior = metrics(path, plant, scenario, False, 0)
                for label, runs in (("planner", planned), ("prior", [prior])):
                    cells = []
                    for key in KEYS:
                        values = [(r.overall or {}).get(key) for r in runs]
                        values = [v for v in values if v is not None]
                        if not values:
                            cells.append("-")
                        elif len(values) > 1:
                            cells.append(f"{np.mean(values):.4g} ± {np.std(values):.2g}")
                        else:
                            cells.append(f"{values[0]:.4g}")
                    stable = all(r.stable for r in runs)
                    table.add_row(scenario, f"{label} x{len(runs)}", "yes" if stable else "NO", *cells)
            console.print(table)


if __name__ == "__main__":
    main()
