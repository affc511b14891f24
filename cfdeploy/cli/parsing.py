"""The option parsers the commands share: lists of numbers, parameter scales."""

from __future__ import annotations

from cfdeploy.runtime.errors import BadInput


def parse_floats(text: str | None, option: str) -> list[float] | None:
    """``1,2;3`` as [1.0, 2.0, 3.0] (None stays None); a bad number is a BadInput naming ``option``."""
    if text is None:
        return None
    try:
        return [float(v) for v in text.replace(";", ",").split(",") if v.strip()]
    except ValueError:
        raise BadInput(f"{option} must be a comma-separated list of numbers, not {text!r}") from None


def parse_scales(items: list[str]) -> dict[str, float]:
    """Repeated ``--scale PARAMETER=FACTOR`` as {parameter: factor}."""
    scales = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            scales[name.strip()] = float(value)
        except ValueError:
            raise BadInput(f"--scale takes PARAMETER=FACTOR (e.g. m=1.2), not {item!r}") from None
    return scales
