"""The command line: a thin shell that parses, calls the library, and prints.

Every error a user can cause ends in one line on stderr and exit code 2.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from cfdeploy.runtime.errors import BadInput
from cfdeploy.analysis.metrics import METRIC_KEYS

app = typer.Typer(
    name="cfdeploy",
    help="Run learned controllers in one fixed-rate loop, in simulation and in flight, and measure them.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)
err = Console(stderr=True)
out = Console()


@app.callback()
def _root() -> None:
    """Run learned controllers in one fixed-rate loop, in simulation and in flight, and measure them."""


def _floats(text: str | None, option: str) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(v) for v in text.replace(";", ",").split(",") if v.strip()]
    except ValueError:
        raise BadInput(f"{option} must be a comma-separated list of numbers, not {text!r}") from None


def _scales(items: list[str]) -> dict[str, float]:
    scales = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            scales[name.strip()] = float(value)
        except ValueError:
            raise BadInput(f"--scale takes PARAMETER=FACTOR (e.g. m=1.2), not {item!r}") from None
    return scales


def _fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        return "yes" if value else "no"
    return f"{value:.4g}"


def metrics_table(metrics: dict, title: str) -> Table:
    table = Table(title=title, title_justify="left")
    table.add_column("metric")
    table.add_column("overall", justify="right")
    segments = metrics.get("segments", [])
    for i, seg in enumerate(segments):
        table.add_column(f"step {i + 1}: {seg['r_from']:.3g}->{seg['r_to']:.3g}", justify="right")
    for key in METRIC_KEYS:
        table.add_row(key, _fmt(metrics["overall"].get(key)), *(_fmt(seg.get(key)) for seg in segments))
    return table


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
    seed: int = typer.Option(0, help="seed of every random draw (measurement noise)"),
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
    as_json: bool = typer.Option(False, "--json", help="print metrics.json to stdout"),
) -> None:
    """Run a controller against a software plant and write a run directory."""
    from cfdeploy.session.simulate import PerturbationOptions, SimConfig, execute, prepare

    config = SimConfig(
        plant=plant, controller=controller, policy=policy, scenario=scenario, profile=profile, duration_s=duration, rate_hz=rate,
        realtime=realtime, seed=seed, Q=_floats(q, "--Q"), R=r_weight, out=out_dir, margins=margins, plan=plan, planner_action=planner_action,
        vehicle=vehicle, calibration=calibration,
        perturb=PerturbationOptions(
            disturbance=disturbance, disturbance_time_s=disturbance_time, disturbance_entry=disturbance_at,
            noise_sigma=noise, noise_time_s=noise_time, delay_s=delay, saturation=saturation, rate_limit=rate_limit,
            unmodelled=unmodelled, scale=_scales(scale),
        ),
    )
    run = prepare(config)
    show_progress = realtime or run.profile.duration_s * run.rate_hz > 200_000
    if show_progress:
        with Progress(TextColumn("simulating"), BarColumn(), TimeRemainingColumn(), console=err, transient=True) as bar:
            task = bar.add_task("run", total=1.0)
            outcome = execute(run, progress=lambda f: bar.update(task, completed=f))
    else:
        outcome = execute(run)
    if as_json:
        sys.stdout.write(json.dumps(json.loads((outcome.path / "metrics.json").read_text()), indent=2) + "\n")
    else:
        metrics = outcome.metrics
        if "overall" in metrics:
            out.print(metrics_table(metrics, run.title))
        timing = metrics["timing"]
        out.print(
            f"timing: period p50 {_fmt(timing['period_ms_p50'])} ms, late p99 {_fmt(timing['late_ms_p99'])} ms, "
            f"overruns {timing['overruns']}"
        )
    for event in outcome.metrics.get("events", []):
        err.print(f"[bold red]{event['kind']}[/] at t = {event['t_s']:.3f} s: {event['reason']}")
    if outcome.status == "unstable":
        err.print("[bold red]the closed loop went unstable[/]: the run is marked unstable in metrics.json")
    err.print(f"run directory: {outcome.path}")
    if outcome.status == "interrupted":
        raise typer.Exit(130)
    if outcome.status == "fault":  # the controller broke (a non-finite action): not a result to trust
        raise typer.Exit(1)


@app.command()
def train(
    plant: str = typer.Option(..., help="crazyflie, nmp, tms or auv"),
    algo: str = typer.Option(..., help="ddpg, td3, ppo or tdmpc2"),
    steps: int = typer.Option(200_000, help="environment steps"),
    seed: int = typer.Option(0, help="seed of the environment, the networks and the exploration"),
    out_dir: Path = typer.Option(Path("training"), "--out", help="where <algo>.onnx, its learning curve and config go"),
    fixed_reference: bool = typer.Option(False, "--fixed-reference", help="train on the benchmark step only (no random references)"),
) -> None:
    """Train a controller with stable-baselines3 and export it to ONNX with its model card (needs the train extra)."""
    try:
        from cfdeploy.training.train import TrainSettings
        from cfdeploy.training.train import train as run_training
    except ImportError as exc:
        raise BadInput(f"training needs the train extra (pip install -e '.[train]'): {exc.name} is missing") from None
    settings = TrainSettings(plant=plant, algo=algo, steps=steps, seed=seed,
                             env={"random_references": not fixed_reference})
    from cfdeploy.training.train import TrainingFailed

    with Progress(TextColumn(f"training {plant}/{algo}"), BarColumn(), TextColumn("{task.completed:,.0f}/{task.total:,.0f} steps"),
                  TimeRemainingColumn(), console=err) as bar:
        task = bar.add_task("train", total=steps)
        try:
            result = run_training(settings, out_dir, progress=lambda done, total: bar.update(task, completed=done))
        except TrainingFailed as exc:
            _error_line(str(exc))
            raise typer.Exit(1) from None
    err.print(f"trained in {result.wall_time_s:.0f} s; ONNX parity error {result.parity_error:.2g}")
    err.print(f"model: {result.onnx_path}  curve: {result.curve_path}  config: {result.config_path}")


@app.command()
def inspect(model: Path = typer.Argument(..., help="an ONNX controller")) -> None:
    """Print a model's card: plant, algorithm, period, observations, action, cost, training, export."""
    from cfdeploy.controllers.load import read_card

    card = read_card(model)
    out.print_json(json.dumps(card.to_dict()))


