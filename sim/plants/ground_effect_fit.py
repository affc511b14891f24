"""The ground effect's fit: the (height, exponent) of ``ground_effect_gain`` through measured points.

A design-time fit (scipy.optimize, a quarter of a second of import), apart
from the plant that uses its result, so a simulation does not load it.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from sim.plants.crazyflie_realistic import DESIGN_GROUND_EFFECT


def fit_ground_effect(points: tuple[tuple[float, float], ...] = DESIGN_GROUND_EFFECT, floor: float = 1.0) -> tuple[float, float]:
    """(height_m, exponent) of ``ground_effect_gain`` that best fit measured points.

    ``points`` are (height in m, extra thrust fraction) pairs; ``floor`` is the
    chosen g(0). The fit is least squares on the logarithm of the gain (relative
    errors). With the default points and floor 1.0 it gives z_h = 0.0249 m and
    n = 2.227, within 8 % of each point (docs/plants/crazyflie_realistic.md).
    """
    z = np.array([p[0] for p in points], dtype=float)
    g = np.array([p[1] for p in points], dtype=float)
    if np.any(z <= 0) or np.any(g <= 0) or np.any(g >= floor):
        raise ValueError("ground-effect points need heights > 0 and gains between 0 and the floor gain")

    def residual(p: np.ndarray) -> np.ndarray:
        return np.log(floor / (1.0 + (z / p[0]) ** p[1])) - np.log(g)

    result = least_squares(residual, x0=[float(np.median(z)) / 2.0, 2.0], bounds=([1e-4, 0.5], [1.0, 8.0]))
    return float(result.x[0]), float(result.x[1])


__all__ = ["fit_ground_effect"]
