"""A Crazyflie 2.1+ through cflib: the link (``backend``), its URI (``uri``) and the kind of vehicle it is for a flight (``kind``)."""

from cfdeploy.vehicles.crazyflie.backend import CrazyflieBackend
from cfdeploy.vehicles.crazyflie.kind import VEHICLE, CrazyflieVehicle
from cfdeploy.vehicles.crazyflie.uri import DEFAULT_URI, check_uri

__all__ = ["DEFAULT_URI", "VEHICLE", "CrazyflieBackend", "CrazyflieVehicle", "check_uri"]
