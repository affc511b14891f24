"""The mission's command on vehicles that are not their calibration: every shipped Crazyflie controller, three vehicles.

Each flight is ``cfdeploy fly --policy P --profile multistep`` on the default
calibration (cf21plus_default.json, hover 38,842 units) against the virtual
Crazyflie, through the real cflib over UDP on 127.0.0.1, whose physics is:

- ``matched``: the default calibration itself;
- ``study``: cf21plus_real_flight_1m.json, fitted to the study's own vehicle (hover near 52k to 54k units);
- ``light``: the default with 30 % less mass.

Prints, per flight: the exit code, the vehicle's own highest z, the hover the
take-off found against the calibration's, and each step's M_p and t_s (the
flight targets: M_p <= 25 %, t_s <= 4 s). Up to four flights run at once (each
its own vehicle on its own port), about 45 s each.

    python benchmarks/takeoff_vehicles.py [--policies td3,ddpg,ppo,lqi] [--vehicles matched,study,light]
"""

from __future__ import annotations

import argparse
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import pandas as pd

from cfdeploy.session.flight import FlightConfig, fly, prepare_flight
from sim.devices.crazyflie import VirtualCrazyflie
from sim.plants.crazyflie_calibration import CALIBRATIONS_DIR, default_calibration, load_calibration

VEHICLES = {
    "matched": default_calibration,
    "study": lambda: load_calibration(CALIBRATIONS_DIR / "cf21plus_real_flight_1m.json"),
    "light": lambda: replace(default_calibration(), mass_kg=default_calibration().mass_kg * 0.7),
}


def one_flight(policy: str, vehicle: str, folder: Path) -> str:
    out, record = folder / f"{vehicle}-{policy}", folder / f"{vehicle}-{policy}-truth.csv"
    with VirtualCrazyflie(port=0, duration_s=120.0, calibration=VEHICLES[vehicle](), log_path=record) as vcf:
        outcome = fly(prepare_flight(FlightConfig(policy=policy, profile="multistep", uri=vcf.uri, out=out)))
    z_max = pd.read_csv(record, keep_default_na=False)["z_m"].max()
    hover = outcome.metrics["safety"]["hover"] or {}
    found = hover.get("found_hover_units")
    steps = "  ".join(f"{s['r_to']:.1f} m: M_p {s['M_p']:4.1f} % t_s {s['t_s'] if s['t_s'] is None else round(s['t_s'], 2)}"
                      for s in outcome.metrics.get("segments", []))
    found_text = f"{found:6.0f} ({hover['difference_pct']:+5.1f} %)" if found is not None else "none"
    return f"{vehicle:8s} {policy:5s} exit {outcome.exit_code}  z_max {z_max:.3f} m  hover {found_text}  {steps}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", default="td3,ddpg,ppo,lqi")
    parser.add_argument("--vehicles", default="matched,study,light")
    args = parser.parse_args()
    jobs = [(p, v) for v in args.vehicles.split(",") for p in args.policies.split(",")]
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(max_workers=1) as pool:
        # One flight at a time: the flight loop is real time, and flights side by side share two cores.
        for line in pool.map(lambda job: one_flight(job[0], job[1], Path(tmp)), jobs):
            print(line, flush=True)


if __name__ == "__main__":
    main()
