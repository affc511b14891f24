"""The command line as the tests drive it, and the one-line error every bad input must end in."""

from __future__ import annotations

import contextlib
import io
import subprocess

from cfdeploy.cli.app import main


def cfdeploy(*args) -> subprocess.CompletedProcess:
    """The CLI in this process, as its entry point runs it, with what it printed."""
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main([str(a) for a in args])
    return subprocess.CompletedProcess(["cfdeploy", *args], code, stdout.getvalue(), stderr.getvalue())


def assert_one_line_error(proc: subprocess.CompletedProcess, *words: str) -> str:
    """Exit code 2 and exactly one line on stderr, ``cfdeploy: error: ...``, holding every word (any case); no traceback."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-2000:], proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cfdeploy: error: "), proc.stderr
    for word in words:
        assert word.lower() in lines[0].lower(), (word, lines[0])
    return lines[0]
