"""The run's plot drawn in a helper process: the same file, and the same error where the figure fails."""

from __future__ import annotations

import numpy as np
import pytest

from cfdeploy.reporting import plot_process
from cfdeploy.reporting.plot_process import plot_helper, plot_run


def _arguments():
    t = np.linspace(0.0, 1.0, 11)
    return t, np.ones_like(t), t, -t, "m", "thrust", "N", "a run"


def test_the_helper_draws_the_plot(tmp_path):
    with plot_helper():
        assert plot_process._helper is not None
        plot_run(tmp_path / "plot.png", *_arguments())
    assert (tmp_path / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_error_of_the_figure_comes_back_from_the_helper(tmp_path):
    with plot_helper(), pytest.raises(FileNotFoundError):
        plot_run(tmp_path / "no such folder" / "plot.png", *_arguments())


def test_without_a_helper_the_plot_is_drawn_here(tmp_path):
    plot_run(tmp_path / "plot.png", *_arguments())
    assert (tmp_path / "plot.png").stat().st_size > 1000
