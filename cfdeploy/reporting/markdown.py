"""The document as Markdown, each figure a PNG beside it."""

from __future__ import annotations

from typing import Any

from cfdeploy.reporting.document import MATTERS_MARK, Cell, Document, Figure, Paragraph, Table, cell_text


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def markdown_document(doc: Document, figure_name: Any) -> str:
    """Markdown; ``figure_name(i, figure)`` gives the file name each figure is written to (beside it)."""
    lines = [f"# {doc.title}", ""]
    if doc.subtitle:
        lines += [doc.subtitle, ""]
    for flag in doc.flags:
        lines += [f"> **Partial report:** {flag}", ""]
    n = 0
    for section in doc.sections:
        lines += [f"## {section.heading}", ""]
        for block in section.blocks:
            if isinstance(block, Table):
                if block.title:
                    lines += [f"**{_md_cell(block.title)}**", ""]
                lines.append("| " + " | ".join(_md_cell(c) for c in block.columns) + " |")
                lines.append("|" + "---|" * len(block.columns))
                for row in block.rows:
                    lines.append("| " + " | ".join(
                        f"**{_md_cell(c.text)}** {MATTERS_MARK}" if isinstance(c, Cell) and c.matters else _md_cell(cell_text(c)) for c in row
                    ) + " |")
                lines.append("")
                if block.note:
                    lines += [f"_{block.note}_", ""]
            elif isinstance(block, Paragraph):
                lines += [(f"> **Note:** {block.text}" if block.flag else block.text), ""]
            elif isinstance(block, Figure):
                n += 1
                lines += [f"![{block.caption}]({figure_name(n, block)})", "", f"_{block.caption}_", ""]
    return "\n".join(lines) + "\n"
