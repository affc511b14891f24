"""Training time: each algorithm's throughput with the study's settings and with the fast ones, and the
wall time to a Crazyflie TD3 that passes its acceptance, measured from the command line.

1. Throughput: a short training (``--steps`` environment steps after a warm-up) of each algorithm
   on ``--plant``, once with the study's settings (one gradient step per environment step, every
   control period a decision) and once with the fast settings cfdeploy's ``--fast`` preset uses
   (``cfdeploy.training.settings.FAST``), in control periods (the plant's ticks) per second, and the
   projected wall time of the study's 200k control periods.
2. Time to an accepted Crazyflie TD3: ``cfdeploy train --plant crazyflie --algo td3 --fast
   --select-by acceptance --select-every 5000 --until-met`` (the training stops at its first accepted
   checkpoint; ``--whole``: the whole ``--fast`` training, without selection) then ``cfdeploy models
   accept`` on what it wrote, as a user runs them, for each of ``--seeds``; the wall time of both
   commands together, whether the model passed, and the steps trained.

    python benchmarks/training_time.py [--plant crazyflie] [--steps 3000] [--seeds 1] [--skip-accept | --skip-throughput] [--whole]

Run it on a quiet machine: the figures are wall times on whatever shares the cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table


def _throughput(plant: str, algo: str, fast: bool, steps: int) -> tuple[float, str]:
    """Control periods per second of a short training of ``steps`` agent steps, and a note (an export that failed)."""
    from cfdeploy.training.provenance import TrainingFailed
    from cfdeploy.training.settings import FAST, TrainSettings
    from cfdeploy.training.train import train

    settings = TrainSettings(plant=plant, algo=algo, steps=steps, learning_starts=min(1000, steps // 4))
    if fast:
        settings = FAST.apply(settings, steps)
    periods = steps * settings.env.get("action_repeat", 1)
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        try:
            return periods / train(settings, Path(out)).wall_time_s, ""
        except TrainingFailed as exc:  # the training ran; only its export failed: time it with the export
            return periods / (time.perf_counter() - t0), f"export failed ({exc})"[:90]


UNTIL_ACCEPTED = ["--select-by", "acceptance", "--select-every", "5000", "--until-met"]


def _accepted_td3(seed: int, until_accepted: bool) -> tuple[float, bool, str]:
    """Wall time of ``cfdeploy train --fast`` plus ``cfdeploy models accept`` for the Crazyflie TD3, and the verdict.

    ``until_accepted``: the training measures its policy every 5,000 steps and stops at the first accepted one.
    """
    with tempfile.TemporaryDirectory() as out:
        cli = [sys.executable, "-m", "cfdeploy"]
        t0 = time.perf_counter()
        trained = subprocess.run([*cli, "train", "--plant", "crazyflie", "--algo", "td3", "--fast", "--seed", str(seed), "--out", out,
                                  *(UNTIL_ACCEPTED if until_accepted else [])], capture_output=True, text=True)
        if trained.returncode != 0:
            return time.perf_counter() - t0, False, trained.stderr.strip().splitlines()[-1:][0] if trained.stderr.strip() else "failed"
        accepted = subprocess.run([*cli, "models", "accept", str(Path(out) / "td3.onnx")], capture_output=True, text=True)
        wall = time.perf_counter() - t0
        failed = [line.strip() for line in accepted.stdout.splitlines() if "FAIL" in line]
        steps = json.loads((Path(out) / "td3.train.json").read_text()).get("steps")
        verdict = "passed" if accepted.returncode == 0 else "; ".join(failed) or accepted.stdout.strip()[-200:]
        return wall, accepted.returncode == 0, f"{verdict} ({steps:,} steps)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", default="crazyflie")
    parser.add_argument("--steps", type=int, default=3000, help="environment steps of each throughput training")
    parser.add_argument("--seeds", type=int, default=1, help="seeds of the time-to-accepted TD3")
    parser.add_argument("--skip-accept", action="store_true", help="throughput only")
    parser.add_argument("--skip-throughput", action="store_true", help="the time to an accepted TD3 only")
    parser.add_argument("--whole", action="store_true", help="time the whole --fast training (no --until-met), as before")
    args = parser.parse_args()
    console = Console(width=160)
    console.print(f"{os.cpu_count()} CPU(s); load average {os.getloadavg()[0]:.1f} at the start")
    if not args.skip_throughput:
        console.print(f"training throughput on {args.plant} ({args.steps} agent steps each); projected: 200k control periods")
    for algo in () if args.skip_throughput else ("ddpg", "td3", "ppo", "tdmpc2"):
        for fast in (False, True):
            rate, note = _throughput(args.plant, algo, fast, args.steps)
            console.print(f"  {algo:7s} {'fast (--fast)' if fast else 'study':14s} {rate:8,.0f} control periods/s   "
                          f"projected {200_000 / rate / 60:6.1f} min  {note}", highlight=False)
    if args.skip_accept:
        return
    how = "cfdeploy train --fast" + ("" if args.whole else " " + " ".join(UNTIL_ACCEPTED))
    accepted = Table(title=f"time to an accepted Crazyflie TD3: {how}, then cfdeploy models accept")
    for column in ("seed", "wall [s]", "accepted", "checks"):
        accepted.add_column(column)
    for seed in range(args.seeds):
        wall, ok, why = _accepted_td3(seed, until_accepted=not args.whole)
        accepted.add_row(str(seed), f"{wall:.0f}", "yes" if ok else "NO", why)
    console.print(accepted)


if __name__ == "__main__":
    main()
