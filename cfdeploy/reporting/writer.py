"""The document written to a file: the file's suffix picks the rendering (.html or .md)."""

from __future__ import annotations

from pathlib import Path

from cfdeploy.reporting.document import Document, Figure
from cfdeploy.reporting.html import html_document
from cfdeploy.reporting.markdown import markdown_document
from cfdeploy.runtime.errors import BadInput


def write_document(doc: Document, out: Path) -> list[Path]:
    """Write the document as ``out`` (.html: self-contained; .md: PNGs beside it); the paths written."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".html", ".htm", ".md", ".markdown"):
        raise BadInput(f"--out {out}: give a file name ending in .html (one self-contained file) or .md (PNGs beside it)")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        if suffix in (".html", ".htm"):
            out.write_text(html_document(doc), encoding="utf-8")
            return [out]
        written: list[Path] = []

        def figure_name(i: int, figure: Figure) -> str:
            name = f"{out.stem}-{i:02d}-{figure.slug}.png"
            (out.parent / name).write_bytes(figure.png)
            written.append(out.parent / name)
            return name

        out.write_text(markdown_document(doc, figure_name), encoding="utf-8")
        return [out, *written]
    except OSError as exc:
        raise BadInput(f"cannot write {out}: {exc.strerror}") from None