models_app = typer.Typer(help="The shipped controllers in trained_models/.", no_args_is_help=True)
app.add_typer(models_app, name="models")


@models_app.command("lqi")
def models_lqi(
    plant: list[str] = typer.Option([], help="plants to export (default: all)"),
    root: Optional[Path] = typer.Option(None, help="trained_models directory"),
) -> None:
    """Export each plant's LQI baseline as a linear ONNX graph (trained_models/<plant>/lqi.onnx)."""
    from cfdeploy.study.catalog import export_lqi
    from cfdeploy.controllers.load import trained_models_dir
    from sim.plants import PLANTS

    for name in plant or list(PLANTS):
        if name not in PLANTS:
            raise BadInput(f"unknown plant {name!r}; choose one of {', '.join(PLANTS)}")
        path = (root or trained_models_dir()) / name / "lqi.onnx"
        error = export_lqi(name, path)
        err.print(f"{path}: parity error {error:.2g}")


@models_app.command("table")
def models_table(
    root: Optional[Path] = typer.Option(None, help="trained_models directory"),
) -> None:
    """Evaluate every shipped controller and write trained_models/README.md."""
    from cfdeploy.study.catalog import catalog_markdown
    from cfdeploy.controllers.load import trained_models_dir

    root = root or trained_models_dir()
    text = catalog_markdown(root)
    (root / "README.md").write_text(text)
    err.print(f"wrote {root / 'README.md'}")


@models_app.command("export")
def models_export(
    saved: list[Path] = typer.Argument(..., help="saved trainings (<algo>.zip, with <algo>.train.json beside it)"),
) -> None:
    """Export saved stable-baselines3 trainings to ONNX again, through the parity gate (needs the train extra)."""
    try:
        from cfdeploy.training.train import TrainingFailed, export_saved
    except ImportError as exc:
        raise BadInput(f"exporting needs the train extra (pip install -e '.[train]'): {exc.name} is missing") from None
    for path in saved:
        try:
            result = export_saved(path)
        except TrainingFailed as exc:
            _error_line(str(exc))
            raise typer.Exit(1) from None
        err.print(f"{result.onnx_path}: ONNX parity error {result.parity_error:.2g}", highlight=False)


