"""The realistic plant's altitude equations, driven by one log's commands on the log's own time stamps.

The equations are those of ``sim.plants.crazyflie_realistic`` (its module
docstring): the firmware's low-thrust cut and clip, the thrust map with its
exponent, drift (linear, or along the discharge curve) and battery cap, the
battery compensation's lagging voltage reading, the command delay, the
first-order thrust lag, ground effect, drag and the floor. Two things make them a predictor of a
log rather than a simulation:

- **Restartable from the log.** A prediction starts at any row from the
  logged altitude and vertical speed (the estimate, less its floor reading:
  the plant's z is the height above the floor). The rotor thrust is not
  logged, but it depends on the commands alone (the battery cap and the drift
  depend on the thrust, not on the height), so it is computed once over the
  whole log from its first row, the motors at rest there.
- **On the log's time stamps.** Each logged command holds from its row's time
  until the next row's, shifted by the delays: the estimate describes the
  vehicle ``estimate_delay_s`` ago, and the motors act ``command_delay_s``
  after a command, so a command reaches the logged altitude their sum after
  its row. The thrust between switches is the lag's exact exponential; the
  height and speed are integrated by RK4 from row to row (intervals longer
  than ``MAX_STEP_S``, such as a late first tick, in equal substeps).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from cfdeploy.identification.logs import FlightLog
from sim.devices.crazyflie.firmware import MAX_THRUST, MIN_THRUST
from sim.plants.crazyflie_calibration import CMD_FULL, CrazyflieCalibration

MAX_STEP_S = 0.0125  # the longest RK4 step: an eighth of the shortest thrust lag the fit allows, or less


@dataclass(frozen=True)
class IntegrationGrid:
    """The instants a log is integrated on: its rows' time stamps, long intervals split into equal substeps."""

    t_s: np.ndarray  # the grid's instants
    row_at: np.ndarray  # the grid index of each row of the log

    @classmethod
    def of(cls, t_rows: np.ndarray, max_step_s: float = MAX_STEP_S) -> "IntegrationGrid":
        dt = np.diff(t_rows)
        pieces = np.maximum(1, np.ceil(dt / max_step_s - 1e-9)).astype(int)
        row_at = np.concatenate([[0], np.cumsum(pieces)])
        t = np.empty(row_at[-1] + 1)
        t[row_at] = t_rows
        for k in np.nonzero(pieces > 1)[0]:
            t[row_at[k]:row_at[k + 1]] = t_rows[k] + dt[k] * np.arange(pieces[k]) / pieces[k]
        return cls(t, row_at)


def durations_of(switch_s: np.ndarray) -> np.ndarray:
    """How long each command holds: to the next switch (the last one: 0)."""
    return np.append(np.diff(switch_s), 0.0)


def firmware_command(cmd: np.ndarray) -> np.ndarray:
    """The command the motors get: the firmware sets below 1000 to 0 and clips at 60000."""
    cmd = np.minimum(np.asarray(cmd, dtype=float), MAX_THRUST)
    return np.where(cmd < MIN_THRUST, 0.0, cmd)


