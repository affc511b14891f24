"""Wall time of whole commands as a user runs them: a fresh process each, start to exit, median of five.

Each command runs ``--repeats`` times (after one run not counted, which warms
the file cache); a simulation writes its run directory into a temporary
folder, so the figure covers the process's start, its imports, the run, its
margins, metrics.json and plot.png. Prints min, median and max per command,
and the load average before and after (the machine may be shared).
Target: each simulation under 1.0 s, ``cfdeploy --help`` well under that.

    python benchmarks/cli_wall.py [--repeats 5] [--only sim-nmp-lqi,help]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

COMMANDS = {
    "help": ["--help"],
    "sim-nmp-lqi": ["sim", "--plant", "nmp", "--controller", "lqi"],
    "sim-nmp-lqi-no-margins": ["sim", "--plant", "nmp", "--controller", "lqi", "--no-margins"],
    "sim-td3-multistep": ["sim", "--policy", "td3.onnx", "--profile", "multistep"],
    "sim-td3-multistep-no-margins": ["sim", "--policy", "td3.onnx", "--profile", "multistep", "--no-margins"],
}


def wall_s(args: list[str], out: Path | None) -> float:
    command = [sys.executable, "-m", "cfdeploy", *args, *(["--out", str(out)] if out is not None else [])]
    started = time.perf_counter()
    proc = subprocess.run(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed ({proc.returncode}): {proc.stderr.strip()[-300:]}")
    return wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--only", default=",".join(COMMANDS), help="comma-separated names among: " + ", ".join(COMMANDS))
    args = parser.parse_args()
    load_before = os.getloadavg()
    print(f"{'command':32s} {'min [s]':>8s} {'median [s]':>11s} {'max [s]':>8s}   (cfdeploy ..., {args.repeats} runs after 1 warm-up)")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.only.split(","):
            cli = COMMANDS[name]
            writes = cli[0] == "sim"
            walls = []
            for i in range(args.repeats + 1):
                walls.append(wall_s(cli, Path(tmp) / f"{name}-{i}" if writes else None))
            walls = walls[1:]
            print(f"{name:32s} {min(walls):8.3f} {statistics.median(walls):11.3f} {max(walls):8.3f}   {' '.join(cli)}")
    load_after = os.getloadavg()
    print(f"{os.cpu_count()} CPUs; load average {load_before[0]:.2f} before, {load_after[0]:.2f} after")


if __name__ == "__main__":
    main()
