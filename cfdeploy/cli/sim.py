"""``cfdeploy sim``: a controller against a software plant, one run directory."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from cfdeploy.cli.app import app, err, out
from cfdeploy.cli.metrics_table import metrics_table
from cfdeploy.cli.parsing import parse_floats, parse_scales
from cfdeploy.reporting.format import fmt


@app.command()
def sim(
    plant: Optional[str] = typer.Option(None, help="crazyflie, nmp, tms or auv (default: crazyflie, or the plant of --policy's card)"),
    controller: Optional[str] = typer.Option(None, help="a built-in controller: lqi (the default)"),
    policy: Optional[str] = typer.Option(None, help="an ONNX controller: a path, or a bare name (td3.onnx) in trained_models/<plant>/"),
    scenario: str = typer.Option("nominal", help="nominal, perturbed, or (auv) operational"),
    profile: Optional[str] = typer.Option(None, help="step, multistep or a CSV file (time_s,reference); default: the plant's benchmark test (multistep for the crazyflie, step otherwise)"),
    duration: Optional[float] = typer.Option(None, help="run length, s (default: the profile's)"),
    rate: Optional[float] = typer.Option(None, help="control rate, Hz (default: the plant's, 100 Hz for the crazyflie, 10 Hz otherwise)"),
    realtime: bool = typer.Option(False, "--realtime", help="pace the loop by the wall clock instead of simulated time"),
    seed: int = typer.Option(0, min=0, help="seed of every random draw (measurement noise)"),
    disturbance: Optional[float] = typer.Option(None, help="step disturbance size (plant input units, or output units with --disturbance-at output)"),
    disturbance_time: Optional[float] = typer.Option(None, help="when the step disturbance starts, s"),
    disturbance_at: str = typer.Option("input", help="where it enters: input, plant (the plant's own channel, e.g. body 2 of the tms) or output"),
    noise: Optional[float] = typer.Option(None, help="measurement noise sigma, output units"),
    noise_time: Optional[float] = typer.Option(None, help="when the noise starts, s"),
    delay: Optional[float] = typer.Option(None, help="input time delay, s"),
    saturation: Optional[float] = typer.Option(None, help="actuator amplitude limit |u| <= A"),
    rate_limit: Optional[float] = typer.Option(None, help="actuator rate limit |du/dt| <= R per second"),
    unmodelled: bool = typer.Option(False, "--unmodelled", help="put Rohrs' Gu(s) = 225/(s^2+12s+225) in series with the input"),
    scale: list[str] = typer.Option([], help="scale a plant parameter, PARAMETER=FACTOR (repeatable), e.g. m=1.2"),
    q: Optional[str] = typer.Option(None, "--Q", help="LQI state weights, comma-separated over (states..., integral of e); default: the plant's"),
    r_weight: Optional[float] = typer.Option(None, "--R", help="LQI input weight; default: the plant's"),
    out_dir: Optional[Path] = typer.Option(None, "--out", help="run directory (default: runs/<time>-<plant>-...)"),
    margins: bool = typer.Option(True, "--margins/--no-margins", help="compute gain and delay margins"),
    plan: bool = typer.Option(True, "--plan/--no-plan", help="a TD-MPC2 model: run its MPPI planner (--no-plan: the policy prior alone)"),
    planner_action: str = typer.Option("mean", help="a TD-MPC2 planner applies the first step of its refitted mean (mean) or, as the paper, an elite drawn by its score (elite)"),
    vehicle: str = typer.Option("reduced", help="the Crazyflie: the paper's reduced model (reduced), or the realistic vehicle a flight meets (realistic: thrust map and lag, drag, ground effect, the floor, a delayed noisy estimate; the dry run of cfdeploy fly)"),
    calibration: Optional[Path] = typer.Option(None, help="--vehicle realistic: its calibration JSON (default: sim/plants/calibrations/cf21plus_default.json)"),
    recovery: Optional[str] = typer.Option(None, help="run-time assurance: fly --policy under a monitor that hands the vehicle to this trusted controller before it leaves its envelope, and back: lqi (the plant's LQI), or a linear controller's .onnx for the same plant (docs/safety.md)"),
    latch: bool = typer.Option(False, "--latch", help="with --recovery: once the recovery controller has the vehicle, it keeps it to the end"),
    as_json: bool = typer.Option(False, "--json", help="print metrics.json to stdout"),
) -> None:
    """Run a controller against a software plant and write a run directory."""
    from cfdeploy.session.simulate import PerturbationOptions, SimConfig, execute, prepare

    config = SimConfig(
        plant=plant, controller=controller, policy=policy, scenario=scenario, profile=profile, duration_s=duration, rate_hz=rate,
        realtime=realtime, seed=seed, Q=parse_floats(q, "--Q"), R=r_weight, out=out_dir, margins=margins, plan=plan,
        planner_action=planner_action, vehicle=vehicle, calibration=calibration, recovery=recovery, latch=latch,
        perturb=PerturbationOptions(
            disturbance=disturbance, disturbance_time_s=disturbance_time, disturbance_entry=disturbance_at,
            noise_sigma=noise, noise_time_s=noise_time, delay_s=delay, saturation=saturation, rate_limit=rate_limit,
            unmodelled=unmodelled, scale=parse_scales(scale),
        ),
    )
    run = prepare(config)
    show_progress = (realtime or run.profile.duration_s * run.rate_hz > 200_000) and err.is_interactive
    if show_progress:
        # Drawn from the loop's own progress calls (every 256 ticks), not by rich's refresh thread: a thread at
        # normal priority that holds the interpreter stalls a --realtime loop whenever other work holds the CPUs.
        with Progress(TextColumn("simulating"), BarColumn(), TimeRemainingColumn(), console=err, transient=True,
                      auto_refresh=False) as bar:
            task = bar.add_task("run", total=1.0)
            outcome = execute(run, progress=lambda f: bar.update(task, completed=f, refresh=True))
    else:
        outcome = execute(run)
    if as_json:
        sys.stdout.write(json.dumps(json.loads((outcome.path / "metrics.json").read_text()), indent=2) + "\n")
    else:
        metrics = outcome.record
        if metrics.measured:
            out.print(metrics_table(metrics, run.title))
        timing = metrics.timing
        out.print(
            f"timing: period p50 {fmt(timing['period_ms_p50'])} ms, late p99 {fmt(timing['late_ms_p99'])} ms, "
            f"overruns {timing['overruns']}"
        )
        takeoff = run.takeoff()
        if takeoff is not None:
            out.print(f"take-off first, as a flight's: the thrust ramp until lift-off from {fmt(takeoff.floor_z_m)} m, then "
                      f"{fmt(takeoff.limits.takeoff_rate_m_s)} m/s to {fmt(takeoff.level_m)} m, by the flight's safety machine; "
                      "measured over the profile, t from its start, step 1 from the floor")
    for event in outcome.record.events:
        err.print(f"[bold red]{event.kind}[/] at t = {event.t_s:.3f} s: {event.reason}")
    if outcome.status == "unstable":
        err.print("[bold red]the closed loop went unstable[/]: the run is marked unstable in metrics.json")
    if outcome.status == "fault":
        err.print("[bold red]the controller failed[/]: the run is marked fault in metrics.json")
    err.print(f"run directory: {outcome.path}")
    if outcome.status == "interrupted":
        raise typer.Exit(130)
    # One rule (README, "Exit codes"): a loop stopped before the profile's end, diverged (unstable) or broken by a
    # non-finite value (fault), exits 1 with its run directory complete; a run to the end exits 0, stable or not.
    if outcome.status in ("unstable", "fault"):
        raise typer.Exit(1)
