"""The sweep's records: each trial's (from Tune's result and its score.json), the best trials copied, sweep.json's config."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

from cfdeploy.study.sweep.config import SweepConfig


def trial_name(config: dict[str, Any], trial_id: str) -> str:
    return f"{config['plant']}-{config['algo']}-seed{config['seed']}-{trial_id}"

def trial_record(result: Any) -> dict[str, Any]:
    trial_config = result.config
    metrics = result.metrics or {}
    trial_id = metrics.get("trial_id", "")
    trial_dir = Path(trial_config["out"]) / "trials" / trial_name(trial_config, trial_id)
    scored = json.loads((trial_dir / "score.json").read_text()) if (trial_dir / "score.json").is_file() else None
    if result.error is not None:
        status = "failed"
    elif scored is None:
        status = "stopped early"
    else:
        status = "rejected" if scored["score"] is None else "done"
    item = {"trial": trial_dir.name, "status": status, "plant": trial_config["plant"], "algo": trial_config["algo"],
            "seed": trial_config["seed"], "steps": trial_config["steps"], "hyperparameters": trial_config["hyper"],
            "timesteps_reached": trial_config["steps"] if scored else metrics.get("timesteps"), "dir": str(trial_dir)}
    if scored is None:
        item["last_mean_return"] = metrics.get("mean_return")  # what it was stopped on
    if result.error is not None:
        item["error"] = " ".join(str(result.error).split())[-500:]
    if scored is not None:
        item.update({k: scored[k] for k in ("score", "stable_fraction", "rejected", "tests", "final_mean_return", "train_wall_s",
                                            "wall_s", "ray")})
        if "selection" in scored:
            item["selection"] = scored["selection"]
    return item

def export_best(trials: list[dict[str, Any]], best_dir: Path) -> dict[str, dict[str, Any]]:
    """Per plant and algorithm (after the --select-by shortfall, where given) the most stable runs, then the highest score
    (then the lowest seed); copied to best/<plant>/."""
    best: dict[str, dict[str, Any]] = {}
    # With --select-by, the criterion's shortfall of each trial's exported checkpoint ranks first.
    ranked = sorted((t for t in trials if t["status"] == "done"),
                    key=lambda t: ((t.get("selection") or {}).get("shortfall", 0.0), -t["stable_fraction"], -t["score"], t["seed"], t["trial"]))
    for item in ranked:
        if item["algo"] in best.get(item["plant"], {}):
            continue
        target = best_dir / item["plant"]
        target.mkdir(parents=True, exist_ok=True)
        for path in Path(item["dir"]).glob(f"{item['algo']}.*"):
            shutil.copy2(path, target / path.name)
        best.setdefault(item["plant"], {})[item["algo"]] = {"trial": item["trial"], "score": item["score"],
                                                          "stable_fraction": item["stable_fraction"],
                                                          **({"selection": item["selection"]} if "selection" in item else {}),
                                                          "onnx": str(target / f"{item['algo']}.onnx")}
    return best

def config_record(config: SweepConfig) -> dict[str, Any]:
    data = dataclasses.asdict(config)
    data["out"] = str(config.out)
    data["space"] = {k: {"low": lo, "high": hi, "log": log} for k, (lo, hi, log) in config.space.items()}
    data["selection"] = ((f"the lowest --select-by {config.select_by} shortfall of the trial's exported checkpoint, then " if config.select_by else "")
                         + f"the most stable bench runs, then the highest score = -(mean over the plant's bench tests of {config.metric}); "
                         "a trial with a run that diverged or faulted is rejected")
    return data