@models_app.command("accept")
def models_accept(models: list[Path] = typer.Argument(..., help="ONNX controllers to check")) -> None:
    """Run the acceptance tests of each model's plant; exit 1 if any fails."""
    from cfdeploy.study.catalog import acceptance
    from cfdeploy.controllers.load import read_card

    failed = False
    for model in models:
        card = read_card(model)
        if card.export.get("role") == "planner":  # a TD-MPC2 planner graph: accepted with the model it plans for
            out.print(f"{model}: the planner of {model.name.replace('.planner', '')}, checked with it", highlight=False)
            continue
        plant = card.plant
        for check in acceptance(model, plant):
            failed |= not check.passed
            mark = "[green]pass[/]" if check.passed else "[bold red]FAIL[/]"
            out.print(f"{model} ({plant}) {check.name}: {mark} {'' if check.passed else check.reason}")
    if failed:
        raise typer.Exit(1)


@app.command()
def fly(
    policy: str = typer.Option(..., help="an ONNX controller: a path, or a bare name (td3.onnx) in trained_models/crazyflie/"),
    profile: str = typer.Option("multistep", help="step, multistep or a CSV file (time_s,reference)"),
    duration: Optional[float] = typer.Option(None, help="profile length, s (default: the profile's)"),
    uri: str = typer.Option("radio://0/80/2M/E7E7E7E7E7", help="the vehicle: a Crazyflie at radio://DONGLE/CHANNEL/RATE/ADDRESS or udp://HOST:PORT (cfdeploy emulate), or a PX4/ArduPilot multirotor at mavlink:CONNECTION, any pymavlink connection string (e.g. mavlink:udpin:127.0.0.1:14550; cfdeploy emulate --mavlink)"),
    calibration: Optional[Path] = typer.Option(None, help="vehicle calibration JSON (default: sim/plants/calibrations/cf21plus_default.json; for mavlink: quad250_mavlink.json)"),
    connect_timeout: float = typer.Option(5.0, help="give up connecting after this many seconds"),
    keepalive: bool = typer.Option(True, "--keepalive/--no-keepalive", help="a Crazyflie: feed the firmware's emergency-stop watchdog (motors cut within 1 s of the host going silent; the vehicle then needs a reboot)"),
    plan: bool = typer.Option(True, "--plan/--no-plan", help="a TD-MPC2 model: fly its MPPI planner (--no-plan: the policy prior alone)"),
    out_dir: Optional[Path] = typer.Option(None, "--out", help="run directory (default: runs/<time>-flight-...)"),
) -> None:
    """Fly a Crazyflie (cflib) or a PX4/ArduPilot multirotor (pymavlink), real or virtual, under the safety layer; write a run directory."""
    from cfdeploy.vehicles.vehicle import check_vehicle_uri

    check_vehicle_uri(uri)  # before the heavy imports: a typo costs no wait
    from cfdeploy.session.flight import FlightConfig, fly as run_flight, prepare_flight

    flight = prepare_flight(FlightConfig(
        policy=policy, profile=profile, duration_s=duration, uri=uri, calibration=calibration, out=out_dir,
        connect_timeout_s=connect_timeout, keepalive=keepalive, plan=plan,
    ))
    # Ctrl-C lands; a second Ctrl-C during a failsafe landing cuts the motors.
    with Progress(TextColumn("{task.description}"), console=err, transient=True) as bar:
        task = bar.add_task(f"connecting to {flight.config.uri}")
        outcome = run_flight(flight, progress=lambda phase, z: bar.update(task, description=f"{phase}: z = {z:.2f} m"))
    metrics = outcome.metrics
    if "overall" in metrics:
        out.print(metrics_table(metrics, f"flight / {flight.controller.path.stem} / {flight.profile.name}"))
    link = metrics["link"]
    out.print(
        f"link: telemetry age p50 {_fmt(link['telemetry_age_ms_p50'])} ms, p99 {_fmt(link['telemetry_age_ms_p99'])} ms, "
        f"loss {_fmt(link['telemetry_loss'])}, round trip {_fmt(link['round_trip_ms'])} ms"
    )
    for event in metrics["safety"]["events"]:
        if event["action"] in ("failsafe_landing", "emergency_stop"):
            err.print(f"[bold red]{event['kind']}[/] at t = {event['t_s']:.3f} s: {event['action']}: {event['reason']}")
    for event in link.get("autopilot_events", []):  # a MAVLink vehicle: what was left to the autopilot, and why
        if event["text"].startswith(("emergency stop", "no link", "left to", "the flight ended", "the autopilot did not")):
            err.print(f"[yellow]autopilot[/] at t = {event['t_s']:.3f} s: {event['text']}", highlight=False)
    err.print(f"ended {metrics['safety']['phase']}; run directory: {outcome.path}")
    if outcome.exit_code:
        raise typer.Exit(outcome.exit_code)


