"""Backends: what the loop reads the measurement from and applies the command to."""

from cfdeploy.backends.base import Backend, Measurement
from cfdeploy.backends.plant import PlantBackend

__all__ = ["Backend", "Measurement", "PlantBackend"]
