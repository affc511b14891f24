"""The benchmark's report: the runs summarised per test and controller, its document (a table per plant and test,
the study's figures and the judged-by-both table beside each nominal one, the figures), and its files.

``summarise`` turns a ``cfdeploy.study.bench.BenchResult`` into the cells (mean and spread over the seeds, the
margins, how the runs ended); ``bench_document`` lays them out; ``write_bench`` writes bench.html, bench.md with its
PNGs, and bench.json (every run's numbers).
"""

from __future__ import annotations

import dataclasses
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np

from cfdeploy import __version__
from cfdeploy.analysis.compare import spread
from cfdeploy.analysis.metrics import METRIC_KEYS, response_label
from cfdeploy.criteria.judgement import LABEL_LEGEND
from cfdeploy.criteria.study_figures import study_nominal
from cfdeploy.record import write_json
from cfdeploy.reporting.report import Document, Figure, Paragraph, Section, Table, Trace, overlay_png, write_document
from cfdeploy.runtime.errors import BadInput
from cfdeploy.study.bench import BenchConfig, BenchResult, BenchTest
from cfdeploy.study.bench_rows import MARGIN_LEGEND, RESPONSE_LEGEND, judged_table, margin_text, optimum_paragraph, response_cell, study_table
from cfdeploy.study.model_table import row_name, shipped_twins, study_twins_note
from cfdeploy.study.study_tables import bound_note
from sim.plants import PLANTS


def summarise(result: BenchResult) -> dict[str, dict[str, dict[str, Any]]]:
    """test key -> controller -> {metric: Spread, "stable": (k, n), "margins": ...}."""
    runs: dict[tuple[str, str], list[dict]] = {}
    margins: dict[tuple, dict] = {}
    for item in result.results:
        if item["kind"] == "run":
            runs.setdefault((item["test"], item["controller"]), []).append(item)
        elif item["kind"] == "margins":
            margins[(item["test"], item["controller"])] = item["margins"]
    tests = {t.key: t for t in result.plan.tests}
    table: dict[str, dict[str, dict[str, Any]]] = {}
    for test in result.plan.tests:
        for controller, _ in result.plan.controllers.get(test.plant, []):
            items = sorted(runs.get((test.key, controller), []), key=lambda i: i["seed"])
            if not items:
                continue
            if result.config.test_margins:
                m = margins.get((test.key, controller))
            else:
                m = next((v for (k, c), v in margins.items() if c == controller and tests[k].margin_key == test.margin_key), None)
            row: dict[str, Any] = {}
            for key in METRIC_KEYS:
                if key in ("GM_dB", "DM_s"):
                    row[key] = spread([m.get(key) if m else None])
                else:
                    row[key] = spread((i.get("overall") or {}).get(key) for i in items)
            costs = [i["J"] for i in items if "J" in i]
            if costs:
                row["J"] = spread(costs)
            row["stable"] = (sum(1 for i in items if i.get("stable")), len(items))
            row["responses"] = [response_label(i.get("status"), i.get("stable"), i.get("settled")) for i in items]
            row["margins"] = m
            row["seeds"] = len(items)
            table.setdefault(test.key, {})[controller] = row
    return table


def _overlay_png(test: BenchTest, result: BenchResult) -> bytes | None:
    """The PNG of every controller's output and command on ``test`` (seed 0 of a noisy one); None where none has a trace."""
    traces, reference = [], None
    for controller, _ in result.plan.controllers.get(test.plant, []):
        item = next((i for i in result.results if i["kind"] == "run" and i["test"] == test.key and i["controller"] == controller
                     and "trace" in i), None)
        if item is None:
            continue
        tr = {k: np.asarray(v) for k, v in item["trace"].items()}
        traces.append(Trace(controller, tr["t"], tr["y"], tr["u"]))
        reference = reference or (tr["t"], tr["r"])
    if not traces:
        return None
    spec = PLANTS[test.plant].spec
    seed = " (seed 0)" if test.noisy else ""
    return overlay_png(traces, reference, f"{test.plant}: {test.title}{seed}", spec.output_unit, spec.input_name, spec.input_unit)


def _where_jobs_ran(config: BenchConfig) -> str:
    """Where the bench's jobs ran, as the report's subtitle says it: on worker processes, or as Ray tasks."""
    if config.address is not None:
        return f"as Ray tasks on the cluster at {config.address}"
    return f"on {config.jobs} worker process{'es' if config.jobs > 1 else ''}"


