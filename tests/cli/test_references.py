"""Every file the repository names exists in it: docs, README and docstrings cite only what a clone has."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

from repo_paths import ROOT

# A path into the tree: a top-level folder of the repository, then a file with an extension we ship.
PATH = re.compile(r"(?<![\w./-])((?:cfdeploy|sim|tests|docs|benchmarks|trained_models)/[\w./-]*\.(?:py|md|json|csv|onnx|toml))(?![\w/])")
TEMPLATE = re.compile(r"[<>{}*]")  # trained_models/<plant>/td3.onnx and the like name a pattern, not a file


def tracked_text_files() -> list[Path]:
    names = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    return [ROOT / n for n in names if n.endswith((".py", ".md", ".toml")) and (ROOT / n).is_file()]


def test_every_path_named_in_the_repository_exists():
    missing = []
    for path in tracked_text_files():
        for line_no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            for match in PATH.finditer(line):
                name = match.group(1).rstrip(".")
                if TEMPLATE.search(name) or (ROOT / name).exists() or (path.parent / name).exists():
                    continue
                missing.append(f"{path.relative_to(ROOT)}:{line_no}: {name}")
    assert not missing, "\n".join(missing)


def test_nothing_cites_the_brief_outside_the_repository():
    cited = []
    pattern = re.compile(r"\b(?:DESIGN|PLANTS|STYLE)\.md\b|\.\./shared\b")
    for path in tracked_text_files():
        if path.resolve() == Path(__file__).resolve():
            continue
        for line_no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            if pattern.search(line):
                cited.append(f"{path.relative_to(ROOT)}:{line_no}: {line.strip()[:80]}")
    assert not cited, "\n".join(cited)
