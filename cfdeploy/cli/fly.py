"""``cfdeploy fly``: a real or virtual vehicle under the safety layer, one run directory."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import typer
from rich.progress import Progress, TextColumn

from cfdeploy.cli.app import app, err, out
from cfdeploy.cli.metrics_table import metrics_table
from cfdeploy.reporting.format import fmt


@app.command()
def fly(
    policy: str = typer.Option(..., help="an ONNX controller: a path, or a bare name (td3.onnx) in trained_models/crazyflie/"),
    profile: str = typer.Option("multistep", help="step, multistep or a CSV file (time_s,reference)"),
    duration: Optional[float] = typer.Option(None, help="profile length, s (default: the profile's)"),
    uri: str = typer.Option("radio://0/80/2M/E7E7E7E7E7", help="the vehicle: a Crazyflie at radio://DONGLE/CHANNEL/RATE/ADDRESS or udp://HOST:PORT (cfdeploy emulate), or a PX4/ArduPilot multirotor at mavlink:CONNECTION, any pymavlink connection string (e.g. mavlink:udpin:127.0.0.1:14550; cfdeploy emulate --mavlink)"),
    calibration: Optional[Path] = typer.Option(None, help="vehicle calibration JSON (default: sim/plants/calibrations/cf21plus_default.json; for mavlink: quad250_mavlink.json)"),
    connect_timeout: Optional[float] = typer.Option(None, help="give up connecting after this many seconds (default 5; for mavlink: 60, which covers an ArduPilot's EKF origin, set about 40 s after boot in SITL; the progress line says what it waits for)"),
    keepalive: bool = typer.Option(True, "--keepalive/--no-keepalive", help="a Crazyflie: feed the firmware's emergency-stop watchdog (motors cut within 1 s of the host going silent; the vehicle then needs a reboot)"),
    reboot: bool = typer.Option(True, "--reboot/--no-reboot", help="a Crazyflie: reboot it over the radio (cflib's power switch) when it is found locked at connect, and after a flight that leaves it locked (the keepalive's watchdog), so the next flight needs no hands (--no-reboot: leave it; a locked vehicle is refused)"),
    plan: bool = typer.Option(True, "--plan/--no-plan", help="a TD-MPC2 model: fly its MPPI planner (--no-plan: the policy prior alone)"),
    recovery: Optional[str] = typer.Option(None, help="run-time assurance: fly --policy under a monitor that hands the vehicle to this trusted controller before it leaves its envelope, and back: lqi (the Crazyflie's flight LQI), or a linear controller's .onnx (docs/safety.md); the safety layer stays under both"),
    latch: bool = typer.Option(False, "--latch", help="with --recovery: once the recovery controller has the vehicle, it keeps it to the end"),
    out_dir: Optional[Path] = typer.Option(None, "--out", help="run directory (default: runs/<time>-flight-...)"),
) -> None:
    """Fly a Crazyflie (cflib) or a PX4/ArduPilot multirotor (pymavlink), real or virtual, under the safety layer; write a run directory."""
    from cfdeploy.vehicles.vehicle import check_vehicle_uri, vehicle_for_uri

    check_vehicle_uri(uri)  # before the heavy imports: a typo costs no wait
    from cfdeploy.reporting.hover import hover_difference_line
    from cfdeploy.session.flight import FlightConfig, prepare_flight
    from cfdeploy.session.flight import fly as run_flight
    from cfdeploy.vehicles.mavlink.events import HANDOVER_KINDS  # what a MAVLink vehicle was left to do

    if connect_timeout is None:  # the kind's own: a MAVLink vehicle may need a minute for its EKF origin
        connect_timeout = vehicle_for_uri(uri).default_connect_timeout_s
    flight = prepare_flight(FlightConfig(
        policy=policy, profile=profile, duration_s=duration, uri=uri, calibration=calibration, out=out_dir,
        connect_timeout_s=connect_timeout, keepalive=keepalive, reboot=reboot, plan=plan, recovery=recovery, latch=latch,
    ))
    # Ctrl-C lands; a second Ctrl-C during a failsafe landing cuts the motors.
    # Only on a terminal: off one, rich ends a progress display with a blank line (before an error's one line, too).
    with Progress(TextColumn("{task.description}"), console=err, transient=True, disable=not err.is_interactive) as bar:
        task = bar.add_task(f"connecting to {flight.config.uri}")
        with _ShowWaits(lambda text: bar.update(task, description=text)):  # what connecting waits for (the EKF, ...)
            outcome = run_flight(flight, progress=lambda phase, z: bar.update(task, description=f"{phase}: z = {z:.2f} m"))
    metrics = outcome.record
    if metrics.measured:
        out.print(metrics_table(metrics, f"flight / {flight.controller.path.stem} / {flight.profile.name}"))
    link = metrics.link
    out.print(
        f"link: telemetry age p50 {fmt(link['telemetry_age_ms_p50'])} ms, p99 {fmt(link['telemetry_age_ms_p99'])} ms, "
        f"loss {fmt(link['telemetry_loss'])}, round trip {fmt(link['round_trip_ms'])} ms"
    )
    for event in metrics.safety["events"]:
        if event["action"] in ("failsafe_landing", "emergency_stop", "no_flight"):
            err.print(f"[bold red]{event['kind']}[/] at t = {event['t_s']:.3f} s: {event['action']}: {event['reason']}")
        elif event["kind"] in ("reboot", "vehicle_locked", "cflib_warning"):
            err.print(f"[yellow]{event['kind']}[/]: {event['reason']}", highlight=False)
    if (hover_line := hover_difference_line(metrics.safety.get("hover"))) is not None:
        err.print(hover_line, highlight=False)
    for event in link.get("autopilot_events", []):  # a MAVLink vehicle: what was left to the autopilot, and why
        if event["kind"] in HANDOVER_KINDS:
            err.print(f"[yellow]autopilot[/] at t = {event['t_s']:.3f} s: {event['reason']}", highlight=False)
    if outcome.not_restored:
        err.print(f"[bold yellow]not put back on the vehicle[/]: {'; '.join(outcome.not_restored)}; set it right from a ground station",
                  highlight=False, soft_wrap=True)
    err.print(f"ended {metrics.safety['phase']}; run directory: {outcome.path}")
    if outcome.exit_code:
        raise typer.Exit(outcome.exit_code)


class _ShowWaits(logging.Handler):
    """While installed (a context manager): what a vehicle's backend says it waits for while connecting (its INFO
    records, logger ``cfdeploy.vehicles``), handed to ``show``."""

    def __init__(self, show) -> None:
        super().__init__(logging.INFO)
        self.show, self.logger, self.level_before = show, logging.getLogger("cfdeploy.vehicles"), logging.NOTSET

    def emit(self, record: logging.LogRecord) -> None:
        self.show(record.getMessage())

    def __enter__(self) -> "_ShowWaits":
        self.level_before = self.logger.level
        self.logger.setLevel(logging.INFO)
        self.logger.addHandler(self)
        return self

    def __exit__(self, *exc: object) -> None:
        self.logger.removeHandler(self)
        self.logger.setLevel(self.level_before)
