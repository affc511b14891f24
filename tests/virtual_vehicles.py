"""The virtual vehicles as the tests start them, and free ports on 127.0.0.1 where nothing answers.

Every vehicle binds a free loopback port (``port=0``: read ``uri`` or ``port``)
and stops by itself ``duration_s`` after it starts, whatever happens to the
test that started it. Both are context managers: leaving the ``with`` block,
by any path, stops the vehicle.
"""

from __future__ import annotations

import socket

from sim.devices.crazyflie import VirtualCrazyflie
from sim.devices.mavlink import VirtualMavlinkVehicle
from sim.devices.udp import HOST


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (bound, read, released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((HOST, 0))
        return sock.getsockname()[1]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago: nothing listens there."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((HOST, 0))
        return sock.getsockname()[1]


def virtual_crazyflie(*, duration_s: float, **options) -> VirtualCrazyflie:
    """A virtual Crazyflie on a free port; ``options`` are ``VirtualCrazyflie``'s (``faults``, ``seed``, ...)."""
    return VirtualCrazyflie(port=0, duration_s=duration_s, **options)


def virtual_mavlink_vehicle(*, duration_s: float, **options) -> VirtualMavlinkVehicle:
    """A virtual MAVLink vehicle on a free port; ``options`` are ``VirtualMavlinkVehicle``'s (``autopilot``, ``params``, ...)."""
    return VirtualMavlinkVehicle(port=0, duration_s=duration_s, **options)
