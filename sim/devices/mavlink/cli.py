"""The virtual MAVLink vehicle's command line: ``python -m sim.devices.mavlink`` (``cfdeploy emulate --mavlink``
runs the same vehicle). Never imports ``cfdeploy``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sim.devices.mavlink.vehicle import DEFAULT_GCS_PORT, DEFAULT_PORT, VirtualMavlinkVehicle
from sim.devices.udp import HOST, link_faults_from_args
from sim.plants.crazyflie_realistic import load_calibration


def serve_in_foreground(vehicle: VirtualMavlinkVehicle) -> str:
    """Serve a started vehicle until its duration ends, it dies, or Ctrl-C; stop it; return a summary line."""
    vehicle.serve_until_done()
    s = vehicle.state()
    how = "died" if s.dead else "stopped"
    failsafes = ", ".join(kind for _, kind in s.failsafes) or "none"
    return (
        f"{how} at t = {s.t_s:.1f} s{' (muted before)' if s.muted else ''}: z = {s.z_m:.3f} m, {s.mode}, "
        f"{'armed' if s.armed else 'disarmed'}{' (never armed)' if not s.ever_armed else ''}, failsafes: {failsafes}, "
        f"{s.setpoint_count} setpoints, {s.packets_in} packets in, {s.packets_out} out"
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sim.devices.mavlink",
                                     description="A virtual ArduPilot Copter (or PX4) multirotor on MAVLink 2 over UDP, 127.0.0.1.")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="UDP port it binds (0: any free one); fly it with mavlink:udpout")
    parser.add_argument("--gcs-port", type=int, default=DEFAULT_GCS_PORT, help="UDP port it streams to (fly it with mavlink:udpin)")
    parser.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    parser.add_argument("--origin-at", type=float, default=0.0, help="its EKF origin is set at this time (s)")
    parser.add_argument("--no-origin", action="store_true", help="never set the EKF origin (no altitude, ever)")
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--loss", type=float, default=0.0)
    parser.add_argument("--loss-from", type=float, default=0.0)
    parser.add_argument("--latency-ms", type=float, default=0.0)
    parser.add_argument("--jitter-ms", type=float, default=0.0)
    parser.add_argument("--mute-at", type=float, default=None)
    parser.add_argument("--die-at", type=float, default=None)
    parser.add_argument("--calibration", type=Path, default=None, help="the plant's calibration JSON")
    parser.add_argument("--seed", type=int, default=0)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        calibration = load_calibration(args.calibration) if args.calibration else None
        faults = link_faults_from_args(args)
        vehicle = VirtualMavlinkVehicle(args.port, gcs=(HOST, args.gcs_port), autopilot=args.autopilot, calibration=calibration,
                                        origin_at_s=None if args.no_origin else args.origin_at, faults=faults,
                                        duration_s=args.duration, seed=args.seed)
        vehicle.start()
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"virtual {args.autopilot} vehicle: fly it with --uri {vehicle.gcs_uri} or {vehicle.uri} "
          f"for {args.duration:g} s (Ctrl-C stops it)", flush=True)
    print(serve_in_foreground(vehicle), flush=True)
    return 0
