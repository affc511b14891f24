"""The nonlinear REMUS AUV yaw model (Prestero 2001), at constant forward speed.

    (m - Yvdot) v' + (m xG - Yrdot) r' = (Yv|v| |v| + Yuv u0) v + (Yr|r| |r| + (Yur - m) u0) r + Yuudr u0^2 dr
    (m xG - Nvdot) v' + (Iz - Nrdot) r' = (Nv|v| |v| + Nuv u0) v + (Nr|r| |r| + (Nur - m xG) u0) r + Nuudr u0^2 dr
    psi' = r

Interface units: sway velocity v in m/s, yaw rate r in deg/s, heading psi in
degrees and rudder dr in degrees (the study's limits, |dr| <= 20 and a
reference of 10, only make sense in degrees). The dynamics convert to
radians inside. Integrated with RK4 in substeps of ``step_s``. The heading
is an integrator and the linearisation about straight-line motion has an
unstable sway-yaw mode, so the open loop is not BIBO stable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.plants.base import LinearModel, NonlinearPlant, PlantSpec, signal_rows

DEG = math.pi / 180.0

SPEC = PlantSpec(
    name="auv",
    title="REMUS AUV yaw (nonlinear, Prestero 2001), heading in degrees",
    states=("v", "r", "psi"),
    output="psi",
    input_name="rudder",
    input_unit="deg",
    units={"v": "m/s", "r": "deg/s", "psi": "deg", "y": "deg", "rudder": "deg"},
    u_bounds=(-20.0, 20.0),
    period_s=0.1,
    episode_s=25.0,
    step_reference=10.0,
    reference_range=(-90.0, 90.0),
    Q=(0.0, 0.0, 1.0, 1.0),
    R=1.0,
    divergence_bound=1000.0,
)


@dataclass(frozen=True)
class AuvParams:
    m: float = 30.50
    xG: float = 0.0
    Iz: float = 3.45
    Yvdot: float = -35.50
    Yrdot: float = 1.93  # Prestero's value; not in the study's table
    Nvdot: float = 1.93
    Nrdot: float = -4.88
    Yvv: float = -1310.00  # Yv|v|
    Yrr: float = 0.63  # Yr|r|
    Nvv: float = -3.18  # Nv|v|
    Nrr: float = -94.00  # Nr|r|
    Yuv: float = -28.60
    Yur: float = 5.22
    Nuv: float = -24.00
    Nur: float = -2.00
    Yuudr: float = 21.37
    Nuudr: float = -17.50
    u0: float = 1.50  # m/s, constant forward speed
    gain: float = 1.0  # rudder effectiveness


class Auv(NonlinearPlant):
    spec = SPEC

    def __init__(self, params: AuvParams | None = None, step_s: float = 0.005):
        super().__init__(params or AuvParams(), step_s)
        p = self.params
        M = np.array([[p.m - p.Yvdot, p.m * p.xG - p.Yrdot], [p.m * p.xG - p.Nvdot, p.Iz - p.Nrdot]])
        self._Minv = np.linalg.inv(M)
        (self._a, self._b), (self._c, self._d) = self._Minv.tolist()

    def _rates(self, v: float, r_deg: float, dr_deg: float) -> tuple[float, float]:
        """(v', r') with r' in deg/s^2."""
        p = self.params
        r = r_deg * DEG
        dr = dr_deg * DEG
        u0 = p.u0
        fy = (p.Yvv * abs(v) + p.Yuv * u0) * v + (p.Yrr * abs(r) + (p.Yur - p.m) * u0) * r + p.Yuudr * u0 * u0 * dr
        fn = (p.Nvv * abs(v) + p.Nuv * u0) * v + (p.Nrr * abs(r) + (p.Nur - p.m * p.xG) * u0) * r + p.Nuudr * u0 * u0 * dr
        vdot = self._a * fy + self._b * fn
        rdot = self._c * fy + self._d * fn
        return vdot, rdot / DEG

    def _derivative(self, x: np.ndarray, u: float, d: float) -> np.ndarray:
        vdot, rdot = self._rates(x[0], x[1], self.params.gain * u + d)
        return np.array([vdot, rdot, x[1]])

    def advance(self, u: float, duration_s: float, d: float = 0.0) -> None:
        # RK4 on plain floats: a 3-state model is faster without numpy.
        if duration_s <= 0.0:
            return
        n = max(1, int(math.ceil(duration_s / self.step_s - 1e-9)))
        h = duration_s / n
        dr = self.params.gain * u + d
        f = self._rates
        v, r, psi = (float(value) for value in self.x)
        for _ in range(n):
            a1, b1 = f(v, r, dr)
            a2, b2 = f(v + 0.5 * h * a1, r + 0.5 * h * b1, dr)
            a3, b3 = f(v + 0.5 * h * a2, r + 0.5 * h * b2, dr)
            a4, b4 = f(v + h * a3, r + h * b3, dr)
            psi += (h / 6.0) * (r + 2.0 * (r + 0.5 * h * b1) + 2.0 * (r + 0.5 * h * b2) + (r + h * b3))
            v += (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            r += (h / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        self.x = np.array([v, r, psi])
        self.t += duration_s

    def linearize(self) -> LinearModel:
        """The linearisation about straight-line motion (v = r = 0), interface units."""
        p = self.params
        u0 = p.u0
        F = np.array([[p.Yuv * u0, (p.Yur - p.m) * u0], [p.Nuv * u0, (p.Nur - p.m * p.xG) * u0]])
        H = np.array([p.Yuudr * u0 * u0, p.Nuudr * u0 * u0])
        A2 = self._Minv @ F  # internal units: v in m/s, r in rad/s
        H2 = self._Minv @ H  # per radian of rudder
        # To interface units: r in deg/s, psi in deg, rudder in deg.
        T = np.diag([1.0, 1.0 / DEG])
        A = np.zeros((3, 3))
        A[:2, :2] = T @ A2 @ np.linalg.inv(T)
        A[2, 1] = 1.0
        E = np.zeros(3)
        E[:2] = T @ H2 * DEG
        return LinearModel(A=A, B=E * p.gain, E=E, signals=signal_rows(SPEC.states, output="psi"))