@app.command()
def emulate(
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
    calibration: Optional[Path] = typer.Option(None, help="the plant's calibration JSON (default: cf21plus_default.json, or quad250_plant.json with --mavlink)"),
    sag: Optional[float] = typer.Option(None, help="a Crazyflie's battery sag: extra volts dropped at full thrust (default: the calibration's)"),
    seed: int = typer.Option(0, help="seed of the noise, loss and jitter"),
) -> None:
    """Run a virtual vehicle in the foreground, for cfdeploy fly --uri: a Crazyflie (udp://127.0.0.1:PORT) or, with --mavlink, a MAVLink multirotor."""
    if mavlink:
        if sag is not None:
            raise BadInput("--sag applies to the virtual Crazyflie only, not with --mavlink")
        _emulate_mavlink(port, gcs_port, autopilot, None if no_origin else origin_at, duration, loss, loss_from, latency_ms, jitter_ms,
                         mute_at, die_at, calibration, seed)
        return
    port = 19850 if port is None else port
    from dataclasses import replace
    from sim.plants.crazyflie_realistic import default_calibration, load_calibration
    from sim.devices.crazyflie import LinkFaults, VirtualCrazyflie, serve_in_foreground

    try:
        vehicle = load_calibration(calibration) if calibration is not None else default_calibration()
        if sag is not None:  # checked where the vehicle takes it: one line if it is not a number >= 0
            vehicle = replace(vehicle, vbat_sag_v=sag)
        faults = LinkFaults(loss=loss, loss_from_s=loss_from, latency_ms=latency_ms, jitter_ms=jitter_ms,
                            mute_at_s=mute_at, die_at_s=die_at, seed=seed)
        vcf = VirtualCrazyflie(port, calibration=vehicle, faults=faults, duration_s=duration, seed=seed)
        vcf.start()
    except (ValueError, OSError) as exc:
        raise BadInput(str(exc)) from None
    out.print(f"virtual Crazyflie on {vcf.uri} for {duration:g} s (Ctrl-C stops it)", highlight=False)
    out.print(serve_in_foreground(vcf), highlight=False)


def _emulate_mavlink(port, gcs_port, autopilot, origin_at_s, duration, loss, loss_from, latency_ms, jitter_ms, mute_at, die_at,
                     calibration, seed) -> None:
    from sim.plants.crazyflie_realistic import load_calibration
    from sim.devices.crazyflie import LinkFaults
    from sim.devices.mavlink import DEFAULT_PORT, HOST, VirtualMavlinkVehicle, serve_in_foreground

    try:
        plant = load_calibration(calibration) if calibration is not None else None
        faults = LinkFaults(loss=loss, loss_from_s=loss_from, latency_ms=latency_ms, jitter_ms=jitter_ms,
                            mute_at_s=mute_at, die_at_s=die_at, seed=seed)
        vehicle = VirtualMavlinkVehicle(DEFAULT_PORT if port is None else port, gcs=(HOST, gcs_port), autopilot=autopilot,
                                        calibration=plant, origin_at_s=origin_at_s, faults=faults, duration_s=duration, seed=seed)
        vehicle.start()
    except (ValueError, OSError) as exc:
        raise BadInput(str(exc)) from None
    origin = "never" if origin_at_s is None else f"at {origin_at_s:g} s"
    out.print(f"virtual {autopilot} multirotor on udp {HOST}:{vehicle.port}, streaming to {HOST}:{gcs_port}, EKF origin {origin}; "
              f"fly it with --uri {vehicle.gcs_uri} (or {vehicle.uri}) for {duration:g} s (Ctrl-C stops it)", highlight=False)
    out.print(serve_in_foreground(vehicle), highlight=False)


