"""The report document: sections of tables, paragraphs and figures, which every renderer draws.

A builder (``cfdeploy.reporting.single``, ``comparison``, ``several``, or the
benchmark) fills a ``Document``; ``cfdeploy.reporting.terminal``, ``html`` and
``markdown`` render it, and ``cfdeploy.reporting.writer`` writes it to a file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

MATTERS_MARK = "!"


@dataclass
class Cell:
    text: str
    matters: bool = False  # a difference that matters: marked in every rendering


@dataclass
class Table:
    title: str
    columns: list[str]
    rows: list[list[Any]]  # str or Cell
    note: str = ""


@dataclass
class Paragraph:
    text: str
    flag: bool = False  # a warning: something in the report is missing or not like for like


@dataclass
class Figure:
    png: bytes
    caption: str
    slug: str


@dataclass
class Section:
    heading: str
    blocks: list[Any] = field(default_factory=list)


@dataclass
class Document:
    title: str
    sections: list[Section] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)  # a partial report says so at the top
    subtitle: str = ""
    data: dict[str, Any] = field(default_factory=dict)  # the report's key figures, for programs (e.g. the offset found)


def cell_text(cell: Any) -> str:
    """A table cell's text, whether it is a ``Cell`` or a plain string."""
    return cell.text if isinstance(cell, Cell) else str(cell)