def bench_document(result: BenchResult) -> Any:
    """The report: one table per plant and test (a row per controller), the study's figures beside the nominal one's, figures."""
    config = result.config
    summary = summarise(result)
    doc = Document("Benchmark study", subtitle=(
        f"cfdeploy {__version__}, {result.started_utc}, {platform.node()} ({os.cpu_count()} CPUs); {len(result.plan.jobs)} runs "
        f"and margin tests in {result.wall_s:.1f} s {_where_jobs_ran(config)}; "
        f"noisy tests over {config.seeds} seed{'s' if config.seeds > 1 else ''}."
    ))
    margins_text = ("GM_dB and DM_s: the empirical margins of each test's own loop (its structural perturbations included)."
                    if config.test_margins else
                    "GM_dB and DM_s: the empirical margins of the controller's loop on the nominal plant (the reduced model, "
                    "or the noise-free realistic vehicle for its table); one value per controller, repeated in each test.")
    setup = [Paragraph(margins_text),
             Paragraph("A noisy test (measurement noise, or the realistic vehicle's estimator) is run once per seed: a cell is "
                       "the mean ± the sample standard deviation over the seeds, and (k/n) says the metric exists in only k of "
                       "the n seeds (a step that did not settle has no t_s). 'response' says how the runs ended.")]
    setup += [Paragraph(RESPONSE_LEGEND), Paragraph(MARGIN_LEGEND), Paragraph(bound_note()), Paragraph(LABEL_LEGEND)]
    crazyflie_twins = shipped_twins([Path(m) for _, m in result.plan.controllers.get("crazyflie", [])])
    if crazyflie_twins:
        setup.append(Paragraph(study_twins_note(crazyflie_twins, bench=True)))
    setup += [Paragraph(note) for note in result.plan.notes]
    doc.sections.append(Section("Setup", setup))
    optima: dict[str, dict[str, dict[str, Any]]] = {}
    for item in result.results:
        if item["kind"] == "optimum":
            optima.setdefault(item["test"].split("/")[0], {})[item["controller"]] = item["optimum"]
    for plant in PLANTS:
        tests = [t for t in result.plan.tests if t.plant == plant]
        if not tests:
            continue
        twins = shipped_twins([Path(m) for _, m in result.plan.controllers.get(plant, [])])
        names = {c: row_name(c, twins) for c, _ in result.plan.controllers.get(plant, [])}
        doc.sections.append(Section(f"{plant}: {PLANTS[plant].spec.title}"))
        section = doc.sections[-1]
        for test in tests:
            rows = []
            for controller, row in summary.get(test.key, {}).items():
                cells = [margin_text(row["margins"], key) if key in ("GM_dB", "DM_s") else row[key].text() for key in METRIC_KEYS]
                rows.append([names.get(controller, controller), *cells, response_cell(row["responses"])])
            seeds = f"{config.seeds} seeds" if test.noisy else "noise-free: one run"
            section.blocks.append(Table(f"{plant}, {test.title} ({seeds})", ["controller", *METRIC_KEYS, "response"], rows,
                                        test.description))
            if test.scenario == "nominal" and test.vehicle == "reduced":
                table, data = study_table(plant, test, summary, tests, names, twins)
                section.blocks.append(table)
                doc.data.setdefault("study", {})[plant] = data
                judged, labels = judged_table(plant, test, summary, data, optima.get(plant, {}), names, twins)
                section.blocks += [optimum_paragraph(plant, optima.get(plant, {})), judged]
                doc.data.setdefault("optimum", {})[plant] = {"optima": optima.get(plant, {}), "judged": labels}
            png = _overlay_png(test, result)
            if png is not None:
                section.blocks.append(Figure(png, f"{plant}, {test.title}: every controller's output and command",
                                             test.key.replace("/", "-")))
    doc.data["summary"] = {test: {c: {k: (dataclasses.asdict(v) if hasattr(v, "mean") else v) for k, v in row.items()}
                                  for c, row in rows.items()} for test, rows in summary.items()}
    return doc


def write_bench(result: BenchResult, out_dir: Path, doc: Any = None) -> list[Path]:
    """bench.html (self-contained), bench.md with its PNGs, and bench.json (every run's numbers) in ``out_dir``."""
    doc = doc if doc is not None else bench_document(result)
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInput(f"cannot create {out_dir}: {exc.strerror}") from None
    written = write_document(doc, out_dir / "bench.html")
    written += write_document(doc, out_dir / "bench.md")
    config = dataclasses.asdict(result.config)
    config["models_root"] = str(config["models_root"]) if config["models_root"] else None
    data = {
        "config": config, "started_utc": result.started_utc, "wall_s": result.wall_s, "notes": result.plan.notes,
        "summary": doc.data["summary"], "study": {**study_nominal().to_dict(), "verdicts": doc.data.get("study", {})},
        "optimum": doc.data.get("optimum", {}),
        "results": [{k: v for k, v in item.items() if k != "trace"} for item in result.results],
    }
    write_json(out_dir / "bench.json", data)
    return [*written, out_dir / "bench.json"]


__all__ = ["bench_document", "summarise", "write_bench"]
