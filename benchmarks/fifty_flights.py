"""Consecutive normal flights of the shipped TD3 against the virtual Crazyflie, as a new user flies them.

Each flight is ``cfdeploy emulate`` (a fresh virtual Crazyflie in its own
process, its noise seeded by the flight's number) and ``cfdeploy fly --policy
td3 --profile multistep`` in another, through the real cflib over UDP on
127.0.0.1. A normal flight ends landed and disarmed with no failsafe (exit code
0). Prints how many did, and for every one that did not, why: its failsafe
events (kind and reason) from the run's metrics.json, or its exit code and last
line of stderr. Also prints each flight's fastest vertical speed in the profile
against the geofence_vz limit (the shipped TD3's dives come closest to a limit)
and the telemetry gaps it held.

    python benchmarks/fifty_flights.py [--flights 50] [--profile multistep] [--policy td3]

Each flight takes about 45 s of real time (the multistep profile is 40 s).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cfdeploy.record import read_log
from cfdeploy.safety import SafetyLimits
from cfdeploy.session.flight import PHASE_CODES

ROOT = Path(__file__).resolve().parents[1]
URI = re.compile(r"udp://127\.0\.0\.1:\d+")


def start_vehicle(seed: int, duration_s: float) -> tuple[subprocess.Popen, str]:
    """``cfdeploy emulate`` on a free port; the process and the URI it printed."""
    proc = subprocess.Popen([sys.executable, "-m", "cfdeploy", "emulate", "--port", "0", "--duration", str(duration_s),
                             "--seed", str(seed)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        match = URI.search(line)
        if match:
            return proc, match.group(0)
        if proc.poll() is not None:
            break
    proc.kill()
    raise SystemExit(f"cfdeploy emulate did not start: {proc.stderr.read().strip()}")


def fly_once(folder: Path, i: int, policy: str, profile: str) -> dict:
    vehicle, uri = start_vehicle(seed=i, duration_s=300.0)
    out = folder / f"flight{i:03d}"
    try:
        fly = subprocess.run([sys.executable, "-m", "cfdeploy", "fly", "--policy", policy, "--profile", profile, "--uri", uri,
                              "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=240)
    finally:
        vehicle.terminate()
        try:
            vehicle.wait(10)
        except subprocess.TimeoutExpired:
            vehicle.kill()
    result = {"flight": i, "exit_code": fly.returncode, "stderr": fly.stderr.strip().splitlines()[-1:] or [""]}
    metrics_path = out / "metrics.json"
    if not metrics_path.is_file():
        result["why"] = f"no metrics.json (exit {fly.returncode}): {result['stderr'][0]}"
        return result
    metrics = json.loads(metrics_path.read_text())
    safety = metrics.get("safety", {})
    result["phase"] = safety.get("phase")
    result["failsafe"] = bool(safety.get("failsafe"))
    failsafe_kinds = ("emergency_stop", "failsafe_landing", "descend_blind", "disarm")
    fs = [e for e in metrics.get("events", []) if e.get("action") in failsafe_kinds and e.get("kind") not in ("disarm",)]
    result["why"] = "; ".join(f"{e['kind']} at {e['t_s']:.2f} s: {e['reason']}" for e in fs) or None
    result["holds"] = sum(1 for e in metrics.get("events", []) if e.get("kind") == "telemetry_gap")
    columns, _ = read_log(out / "log.csv")
    flying = columns["phase"] == PHASE_CODES["flying"]
    result["max_abs_vz"] = float(np.nanmax(np.abs(columns["vz"][flying]))) if flying.any() else float("nan")
    if fs:  # the link as the loop saw it over the 0.3 s before the first failsafe
        t = columns["t"]
        window = (t > fs[0]["t_s"] - 0.3) & (t <= fs[0]["t_s"] + 1e-9)
        heard = columns.get("heard_age", np.full(len(t), np.nan))[window]
        result["why"] += (f" [the 0.3 s before: telemetry age up to {np.nanmax(columns['meas_age'][window]):.0f} ms, the vehicle "
                          f"last heard up to {np.nanmax(heard) if np.isfinite(heard).any() else float('nan'):.0f} ms before, "
                          f"ticks late up to {np.nanmax(columns['late'][window]):.0f} ms]")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flights", type=int, default=50)
    parser.add_argument("--policy", default="td3")
    parser.add_argument("--profile", default="multistep")
    parser.add_argument("--keep", type=Path, default=None, help="keep every run directory under this folder")
    args = parser.parse_args()
    limit = SafetyLimits().max_abs_vz_m_s
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep if args.keep is not None else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for i in range(args.flights):
            t0 = time.monotonic()
            r = fly_once(folder, i, args.policy, args.profile)
            results.append(r)
            normal = r["exit_code"] == 0 and r.get("phase") == "disarmed" and not r.get("failsafe")
            r["normal"] = normal
            print(f"flight {i + 1}/{args.flights}: {'normal' if normal else 'NOT NORMAL'}, exit {r['exit_code']}, "
                  f"ended {r.get('phase')}, max |vz| {r.get('max_abs_vz', float('nan')):.3f} m/s (limit {limit:g}), "
                  f"gaps held {r.get('holds', 0)}, {time.monotonic() - t0:.0f} s", flush=True)
            if not normal:
                print(f"    why: {r.get('why') or r['stderr'][0]}", flush=True)
    normal = [r for r in results if r["normal"]]
    vz = np.array([r.get("max_abs_vz", np.nan) for r in results], dtype=float)
    print(f"\n{len(normal)} of {len(results)} flights of {args.policy} ({args.profile}) ended landed and disarmed with no failsafe")
    if np.isfinite(vz).any():
        print(f"fastest |vz| in the profile: median {np.nanmedian(vz):.3f}, max {np.nanmax(vz):.3f} m/s "
              f"(geofence_vz limit {limit:g} m/s)")
    print(f"telemetry gaps held: {sum(r.get('holds', 0) for r in results)}")
    for r in results:
        if not r["normal"]:
            print(f"flight {r['flight'] + 1}: exit {r['exit_code']}, ended {r.get('phase')}: {r.get('why') or r['stderr'][0]}")


if __name__ == "__main__":
    main()