@app.command()
def report(
    runs: Optional[list[Path]] = typer.Argument(None, help="run directories (cfdeploy sim, fly, or an import): one, two side by side, or more", show_default=False),
    out_file: Optional[Path] = typer.Option(None, "--out", help="FILE.html (one self-contained file, plots embedded) or FILE.md (PNGs beside it); default: runs/reports/<time>-<runs>.html"),
    import_logs: list[Path] = typer.Option([], "--import", help="a flight log from elsewhere (CSV): import it as a run directory and report it (repeatable)"),
    columns: Optional[str] = typer.Option(None, help="--import: which column is which, time=COL,y=COL,ref=COL,u=COL (ref=VALUE: a constant reference); default: guessed from the names"),
    plant: str = typer.Option("crazyflie", help="--import: the plant the log was flown on"),
    rate: Optional[float] = typer.Option(None, help="--import: the rate its loop aimed for, Hz (default: the plant's)"),
    u_offset: Optional[float] = typer.Option(None, help="--import: subtract this from the command column (default: for a Crazyflie total thrust in N, the hover thrust; else 0)"),
    controller: Optional[str] = typer.Option(None, help="--import: a label for the controller that flew it (e.g. td3)"),
    import_out: Optional[Path] = typer.Option(None, "--import-out", help="--import: the run directory it becomes (default: runs/<time>-import-<name>)"),
) -> None:
    """Report runs: metrics, plots and timing; a simulation beside a flight, metric by metric; logs from elsewhere."""
    from cfdeploy.session.importer import import_log, parse_columns_option
    from cfdeploy.reporting.report import build_report, default_report_path, load_runs, print_document, write_document

    if not import_logs:
        used = [name for name, value in (("--columns", columns), ("--rate", rate), ("--u-offset", u_offset),
                                         ("--controller", controller), ("--import-out", import_out)) if value is not None]
        if used:
            raise BadInput(f"{used[0]} applies to --import FILE.csv only")
    if import_out is not None and len(import_logs) > 1:
        raise BadInput("--import-out names one run directory: give it with one --import only")
    mapping = parse_columns_option(columns)
    paths: list[Path] = []
    for log in import_logs:
        outcome = import_log(log, columns=mapping, plant=plant, rate_hz=rate, u_offset=u_offset, controller=controller, out=import_out)
        err.print(f"imported {log} -> {outcome.path}", highlight=False, markup=False, soft_wrap=True)
        for note in outcome.notes:
            err.print(f"  {note}", highlight=False, markup=False, soft_wrap=True)
        paths.append(outcome.path)
    paths += list(runs or [])
    if not paths:
        raise BadInput("give one or more run directories, or --import FILE.csv")
    loaded, skipped = [], []
    for path in paths:
        try:
            loaded.extend(load_runs([path]))
        except BadInput as exc:
            if len(paths) == 1:
                raise
            skipped.append(str(exc))
    if not loaded:
        raise BadInput(skipped[0] if len(skipped) == 1 else f"no run could be read ({'; '.join(skipped)})")
    loaded = load_runs([run.path for run in loaded])  # labels over the whole set; refuses a mix of plants
    document = build_report(loaded)
    document.flags[:0] = [f"left out: {reason}" for reason in skipped]
    for reason in skipped:
        _error_line(reason, prefix="warning: left out: ")
    print_document(document, out)
    target = out_file if out_file is not None else default_report_path(loaded)
    written = write_document(document, target)
    err.print(f"report: {written[0]}" + (f" (and {len(written) - 1} PNGs beside it)" if len(written) > 1 else ""),
              highlight=False, markup=False, soft_wrap=True)


