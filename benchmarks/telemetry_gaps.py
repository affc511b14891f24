"""Telemetry gaps at 1 m, the uplink working: what the vehicle did, from its own record.

The shipped TD3 hovers at 1 m against the virtual Crazyflie (through the real
cflib, in this process); 1.5 s into the hover the vehicle's telemetry goes
silent (``LinkFaults.telemetry_gap_at_s``) for each gap length, and for good.
Prints, per gap: how the flight went (its gap events and its end), the
vehicle's true lowest altitude and fastest vertical speed over the gap, how far
the dead reckoning was off when the telemetry came back, and the true speed
of its first contact with the floor after the gap (the target: under 0.5 m/s).

    python benchmarks/telemetry_gaps.py [--gaps 0.1 0.3 1.0 30] [--repeats 1]
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd

from cfdeploy.session.flight import FlightConfig, fly, prepare_flight
from sim.devices.crazyflie import VirtualCrazyflie

HOVER_M = 1.0
GAP_KINDS = ("telemetry_gap", "telemetry_back", "gap_too_long", "blind_touchdown", "link_silent", "stale_telemetry", "link_lost")


def fly_with_a_gap(folder: Path, gap_s: float, seed: int) -> dict:
    record_path, out, profile = folder / f"vehicle-{gap_s}-{seed}.csv", folder / f"run-{gap_s}-{seed}", folder / "hover.csv"
    profile.write_text(f"time_s,reference\n0,{HOVER_M}\n")
    outcome: list = []
    with VirtualCrazyflie(port=0, duration_s=90.0, seed=seed, log_path=record_path) as vcf:
        flight = prepare_flight(FlightConfig(policy="td3", profile=str(profile), duration_s=5.0, uri=vcf.uri, out=out))
        failed: list[BaseException] = []

        def pilot_flies() -> None:
            try:
                outcome.append(fly(flight))
            except BaseException as exc:  # reported below, with what the vehicle saw
                failed.append(exc)

        pilot = threading.Thread(target=pilot_flies, daemon=True)
        pilot.start()
        if not vcf.wait_for(lambda s: s.z_m > HOVER_M - 0.03 or not pilot.is_alive(), 30.0) or not pilot.is_alive():
            pilot.join(10.0)
            why = failed[0] if failed else (outcome[0].metrics["events"][-3:] if outcome else "still flying")
            raise SystemExit(f"the flight never reached its hover: {why!r}; the vehicle: {vcf.state().events[-5:]}")
        time.sleep(1.5)
        gap_at = vcf.elapsed_s()
        vcf.set_faults(telemetry_gap_at_s=gap_at, telemetry_gap_s=gap_s)
        pilot.join(60.0)
        vcf.wait_for(lambda s: not s.motors_on, 2.0)
        time.sleep(0.1)
    record = pd.read_csv(record_path, keep_default_na=False, dtype={"events": str})
    z, vz, t = (record[c].to_numpy(dtype=float) for c in ("z_m", "vz_mps", "t_s"))
    during = (t >= gap_at) & (t <= gap_at + min(gap_s, 10.0) + 0.1)
    contacts = [-vz[i - 1] for i in range(1, len(z)) if z[i] == 0.0 and z[i - 1] > 0.0 and t[i] > gap_at]
    events = outcome[0].metrics["events"] if outcome else []
    back = [e["reason"] for e in events if e["kind"] == "telemetry_back"]
    off = back[0].split("dead reckoning was ")[1].split(" m off")[0] if back and "dead reckoning was" in back[0] else "-"
    cut = [f"{e['kind']}: {e['reason']}" for e in events if e["action"] == "emergency_stop"]
    return {
        "cut": cut,
        "gap_s": gap_s, "events": [e["kind"] for e in events if e["kind"] in GAP_KINDS],
        "end": outcome[0].metrics["status"] if outcome else "did not end", "exit": outcome[0].exit_code if outcome else None,
        "min_z": float(z[during].min()), "max_abs_vz": float(np.abs(vz[during]).max()), "off": off,
        "touchdown": contacts[0] if contacts else float("nan"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gaps", type=float, nargs="+", default=[0.1, 0.3, 1.0, 30.0])
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        print("gap s | events | end (exit) | true min z over the gap, m | true max |vz| over it, m/s | reckoning off, m | "
              "touchdown, m/s")
        for gap_s in args.gaps:
            for seed in range(args.repeats):
                r = fly_with_a_gap(Path(tmp), gap_s, seed)
                print(f"{r['gap_s']:g} | {', '.join(r['events']) or '-'} | {r['end']} ({r['exit']}) | {r['min_z']:.3f} | "
                      f"{r['max_abs_vz']:.3f} | {r['off']} | {r['touchdown']:.2f}", flush=True)
                for line in r["cut"]:
                    print(f"    {line}", flush=True)


if __name__ == "__main__":
    main()
