"""A run's log.csv, written and read, and any CSV log from elsewhere read the same way.

``log.csv`` has one row per tick and a header whose cells carry their units,
``name [unit]`` (e.g. ``y [m]``, ``late [ms]``), so it opens as is in pandas
and PlotJuggler. It is flushed as it goes (at least every ``flush_s`` of wall
time), so a killed process loses at most the last 0.1 s.
"""

from __future__ import annotations

import codecs
import csv
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cfdeploy.runtime.errors import BadInput

_HEADER_CELL = re.compile(r"^(?P<name>[^\[\]]+?)\s*(?:\[(?P<unit>[^\]]*)\])?$")
# Many loggers write units in parentheses, "Altitude (m)": read as a unit when nothing else is.
_PAREN_UNIT = re.compile(r"^(?P<name>.+?)\s*\((?P<unit>[^()]{1,12})\)$")


class LogWriter:
    """Appends tick rows to log.csv, flushing at least every ``flush_s`` seconds of wall time."""

    def __init__(self, path: Path, columns: list[str], units: dict[str, str], flush_s: float = 0.05):
        self.path = Path(path)
        self.columns = columns
        self.flush_s = flush_s
        self._handle = self.path.open("w", newline="", buffering=1 << 16)
        header = [name if name == "tick" else f"{name} [{units.get(name, '-')}]" for name in columns]
        self._handle.write(",".join(header) + "\n")
        self._handle.flush()
        self._pending: list[tuple] = []
        self._row_format = "%d" + ",%.10g" * (len(columns) - 1)
        self._last_flush = time.monotonic()

    def append(self, row: tuple) -> None:
        self._pending.append(row)
        now = time.monotonic()
        if now - self._last_flush >= self.flush_s:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        if self._pending:
            fmt = self._row_format
            self._handle.write("\n".join([fmt % row for row in self._pending]) + "\n")
            self._pending.clear()
        self._handle.flush()

    def close(self) -> None:
        if not self._handle.closed:
            self.flush()
            self._handle.close()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def parse_header(cells: list[str]) -> tuple[list[str], dict[str, str]]:
    names, units = [], {}
    for cell in cells:
        match = _HEADER_CELL.match(cell.strip())
        name = match.group("name").strip() if match else cell.strip()
        unit = match.group("unit") if match else None
        if unit is None:
            paren = _PAREN_UNIT.match(name)
            if paren:
                name, unit = paren.group("name").strip(), paren.group("unit").strip()
        names.append(name)
        if unit is not None:
            units[name] = unit
    return names, units


