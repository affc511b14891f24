"""A run's plot drawn in a helper process started with the command, so matplotlib's import runs beside the run.

matplotlib (half a second of import on a 2-core machine) is most of what a
short simulation waits for. ``plot_helper()`` starts
``python -m cfdeploy.reporting.plot_process`` at once: the helper imports
matplotlib while the command imports the rest and runs the loop and its
margins, then waits on its stdin for one figure (``figures.plot_run``'s
arguments, pickled), draws it and exits. ``plot_run`` sends the figure to
the helper when one is running, else draws it here. An error the figure
raises in the helper comes back and is raised here as it would have been
(the run keeps its status and says that its plot failed); a helper that
could not start or died some other way costs nothing but the wait: the
figure is drawn here instead. Leaving ``plot_helper()`` unused ends the helper.
"""

from __future__ import annotations

import contextlib
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any, Iterator

PLOT_FAILED = 3  # the helper's exit code when the figure raised; stdout then holds the exception, pickled
_helper: subprocess.Popen | None = None


@contextlib.contextmanager
def plot_helper() -> Iterator[None]:
    """Start the helper for the next ``plot_run`` of this process; stop it on the way out if it was not used."""
    global _helper
    try:
        _helper = subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                   stderr=subprocess.DEVNULL)
    except OSError:
        _helper = None  # no helper: figures are drawn here
    try:
        yield
    finally:
        helper, _helper = _helper, None
        if helper is not None:
            helper.kill()
            helper.communicate()


def _draw_here(*args: Any, **kwargs: Any) -> None:
    from cfdeploy.reporting.figures import plot_run as draw  # matplotlib: loaded only where a figure is drawn here

    draw(*args, **kwargs)


def plot_run(path: Path, *args: Any, **kwargs: Any) -> None:
    """``figures.plot_run``: in the helper when one is waiting, else here."""
    global _helper
    helper, _helper = _helper, None
    if helper is not None:
        try:
            out, _ = helper.communicate(pickle.dumps((path, args, kwargs)), timeout=120)
        except (OSError, subprocess.TimeoutExpired):
            helper.kill()
            helper.communicate()
        else:
            if helper.returncode == 0:
                return
            if helper.returncode == PLOT_FAILED and out:
                raise pickle.loads(out)
    _draw_here(path, *args, **kwargs)


def _serve() -> int:
    """The helper: import matplotlib now, then draw the one figure that arrives on stdin (none: exit)."""
    from cfdeploy.reporting.figures import plot_run as draw

    job = sys.stdin.buffer.read()
    if not job:
        return 0
    path, args, kwargs = pickle.loads(job)
    try:
        draw(path, *args, **kwargs)
    except Exception as exc:
        sys.stdout.buffer.write(pickle.dumps(exc))
        return PLOT_FAILED
    return 0


if __name__ == "__main__":
    sys.exit(_serve())
