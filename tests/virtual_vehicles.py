"""The virtual vehicles as the tests start them, their own records read back, and free ports on 127.0.0.1 where nothing answers.

Every vehicle binds a free loopback port (``port=0``: read ``uri`` or ``port``)
and stops by itself ``duration_s`` after it starts, whatever happens to the
test that started it. Both are context managers: leaving the ``with`` block,
by any path, stops the vehicle. Given ``log_path``, a vehicle writes its own
record (its true state at every physics step); ``read_vehicle_record`` reads it.

A test that drives the virtual Crazyflie through cflib itself (no flight)
connects with ``link`` and arms it with ``unlock``: the firmware's thrust lock
holds until a setpoint of zero thrust, as on a real Crazyflie.
"""

from __future__ import annotations

import socket
import threading
from contextlib import contextmanager
from pathlib import Path

import cflib.crtp
import pandas as pd
import pytest
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie
from cflib.crtp.udpdriver import UdpDriver

from sim.devices.crazyflie import VirtualCrazyflie
from sim.devices.mavlink import VirtualMavlinkVehicle
from sim.devices.udp import HOST

CONNECT_TIMEOUT_S = 5.0
HOVER_PLUS = 45000  # a legacy setpoint's thrust above the 29 g hover command (~38.8k): climbs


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
    """A vehicle's own record (``sim.devices.vehicle_record``) with pandas; ``events`` is "" where nothing happened."""
    return pd.read_csv(path, keep_default_na=False, dtype={"events": str})


def record_events(record: pd.DataFrame) -> list[tuple[float, str]]:
    """Every event in a vehicle's record, with the time of the row it came in."""
    return [(float(t), text) for t, cell in zip(record["t_s"], record["events"]) if cell for text in str(cell).split("; ")]


def floor_contacts(record: pd.DataFrame, after_s: float = 0.0) -> list[float]:
    """The vehicle's true speed at each contact with the floor after ``after_s``, from its own record."""
    z, vz, t = (record[c].to_numpy() for c in ("z_m", "vz_mps", "t_s"))
    return [-float(vz[i - 1]) for i in range(1, len(z)) if z[i] == 0.0 and z[i - 1] > 0.0 and t[i] > after_s]


@contextmanager
def link(vcf: VirtualCrazyflie, timeout_s: float = CONNECT_TIMEOUT_S):
    """A fully connected SyncCrazyflie; fails the test instead of hanging (cflib's open_link can block forever)."""
    if UdpDriver not in cflib.crtp.CLASSES:  # cflib.crtp.init_drivers() appends its drivers on every call: once per process
        cflib.crtp.init_drivers()
    scf = SyncCrazyflie(vcf.uri)
    fully = threading.Event()
    scf.cf.fully_connected.add_callback(lambda uri: fully.set())
    opener = threading.Thread(target=scf.open_link, daemon=True)
    opener.start()
    opener.join(timeout_s)
    if opener.is_alive() or not scf.is_link_open():
        scf.cf.close_link()
        pytest.fail(f"cflib did not connect to {vcf.uri} within {timeout_s} s")
    if not fully.wait(timeout_s):
        scf.close_link()
        pytest.fail(f"cflib connected to {vcf.uri} but never reported fully connected")
    try:
        yield scf
    finally:
        scf.close_link()


def send_one(vcf: VirtualCrazyflie, cf: Crazyflie, thrust: int) -> None:
    """Send one setpoint and wait until the vehicle has acted on it."""
    count = vcf.state().setpoint_count
    cf.commander.send_setpoint(0.0, 0.0, 0.0, thrust)
    assert vcf.wait_for(lambda s: s.setpoint_count > count, 1.0)


def unlock(vcf: VirtualCrazyflie, cf: Crazyflie) -> None:
    """The unlock setpoint (zero thrust), acted on: the firmware's thrust lock is released."""
    send_one(vcf, cf, 0)
    assert not vcf.state().thrust_locked
