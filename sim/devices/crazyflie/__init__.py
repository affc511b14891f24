"""A virtual Crazyflie: a UDP peer that stock cflib connects to with ``udp://``.

It runs the realistic altitude plant (``sim.plants.crazyflie_realistic``) in
real time and answers as the firmware does, so the code that flies a real
Crazyflie through cflib flies this one unchanged::

    with VirtualCrazyflie(port=0, duration_s=30) as vcf:        # port 0: any free port
        with SyncCrazyflie(vcf.uri) as scf: ...

    cfdeploy emulate --port 19850 --loss 0.3 --loss-from 3 --duration 60

What it answers was read from cflib 0.1.34's own source (docs/crazyflie.md,
"What cflib needs from a peer"). The package is split as cflib splits its
client, one object per service, each in its own module:

- ``crtp``: the packet framing, the variable types, the errno values.
- ``toc``: the table of contents that log and param serve.
- ``firmware``: what the firmware does with setpoints (``Firmware``): the
  thrust map and lock, the commander's watchdog, emergency stop and its
  keepalive, the supervisor's state, the battery's low-power state.
- ``link``: link port 15 (echo, source, sink) and platform port 13 (versions,
  device type, legacy arming).
- ``log``: log port 5 (TOC, blocks, streaming).
- ``param``: param port 2 (TOC, read, write, misc).
- ``memory``: memory port 4 (no memories).
- ``commander``: commander port 3 (legacy setpoints) and generic commander
  port 7 (stop, notify stop).
- ``supervisor``: supervisor port 9 and the localization port's (6)
  emergency-stop route.
- ``device``: ``VirtualCrazyflie``, the UDP device that composes them on
  ``sim.devices.udp``'s ``VirtualDevice``, and ``serve_in_foreground``.

Link faults (``LinkFaults``: ``sim.devices.link_faults``; the UDP server is ``sim.devices.udp``'s):
packet loss (seeded, each datagram in each direction, from ``loss_from_s`` on),
added one-way latency and jitter (each direction; order kept), going mute at a
time (socket open, nothing received or sent), dying at a time (socket closed:
cflib sees the link fail), a telemetry gap (``telemetry_gap_at_s`` for
``telemetry_gap_s``: the log blocks stream nothing, every packet is still
received, acted on and answered). Battery sag through ``set_battery_sag`` or the param
``sim.vbatSag``.

Packet loss and cflib: cflib's UDP driver never resends, and connecting is a
chain of some 60 request/reply pairs, so with loss from the start the chain
breaks at the first lost packet and cflib waits forever (``open_link`` of
``SyncCrazyflie`` never returns); a tool must connect under its own timeout.
Loss that starts after connecting (``loss_from_s``, or ``set_faults``) thins
the log stream and the setpoints instead.

It binds 127.0.0.1 only and stops by itself after ``duration_s``. Its command
line is ``cfdeploy emulate``. This package never imports ``cfdeploy``.
"""

from __future__ import annotations

from sim.devices.crazyflie.device import DEFAULT_PORT, VehicleState, VirtualCrazyflie, serve_in_foreground
from sim.devices.crazyflie.firmware import (
    BIT_AUTO_ARMED,
    BIT_CAN_BE_ARMED,
    BIT_CAN_FLY,
    BIT_IS_ARMED,
    BIT_IS_CRASHED,
    BIT_IS_FLYING,
    BIT_IS_LOCKED,
    BIT_IS_TUMBLED,
    ESTOP_WATCHDOG_S,
    LEVEL_OUT_S,
    MAX_THRUST,
    MIN_THRUST,
    PM_LOW_POWER_V,
    SHUTDOWN_S,
    Firmware,
)
from sim.devices.crazyflie.link import DEVICE_TYPE, FIRMWARE_VERSION, PROTOCOL_VERSION
from sim.devices.crazyflie.log import LOG_TOC
from sim.devices.crazyflie.param import PARAM_TOC
from sim.devices.link_faults import LinkFaults
from sim.devices.udp import HOST, TICK_S
from sim.devices.vehicle_record import DeviceEvent

__all__ = [
    "BIT_AUTO_ARMED",
    "BIT_CAN_BE_ARMED",
    "BIT_CAN_FLY",
    "BIT_IS_ARMED",
    "BIT_IS_CRASHED",
    "BIT_IS_FLYING",
    "BIT_IS_LOCKED",
    "BIT_IS_TUMBLED",
    "DEFAULT_PORT",
    "DEVICE_TYPE",
    "DeviceEvent",
    "ESTOP_WATCHDOG_S",
    "FIRMWARE_VERSION",
    "Firmware",
    "HOST",
    "LEVEL_OUT_S",
    "LOG_TOC",
    "LinkFaults",
    "MAX_THRUST",
    "MIN_THRUST",
    "PARAM_TOC",
    "PM_LOW_POWER_V",
    "PROTOCOL_VERSION",
    "SHUTDOWN_S",
    "TICK_S",
    "VehicleState",
    "VirtualCrazyflie",
    "serve_in_foreground",
]
