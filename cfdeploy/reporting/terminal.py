"""The document in the terminal: rich tables; figures are only named (they are in the HTML or Markdown file)."""

from __future__ import annotations

from typing import Any

from cfdeploy.reporting.document import MATTERS_MARK, Cell, Document, Figure, Paragraph, Table, cell_text


def print_document(doc: Document, console: Any) -> None:
    """The document in the terminal: rich tables; figures are named (they are in the HTML or Markdown file)."""
    from rich.table import Table as RichTable

    console.rule(f"[bold]{doc.title}")
    if doc.subtitle:
        console.print(doc.subtitle, highlight=False)
    for flag in doc.flags:
        console.print(f"[bold yellow]partial:[/] {flag}", highlight=False)
    for section in doc.sections:
        console.print(f"\n[bold]{section.heading}[/]", highlight=False)
        for block in section.blocks:
            if isinstance(block, Table):
                table = RichTable(title=block.title or None, title_justify="left", caption=block.note or None, caption_justify="left")
                for i, column in enumerate(block.columns):
                    numeric = i > 0 and all(_numeric(cell_text(row[i])) for row in block.rows if i < len(row))
                    # The first column names the rows: keep it whole, let the others wrap in a narrow terminal.
                    widest = max([len(column), *(len(cell_text(row[0])) for row in block.rows if row)]) if i == 0 else None
                    table.add_column(column, justify="right" if numeric else "left", overflow="fold",
                                     min_width=min(widest, 40) if widest else None)
                for row in block.rows:
                    table.add_row(*[
                        f"[bold red]{_escape_rich(c.text)} {MATTERS_MARK}[/]" if isinstance(c, Cell) and c.matters else _escape_rich(cell_text(c))
                        for c in row
                    ])
                console.print(table)
            elif isinstance(block, Paragraph):
                console.print(("[bold yellow]" if block.flag else "") + _escape_rich(block.text) + ("[/]" if block.flag else ""),
                              highlight=False)
            elif isinstance(block, Figure):
                console.print(f"[dim]figure: {_escape_rich(block.caption)}[/]", highlight=False)


def _numeric(text: str) -> bool:
    """A cell that reads as a number (or a number with ± spread, a unit or a mark), for right-justifying its column."""
    head = text.replace("±", " ").replace("%", " ").replace(MATTERS_MARK, " ").replace("/", " ").split()
    if not head:
        return True
    try:
        float(head[0])
        return True
    except ValueError:
        return head[0] in ("-", "inf", "-inf", "yes", "no")


def _escape_rich(text: str) -> str:
    from rich.markup import escape

    return escape(text)
