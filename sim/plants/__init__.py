"""The four benchmark plants, by name."""

from __future__ import annotations

from sim.plants.auv import Auv
from sim.plants.base import Plant, PlantSpec
from sim.plants.crazyflie import Crazyflie
from sim.plants.nmp import Nmp
from sim.plants.tms import Tms

PLANTS: dict[str, type[Plant]] = {"crazyflie": Crazyflie, "nmp": Nmp, "tms": Tms, "auv": Auv}


def plant_spec(name: str) -> PlantSpec:
    try:
        return PLANTS[name].spec
    except KeyError:
        raise KeyError(f"unknown plant {name!r}; choose one of {', '.join(PLANTS)}") from None


def make_plant(name: str, scale: dict[str, float] | None = None, step_s: float = 0.005) -> Plant:
    """A fresh plant, with parameters multiplied by the factors in ``scale``."""
    plant = PLANTS[plant_spec(name).name](step_s=step_s)
    if scale:
        base = plant.parameters()
        unknown = sorted(set(scale) - set(base))
        if unknown:
            raise KeyError(f"plant {name!r} has no parameter {unknown[0]!r}; it has {', '.join(sorted(base))}")
        plant = plant.with_parameters(**{key: base[key] * factor for key, factor in scale.items()})
    return plant


__all__ = ["PLANTS", "make_plant", "plant_spec"]
