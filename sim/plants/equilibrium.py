"""The equilibrium that holds a plant's output at a reference: the state and input its cost is measured from."""

from __future__ import annotations

import numpy as np

from sim.plants import make_plant


def equilibrium(plant_name: str, reference: float) -> tuple[np.ndarray, float]:
    """x_ss and u_ss holding the output at ``reference`` (from the nominal linear model)."""
    model = make_plant(plant_name).linearize()
    n = model.A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = model.A
    M[:n, n] = model.B
    M[n, :n] = model.C.ravel()
    rhs = np.zeros(n + 1)
    rhs[n] = reference
    solution = np.linalg.lstsq(M, rhs, rcond=None)[0]
    return solution[:n], float(solution[n])
