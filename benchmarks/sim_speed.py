"""As fast as possible: simulated seconds per wall second, one 25 s episode per plant with LQI.

Prints, per plant (and the realistic Crazyflie, the dry run of a flight:
its take-off, then the step), the median over repeats of the loop alone and
of the loop writing its log.csv (what `cfdeploy sim` does, before metrics
and margins). Target: every plant at 5,000x real time or more, loop only.

    python benchmarks/sim_speed.py [--repeats 7] [--only auv,crazyflie_realistic]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from cfdeploy.record import LogWriter
from cfdeploy.session.closed_loop import closed_loop, loop_columns_of, takeoff_lead_in
from cfdeploy.session.simulate import SimConfig, prepare
from sim.plants import PLANTS

ROWS = {**{name: (name, "reduced") for name in PLANTS}, "crazyflie_realistic": ("crazyflie", "realistic")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--seconds", type=float, default=25.0, help="simulated seconds per episode")
    parser.add_argument("--only", default=None, help="comma-separated rows, among: " + ", ".join(ROWS))
    args = parser.parse_args()
    table = Table(title=f"simulated {args.seconds:g} s episode, LQI, nominal, step (median of {args.repeats})")
    for column in ("plant", "rate [Hz]", "ticks", "loop only [x real time]", "with log.csv [x real time]", "per tick [us]"):
        table.add_column(column, justify="right")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.only.split(",") if args.only else ROWS:
            plant, vehicle = ROWS[name]
            run = prepare(SimConfig(plant=plant, profile="step", duration_s=args.seconds, margins=False, vehicle=vehicle))
            columns, units = loop_columns_of(run, takeoff_lead_in(run))  # the realistic vehicle's take-off: its columns
            bare, logged = [], []
            closed_loop(run, run.plant, run.profile)  # warm caches (matrix exponentials)
            for i in range(args.repeats):
                t0 = time.perf_counter()
                closed_loop(run, run.plant, run.profile)
                bare.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                with LogWriter(Path(tmp) / f"{name}-{i}.csv", columns, units) as log:
                    closed_loop(run, run.plant, run.profile, sink=log)
                logged.append(time.perf_counter() - t0)  # the last rows are written when the log closes
            ticks = len(closed_loop(run, run.plant, run.profile).rows)  # the realistic vehicle's take-off comes first
            wall_bare, wall_logged = statistics.median(bare), statistics.median(logged)
            table.add_row(
                name, f"{run.rate_hz:g}", str(ticks), f"{ticks / run.rate_hz / wall_bare:,.0f}",
                f"{ticks / run.rate_hz / wall_logged:,.0f}", f"{wall_logged / ticks * 1e6:.1f}",
            )
    Console(width=160).print(table)


if __name__ == "__main__":
    main()
