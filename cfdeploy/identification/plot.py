"""The plot of a calibration against a log: measured altitude, and each --check window's prediction from its start."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no screen needed; must precede pyplot
import matplotlib.pyplot as plt  # noqa: E402

from cfdeploy.identification.check import check_windows, window_errors  # noqa: E402
from cfdeploy.identification.logs import FlightLog  # noqa: E402
from cfdeploy.identification.model import AltitudeModel  # noqa: E402
from sim.plants.crazyflie_calibration import CrazyflieCalibration  # noqa: E402


def plot_windows(path: Path, log: FlightLog, calibration: CrazyflieCalibration, horizon_s: float = 1.0,
                 from_s: float | None = None) -> Path:
    """Above: the logged altitude, each window's prediction and the constant-vz line; below: each window's end error."""
    starts, ends = check_windows(log, horizon_s, from_s)
    model = AltitudeModel(log, calibration)
    errors = window_errors(log, calibration, horizon_s, from_s)
    t, z, vz = log.t_s, log.z_m, log.vz_mps
    fig, (ax_z, ax_e) = plt.subplots(2, 1, sharex=True, figsize=(9, 6), height_ratios=(3, 2))
    ax_z.plot(t, z, color="k", lw=1.2, label="measured (the log's estimate)")
    for i, (tp, zp) in enumerate(model.paths(starts, ends)):
        ax_z.plot(tp, zp, color="C0", lw=1.6, label=f"predicted from each window's start ({calibration.name})" if i == 0 else None)
        ax_z.plot(tp[[0, -1]], [z[starts[i]], z[starts[i]] + vz[starts[i]] * (tp[-1] - tp[0])], color="C1", lw=0.9, ls=":",
                  label="constant vz" if i == 0 else None)
        ax_z.plot(tp[0], zp[0], "o", color="C0", ms=3)
    ax_z.axvline(log.liftoff_s, color="0.6", lw=0.8, ls="--")
    ax_z.set_ylabel("altitude [m]")
    ax_z.set_title(f"{log.name}: windows of {horizon_s:g} s from lift-off, restarted from the logged z and vz", fontsize=10)
    ax_z.grid(alpha=0.3)
    ax_z.legend(loc="best", fontsize=8)
    mid = 0.5 * (t[starts] + t[ends])
    width = 0.35 * horizon_s
    ax_e.bar(mid - width / 2, 100.0 * errors["model"], width=width, color="C0", label=calibration.name)
    ax_e.bar(mid + width / 2, 100.0 * errors["constant_vz"], width=width, color="C1", alpha=0.6, label="constant vz")
    ax_e.axhline(0.0, color="k", lw=0.8)
    ax_e.set_ylabel("error at the window's end [cm]")
    ax_e.set_xlabel("time [s]")
    ax_e.grid(alpha=0.3)
    ax_e.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


__all__ = ["plot_windows"]
