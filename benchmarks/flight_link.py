"""The flight link at 100 Hz, through cflib against the virtual Crazyflie on 127.0.0.1.

The vehicle runs in its own process, as a real one is its own machine. Prints,
for a hover flight with the shipped TD3:
- the setpoint period as the vehicle receives it (p50/p99/max), timed at the
  emulator when each legacy setpoint is handled;
- the telemetry age at decision time (p50/p99/max, host side: tick start
  minus the arrival of the sample it acts on);
and, over ``--mutes`` flights whose link goes mute mid-flight, the failsafe
detection time (the emergency stop's tick minus the arrival of the last
telemetry packet). Targets (issue 5): setpoint period p99 within 1 ms of
10 ms, telemetry age p99 under 2 ms, detection under 150 ms.

    python benchmarks/flight_link.py [--seconds 10] [--mutes 3]
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from cfdeploy.record import read_log
from cfdeploy.session.flight import PHASE_CODES, FlightConfig, fly, prepare_flight
from sim.devices.crazyflie import LinkFaults, VirtualCrazyflie


class TimedVirtualCrazyflie(VirtualCrazyflie):
    """The virtual Crazyflie, noting when (its own clock, s) each legacy setpoint was handled.

    Its thread runs SCHED_FIFO where allowed, as every virtual vehicle's does
    (``sim.devices.udp``): a real vehicle's firmware keeps its own time whatever
    the host does, and on a loaded 2-core host the emulator's thread would
    otherwise be the jitter being measured.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.setpoint_times_s: list[float] = []

    def _commander(self, pk, now):
        if pk.channel == 0:
            self.setpoint_times_s.append(now)
        return super()._commander(pk, now)


def hover_profile(folder: Path) -> str:
    path = folder / "hover.csv"
    path.write_text("time_s,reference\n0,0.5\n")
    return str(path)


def serve(port_file: Path, dump_file: Path, duration_s: float, mute_at_s: float | None) -> None:
    """The vehicle in its own process (as a real one is): serve until SIGINT, then dump its setpoint times."""
    faults = LinkFaults(mute_at_s=mute_at_s)
    vcf = TimedVirtualCrazyflie(port=0, duration_s=duration_s, faults=faults).start()
    port_file.write_text(str(vcf.port))
    try:
        while not vcf.join(0.2):
            pass
    except KeyboardInterrupt:
        pass
    vcf.stop()
    dump_file.write_text(json.dumps({"setpoint_times_s": vcf.setpoint_times_s, "realtime": getattr(vcf, "realtime", False)}))


def fly_once(folder: Path, name: str, seconds: float, mute_at_s: float | None = None):
    port_file, dump_file = folder / f"{name}.port", folder / f"{name}.json"
    server = subprocess.Popen([sys.executable, __file__, "--serve", str(port_file), str(dump_file), str(seconds + 30.0),
                               str(mute_at_s if mute_at_s is not None else -1)])
    try:
        deadline = time.monotonic() + 20.0
        while not port_file.is_file() or not port_file.read_text():
            if time.monotonic() > deadline or server.poll() is not None:
                raise SystemExit("the virtual Crazyflie did not start")
            time.sleep(0.05)
        uri = f"udp://127.0.0.1:{int(port_file.read_text())}"
        config = FlightConfig(policy="td3", profile=hover_profile(folder), duration_s=seconds, uri=uri, out=folder / name)
        outcome = fly(prepare_flight(config))
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:  # a starved machine: the figures of this flight are lost, not the run
            server.kill()
            server.wait(5)
            raise SystemExit("the virtual Crazyflie did not stop within 10 s of SIGINT (a stalled machine?); run the benchmark again") from None
    dumped = json.loads(dump_file.read_text())
    columns, _ = read_log(outcome.path / "log.csv")
    return outcome, columns, np.array(dumped["setpoint_times_s"]), dumped["realtime"]


def pct(values: np.ndarray) -> tuple[str, str, str]:
    return tuple(f"{v:.3f}" for v in (np.percentile(values, 50), np.percentile(values, 99), values.max()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="hover time of the timing flight")
    parser.add_argument("--mutes", type=int, default=3, help="flights that go mute, for the detection time")
    parser.add_argument("--serve", nargs=4, metavar=("PORT_FILE", "DUMP_FILE", "DURATION", "MUTE_AT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve:
        mute_at = float(args.serve[3])
        serve(Path(args.serve[0]), Path(args.serve[1]), float(args.serve[2]), mute_at if mute_at >= 0 else None)
        return
    console = Console(width=160)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        console.print(f"hover flight, {args.seconds:g} s of profile ...")
        outcome, log, stamps, realtime = fly_once(folder, "hover", args.seconds)
        flying = log["phase"] == PHASE_CODES["flying"]
        t_fly = log["t"][flying]
        # The vehicle's setpoints during the profile: its clock is not the host's, so select by count.
        first = int(np.argmax(flying))
        period_ms = np.diff(stamps[first:first + int(flying.sum())]) * 1e3
        age_ms = log["meas_age"][flying]
        table = Table(title=f"flight link, 100 Hz, td3 hover, {len(t_fly)} ticks in the profile (exit {outcome.exit_code})")
        for column in ("figure", "p50", "p99", "max", "target"):
            table.add_column(column, justify="right")
        table.add_row("setpoint period at the vehicle [ms]", *pct(period_ms), "p99 within 1 ms of 10 ms")
        table.add_row("loop period at the host [ms]", *pct(np.diff(t_fly) * 1e3), "")
        table.add_row("telemetry age at decision [ms]", *pct(age_ms), "p99 < 2 ms")
        link = outcome.metrics["link"]
        detections = []
        for i in range(args.mutes):
            console.print(f"mute flight {i + 1}/{args.mutes} ...")
            mute_outcome, mute_log, _, _ = fly_once(folder, f"mute{i}", 4.0, mute_at_s=2.5 + 0.013 * i)
            stop = mute_log["phase"] == PHASE_CODES["emergency_stop"]
            if stop.any():
                detections.append(float(mute_log["meas_age"][stop][0]))
        if detections:
            d = np.array(detections)
            table.add_row("failsafe detection after a mute [ms]", f"{np.median(d):.1f}", "-", f"{d.max():.1f}", "< 150 ms")
        console.print(table)
        console.print(f"emulator thread SCHED_FIFO: {realtime}")
        console.print(
            f"telemetry loss {link['telemetry_loss']:.4f} ({link['telemetry_received']} of {link['telemetry_expected']}), "
            f"round trip (cflib echo, p95) {link['round_trip_ms']:.3f} ms, overruns {outcome.metrics['timing']['overruns']}, "
            f"mute detections {', '.join(f'{d:.1f}' for d in detections)} ms"
        )


if __name__ == "__main__":
    main()
