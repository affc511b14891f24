"""The hyperparameters a sweep may vary, and the command line's grid (``--grid``) and search space (``--space``)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from cfdeploy.runtime.errors import BadInput
from cfdeploy.training.settings import TrainSettings

NOT_HYPERPARAMETERS = ("plant", "algo", "steps", "seed", "env")


def hyperparameters() -> dict[str, str]:
    """The settings of ``TrainSettings`` a sweep may vary: name -> "int", "float" or "hidden"."""
    kinds = {}
    for f in dataclasses.fields(TrainSettings):
        if f.name in NOT_HYPERPARAMETERS:
            continue
        kinds[f.name] = "hidden" if "tuple" in str(f.type) else ("int" if str(f.type).startswith("int") else "float")
    return kinds

def _value(name: str, kind: str, text: str) -> Any:
    try:
        if kind == "hidden":
            value: Any = [int(n) for n in text.split("x")]
            ok = all(n > 0 for n in value)
        else:
            value = int(text) if kind == "int" else float(text)
            ok = math.isfinite(value) and value > 0 or (value == 0 and name in ("policy_noise", "noise_clip"))
    except ValueError:
        ok = False
    if not ok:
        what = "layer sizes like 64x64" if kind == "hidden" else ("a positive whole number" if kind == "int" else "a positive number")
        raise BadInput(f"--grid/--space {name}: {text!r} is not {what}")
    return value

def _known(name: str) -> str:
    kinds = hyperparameters()
    if name not in kinds:
        raise BadInput(f"unknown hyperparameter {name!r}; choose from {', '.join(kinds)}")
    return kinds[name]

def parse_grid(items: list[str]) -> dict[str, list[Any]]:
    """``["actor_lr=1e-4,3e-4", "hidden=64x64,128x128"]`` -> {name: [values]}; BadInput for a bad item."""
    grid: dict[str, list[Any]] = {}
    for item in items:
        name, sep, values = item.partition("=")
        name = name.strip()
        if not sep or not values.strip():
            raise BadInput(f"--grid {item!r}: write NAME=V1,V2 (e.g. actor_lr=1e-4,3e-4)")
        kind = _known(name)
        if name in grid:
            raise BadInput(f"--grid {name} is given twice")
        grid[name] = [_value(name, kind, v.strip()) for v in values.split(",") if v.strip()]
    return grid

def parse_space(items: list[str]) -> dict[str, tuple[float, float, bool]]:
    """``["actor_lr=1e-5:1e-3:log", "tau=0.001:0.02"]`` -> {name: (low, high, log)}; BadInput for a bad item."""
    space: dict[str, tuple[float, float, bool]] = {}
    for item in items:
        name, sep, spec = item.partition("=")
        name, parts = name.strip(), spec.split(":")
        if not sep or len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != "log"):
            raise BadInput(f"--space {item!r}: write NAME=LOW:HIGH or NAME=LOW:HIGH:log (e.g. actor_lr=1e-5:1e-3:log)")
        kind = _known(name)
        if kind == "hidden":
            raise BadInput(f"--space {name}: layer sizes are searched with --grid, not a range")
        low, high = (_value(name, kind, p.strip()) for p in parts[:2])
        if not low < high:
            raise BadInput(f"--space {name}: LOW {low:g} must be under HIGH {high:g}")
        space[name] = (low, high, len(parts) == 3)
    return space
