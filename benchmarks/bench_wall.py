"""Wall time of `cfdeploy bench` as a user runs it: a fresh process, the whole default study.

    python benchmarks/bench_wall.py                      # the default bench (every plant, 5 seeds, a job per CPU)
    python benchmarks/bench_wall.py --plant nmp --jobs 1 # any bench options pass through

Prints the wall time, the machine's CPU count and its load average before and
after (the bench shares the machine with whatever else runs), and the
slowest jobs from bench.json. Target: the default bench under 2 minutes on
2 cores.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str]) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench"
        load_before = os.getloadavg()
        started = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "cfdeploy", "bench", *argv, "--out", str(out)], cwd=ROOT,
                              capture_output=True, text=True)
        wall = time.perf_counter() - started
        load_after = os.getloadavg()
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            return proc.returncode
        data = json.loads((out / "bench.json").read_text())
        results = data["results"]
        print(f"cfdeploy bench {' '.join(argv) or '(defaults)'}: {wall:.1f} s wall, process start to report written")
        print(f"  {len(results)} jobs, {data['wall_s']:.1f} s of them in the pool of {data['config']['jobs']} workers; "
              f"{sum(r['wall_s'] for r in results):.1f} s of job time in all")
        print(f"  {os.cpu_count()} CPUs; load average {load_before[0]:.2f} before, {load_after[0]:.2f} after")
        print("  slowest jobs:")
        for item in sorted(results, key=lambda r: -r["wall_s"])[:8]:
            print(f"    {item['wall_s']:6.2f} s  {item['kind']:8s} {item['test']:40s} {item['controller']} seed {item['seed']}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
