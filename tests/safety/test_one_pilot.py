"""One vehicle, one pilot: the host's lock per vehicle URI, and the virtual Crazyflie's one peer at a time.

The flight with two hosts is in tests/safety/test_host_faults.py; here the two
pieces it stands on: the lock (taken, refused in one line, released on every
path out, SIGKILL included) and the virtual vehicle, which like a real one
does not let a second peer take it over.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import cflib.crtp
import pytest
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie
from cflib.crtp.udpdriver import UdpDriver
from repo_paths import ROOT
from virtual_vehicles import virtual_crazyflie

from cfdeploy.runtime.errors import BadInput
from cfdeploy.vehicles.vehicle_lock import VehicleLock, lock_path

if UdpDriver not in cflib.crtp.CLASSES:
    cflib.crtp.init_drivers()


def test_the_second_lock_on_a_uri_is_refused_in_one_line_naming_the_first(tmp_path):
    uri = f"udp://127.0.0.1:{os.getpid() % 50000 + 10000}"
    with VehicleLock(uri) as first:
        first.note_run(tmp_path / "run-a")
        with pytest.raises(BadInput) as refused:
            VehicleLock(uri).__enter__()
        line = str(refused.value)
        assert "\n" not in line and uri in line and f"pid {os.getpid()}" in line and str(tmp_path / "run-a") in line
        with VehicleLock(uri + "1"):  # another vehicle: its own lock
            pass
    with VehicleLock(uri):  # released on the way out
        pass
    assert lock_path(uri) != lock_path(uri + "1") and lock_path(uri).name.startswith("cfdeploy-")


def test_a_killed_holder_leaves_the_lock_free():
    uri = f"udp://127.0.0.1:{os.getpid() % 50000 + 10001}"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from cfdeploy.vehicles.vehicle_lock import VehicleLock\n"
         f"lock = VehicleLock({uri!r}).__enter__(); print('held', flush=True); time.sleep(60)"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(BadInput, match=f"pid {holder.pid}"):
            VehicleLock(uri).__enter__()
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait(5)
    finally:
        holder.kill()
    with VehicleLock(uri):  # the kernel released it with the process: no stale lock
        pass


@pytest.mark.realtime
def test_the_virtual_crazyflie_answers_one_peer_and_ignores_a_second_one():
    with virtual_crazyflie(duration_s=20.0) as vcf:
        first = SyncCrazyflie(vcf.uri)
        opener = threading.Thread(target=first.open_link, daemon=True)
        opener.start()
        opener.join(5.0)
        assert first.is_link_open()
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as second:
                second.settimeout(0.5)
                second.sendto(bytes([0xF0, 1, 2]), ("127.0.0.1", vcf.port))  # an echo request from another host
                with pytest.raises(socket.timeout):
                    second.recv(64)  # no answer: the first has the link
                second.sendto(b"\xff", ("127.0.0.1", vcf.port))
                assert second.recv(64)  # a scan probe is still answered: it takes nothing over
            texts = [text for _, text in vcf.state().events]
            assert sum("ignored a second peer" in t for t in texts) == 1
            assert first.cf.param.get_value("stabilizer.estimator") == "2"  # the first still has its link
        finally:
            first.close_link()
        # The first is gone (silent for over a second): the next peer takes the link, and it is noted.
        time.sleep(vcf._peer_timeout_s + 0.2)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as third:
            third.settimeout(1.0)
            third.sendto(bytes([0xF0, 1, 2]), ("127.0.0.1", vcf.port))
            assert third.recv(64)
        assert any("took the link" in text for _, text in vcf.state().events)
