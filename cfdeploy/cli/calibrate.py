"""``cfdeploy calibrate``: fit the realistic vehicle to flight logs, or check a calibration against a log.

Thin: it parses, calls ``cfdeploy.identification``, and prints. The method
and what it identifies are in docs/calibration.md.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from cfdeploy.cli.app import app, err, out
from cfdeploy.reporting.format import fmt
from cfdeploy.runtime.errors import BadInput


@app.command()
def calibrate(
    logs: list[Path] = typer.Argument(..., help="flight logs: run directories of this tool, or CSVs from elsewhere (--columns)"),
    columns: Optional[str] = typer.Option(None, help="a CSV's columns, ROLE=COLUMN pairs over time, y (the altitude estimate), vz and cmd (the thrust command as sent, firmware units), e.g. time=Time,y=Altitude,vz=Velocity,cmd=PWM (default: guessed from the header's names)"),
    calibration: Optional[Path] = typer.Option(None, help="a fit: the prior, whose values the fit starts from and holds where the logs say nothing (default: sim/plants/calibrations/cf21plus_default.json); --check: the calibration to check"),
    out_path: Optional[Path] = typer.Option(None, "--out", help="a fit: where the fitted calibration JSON goes"),
    plot: Optional[Path] = typer.Option(None, help="a PNG of measured against predicted altitude over the 1 s windows of --check (of the first log, for a fit)"),
    check: bool = typer.Option(False, "--check", help="check --calibration against one LOG instead of fitting: RMSE of the altitude 0.5, 1 and 2 s ahead, beside the default calibration and two naive predictors"),
    as_json: bool = typer.Option(False, "--json", help="--check: print the figures as JSON"),
    bootstrap: int = typer.Option(30, help="a fit: block-bootstrap replicas for the uncertainties (0: none)"),
    seed: int = typer.Option(0, help="a fit: seed of the bootstrap's draws"),
    until: Optional[float] = typer.Option(None, "--until", help="a fit: use each log only up to this time, s from its first row (e.g. fit one half, check the other)"),
    check_from: Optional[float] = typer.Option(None, "--from", help="--check: windows from this time, s from the log's first row, if after lift-off"),
    name: Optional[str] = typer.Option(None, help="a fit: the calibration's name (default: the --out file's stem)"),
) -> None:
    """Identify the realistic Crazyflie from flight logs (--out cal.json), or check a calibration against a log (--check)."""
    from cfdeploy.identification import CALIBRATE_ROLES, COLUMNS_EXAMPLE, read_flight_log
    from cfdeploy.record.foreign_columns import parse_columns_option

    mapping = parse_columns_option(columns, roles=CALIBRATE_ROLES, example=COLUMNS_EXAMPLE)
    if plot is not None and not plot.parent.is_dir():
        raise BadInput(f"--plot {plot}: no directory {plot.parent}")
    if check_from is not None and not math.isfinite(check_from):
        raise BadInput(f"--from must be a number of seconds, not {check_from:g}")
    if check:
        _refuse_options({"--out": out_path, "--until": until, "--name": name}, "a fit, not --check")
        if len(logs) != 1:
            raise BadInput(f"--check takes one log, not {len(logs)}")
        if calibration is None:
            raise BadInput("--check needs --calibration CAL.json: the calibration to check")
        _check(read_flight_log(logs[0], mapping), _load(calibration), as_json, plot, check_from)
        return
    _refuse_options({"--json": as_json or None, "--from": check_from}, "--check")
    if out_path is None:
        raise BadInput("give --out CAL.json: where the fitted calibration goes (or --check to check one)")
    if not out_path.parent.is_dir():
        raise BadInput(f"--out {out_path}: no directory {out_path.parent}")
    if bootstrap < 0 or bootstrap == 1:
        raise BadInput(f"--bootstrap takes 0 (no uncertainties) or 2 and more replicas, not {bootstrap}")
    if until is not None and not (until > 0 and math.isfinite(until)):
        raise BadInput(f"--until must be a positive number of seconds, not {until:g}")
    prior = _load(calibration)
    flights = [read_flight_log(path, mapping) for path in logs]  # every log is checked before the fit starts
    _fit(flights, prior, out_path, name or out_path.stem, plot, bootstrap, seed, until)


def _refuse_options(given: dict, what: str) -> None:
    for option, value in given.items():
        if value is not None:
            raise BadInput(f"{option} applies to {what}")


def _load(path: Optional[Path]):
    from sim.plants.crazyflie_calibration import default_calibration, load_calibration

    if path is None:
        return default_calibration()
    try:
        return load_calibration(path)
    except ValueError as exc:
        raise BadInput(f"--calibration: {exc}") from None


def _with_sd(value: float, sd: float) -> tuple[str, str]:
    """A value and its uncertainty, both to the uncertainty's second significant digit."""
    if not sd > 0.0 or not math.isfinite(sd):
        return f"{value:.5g}", "-"
    digits = max(0, 1 - int(math.floor(math.log10(sd))))
    return f"{value:.{digits}f}", f"{sd:.{digits}f}"


