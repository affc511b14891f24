"""The figures of docs/optimum.md: J* of every plant's nominal test, and J*_bound within each study bound.

For each plant: J* (``cfdeploy.criteria.optimum``), its response's M_p, M_u and t_s, the solver's time,
and J*_bound within the study's bound of "as good as the study's" for each learned algorithm (its
nominal M_p plus 5 points, its t_s times 1.1: ``cfdeploy/criteria/data/study_nominal.json``). Prints
two Markdown tables and the load average (the machine may be shared: solve times move with it).

    python benchmarks/optimum_figures.py [--plants nmp,tms,auv,crazyflie]
"""

from __future__ import annotations

import argparse
import os

from cfdeploy.criteria.optimum import Optimum, ResponseBound, optimum
from cfdeploy.criteria.study_figures import LEARNED, study_nominal
from sim.plants import PLANTS


def cell(value: float | None, digits: int = 4) -> str:
    return "-" if value is None else f"{value:.{digits}g}"


def figures(result: Optimum) -> list[str]:
    overall = result.metrics()["overall"]
    return [cell(result.J), cell(overall["M_p"], 3), cell(overall["M_u"], 3), cell(overall["t_s"], 3),
            f"{result.status.solve_s:.2f}", result.status.message]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plants", default=",".join(PLANTS))
    plants = parser.parse_args().plants.split(",")
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    print("\n| plant | test | ticks | J* | M_p % | M_u % | t_s s | solve s | IPOPT |\n|---|---|---|---|---|---|---|---|---|")
    for plant in plants:
        best = optimum(plant)
        print(f"| {plant} | {best.profile} | {len(best.t)} | " + " | ".join(figures(best)) + " |")
    table = study_nominal()
    print("\n| plant | study bound of | M_p <= % | t_s <= s | J*_bound | M_p % | M_u % | t_s s | solve s | IPOPT |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for plant in plants:
        for algorithm in LEARNED:
            figure = table.figure(plant, algorithm)
            bound = ResponseBound(figure.M_p + table.M_p_points, figure.t_s * table.t_s_ratio)
            bounded = optimum(plant, bound=bound)
            row = figures(bounded) if bounded.status.success else ["infeasible", "-", "-", "-", f"{bounded.status.solve_s:.2f}",
                                                                    bounded.status.message]
            print(f"| {plant} | {algorithm} | {bound.max_overshoot_pct:g} | {bound.max_settling_s:.4g} | " + " | ".join(row) + " |")
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
