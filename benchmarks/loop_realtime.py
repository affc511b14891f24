"""The real-time loop: period and lateness at 100 Hz and 500 Hz, LQI on the software Crazyflie.

Prints period and lateness p50/p99/max and overruns per rate. Targets at
100 Hz: p99 lateness under 0.2 ms and zero overruns on a 2-core machine.

    python benchmarks/loop_realtime.py [--seconds 30] [--rates 100,500]
"""

from __future__ import annotations

import argparse

import numpy as np
from rich.console import Console
from rich.table import Table

from cfdeploy.profiles import Profile
from cfdeploy.simulate import SimConfig, closed_loop, prepare


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--rates", default="100,500")
    args = parser.parse_args()
    console = Console(width=160)
    table = Table(title=f"real-time loop, {args.seconds:g} s per rate, crazyflie + LQI")
    for column in ("rate [Hz]", "ticks", "period p50 [ms]", "period p99 [ms]", "period max [ms]",
                   "late p50 [ms]", "late p99 [ms]", "late max [ms]", "overruns"):
        table.add_column(column, justify="right")
    for rate in (float(r) for r in args.rates.split(",")):
        run = prepare(SimConfig(plant="crazyflie", rate_hz=rate, margins=False))
        profile = Profile("hold", (0.0,), (0.5,), args.seconds)
        console.print(f"running {args.seconds:g} s at {rate:g} Hz ...")
        result = closed_loop(run, run.plant, profile, realtime=True)
        late = result.array("late")
        period = np.diff(result.array("t")) * 1e3
        table.add_row(
            f"{rate:g}", str(len(result.rows)),
            *(f"{np.percentile(period, q):.4f}" for q in (50, 99)), f"{period.max():.4f}",
            *(f"{np.percentile(late, q):.4f}" for q in (50, 99)), f"{late.max():.4f}",
            str(result.overruns),
        )
    console.print(table)


if __name__ == "__main__":
    main()