def _fit(flights, prior, out_path: Path, name: str, plot: Optional[Path], bootstrap: int, seed: int, until: Optional[float]) -> None:
    from cfdeploy.identification import FITTED, HELD, fit_calibration, recorded
    from sim.plants.crazyflie_calibration import save_calibration

    with Progress(TextColumn("calibrate"), BarColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=err,
                  transient=True) as bar:
        task = bar.add_task("", total=1 + bootstrap)
        result = fit_calibration(flights, prior, bootstrap=bootstrap, seed=seed, until_s=until,
                                 progress=lambda done, total, what: bar.update(task, completed=done, description=what))
    sources = [f"{log.name} (sha256 {log.sha256[:12]})" for log in flights]
    fitted = recorded(result, prior, name, sources)
    try:
        save_calibration(fitted, out_path)
    except OSError as exc:
        raise BadInput(f"--out {out_path}: cannot write it ({exc.strerror or exc})") from None
    table = Table(title=f"fitted to {', '.join(log.name for log in flights)}{'' if until is None else f' up to {until:g} s'} "
                        f"(prior {prior.name}; " + (f"+- one sd over {bootstrap} bootstrap replicas)" if bootstrap else "no bootstrap: no uncertainties)"),
                  title_justify="left")
    for column, justify in (("value", "left"), ("fitted", "right"), ("+-", "right"), ("unit", "left"), ("what", "left")):
        table.add_column(column, justify=justify)
    for f in FITTED:
        table.add_row(f.name, *_with_sd(result.values[f.name], result.sd[f.name]), f.unit, f.text)
    table.add_row("effective_lag_s", *_with_sd(result.values["effective_lag_s"], result.sd["effective_lag_s"]), "s",
                  "lag + both delays")
    table.add_row("motor_thrust_full_n", fmt(fitted.motor_thrust_full_n), "-", "N", "from hover and mass")
    out.print(table)
    out.print(f"held at the prior: {', '.join(HELD)}", highlight=False)
    for log, errors in zip(flights, result.in_sample(1.0)):
        if len(errors["model"]):
            rms = {k: 100.0 * float((errors[k] ** 2).mean() ** 0.5) for k in ("model", "constant_vz", "z_held")}
            out.print(f"{log.name}: 1 s ahead, {fmt(rms['model'])} cm RMSE over {len(errors['model'])} windows (constant vz "
                      f"{fmt(rms['constant_vz'])} cm, z held {fmt(rms['z_held'])} cm), on the log it was fitted to", highlight=False)
    if plot is not None:
        _plot(plot, flights[0], fitted)
    err.print(f"calibration: {out_path}", highlight=False)


def _check(log, calibration, as_json: bool, plot: Optional[Path], check_from: Optional[float]) -> None:
    from cfdeploy.identification import check_calibration

    figures = check_calibration(log, calibration, from_s=check_from)
    if plot is not None:
        _plot(plot, log, calibration, check_from)
    if as_json:
        sys.stdout.write(json.dumps(figures, indent=2) + "\n")
        return
    begin = log.liftoff_s if check_from is None else max(log.liftoff_s, check_from)
    table = Table(title=f"{calibration.name} on {log.name}: altitude error at the end of each window from t = {begin:.3g} s "
                        f"(lift-off {log.liftoff_s:.3g} s), RMSE in cm", title_justify="left")
    for column in ("window", "n", calibration.name, "default", "z held", "constant vz", "vs constant vz"):
        table.add_column(column, justify="right")
    for horizon, row in sorted(figures["windows"].items(), key=lambda item: float(item[0])):
        ratio = row["constant_vz_rmse_m"] / row["rmse_m"] if row["rmse_m"] and row["constant_vz_rmse_m"] is not None else None
        table.add_row(f"{float(horizon):g} s", str(row["n"]), *(_cm(row[k]) for k in ("rmse_m", "default_rmse_m", "z_held_rmse_m",
                      "constant_vz_rmse_m")), f"{ratio:.2f}x better" if ratio and ratio >= 1.0 else
                      (f"{1.0 / ratio:.2f}x worse" if ratio else "-"))
    out.print(table)


def _cm(value: Optional[float]) -> str:
    return fmt(None if value is None else 100.0 * value)


def _plot(path: Path, log, calibration, check_from: Optional[float] = None) -> None:
    from cfdeploy.identification.plot import plot_windows

    try:
        plot_windows(path, log, calibration, 1.0, check_from)
    except (OSError, ValueError) as exc:  # no such directory; a suffix matplotlib cannot write
        raise BadInput(f"--plot {path}: cannot write it ({getattr(exc, 'strerror', None) or exc})") from None
    err.print(f"plot: {path}", highlight=False)
