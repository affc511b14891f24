"""``cfdeploy replay``: a run's logged observations through a policy, the command sent against the policy's, per tick."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Optional

import typer

from cfdeploy.cli.app import app, err, out
from cfdeploy.reporting.format import fmt


@app.command()
def replay(
    run: Path = typer.Argument(..., help="a run directory (cfdeploy sim, fly, or report --import)"),
    policy: str = typer.Option(..., help="the ONNX controller to replay through: a path, or a bare name in trained_models/<plant>/"),
    out_path: Optional[Path] = typer.Option(None, "--out", help="write every tick to this CSV (tick, t, decided_by, u_sent, u_logged, u_policy, difference)"),
    show: int = typer.Option(5, min=0, help="print this many of the largest differences over the policy's ticks"),
) -> None:
    """Recompute every logged command through a policy; print the largest difference the policy's ticks leave unexplained."""
    import numpy as np

    from cfdeploy.session.replay import replay_run

    result = replay_run(run, policy)
    for line in result.card_differences:
        err.print(f"the run's card differs: {line}", highlight=False, markup=False, soft_wrap=True)
    for note in result.notes:
        err.print(f"note: {note}", highlight=False, markup=False, soft_wrap=True)
    counts = ", ".join(f"{who} {n}" for who, n in result.counts().items())
    out.print(f"{result.run} through {result.policy.name}: {len(result.tick)} ticks ({counts})", highlight=False, markup=False, soft_wrap=True)
    largest, tick = result.largest
    unexplained = int(result.unexplained.sum())
    out.print(f"float32 rounding bound: {fmt(result.bound)} (1e-6 of the action range)", highlight=False, markup=False)
    where = "" if tick is None else f" at tick {tick} (t = {fmt(float(result.t[list(result.tick).index(tick)]))} s)"
    out.print(f"largest unexplained difference: {fmt(largest)}{where}; {unexplained} ticks beyond the bound",
              highlight=False, markup=False, soft_wrap=True)
    if show and unexplained:
        diff = np.where(result.unexplained, np.abs(np.nan_to_num(result.difference)), -1.0)
        for i in np.argsort(diff)[::-1][:show]:
            if diff[i] < 0:
                break
            out.print(f"  tick {int(result.tick[i])}, t = {fmt(float(result.t[i]))} s: sent {fmt(float(result.u_sent[i]))}, "
                      f"policy {fmt(float(result.u_policy[i]))}, difference {fmt(float(result.difference[i]))}", highlight=False, markup=False)
    if out_path is not None:
        with open(out_path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["tick", "t", "decided_by", "u_sent", "u_logged", "u_policy", "difference"])
            writer.writerows(result.rows())
        err.print(f"every tick: {out_path}", highlight=False, markup=False)
