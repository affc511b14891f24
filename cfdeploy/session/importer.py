"""Logs from elsewhere: a foreign flight log (CSV) turned into a run directory and measured like any run.

``import_log`` reads the CSV (``cfdeploy.record.log.read_table``: units in the
header as ``name [unit]`` or ``name (unit)``), decides which column is time,
output, reference and command (``guess_columns``, or the user's
``--columns``), and writes log.csv, manifest.json, metrics.json and plot.png
with the same metrics code as a simulation (``cfdeploy.analysis.metrics.run_metrics``).

The metrics use the log's own time stamps: integrals by the trapezoidal rule
over the real intervals, the command held for its real duration, rise and
settling times interpolated between the real samples. A loop that did not
keep its rate (a sleep-paced one, say) is measured as it ran, and its timing
(period p50/p99, the rate it really ran at, the ticks it missed against the
rate it aimed for) goes in metrics.json under "timing".
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cfdeploy.analysis.metrics import run_metrics, segment_bounds
from cfdeploy.record import Manifest, Metrics, read_table
from cfdeploy.record.foreign_columns import IMPORT_ROLES as ROLES
from cfdeploy.record.foreign_columns import columns_list, find_column, guess_columns, header_words, time_scale
from cfdeploy.runtime.columns import loop_units
from cfdeploy.runtime.errors import BadInput
from cfdeploy.session.run_session import RunSession
from sim.plants import PLANTS, make_plant

G_M_S2 = 9.81  # as in the vehicle calibrations


@dataclass
class ImportOutcome:
    path: Path
    mapping: dict[str, str]  # role -> source column (or "constant VALUE")
    notes: list[str] = field(default_factory=list)  # what the import decided, for the user
    record: Metrics | None = None  # what metrics.json holds

    @property
    def metrics(self) -> dict[str, Any]:
        """metrics.json's content, as written (``record.to_dict()``)."""
        return self.record.to_dict() if self.record is not None else {}


def _hover_thrust_n(plant: str) -> float | None:
    if plant != "crazyflie":
        return None
    return float(make_plant(plant).parameters()["m"]) * G_M_S2


def _slug(name: str) -> str:
    return re.sub(r"[^0-9a-z]+", "_", name.lower()).strip("_") or "column"


