"""Reference profiles: piecewise-constant references over a run.

A profile is a list of (time, reference) steps and a duration. The built-in
ones are ``step`` (the plant's benchmark step from rest), ``multistep``
(0 -> 0.5 -> 1.0 -> 0.5 of the plant's reference scale, each level held 10 s)
and ``ident`` (a flight made for system identification: steps up and down of
several sizes, then a square chirp, 20 s; ``IDENT_STEPS``);
any other name is read as a CSV file with a header ``time_s,reference`` and
one row per step, in increasing time, the first at t = 0.
"""

from __future__ import annotations

import bisect
import csv
import math
from dataclasses import dataclass
from pathlib import Path

from cfdeploy.runtime.errors import BadInput
from sim.plants.base import PlantSpec

BUILTIN = ("step", "multistep", "ident")


def default_profile(plant: str) -> str:
    """A plant's benchmark test: the multistep profile for the Crazyflie, the step from rest for the others."""
    return "multistep" if plant == "crazyflie" else "step"

# The identification profile, in fractions of the plant's step reference: a hover hides model errors, so the steps
# (up and down, of several sizes) and a square chirp of shrinking half-periods (1 s down to 0.2 s, between 0.5 and
# 0.7) carry what a calibration is fitted to: the thrust-to-weight, the lag, and how both move over the flight.
_CHIRP_HALF_PERIODS_S = (1.0, 0.8, 0.6, 0.5, 0.4, 0.3, 0.3, 0.25, 0.25, 0.2, 0.2)
IDENT_DURATION_S = 20.0


def _ident_steps() -> tuple[tuple[float, float], ...]:
    steps = [(0.0, 0.5), (4.0, 1.0), (7.0, 0.3), (10.0, 0.8), (12.0, 0.5)]
    t = 12.0
    for i, half in enumerate(_CHIRP_HALF_PERIODS_S):
        t += half
        steps.append((round(t, 6), 0.7 if i % 2 == 0 else 0.5))
    steps.append((round(t + 0.5, 6), 0.5))
    return tuple(steps)


IDENT_STEPS = _ident_steps()


@dataclass(frozen=True)
class Profile:
    name: str
    times_s: tuple[float, ...]
    references: tuple[float, ...]
    duration_s: float

    def reference(self, t: float) -> float:
        """The reference in force at time ``t`` (s)."""
        i = bisect.bisect_right(self.times_s, t + 1e-9) - 1
        return self.references[max(i, 0)]

    def describe(self) -> dict:
        return {"name": self.name, "steps": [[t, r] for t, r in zip(self.times_s, self.references)], "duration_s": self.duration_s}


def builtin_profile(name: str, spec: PlantSpec, step_reference: float | None = None, duration_s: float | None = None) -> Profile:
    if name == "step":
        size = spec.step_reference if step_reference is None else step_reference
        return Profile("step", (0.0,), (size,), duration_s or spec.step_duration_s or spec.episode_s)
    if name == "multistep":
        scale = (spec.step_reference if step_reference is None else step_reference) / 1.0
        levels = tuple(level * scale for level in spec.multistep_levels)
        hold = spec.multistep_hold_s
        times = tuple(i * hold for i in range(len(levels)))
        return Profile("multistep", times, levels, duration_s or hold * len(levels))
    if name == "ident":
        scale = spec.step_reference if step_reference is None else step_reference
        steps = [(t, r) for t, r in IDENT_STEPS if duration_s is None or t < duration_s]
        # Consecutive equal levels are one step: the metrics measure a step where the reference changes.
        merged = [steps[0]] + [b for a, b in zip(steps, steps[1:]) if b[1] != a[1]]
        return Profile("ident", tuple(t for t, _ in merged), tuple(r * scale for _, r in merged), duration_s or IDENT_DURATION_S)
    raise KeyError(name)


def read_profile_file(path: Path, duration_s: float | None = None) -> Profile:
    """Read a CSV profile (``time_s,reference``); the run lasts until the last step + 10 s unless told."""
    if not path.is_file():
        raise BadInput(f"profile {str(path)!r} is neither a built-in profile ({', '.join(BUILTIN)}) nor a file")
    times: list[float] = []
    refs: list[float] = []
    try:
        # utf-8-sig: a spreadsheet's "CSV UTF-8" starts with a byte-order mark before the header.
        with path.open(newline="", encoding="utf-8-sig") as handle:
            reader = csv.reader(handle)
            header = next(reader, None)
            if header is None or [cell.strip() for cell in header[:2]] != ["time_s", "reference"]:
                raise BadInput(f"profile {path.name}: the first line must be the header 'time_s,reference'")
            for line_no, row in enumerate(reader, start=2):
                if not row or all(not cell.strip() for cell in row):
                    continue
                if len(row) < 2:
                    raise BadInput(f"profile {path.name}, line {line_no}: expected 'time_s,reference', got {','.join(row)!r}")
                try:
                    t, r = float(row[0]), float(row[1])
                except ValueError:
                    raise BadInput(f"profile {path.name}, line {line_no}: {','.join(row[:2])!r} is not two numbers") from None
                if not (math.isfinite(t) and math.isfinite(r)):
                    raise BadInput(f"profile {path.name}, line {line_no}: time and reference must be finite")
                if times and t <= times[-1]:
                    raise BadInput(f"profile {path.name}, line {line_no}: times must increase ({t} after {times[-1]})")
                times.append(t)
                refs.append(r)
    except (UnicodeDecodeError, csv.Error):  # csv.Error: e.g. a binary file's "field larger than field limit"
        raise BadInput(f"profile {path.name} is not a text CSV file") from None
    if not times:
        raise BadInput(f"profile {path.name} has no steps")
    if times[0] != 0.0:
        raise BadInput(f"profile {path.name}: the first step must be at time_s = 0, not {times[0]}")
    return Profile(path.stem, tuple(times), tuple(refs), duration_s or times[-1] + 10.0)


def load_profile(name: str, spec: PlantSpec, duration_s: float | None = None, step_reference: float | None = None) -> Profile:
    """A built-in profile by name or a CSV file, checked against what the plant can follow."""
    if duration_s is not None and not (duration_s > 0 and math.isfinite(duration_s)):
        raise BadInput(f"--duration must be a positive number of seconds, not {duration_s}")
    if name in BUILTIN:
        profile = builtin_profile(name, spec, step_reference, duration_s)
    else:
        profile = read_profile_file(Path(name), duration_s)
    low, high = spec.reference_range
    for t, r in zip(profile.times_s, profile.references):
        if not low <= r <= high:
            raise BadInput(
                f"reference {r:g} {spec.output_unit} at t = {t:g} s is outside what the {spec.name} plant can follow "
                f"([{low:g}, {high:g}] {spec.output_unit})"
            )
    return profile