@dataclass
class LogTable:
    """A CSV log read by ``read_table``: numeric columns by name, their units, and what was odd about it."""

    path: Path
    names: list[str]  # every column, in the file's order
    columns: dict[str, np.ndarray]  # the numeric ones
    units: dict[str, str]
    text_columns: list[str] = field(default_factory=list)  # left out: not numbers (only with allow_text)
    notes: list[str] = field(default_factory=list)
    first_text: dict[str, tuple[int, str]] = field(default_factory=dict)  # text column -> (line, cell) of its first text

    def not_a_number(self, name: str) -> BadInput:
        """The one-line error for using text column ``name`` as numbers."""
        line_no, cell = self.first_text.get(name, (0, "?"))
        shown = cell if len(cell) <= 24 else cell[:21] + "..."
        return BadInput(f"{self.path}, line {line_no}: {shown!r} in column {name!r} is not a number")

    @property
    def rows(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0


# A byte-order mark names its encoding: UTF-16 from Excel's "Unicode text" or Windows PowerShell, UTF-32 rarely.
# UTF-32 LE's mark begins with UTF-16 LE's, so it is looked for first.
_BOMS = ((codecs.BOM_UTF32_LE, "utf-32", "UTF-32"), (codecs.BOM_UTF32_BE, "utf-32", "UTF-32"),
         (codecs.BOM_UTF16_LE, "utf-16", "UTF-16"), (codecs.BOM_UTF16_BE, "utf-16", "UTF-16"))
# Characters no text log holds (C0 controls other than tab, line ends and form feeds): read as Latin-1, a binary
# file would decode, so these are what tells it from text.
_CONTROL = re.compile(r"[\x00-\x08\x0e-\x1f]")


def _utf16_without_bom(data: bytes) -> str | None:
    """"utf-16-le" or "utf-16-be" where the bytes look like mostly ASCII text in UTF-16 without a mark, else None."""
    if len(data) < 4 or len(data) % 2:
        return None
    even, odd = data[0::2], data[1::2]
    for codec, zeros, chars in (("utf-16-le", odd, even), ("utf-16-be", even, odd)):
        if chars.count(0) == 0 and zeros.count(0) >= 0.9 * len(zeros):
            return codec
    return None


def decode_log(data: bytes, path: Path) -> tuple[str, str | None]:
    """A log's text and, where it was not UTF-8, a note saying how it was read; ``BadInput`` for a binary file.

    UTF-8 (with or without its byte-order mark) is the usual case. A UTF-16
    or UTF-32 mark is read as it says (so is UTF-16 without one, recognised
    by its NUL bytes); bytes that are not UTF-8 are read as Latin-1 (an
    older or a Windows logger's file: names and units with accents).
    """
    for bom, codec, name in _BOMS:
        if data.startswith(bom):
            try:
                return data.decode(codec), f"read as {name} (its byte-order mark says so)"
            except UnicodeDecodeError:
                raise BadInput(f"{path} starts with a {name} byte-order mark but is not {name} text") from None
    codec = _utf16_without_bom(data)
    if codec is not None:
        return data.decode(codec, errors="replace"), f"read as {codec.upper()} (no byte-order mark; its NUL bytes say so)"
    if b"\x00" in data:
        raise BadInput(f"{path} is not a text CSV file (it holds NUL bytes)")
    try:
        return data.decode("utf-8-sig"), None
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    if _CONTROL.search(text):
        raise BadInput(f"{path} is not a text CSV file (neither UTF-8 nor Latin-1 text: it holds control bytes)")
    return text, "not UTF-8: read as Latin-1 (ISO 8859-1); names and units with accents may differ from the logger's"


def _delimiter(header_line: str) -> str:
    counts = {d: header_line.count(d) for d in (",", ";", "\t")}
    return max(counts, key=lambda d: (counts[d], d == ","))


def read_table(path: Path, allow_text: bool = False) -> LogTable:
    """Read a CSV log (ours or anyone's); anything wrong with it is a one-line ``BadInput`` naming the file.

    - The header's cells may carry units, ``name [unit]`` (ours) or ``name (unit)``
      (many loggers'). Leading blank and ``#`` comment lines are skipped; the
      delimiter is the header's most frequent of comma, semicolon and tab.
    - The last row may be cut short (a writer killed mid-line): it is left out,
      with a note. A short or malformed row anywhere else is corruption.
    - An empty cell is a missing value (NaN). With ``allow_text`` a column
      holding text is left out (with a note) instead of being an error.
    - Not UTF-8: UTF-16 and UTF-32 are read, and other bytes as Latin-1, with a
      note (``decode_log``); a binary file is refused.
    """
    path = Path(path)
    if path.is_dir():
        raise BadInput(f"{path} is a directory, not a log")
    if not path.is_file():
        raise BadInput(f"no log at {path}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BadInput(f"cannot read {path}: {exc.strerror}") from None
    text, encoding_note = decode_log(data, path)
    if "\x00" in text:
        raise BadInput(f"{path} is not a text CSV file (it holds NUL bytes)")
    lines = text.splitlines()
    first = 0
    while first < len(lines) and (not lines[first].strip() or lines[first].lstrip().startswith("#")):
        first += 1
    if first >= len(lines):
        raise BadInput(f"{path}: the log is empty")
    delimiter = _delimiter(lines[first])
    try:
        reader = csv.reader(lines[first:], delimiter=delimiter)
        records = [(first + reader.line_num, row) for row in reader]
    except csv.Error as exc:
        raise BadInput(f"{path} is not a readable CSV file ({exc})") from None
    header = [cell.strip() for cell in records[0][1]]
    names, units = parse_header(header)
    notes: list[str] = [encoding_note] if encoding_note else []
    seen: dict[str, int] = {}
    for i, name in enumerate(names):
        if not name:
            name = f"column {i + 1}"
        if name in seen:
            seen[name] += 1
            renamed = f"{name} ({seen[name]})"
            notes.append(f"column {i + 1} repeats the name {name!r}: read as {renamed!r}")
            if name in units:
                units[renamed] = units[name]
            name = renamed
        else:
            seen[name] = 1
        names[i] = name
    body = [(line_no, row) for line_no, row in records[1:] if any(cell.strip() for cell in row)]
    width = len(names)
    values: list[list[float]] = [[] for _ in names]
    text_cells: dict[int, tuple[int, str]] = {}  # column -> its first text cell (line, cell)

    def parse(line_no: int, row: list[str], last: bool) -> list[float] | None:
        """The row's numbers; None for a torn last row; raises for corruption."""
        if len(row) != width:
            if last:
                return None
            raise BadInput(f"{path}, line {line_no}: {len(row)} values where the header has {width}; the log is corrupt")
        parsed: list[float] = []
        for j, cell in enumerate(row):
            cell = cell.strip()
            try:
                parsed.append(float(cell) if cell else math.nan)
                continue
            except ValueError:
                parsed.append(math.nan)
            if last and j not in text_cells:
                return None  # a number cut in half
            if allow_text:
                text_cells.setdefault(j, (line_no, cell))
                continue
            shown = cell if len(cell) <= 24 else cell[:21] + "..."
            raise BadInput(f"{path}, line {line_no}: {shown!r} in column {names[j]!r} is not a number")
        return parsed

    for position, (line_no, row) in enumerate(body):
        parsed = parse(line_no, row, last=position == len(body) - 1 and position > 0)
        if parsed is None:
            notes.append(f"the last line ({line_no}) was cut short and is left out")
            break
        for j, value in enumerate(parsed):
            values[j].append(value)
    if not values or not values[0]:
        raise BadInput(f"{path} has a header but no rows of data")
    columns: dict[str, np.ndarray] = {}
    text_columns: list[str] = []
    first_text: dict[str, tuple[int, str]] = {}
    for j, name in enumerate(names):
        if j in text_cells:
            text_columns.append(name)
            first_text[name] = text_cells[j]
            line_no, cell = text_cells[j]
            notes.append(f"column {name!r} holds text (line {line_no}: {cell[:24]!r}) and is left out")
            continue
        columns[name] = np.array(values[j], dtype=float)
    return LogTable(path, names, columns, units, text_columns, notes, first_text)


def read_log(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Columns of a log.csv by name (units stripped from the header), and their units.

    A row cut short by a killed writer (the last line only) is left out; any
    other problem is a ``BadInput`` naming the file (``read_table``).
    """
    table = read_table(path)
    return table.columns, table.units