def import_log(
    path: Path,
    columns: dict[str, str] | None = None,
    plant: str = "crazyflie",
    rate_hz: float | None = None,
    u_offset: float | None = None,
    controller: str | None = None,
    out: Path | None = None,
    runs_root: Path = Path("runs"),
) -> ImportOutcome:
    """Turn a foreign CSV log into a run directory; raises ``BadInput`` naming the file and the problem.

    Parameters
    ----------
    columns : role -> column, overriding the guess (roles: time, y, ref, u);
        ``ref`` may be a number, a constant reference.
    plant : the plant the log was flown on (for its units, actuator range and
        hover thrust).
    rate_hz : the rate the logged loop aimed for (default: the plant's); the
        timing says how far it fell short.
    u_offset : subtracted from the command column. Default: for a Crazyflie
        log whose command is a total thrust in N, the hover thrust m g of the
        study's 27 g vehicle, so that u is the deviation from hover the
        metrics use (and the simulation logs); 0 otherwise.
    controller : a label for the controller that flew (e.g. td3).
    """
    from cfdeploy.analysis.timing import timing_integrity
    from cfdeploy.reporting.figures import plot_run

    path = Path(path)
    if plant not in PLANTS:
        raise BadInput(f"unknown plant {plant!r}; choose one of {', '.join(PLANTS)}")
    spec = PLANTS[plant].spec
    if rate_hz is not None and not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise BadInput(f"--rate must be a positive number of Hz, not {rate_hz:g}")
    if u_offset is not None and not math.isfinite(u_offset):
        raise BadInput("--u-offset must be a finite number")
    table = read_table(path, allow_text=True)
    given = dict(columns or {})
    guessed = guess_columns(table.names)
    mapping: dict[str, str] = {}
    notes: list[str] = [f"read {table.rows} rows of {path.name}"] + [f"{path.name}: {n}" for n in table.notes]
    constant_ref: float | None = None
    for role in ROLES:
        if role in given:
            wanted = given[role]
            name = find_column(table, wanted)
            if name is None and role == "ref":
                try:
                    constant_ref = float(wanted)
                except ValueError:
                    constant_ref = None
                if constant_ref is not None and math.isfinite(constant_ref):
                    mapping[role] = f"constant {constant_ref:g}"
                    continue
            if name is None:
                raise BadInput(f"{path}: --columns {role}={wanted}: no such column; the columns are {columns_list(table)}")
            if name not in table.columns:
                raise table.not_a_number(name)
            mapping[role] = name
        elif role in guessed:
            if guessed[role] not in table.columns:
                raise table.not_a_number(guessed[role])
            mapping[role] = guessed[role]
    how = {role: ("given" if role in given else "guessed from its name") for role in mapping}
    if "y" not in mapping:
        raise BadInput(f"{path}: no column for the output (y); the columns are {columns_list(table)}; give --columns y=NAME")
    if "ref" not in mapping:
        raise BadInput(f"{path}: no column for the reference; the columns are {columns_list(table)}; "
                       f"give --columns ref=NAME, or ref=VALUE for a constant reference")
    nominal = rate_hz if rate_hz is not None else 1.0 / spec.period_s
    n_rows = table.rows
    if "time" in mapping:
        time_name = mapping["time"]
        scale, time_unit = time_scale(time_name, table.units.get(time_name))
        t_file = table.columns[time_name] * scale
    elif rate_hz is not None:
        time_unit = f"none: rows assumed {1e3 / rate_hz:g} ms apart (--rate)"
        t_file = np.arange(n_rows) / rate_hz
    else:
        raise BadInput(f"{path}: no time column; the columns are {columns_list(table)}; "
                       f"give --columns time=NAME (or --rate HZ for rows evenly spaced at that rate)")
    y = table.columns[mapping["y"]]
    r = np.full(n_rows, constant_ref) if constant_ref is not None else table.columns[mapping["ref"]]
    u_name = mapping.get("u")
    u_raw = table.columns[u_name] if u_name is not None else np.full(n_rows, math.nan)
    keep = np.isfinite(t_file) & np.isfinite(y) & np.isfinite(r)
    if keep.sum() < n_rows:
        notes.append(f"{n_rows - int(keep.sum())} rows without time, output or reference are left out")
    if keep.sum() < 2:
        raise BadInput(f"{path}: fewer than two rows have time, output and reference")
    index = np.nonzero(keep)[0]
    t_file, y, r, u_raw = t_file[index], y[index], r[index], u_raw[index]
    dt = np.diff(t_file)
    if (dt < 0).any():
        row = int(index[int(np.nonzero(dt < 0)[0][0]) + 1]) + 1
        raise BadInput(f"{path}: time goes backwards at data row {row} ({mapping.get('time')!r}); the log is out of order")
    duplicate = np.concatenate([[False], dt == 0])
    if duplicate.any():
        notes.append(f"{int(duplicate.sum())} rows repeat the time stamp before them and are left out")
        index, t_file, y, r, u_raw = index[~duplicate], t_file[~duplicate], y[~duplicate], r[~duplicate], u_raw[~duplicate]
        if len(t_file) < 2:
            raise BadInput(f"{path}: fewer than two rows have distinct time stamps")
    t0_file = float(t_file[0])
    t = t_file - t0_file
    has_u = u_name is not None and np.isfinite(u_raw).any()
    offset_note = None
    if u_offset is None:
        u_offset = 0.0
        hover = _hover_thrust_n(plant)
        u_unit = (table.units.get(u_name) or "") if u_name else ""
        looks_total = has_u and "thrust" in header_words(u_name or "") and u_unit in ("N", "") and np.nanmin(u_raw) >= 0.0
        if hover is not None and looks_total and np.nanmedian(u_raw) > 0.5 * hover:
            u_offset = hover
            offset_note = (f"u = {u_name!r} - {hover:.4g} N: a total thrust made the deviation from hover that the "
                           f"metrics use (hover = m g, m = {hover / G_M_S2:g} kg, the study's value; --u-offset to change)")
    elif u_offset != 0.0:
        offset_note = f"u = {u_name!r} - {u_offset:g} (--u-offset)"
    u = u_raw - u_offset
    for role in ROLES:
        if role in mapping:
            unit = table.units.get(mapping[role]) if not mapping[role].startswith("constant ") else None
            notes.append(f"{role} <- {mapping[role]!r}" + (f" [{unit}]" if unit else "") + f" ({how[role]})")
    if "time" in mapping:
        notes.append(f"time unit {time_unit}; time counted from the first row (t = {t0_file:.6g} s in the file)")
    else:
        notes.append(f"time: {time_unit}")
    if offset_note:
        notes.append(offset_note)
    if not has_u:
        notes.append("no command column: the control-signal metrics (IACE, IACER, u_max) are left out; --columns u=NAME")
    period = float(np.median(np.diff(t)))
    measured = run_metrics(t, r, y, u if has_u else np.zeros_like(t), period_s=period)
    stable = measured.pop("stable")
    timing = timing_integrity(t, nominal)
    timing["rate_hz_nominal_source"] = "--rate" if rate_hz is not None else f"the {plant} plant's control rate"
    bounds = segment_bounds(r)
    steps = [[float(t[i0]), float(r[i0])] for i0, _ in bounds]
    duration = float(t[-1] + period)

    extra = [n for n in table.names if n in table.columns and n not in mapping.values()]
    extra_names = {}
    for name in extra:
        slug = f"src.{_slug(name)}"
        while slug in extra_names.values():
            slug += "_"
        extra_names[name] = slug
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    manifest = Manifest(
        kind="import", status="imported", plant={"name": plant},
        controller={"algorithm": controller, "model": None, "card_sha256": None},
        profile={"name": "imported", "steps": steps, "duration_s": duration},
        loop={"rate_hz": nominal, "rate_hz_effective": timing["rate_hz_effective"], "clock": "unknown (a log from elsewhere)"},
        sections={"source": {
            "file": path.name, "sha256": digest, "rows": table.rows, "rows_used": len(t),
            "columns": mapping, "columns_how": how, "u_offset": u_offset, "time_unit": time_unit, "t0_in_file_s": t0_file,
            "extra_columns": extra_names, "notes": notes,
        }},
    )
    session = RunSession.claim(manifest, out, runs_root, f"import-{_slug(path.stem)}")
    with session.guard():  # an exception from here on marks the manifest "failed"
        log_columns = ["tick", "t", "r", "y", "y_meas", "u", *extra_names.values()]
        units = loop_units(spec.output_unit, spec.input_unit if has_u else "-", ())
        for name, slug in extra_names.items():
            units[slug] = table.units.get(name, "-")
        extra_values = [table.columns[name][index] for name in extra]
        with session.log(log_columns, units) as log:
            for k in range(len(t)):
                log.append((k, t[k], r[k], y[k], y[k], u[k], *(v[k] for v in extra_values)))
        metrics = Metrics(status="imported", stable=stable, timing=timing, has_margins_key=False,
                          sections={"scope": "every row of the log; t from its first row" + (f"; {offset_note}" if offset_note else "")})
        metrics.with_measurement(measured).leave_out(() if has_u else ("IACE", "IACER", "u_max"))
    label = controller or path.stem

    def plot(plot_path: Path) -> None:
        plot_run(plot_path, t, r, y, u if has_u else np.zeros_like(t), spec.output_unit, spec.input_name,
                 spec.input_unit, f"imported / {label} / {path.name}")

    session.finish(metrics, "imported", plot=plot)
    return ImportOutcome(session.path, mapping, notes, record=metrics)

