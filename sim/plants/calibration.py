"""A vehicle calibration file's fields, checked: one line naming the first bad field, as ``ValueError``.

Every vehicle's calibration is a flat JSON object whose fields are those of
a dataclass: text fields (a name, notes), and numbers that must be finite,
some of them positive, non-negative or whole. ``checked_fields`` does the
checking once for every vehicle kind; each calibration adds its own checks
of how the fields relate.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Iterable


def checked_fields(
    values: Any,
    cls: type,
    source: str,
    text: Iterable[str] = ("name", "notes"),
    positive: Iterable[str] = (),
    non_negative: Iterable[str] = (),
    whole: Iterable[str] = (),
    kind: str = "",
) -> dict[str, Any]:
    """``values`` (the JSON file's content) checked against the fields of dataclass ``cls``; whole numbers as int.

    ``kind`` names the vehicle in the unknown-field message (e.g. " for a MAVLink vehicle").
    """
    if not isinstance(values, dict):
        raise ValueError(f"{source}: expected a JSON object of parameters, got {type(values).__name__}")
    text, positive, non_negative, whole = set(text), set(positive), set(non_negative), set(whole)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ValueError(f"{source}: unknown field {unknown[0]!r}{kind}; the fields are {', '.join(fields)}")
    missing = [name for name, f in fields.items() if f.default is dataclasses.MISSING and name not in values]
    if missing:
        raise ValueError(f"{source}: missing field {missing[0]!r}")
    checked: dict[str, Any] = {}
    for name, value in values.items():
        if name in text:
            if not isinstance(value, str):
                raise ValueError(f"{source}: field {name!r} must be a string, not {value!r}")
            checked[name] = value
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{source}: field {name!r} must be a finite number, not {value!r}")
        if name in positive and not value > 0:
            raise ValueError(f"{source}: field {name!r} must be > 0, not {value!r}")
        if name in non_negative and not value >= 0:
            raise ValueError(f"{source}: field {name!r} must be >= 0, not {value!r}")
        if name in whole and value != int(value):
            raise ValueError(f"{source}: field {name!r} must be a whole number, not {value!r}")
        checked[name] = int(value) if name in whole else float(value)
    return checked


def read_calibration_json(path: str | Path) -> Any:
    """A calibration file's JSON content; ``ValueError`` naming the file when it is missing, unreadable or not JSON."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"no calibration file at {path}") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error.msg}, line {error.lineno})") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: cannot read it as a calibration ({getattr(error, 'strerror', None) or error})") from None
