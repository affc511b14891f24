"""Which column of a log from elsewhere holds what: the roles, the guess from header names, and ``--columns``.

A foreign CSV (read by ``cfdeploy.record.log.read_table``) names its columns
as its writer pleased. Each command that reads one asks for the roles it needs:
``cfdeploy report --import`` time, the output, the reference and the command
(``IMPORT_ROLES``); ``cfdeploy calibrate`` time, the altitude, the vertical
speed and the firmware's thrust command (``cmd``, in command units, not
newtons). ``guess_columns`` finds each role by its header's name,
``parse_columns_option`` reads the user's ``ROLE=COLUMN`` pairs that override
the guess, and ``find_column`` finds a named column with or without its unit.
"""

from __future__ import annotations

import re

from cfdeploy.record.log import LogTable
from cfdeploy.runtime.errors import BadInput

IMPORT_ROLES = ("time", "y", "ref", "u")  # what report --import maps, in its order
TIME_UNITS = {"s": 1.0, "sec": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9}
ROLE_ALIASES = {
    "time": "time", "t": "time", "y": "y", "output": "y", "ref": "ref", "r": "ref", "reference": "ref", "u": "u",
    "command": "u", "vz": "vz", "velocity": "vz", "cmd": "cmd",
}
ROLE_TEXT = {"time": "time", "y": "the output", "ref": "the reference", "u": "the command", "vz": "the vertical speed",
             "cmd": "the thrust command (firmware units)"}

# Header names each role answers to, best first (compared without units, case and punctuation).
ROLE_WORDS = {
    "time": ("time", "t", "timestamp", "time s", "stamp", "elapsed", "seconds", "sec"),
    "y": ("altitude", "z", "stateestimate z", "height", "alt", "y", "output", "heading", "psi", "position", "pos"),
    "ref": ("reference", "ref", "setpoint", "z ref", "zref", "target", "r", "desired", "sp"),
    "u": ("u", "thrust", "command", "cmd", "control", "input", "action", "rudder", "force", "pwm"),
    "vz": ("vz", "stateestimate vz", "velocity", "vertical velocity", "vertical speed", "z velocity", "velocity z",
           "climb rate", "speed"),
    "cmd": ("cmd", "pwm", "thrust cmd", "cmd thrust", "thrust command", "motor command", "command"),
}
# Words that rule a header out of a role, e.g. "Position Error" is not the output.
ROLE_EXCLUDE = {
    "time": (),
    "y": ("error", "integral", "ref", "reference", "setpoint", "target", "velocity", "speed", "rate"),
    "ref": ("error", "integral"),
    "u": ("error", "integral"),
    "vz": ("error", "integral", "ref", "reference", "setpoint", "target"),
    "cmd": ("error", "integral"),
}


def header_words(name: str) -> str:
    """A header's name as lower-case words, without punctuation: how names are compared."""
    return " ".join(re.sub(r"[^0-9a-zA-Z]+", " ", name).lower().split())


def _and_list(items: tuple[str, ...]) -> str:
    return items[0] if len(items) == 1 else f"{', '.join(items[:-1])} and {items[-1]}"


def parse_columns_option(text: str | None, roles: tuple[str, ...] = IMPORT_ROLES,
                         example: str = "time=Time,y=Altitude,ref=Reference,u=Thrust") -> dict[str, str]:
    """``--columns ROLE=COLUMN,...`` as role -> column, for the ``roles`` a command takes.

    For report --import a ``ref`` may be a number: a constant reference.
    """
    if text is None or not text.strip():
        return {}
    mapping: dict[str, str] = {}
    for item in text.split(","):
        if not item.strip():
            continue
        role, sep, column = item.partition("=")
        role = role.strip().lower()
        if not sep or not column.strip():
            raise BadInput(f"--columns takes ROLE=COLUMN pairs (e.g. {example}), not {item.strip()!r}")
        if ROLE_ALIASES.get(role) not in roles:
            raise BadInput(f"--columns: unknown role {role!r}; the roles are {_and_list(roles)}")
        mapping[ROLE_ALIASES[role]] = column.strip()
    return mapping


def guess_columns(names: list[str], roles: tuple[str, ...] = ("time", "ref", "y", "u")) -> dict[str, str]:
    """Which header holds each role, by name, guessed in the order of ``roles``; roles not found are left out.

    The order matters: a column goes to the first role that finds it (the
    reference before the output, so that "z ref" does not become the output).
    """
    taken: set[str] = set()
    found: dict[str, str] = {}
    for role in roles:
        best: tuple[tuple[int, int], str] | None = None
        for name in names:
            if name in taken:
                continue
            words = header_words(name)
            if any(bad in words.split() for bad in ROLE_EXCLUDE[role]):
                continue
            for rank, word in enumerate(ROLE_WORDS[role]):
                if words == word:
                    score = (0, rank)  # the whole name
                elif len(word) > 1 and f" {word} " in f" {words} ":
                    score = (1, rank)  # a word of the name
                else:
                    continue
                if best is None or score < best[0]:
                    best = (score, name)
        if best is not None:
            found[role] = best[1]
            taken.add(best[1])
    return found


def time_scale(name: str, unit: str | None) -> tuple[float, str]:
    """(seconds per unit, the unit as shown) of a time column, from its unit or its name's suffix (_ms, _us, _ns)."""
    if unit and unit.strip().lower() in TIME_UNITS:
        return TIME_UNITS[unit.strip().lower()], unit.strip()
    match = re.search(r"(?:^|[_\s])(ms|us|ns)$", name.strip().lower())
    if match:
        return TIME_UNITS[match.group(1)], match.group(1)
    return 1.0, "s (assumed)" if unit is None else unit


def find_column(table: LogTable, wanted: str) -> str | None:
    """A column by its name, with or without its unit, in any case."""
    for name in table.names:
        unit = table.units.get(name)
        shown = [name, f"{name} [{unit}]", f"{name} ({unit})"] if unit else [name]
        if any(wanted.strip().lower() == s.lower() for s in shown):
            return name
    return None


def columns_list(table: LogTable) -> str:
    """Every column's name, quoted, for an error message."""
    return ", ".join(repr(n) for n in table.names)
