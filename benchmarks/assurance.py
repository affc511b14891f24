"""The cost of run-time assurance per tick: the monitor's prediction, and the policy with it, at 100 Hz.

Runs the Crazyflie's dry run (the realistic vehicle, simulated clock) of the
kept reduced-model TD3 and of the shipped td3 under ``--recovery lqi``, and
with ``--flight`` the kept TD3 flown on the virtual Crazyflie (real time,
through cflib; the monitor then also computes the dead-man envelope's cap where
a hand-over nears). Prints, per run, the ticks the policy flew, the monitor's
time per tick and the tick's whole compute (the policy's and the monitor's),
p50 and p99. Target: the p99 of the whole compute under 1 ms.

    python benchmarks/assurance.py [--flight]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from cfdeploy.record.log import read_log
from cfdeploy.session.simulate import SimConfig, execute, prepare

ROOT = Path(__file__).resolve().parents[1]
KEPT_TD3 = ROOT / "tests" / "data" / "models" / "crazyflie_td3_reduced_model.onnx"


def figures(run_dir: Path) -> dict:
    metrics = json.loads((run_dir / "metrics.json").read_text())
    columns, _ = read_log(run_dir / "log.csv")
    ctl, compute_ms = columns["ctl"], columns["compute"]
    compute_us = compute_ms[np.isfinite(ctl)] * 1e3
    policy_us = compute_ms[ctl == 0] * 1e3
    a = metrics["assurance"]
    return {"ticks": int(np.isfinite(ctl).sum()), "handovers": a["handovers"], "monitor_p50": a["monitor_us_p50"],
            "monitor_p99": a["monitor_us_p99"], "tick_p50": float(np.percentile(policy_us, 50)),
            "tick_p99": float(np.percentile(policy_us, 99)), "all_p99": float(np.percentile(compute_us, 99))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flight", action="store_true", help="also fly the kept TD3 on the virtual Crazyflie (about 45 s)")
    args = parser.parse_args()
    table = Table(title="run-time assurance per tick at 100 Hz (microseconds)")
    for column in ("run", "ticks", "hand-overs", "monitor p50", "monitor p99", "policy + monitor p50", "policy + monitor p99"):
        table.add_column(column, justify="right")
    with tempfile.TemporaryDirectory() as tmp:
        for name, policy in (("kept TD3, dry run", KEPT_TD3), ("shipped td3, dry run", "td3")):
            out = Path(tmp) / name.replace(" ", "_").replace(",", "")
            execute(prepare(SimConfig(policy=str(policy), vehicle="realistic", margins=False, out=out, recovery="lqi")))
            f = figures(out)
            table.add_row(name, str(f["ticks"]), str(f["handovers"]), f"{f['monitor_p50']:.0f}", f"{f['monitor_p99']:.0f}",
                          f"{f['tick_p50']:.0f}", f"{f['tick_p99']:.0f}")
        if args.flight:
            from cfdeploy.session.flight import FlightConfig, fly, prepare_flight
            from sim.devices.crazyflie import VirtualCrazyflie

            out = Path(tmp) / "flight"
            with VirtualCrazyflie(port=0, duration_s=120.0) as vcf:
                fly(prepare_flight(FlightConfig(policy=str(KEPT_TD3), uri=vcf.uri, out=out, recovery="lqi")))
            f = figures(out)
            table.add_row("kept TD3, virtual Crazyflie", str(f["ticks"]), str(f["handovers"]), f"{f['monitor_p50']:.0f}",
                          f"{f['monitor_p99']:.0f}", f"{f['tick_p50']:.0f}", f"{f['tick_p99']:.0f}")
    Console().print(table)
    print("policy + monitor: the ticks the policy flew (the monitor runs on those), from log.csv's compute column")


if __name__ == "__main__":
    main()
