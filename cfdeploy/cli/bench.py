"""``cfdeploy bench``: the benchmark study, every shipped controller on every plant's tests."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from cfdeploy.cli.app import app, err, out


@app.command()
def bench(
    plant: list[str] = typer.Option([], help="plants to run (repeatable, or comma-separated; default: every plant)"),
    controllers: Optional[str] = typer.Option(None, help="comma-separated shipped controllers, e.g. lqi,td3 (default: every one)"),
    seeds: Optional[int] = typer.Option(None, help="seeds of each noisy test (default: 5)"),
    jobs: Optional[int] = typer.Option(None, help="worker processes (default: the machine's CPU count)"),
    address: Optional[str] = typer.Option(None, help="run the jobs as Ray tasks on the Ray cluster whose head is at HOST:PORT instead of a process pool (the sweep extra); the figures are the same"),
    test_margins: bool = typer.Option(False, "--test-margins", help="margins of each test's own loop (its delay, actuator limits and dynamics) instead of the nominal plant's; minutes for the AUV's operational test"),
    out_dir: Optional[Path] = typer.Option(None, "--out", help="report directory (default: runs/<time>-bench): bench.html, bench.md with its PNGs, bench.json"),
) -> None:
    """Reproduce the benchmark study: every shipped controller on every plant's tests; tables and figures."""
    from cfdeploy.record import claim_run_dir, new_run_dir
    from cfdeploy.reporting.report import print_document
    from cfdeploy.study.bench import BenchConfig, plan, run_bench
    from cfdeploy.study.bench_report import bench_document, write_bench

    names = [name.strip() for item in plant for name in item.split(",") if name.strip()]
    config = BenchConfig(plants=names or None, controllers=[c.strip() for c in controllers.split(",") if c.strip()] if controllers else None,
                         test_margins=test_margins)
    if seeds is not None:
        config.seeds = seeds
    if jobs is not None:
        config.jobs = jobs
    if address is not None:
        from cfdeploy.study.ray_engine import check_address, require_ray

        require_ray()
        check_address(address)
        config.address = address
    the_plan = plan(config)  # checks every option before anything is written
    target = claim_run_dir(out_dir) if out_dir is not None else new_run_dir(Path("runs"), "bench")
    with Progress(TextColumn("bench"), BarColumn(), TextColumn("{task.completed}/{task.total} jobs"), TextColumn("{task.description}"),
                  TimeRemainingColumn(), console=err, transient=True) as bar:
        task = bar.add_task("", total=len(the_plan.jobs))
        result = run_bench(config, progress=lambda done, total, what: bar.update(task, completed=done, description=what))
    document = bench_document(result)
    write_bench(result, target, document)
    print_document(document, out)
    where = f"as Ray tasks on {address}" if address is not None else f"on {config.jobs} worker process(es)"
    err.print(f"bench: {len(the_plan.jobs)} jobs in {result.wall_s:.1f} s {where}; "
              f"report: {target / 'bench.html'}, {target / 'bench.md'}, {target / 'bench.json'}", highlight=False, markup=False,
              soft_wrap=True)
