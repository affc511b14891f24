"""The document as one self-contained HTML file: styles inline, every figure a base64 PNG data URI."""

from __future__ import annotations

import base64
from html import escape

from cfdeploy.reporting.document import MATTERS_MARK, Cell, Document, Figure, Paragraph, Table, cell_text

_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
th { background: #f3f3f3; }
td.matters { background: #fde2e2; color: #a00; font-weight: bold; }
caption { caption-side: top; text-align: left; font-weight: bold; padding: 0.3em 0; }
p.note { color: #555; font-size: 0.85em; }
p.flag, div.flag { background: #fff4d6; border-left: 4px solid #e0a800; padding: 0.4em 0.8em; }
figure { margin: 1em 0; } figure img { max-width: 100%; } figcaption { color: #555; font-size: 0.85em; }
"""


def html_document(doc: Document) -> str:
    """One self-contained HTML file: styles inline, every figure a base64 PNG data URI."""
    e = escape
    parts = ["<!DOCTYPE html>", "<html lang=\"en\"><head><meta charset=\"utf-8\">", f"<title>{e(doc.title)}</title>",
             f"<style>{_CSS}</style></head><body>", f"<h1>{e(doc.title)}</h1>"]
    if doc.subtitle:
        parts.append(f"<p>{e(doc.subtitle)}</p>")
    for flag in doc.flags:
        parts.append(f"<div class=\"flag\"><b>Partial report:</b> {e(flag)}</div>")
    for section in doc.sections:
        parts.append(f"<h2>{e(section.heading)}</h2>")
        for block in section.blocks:
            if isinstance(block, Table):
                parts.append("<table>")
                if block.title:
                    parts.append(f"<caption>{e(block.title)}</caption>")
                parts.append("<tr>" + "".join(f"<th>{e(c)}</th>" for c in block.columns) + "</tr>")
                for row in block.rows:
                    cells = []
                    for c in row:
                        if isinstance(c, Cell) and c.matters:
                            cells.append(f"<td class=\"matters\" title=\"a difference that matters\">{e(c.text)} {MATTERS_MARK}</td>")
                        else:
                            cells.append(f"<td>{e(cell_text(c))}</td>")
                    parts.append("<tr>" + "".join(cells) + "</tr>")
                parts.append("</table>")
                if block.note:
                    parts.append(f"<p class=\"note\">{e(block.note)}</p>")
            elif isinstance(block, Paragraph):
                parts.append(f"<p class=\"flag\">{e(block.text)}</p>" if block.flag else f"<p>{e(block.text)}</p>")
            elif isinstance(block, Figure):
                data = base64.b64encode(block.png).decode("ascii")
                parts.append(f"<figure><img alt=\"{e(block.caption)}\" src=\"data:image/png;base64,{data}\">"
                             f"<figcaption>{e(block.caption)}</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
