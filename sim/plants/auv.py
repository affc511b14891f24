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
    # The study's weights, identified from its LQI row (python -m cfdeploy.study.study_weights --plant auv; docs/study.md).
    Q=(0.0, 0.0, 0.0, 0.1336),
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

    # The state as plain floats (v, r, psi): a 3-state model is faster without numpy.
    @property
    def x(self) -> np.ndarray:  # type: ignore[override]
        return np.array(self._xs)

    @x.setter
    def x(self, value: np.ndarray) -> None:
        self._xs = [float(v) for v in np.asarray(value, dtype=float).ravel()]

    def signals_true(self) -> dict[str, float]:
        v, r, psi = self._xs
        return {"v": v, "r": r, "psi": psi, "y": psi}

    @property
    def output(self) -> float:
        return self._xs[2]

    def advance(self, u: float, duration_s: float, d: float = 0.0) -> None:
        """RK4 in substeps of ``step_s``: ``_rates`` written out four times over plain floats.

        The same operations in the same order as ``_rates`` and the textbook
        stages (constants that do not change within the interval computed
        once), so the same numbers to the last bit, four times faster.
        """
        if duration_s <= 0.0:
            return
        n = max(1, int(math.ceil(duration_s / self.step_s - 1e-9)))
        h = duration_s / n
        p = self.params
        u0 = p.u0
        Yvv, Yyv, Yrr, Yyr = p.Yvv, p.Yuv * u0, p.Yrr, (p.Yur - p.m) * u0
        Nvv, Nnv, Nrr, Nnr = p.Nvv, p.Nuv * u0, p.Nrr, (p.Nur - p.m * p.xG) * u0
        dr = (p.gain * u + d) * DEG
        Yd, Nd = p.Yuudr * u0 * u0 * dr, p.Nuudr * u0 * u0 * dr
        a, b, c, e = self._a, self._b, self._c, self._d
        half, sixth = 0.5 * h, h / 6.0
        v, r, psi = self._xs
        for _ in range(n):
            rr = r * DEG
            fy = (Yvv * abs(v) + Yyv) * v + (Yrr * abs(rr) + Yyr) * rr + Yd
            fn = (Nvv * abs(v) + Nnv) * v + (Nrr * abs(rr) + Nnr) * rr + Nd
            a1, b1 = a * fy + b * fn, (c * fy + e * fn) / DEG
            v2, r2 = v + half * a1, r + half * b1
            rr = r2 * DEG
            fy = (Yvv * abs(v2) + Yyv) * v2 + (Yrr * abs(rr) + Yyr) * rr + Yd
            fn = (Nvv * abs(v2) + Nnv) * v2 + (Nrr * abs(rr) + Nnr) * rr + Nd
            a2, b2 = a * fy + b * fn, (c * fy + e * fn) / DEG
            v3, r3 = v + half * a2, r + half * b2
            rr = r3 * DEG
            fy = (Yvv * abs(v3) + Yyv) * v3 + (Yrr * abs(rr) + Yyr) * rr + Yd
            fn = (Nvv * abs(v3) + Nnv) * v3 + (Nrr * abs(rr) + Nnr) * rr + Nd
            a3, b3 = a * fy + b * fn, (c * fy + e * fn) / DEG
            v4, r4 = v + h * a3, r + h * b3
            rr = r4 * DEG
            fy = (Yvv * abs(v4) + Yyv) * v4 + (Yrr * abs(rr) + Yyr) * rr + Yd
            fn = (Nvv * abs(v4) + Nnv) * v4 + (Nrr * abs(rr) + Nnr) * rr + Nd
            a4, b4 = a * fy + b * fn, (c * fy + e * fn) / DEG
            psi += sixth * (r + 2.0 * r2 + 2.0 * r3 + r4)
            v += sixth * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            r += sixth * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        self._xs = [v, r, psi]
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