class ThrustHistory:
    """The rotor thrust (N) over a whole log, as the plant's lag, map, drift and battery make it from the commands."""

    def __init__(self, t_rows: np.ndarray, cmd: np.ndarray, cal: CrazyflieCalibration):
        delay = cal.command_delay_s + cal.estimate_delay_s
        self.switch_s = np.asarray(t_rows, dtype=float) + delay
        self.tau_s = tau = cal.thrust_tau_s
        full, p = cal.thrust_full_n, cal.thrust_exponent
        drifting, gain_of = cal.drifting, cal.thrust_gain
        lag_c = cal.vbat_compensation_lag_s
        drop, discharge = cal.vbat_drop_full_v + cal.vbat_sag_v, cal.vbat_discharge_v_per_s / full
        per_weight, compensation, empty = 1.0 / cal.weight_n, cal.vbat_compensation_v, cal.vbat_empty_v
        durations = durations_of(self.switch_s)
        read_decays = np.exp(-durations / lag_c).tolist() if lag_c > 0.0 else None
        decays = np.exp(-durations / tau).tolist()
        ratios = np.clip(firmware_command(cmd) / CMD_FULL, 0.0, 1.0).tolist()
        starts, targets, drawn_s = [], [], []
        thrust, drawn, rest = 0.0, 0.0, cal.vbat_full_v  # the motors at rest at the log's first row
        read = rest  # the voltage the compensation reads, the motors at rest

        def target_of(ratio: float, vbat: float, gain: float) -> float:
            """The rotor thrust a command ratio asks for, capped by what the battery at ``vbat`` delivers."""
            available = vbat / compensation
            level = ratio if ratio < available else (available if available > 0.0 else 0.0)
            return full * (gain if gain > 0.0 else 0.0) * (level if p == 1.0 else level**p)

        for k, (ratio, dt, decay) in enumerate(zip(ratios, durations.tolist(), decays)):  # a plain loop: each step needs the last
            gain = gain_of(drawn) if drifting else 1.0
            target = target_of(ratio, rest - drop * (thrust if thrust > 0.0 else 0.0) / full, gain)
            if read_decays is not None:  # compensated by the lagging reading: the motors see vbat / read of the command
                # vbat under the step's mean thrust (one correction of the target's first guess), as the plant's substeps see it
                mean = target + (thrust - target) * tau * (1.0 - decay) / dt if dt > 0.0 else thrust
                vbat = rest - drop * (mean if mean > 0.0 else 0.0) / full
                target = target_of(ratio * (vbat if vbat > 0.0 else 0.0) / read, vbat, gain)
                read = vbat + (read - vbat) * read_decays[k]
            starts.append(thrust)
            targets.append(target)
            drawn_s.append(drawn)
            integral_n_s = target * dt + (thrust - target) * tau * (1.0 - decay)  # the thrust's integral over the step
            drawn += integral_n_s * per_weight
            rest = max(empty, rest - discharge * integral_n_s)
            thrust = target + (thrust - target) * decay
        self.start_n, self.target_n = np.array(starts), np.array(targets)
        self.drawn_s = np.array(drawn_s)  # hover-seconds of load drawn by each row's switch (the drift's clock)

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """The thrust at instants ``t_s`` (0 before the first command acts)."""
        j = np.searchsorted(self.switch_s, t_s, side="right") - 1
        jj = np.maximum(j, 0)
        target = self.target_n[jj]
        thrust = target + (self.start_n[jj] - target) * np.exp(-(t_s - self.switch_s[jj]) / self.tau_s)
        return np.where(j < 0, 0.0, thrust)


