"""``cfdeploy report``: run directories (and logs from elsewhere, imported first) as one report."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cfdeploy.cli.app import app, err, error_line, out
from cfdeploy.runtime.errors import BadInput

# The suffixes cfdeploy.reporting.writer.write_document renders (and its message for any other), checked here before
# the report is built, printed or a log imported: a name it would refuse at the end is refused first.
REPORT_SUFFIXES = (".html", ".htm", ".md", ".markdown")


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
    from cfdeploy.record.foreign_columns import parse_columns_option
    from cfdeploy.record.run_data import label_runs, load_run
    from cfdeploy.reporting.report import build_report, default_report_path, print_document, write_document
    from cfdeploy.session.importer import import_log

    if out_file is not None and out_file.suffix.lower() not in REPORT_SUFFIXES:  # before anything is imported or printed
        raise BadInput(f"--out {out_file}: give a file name ending in .html (one self-contained file) or .md (PNGs beside it)")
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
            loaded.append(load_run(path))
        except BadInput as exc:
            if len(paths) == 1:
                raise
            skipped.append(str(exc))
    if not loaded:
        raise BadInput(skipped[0] if len(skipped) == 1 else f"no run could be read ({'; '.join(skipped)})")
    loaded = label_runs(loaded)  # labels over the whole set; refuses a mix of plants (each run is read once)
    document = build_report(loaded, _optimum_beside(loaded[0]) if len(loaded) == 1 else None)
    document.flags[:0] = [f"left out: {reason}" for reason in skipped]
    for reason in skipped:
        error_line(reason, prefix="warning: left out: ")
    print_document(document, out)
    target = out_file if out_file is not None else default_report_path(loaded)
    written = write_document(document, target)
    err.print(f"report: {written[0]}" + (f" (and {len(written) - 1} PNGs beside it)" if len(written) > 1 else ""),
              highlight=False, markup=False, soft_wrap=True)


def _optimum_beside(run):
    """The optimum of a simulated run's test, where it is its plant's nominal benchmark test (J* and its response, for the
    report to draw beside it); None for any other run (a flight, a perturbed run, the realistic vehicle), or where the
    optimum cannot be solved (CasADi missing: a line says so)."""
    from cfdeploy.criteria.judgement import run_beside_optimum
    from cfdeploy.reporting.report import OptimumBeside

    try:
        beside = run_beside_optimum(run)
    except BadInput as exc:
        error_line(f"J* left out of the report: {exc}", prefix="warning: ")
        return None
    if beside is None:
        return None
    best = beside.best
    overall = best.metrics()["overall"]
    return OptimumBeside(beside.J, best.J_measured, best.t, best.y, best.u, overall.get("M_p"), overall.get("t_s"))
