"""The real-time loop: period and lateness at 100 Hz and 500 Hz, LQI on the software Crazyflie.

Prints period and lateness p50/p99/max and overruns per rate, and the
hypervisor's steal time over the run (Linux, /proc/stat): on a virtual
machine a stall of the whole machine shows there, not in this process.
Targets at 100 Hz: p99 lateness under 0.2 ms and zero overruns on a 2-core
machine; with two busy processes beside it (``--busy 2`` starts them, each
``python -c "while True: pass"``, and stops them after): zero overruns in
30 s and p99 lateness under 0.5 ms.

    python benchmarks/loop_realtime.py [--seconds 30] [--rates 100,500] [--busy 2]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys

import numpy as np
from rich.console import Console
from rich.table import Table

from cfdeploy.runtime.profiles import Profile
from cfdeploy.session.closed_loop import closed_loop
from cfdeploy.session.simulate import SimConfig, prepare


def steal_ms() -> float | None:
    """CPU time the hypervisor took from this machine so far, all cores, in ms (None off Linux)."""
    try:
        with open("/proc/stat") as stat:
            fields = stat.readline().split()
        return int(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


@contextlib.contextmanager
def busy_processes(count: int):
    """``count`` processes that burn a CPU each (the load a shared machine puts beside the loop), stopped on the way out."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        yield
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--rates", default="100,500")
    parser.add_argument("--busy", type=int, default=0, help="busy processes to run beside the loop (e.g. 2 on a 2-core machine)")
    args = parser.parse_args()
    console = Console(width=160)
    load = f", {args.busy} busy processes beside it" if args.busy else ""
    table = Table(title=f"real-time loop, {args.seconds:g} s per rate, crazyflie + LQI, spin before each deadline: 1.5 ms or 30 % of the period{load}")
    for column in ("rate [Hz]", "ticks", "period p50 [ms]", "period p99 [ms]", "period max [ms]",
                   "late p50 [ms]", "late p99 [ms]", "late max [ms]", "overruns", "steal [ms]"):
        table.add_column(column, justify="right")
    for rate in (float(r) for r in args.rates.split(",")):
        run = prepare(SimConfig(plant="crazyflie", rate_hz=rate, margins=False))
        profile = Profile("hold", (0.0,), (0.5,), args.seconds)
        console.print(f"running {args.seconds:g} s at {rate:g} Hz ...")
        with busy_processes(args.busy):
            steal0 = steal_ms()
            result = closed_loop(run, run.plant, profile, realtime=True)
            steal1 = steal_ms()
        late = result.array("late")
        period = np.diff(result.array("t")) * 1e3
        table.add_row(
            f"{rate:g}", str(len(result.rows)),
            *(f"{np.percentile(period, q):.4f}" for q in (50, 99)), f"{period.max():.4f}",
            *(f"{np.percentile(late, q):.4f}" for q in (50, 99)), f"{late.max():.4f}",
            str(result.overruns), "n/a" if steal0 is None or steal1 is None else f"{steal1 - steal0:.0f}",
        )
    console.print(table)


if __name__ == "__main__":
    main()
