"""A Crazyflie 2.1+ through cflib: the link (``backend``) and the kind of vehicle it is for a flight (``kind``)."""

from cfdeploy.vehicles.crazyflie.backend import DEFAULT_URI, CrazyflieBackend, check_uri
from cfdeploy.vehicles.crazyflie.kind import VEHICLE, CrazyflieVehicle

__all__ = ["DEFAULT_URI", "VEHICLE", "CrazyflieBackend", "CrazyflieVehicle", "check_uri"]