class AltitudeModel:
    """Predictions of one log's altitude by one calibration (or several at once), restarted from the logged state.

    Parameters
    ----------
    log : the flight log (its commands drive the model).
    calibration : the vehicle's parameters; or a sequence of calibrations that
        differ only in the thrust's terms and the ground effect's strength
        (a fit's Jacobian), predicted together in one pass.
    grid : the log's integration grid, if already made (``IntegrationGrid.of(log.t_s)``).
    """

    def __init__(self, log: FlightLog, calibration: CrazyflieCalibration | Sequence[CrazyflieCalibration],
                 grid: IntegrationGrid | None = None):
        self.single = isinstance(calibration, CrazyflieCalibration)
        cals = [calibration] if isinstance(calibration, CrazyflieCalibration) else list(calibration)
        p = cals[0]
        held = (p.mass_kg, p.gravity_mps2, p.drag_n_per_mps, p.ground_effect_height_m, p.ground_effect_exponent)
        if any((c.mass_kg, c.gravity_mps2, c.drag_n_per_mps, c.ground_effect_height_m, c.ground_effect_exponent) != held
               for c in cals):
            raise ValueError("calibrations predicted together must share mass, gravity, drag and the ground effect's shape")
        self.log, self.cal = log, p
        self.grid = grid if grid is not None else IntegrationGrid.of(log.t_s)
        t = self.grid.t_s
        self._h = np.diff(t)
        self._copies = len(cals)
        histories = [ThrustHistory(log.t_s, log.cmd, c) for c in cals]
        self._thrust = np.concatenate([h.at(t) for h in histories])  # copy c's thrust at grid point g: [c * len(t) + g]
        self._thrust_mid = np.concatenate([h.at(t[:-1] + 0.5 * self._h) for h in histories])
        self._floors = np.array([c.ground_effect_floor for c in cals])
        self._shape = (p.ground_effect_height_m, p.ground_effect_exponent)
        self._weight, self._drag, self._per_mass = p.weight_n, p.drag_n_per_mps, 1.0 / p.mass_kg

    def _acceleration(self, z: np.ndarray, vz: np.ndarray, thrust: np.ndarray, floor) -> tuple[np.ndarray, np.ndarray]:
        height, exponent = self._shape
        if floor is not None:
            lift = 1.0 + floor / (1.0 + (np.maximum(z, 0.0) / height) ** exponent)
            force = thrust * lift - self._weight - self._drag * vz
        else:
            force = thrust - self._weight - self._drag * vz
        acc = force * self._per_mass
        if z.min() > 0.0:
            return vz, acc
        resting = (z <= 0.0) & (vz <= 0.0) & (force <= 0.0)  # on the floor, which carries the rest
        return np.where(resting, 0.0, vz), np.where(resting, 0.0, acc)

    def predict(self, start_rows: np.ndarray, at_rows: np.ndarray) -> np.ndarray:
        """The predicted altitude estimate (as logged) at rows ``at_rows`` (n, q), each window from its ``start_rows`` (n,).

        Each window starts from the logged altitude and vertical speed at its
        start row; every row asked for must be at or after it. The result is
        (n, q), or (copies, n, q) for a sequence of calibrations.
        """
        start_rows = np.asarray(start_rows, dtype=int)
        at_rows = np.asarray(at_rows, dtype=int).reshape(len(start_rows), -1)
        copies, (n, q) = self._copies, at_rows.shape
        out = np.empty((copies, n, q))
        if n:
            self._integrate(start_rows, at_rows, out)
        out += self.log.floor_m
        return out[0] if self.single else out

    def _integrate(self, start_rows: np.ndarray, at_rows: np.ndarray, out: np.ndarray) -> None:
        copies, (n, q) = self._copies, at_rows.shape
        row_at = self.grid.row_at
        begin, targets = row_at[start_rows], row_at[at_rows]
        steps = targets - begin[:, None]  # how many grid steps to each asked-for row
        length = steps.max(axis=1)
        order = np.argsort(-length, kind="stable")  # longest first: the windows still going are always a prefix
        begin, steps, length = begin[order], steps[order], length[order]
        # One lane per (window, copy), the copies of a window side by side.
        z = np.repeat(self.log.z_m[start_rows[order]] - self.log.floor_m, copies)
        vz = np.repeat(self.log.vz_mps[start_rows[order]].astype(float), copies)
        lane_begin = np.repeat(begin, copies)
        g = len(self.grid.t_s)
        at_point = np.tile(np.arange(copies) * g, n) + lane_begin  # a lane's grid point in the concatenated thrust
        at_mid = np.tile(np.arange(copies) * (g - 1), n) + lane_begin
        floors = None if not self._floors.any() else (np.tile(self._floors, n) if copies > 1 else float(self._floors[0]))
        # Which (window, horizon) is recorded after which step (step 0: at the start).
        flat = np.argsort(steps, axis=None, kind="stable")
        cuts = np.searchsorted(steps.ravel()[flat], np.arange(int(length[0]) + 2))
        recorded = np.empty((n * q, copies))
        going = (copies * np.searchsorted(-length, -np.arange(int(length[0])), side="left")).tolist()  # lanes past step j
        h_all, thrust, thrust_mid = self._h, self._thrust, self._thrust_mid
        acc = self._acceleration
        sel = flat[cuts[0]:cuts[1]]
        recorded[sel] = z.reshape(n, copies)[sel // q]
        for j, k in enumerate(going):
            h = h_all[lane_begin[:k] + j]
            point, mid = at_point[:k] + j, at_mid[:k] + j
            floor = floors[:k] if isinstance(floors, np.ndarray) else floors
            zk, vk = z[:k], vz[:k]
            k1z, k1v = acc(zk, vk, thrust[point], floor)
            k2z, k2v = acc(zk + 0.5 * h * k1z, vk + 0.5 * h * k1v, thrust_mid[mid], floor)
            k3z, k3v = acc(zk + 0.5 * h * k2z, vk + 0.5 * h * k2v, thrust_mid[mid], floor)
            k4z, k4v = acc(zk + h * k3z, vk + h * k3v, thrust[point + 1], floor)
            z_new = zk + h / 6.0 * (k1z + 2.0 * k2z + 2.0 * k3z + k4z)
            vz_new = vk + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
            if z_new.min() <= 0.0:  # the floor: no penetration, an inelastic contact
                below = z_new <= 0.0
                z_new = np.where(below, 0.0, z_new)
                vz_new = np.where(below & (vz_new < 0.0), 0.0, vz_new)
            z[:k], vz[:k] = z_new, vz_new
            sel = flat[cuts[j + 1]:cuts[j + 2]]
            if len(sel):
                recorded[sel] = z.reshape(n, copies)[sel // q]
        out[:, order, :] = recorded.reshape(n, q, copies).transpose(2, 0, 1)

    def paths(self, start_rows: np.ndarray, end_rows: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Each window's predicted altitude at every row from its start to its end: (t_s, z_m) per window."""
        paths = []
        for start, end in zip(np.asarray(start_rows, dtype=int), np.asarray(end_rows, dtype=int)):
            rows = np.arange(start, end + 1)
            z = self.predict(np.array([start]), rows[None, :])[0]
            paths.append((self.log.t_s[rows], z))
        return paths
