"""``cfdeploy emulate``: a virtual vehicle in the foreground, a Crazyflie or a MAVLink multirotor, for ``cfdeploy fly --uri``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cfdeploy.cli.app import app, out
from cfdeploy.runtime.errors import BadInput

# The options that only the virtual MAVLink multirotor takes: given without --mavlink they would be ignored.
MAVLINK_ONLY = (("gcs_port", "--gcs-port"), ("autopilot", "--autopilot"), ("origin_at", "--origin-at"), ("no_origin", "--no-origin"))


def _given(ctx: typer.Context, name: str) -> bool:
    """Whether the option was on the command line (not its default)."""
    source = ctx.get_parameter_source(name)
    return source is not None and source.name == "COMMANDLINE"


@app.command()
def emulate(
    ctx: typer.Context,
    mavlink: bool = typer.Option(False, "--mavlink", help="a virtual MAVLink multirotor (ArduPilot Copter, or --autopilot px4) instead of a Crazyflie"),
    port: Optional[int] = typer.Option(None, help="UDP port on 127.0.0.1 (0: any free one; default 19850, or 14555 with --mavlink: fly it with mavlink:udpout)"),
    gcs_port: int = typer.Option(14550, help="--mavlink: the UDP port it streams to, as SITL does (fly it with mavlink:udpin:127.0.0.1:PORT)"),
    autopilot: str = typer.Option("ardupilot", help="--mavlink: ardupilot or px4"),
    origin_at: float = typer.Option(0.0, help="--mavlink: its EKF origin is set at this time, s (no altitude before it)"),
    no_origin: bool = typer.Option(False, "--no-origin", help="--mavlink: never set the EKF origin (armable, but never an altitude)"),
    duration: float = typer.Option(600.0, help="stop by itself after this many seconds"),
    loss: float = typer.Option(0.0, help="packet loss rate, each direction (0..1)"),
    loss_from: float = typer.Option(0.0, help="loss starts at this time, s (so a link can connect first)"),
    latency_ms: float = typer.Option(0.0, help="added one-way latency, ms"),
    jitter_ms: float = typer.Option(0.0, help="latency jitter, +/- ms"),
    mute_at: Optional[float] = typer.Option(None, help="go mute at this time, s (socket open, no traffic)"),
    die_at: Optional[float] = typer.Option(None, help="die at this time, s (socket closed)"),
    telemetry_gap_at: Optional[float] = typer.Option(None, help="a Crazyflie: its telemetry goes silent at this time, s, the uplink working (with --telemetry-gap)"),
    telemetry_gap: float = typer.Option(0.0, help="a Crazyflie: how long its telemetry stays silent from --telemetry-gap-at, s"),
    calibration: Optional[Path] = typer.Option(None, help="the plant's calibration JSON (default: cf21plus_default.json, or quad250_plant.json with --mavlink)"),
    sag: Optional[float] = typer.Option(None, help="a Crazyflie's battery sag: extra volts dropped at full thrust (default: the calibration's)"),
    seed: int = typer.Option(0, min=0, help="seed of the noise, loss and jitter"),
    log: Optional[Path] = typer.Option(None, "--log", help="write the vehicle's own record to this CSV file: its true state at every physics step (time, z, vz, the motor command it applies, armed or locked, its firmware's or autopilot's events), flushed as it goes"),
) -> None:
    """Run a virtual vehicle in the foreground, for cfdeploy fly --uri: a Crazyflie (udp://127.0.0.1:PORT) or, with --mavlink, a MAVLink multirotor."""
    if mavlink:
        if sag is not None:
            raise BadInput("--sag applies to the virtual Crazyflie only, not with --mavlink")
        if telemetry_gap_at is not None or telemetry_gap:
            raise BadInput("--telemetry-gap-at and --telemetry-gap apply to the virtual Crazyflie only, not with --mavlink")
        _emulate_mavlink(port, gcs_port, autopilot, None if no_origin else origin_at, duration, loss, loss_from, latency_ms, jitter_ms,
                         mute_at, die_at, calibration, seed, log)
        return
    given = [option for name, option in MAVLINK_ONLY if _given(ctx, name)]
    if given:
        raise BadInput(f"{given[0]} applies to the virtual MAVLink multirotor: give it with --mavlink")
    port = 19850 if port is None else port
    from dataclasses import replace

    from sim.devices.crazyflie import LinkFaults, VirtualCrazyflie, serve_in_foreground
    from sim.plants.crazyflie_calibration import default_calibration, load_calibration

    try:
        vehicle = load_calibration(calibration) if calibration is not None else default_calibration()
        if sag is not None:  # checked where the vehicle takes it: one line if it is not a number >= 0
            vehicle = replace(vehicle, vbat_sag_v=sag)
        faults = LinkFaults(loss=loss, loss_from_s=loss_from, latency_ms=latency_ms, jitter_ms=jitter_ms,
                            mute_at_s=mute_at, die_at_s=die_at, seed=seed, telemetry_gap_at_s=telemetry_gap_at,
                            telemetry_gap_s=telemetry_gap)
        vcf = VirtualCrazyflie(port, calibration=vehicle, faults=faults, duration_s=duration, seed=seed, log_path=log)
        vcf.start()
    except (ValueError, OSError) as exc:
        raise BadInput(str(exc)) from None
    out.print(f"virtual Crazyflie on {vcf.uri} for {duration:g} s (Ctrl-C stops it)", highlight=False)
    _say_record(log)
    out.print(serve_in_foreground(vcf), highlight=False)


def _emulate_mavlink(port, gcs_port, autopilot, origin_at_s, duration, loss, loss_from, latency_ms, jitter_ms, mute_at, die_at,
                     calibration, seed, log) -> None:
    from sim.devices.crazyflie import LinkFaults
    from sim.devices.mavlink import DEFAULT_PORT, HOST, VirtualMavlinkVehicle, serve_in_foreground
    from sim.plants.crazyflie_calibration import load_calibration

    try:
        plant = load_calibration(calibration) if calibration is not None else None
        faults = LinkFaults(loss=loss, loss_from_s=loss_from, latency_ms=latency_ms, jitter_ms=jitter_ms,
                            mute_at_s=mute_at, die_at_s=die_at, seed=seed)
        vehicle = VirtualMavlinkVehicle(DEFAULT_PORT if port is None else port, gcs=(HOST, gcs_port), autopilot=autopilot,
                                        calibration=plant, origin_at_s=origin_at_s, faults=faults, duration_s=duration, seed=seed,
                                        log_path=log)
        vehicle.start()
    except (ValueError, OSError) as exc:
        raise BadInput(str(exc)) from None
    origin = "never" if origin_at_s is None else f"at {origin_at_s:g} s"
    out.print(f"virtual {autopilot} multirotor on udp {HOST}:{vehicle.port}, streaming to {HOST}:{gcs_port}, EKF origin {origin}; "
              f"fly it with --uri {vehicle.gcs_uri} (or {vehicle.uri}) for {duration:g} s (Ctrl-C stops it)", highlight=False)
    _say_record(log)
    out.print(serve_in_foreground(vehicle), highlight=False)


def _say_record(log: Optional[Path]) -> None:
    if log is not None:
        out.print(f"its own record: {log} (its true state at every physics step, flushed as it goes)", highlight=False, soft_wrap=True)
