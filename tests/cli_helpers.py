"""The command line as the tests drive it, and the one-line error every bad input (and every failed run) must end in."""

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


def ended(proc: subprocess.Popen, timeout_s: float) -> subprocess.CompletedProcess:
    """Wait for ``proc`` to end, its pipes read, and return it as ``subprocess.run`` would have."""
    stdout, stderr = proc.communicate(timeout=timeout_s)
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


def assert_one_line_error(proc: subprocess.CompletedProcess, *words: str, exit_code: int = 2, match_case: bool = False) -> str:
    """Exit code ``exit_code`` and exactly one line on stderr, ``cfdeploy: error: ...``, holding every word; no traceback.

    Exit code 2 is input refused before anything is written, 1 a run that failed
    after its directory was claimed (README, "Exit codes"). The words match in any
    case unless ``match_case``. Returns the line.
    """
    assert proc.returncode == exit_code, (proc.returncode, proc.stdout[-2000:], proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cfdeploy: error: "), proc.stderr
    for word in words:
        assert (word in lines[0]) if match_case else (word.lower() in lines[0].lower()), (word, lines[0])
    return lines[0]
