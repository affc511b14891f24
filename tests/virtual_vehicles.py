"""The virtual vehicles as the tests start them, their own records read back, and free ports on 127.0.0.1 where nothing answers.

Every vehicle binds a free loopback port (``port=0``: read ``uri`` or ``port``)
and stops by itself ``duration_s`` after it starts, whatever happens to the
test that started it. Both are context managers: leaving the ``with`` block,
by any path, stops the vehicle. Given ``log_path``, a vehicle writes its own
record (its true state at every physics step); ``read_vehicle_record`` reads it.
"""

from __future__ import annotations

import socket
from pathlib import Path

import pandas as pd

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


def read_vehicle_record(path: Path) -> pd.DataFrame:
    """A vehicle's own record (``sim.devices.record``) with pandas; ``events`` is "" where nothing happened."""
    return pd.read_csv(path, keep_default_na=False, dtype={"events": str})


def record_events(record: pd.DataFrame) -> list[tuple[float, str]]:
    """Every event in a vehicle's record, with the time of the row it came in."""
    return [(float(t), text) for t, cell in zip(record["t_s"], record["events"]) if cell for text in str(cell).split("; ")]