@app.command()
def bench(
    plant: list[str] = typer.Option([], help="plants to run (repeatable, or comma-separated; default: every plant)"),
    controllers: Optional[str] = typer.Option(None, help="comma-separated shipped controllers, e.g. lqi,td3 (default: every one)"),
    seeds: Optional[int] = typer.Option(None, help="seeds of each noisy test (default: 5)"),
    jobs: Optional[int] = typer.Option(None, help="worker processes (default: 2, both cores of the reference machine)"),
    test_margins: bool = typer.Option(False, "--test-margins", help="margins of each test's own loop (its delay, actuator limits and dynamics) instead of the nominal plant's; minutes for the AUV's operational test"),
    out_dir: Optional[Path] = typer.Option(None, "--out", help="report directory (default: runs/<time>-bench): bench.html, bench.md with its PNGs, bench.json"),
) -> None:
    """Reproduce the benchmark study: every shipped controller on every plant's tests; tables and figures."""
    from cfdeploy.study.bench import BenchConfig, bench_document, plan, run_bench, write_bench
    from cfdeploy.reporting.report import print_document
    from cfdeploy.record import claim_run_dir, new_run_dir

    names = [name.strip() for item in plant for name in item.split(",") if name.strip()]
    config = BenchConfig(plants=names or None, controllers=[c.strip() for c in controllers.split(",") if c.strip()] if controllers else None,
                         test_margins=test_margins)
    if seeds is not None:
        config.seeds = seeds
    if jobs is not None:
        config.jobs = jobs
    the_plan = plan(config)  # checks every option before anything is written
    target = claim_run_dir(out_dir) if out_dir is not None else new_run_dir(Path("runs"), "bench")
    with Progress(TextColumn("bench"), BarColumn(), TextColumn("{task.completed}/{task.total} jobs"), TextColumn("{task.description}"),
                  TimeRemainingColumn(), console=err, transient=True) as bar:
        task = bar.add_task("", total=len(the_plan.jobs))
        result = run_bench(config, progress=lambda done, total, what: bar.update(task, completed=done, description=what))
    document = bench_document(result)
    write_bench(result, target, document)
    print_document(document, out)
    err.print(f"bench: {len(the_plan.jobs)} jobs in {result.wall_s:.1f} s on {config.jobs} worker process(es); "
              f"report: {target / 'bench.html'}, {target / 'bench.md'}, {target / 'bench.json'}", highlight=False, markup=False,
              soft_wrap=True)


def _error_line(message: str, prefix: str = "error: ") -> None:
    """One line on stderr, never wrapped."""
    print(f"cfdeploy: {prefix}{' '.join(message.split())}", file=sys.stderr, flush=True)


def _usage_error(exc: BaseException) -> bool:
    """A command-line usage error (bad option, bad value) from typer's click, whichever copy it uses."""
    return getattr(exc, "exit_code", None) == 2 and hasattr(exc, "format_message")


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the app and turn user errors into one line and exit code 2."""
    try:
        result = app(args=argv, standalone_mode=False, prog_name="cfdeploy")
    except BadInput as exc:
        _error_line(str(exc))
        return 2
    except (typer.Exit, typer.Abort, KeyboardInterrupt) as exc:
        if isinstance(exc, typer.Exit):
            return exc.exit_code
        _error_line("interrupted", prefix="")
        return 130
    except Exception as exc:
        if type(exc).__name__ == "NoArgsIsHelpError" and getattr(exc, "ctx", None) is not None:
            print(exc.ctx.get_help())
            return 0
        if _usage_error(exc):
            message = " ".join(exc.format_message().split())
            _error_line(message)
            return 2
        raise
    return result if isinstance(result, int) else 0


def entry() -> None:
    sys.exit(main())


from cfdeploy.cli import calibrate  # noqa: E402,F401  (registers cfdeploy calibrate on the app)


if __name__ == "__main__":
    entry()
