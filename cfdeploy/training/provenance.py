"""What every training leaves behind, whatever the algorithm: its code version, its learning curve, and how it failed."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np

from cfdeploy import __version__


class TrainingFailed(Exception):
    """Training ran but its result cannot be shipped (e.g. the export's parity gate failed)."""


def code_version() -> str:
    """The package version, with the git commit where the code runs from a checkout."""
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        if rev.returncode == 0 and rev.stdout.strip():
            return f"{__version__}+g{rev.stdout.strip()}"
    except (OSError, subprocess.SubprocessError):
        pass
    return __version__


def plot_curve(path: Path, steps: list[int], returns: list[float], title: str) -> None:
    """The episode returns against environment steps, with a moving mean, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    if returns:
        ax.plot(steps, returns, ".", color="C0", alpha=0.4, label="episode return")
        window = max(1, len(returns) // 20)
        smooth = np.convolve(returns, np.ones(window) / window, mode="valid")
        ax.plot(steps[window - 1:], smooth, color="C1", label=f"moving mean ({window})")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
