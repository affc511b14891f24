"""What is simulated: the plant models, their perturbations, and the virtual vehicles (a Crazyflie and a MAVLink multirotor on loopback UDP).

This package never imports ``cfdeploy``: it is the world the deployment tool
acts on, not part of the tool.
"""

from sim.plants import PLANTS, make_plant
from sim.plants.base import LinearModel, Plant, PlantSpec

__all__ = ["PLANTS", "LinearModel", "Plant", "PlantSpec", "make_plant"]
