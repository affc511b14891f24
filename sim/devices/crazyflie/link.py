"""Who is there: the link port (15) and the platform port (13), with the versions they report.

- link port 15: ch 0 echo (cflib pings every 0.1 s once connected), ch 1 link
  source ("Bitcraze Crazyflie"), ch 2 sink. (The null packet 0xFF, cflib's
  scan probe, never reaches a service: the device answers it.)
- platform port 13 ch 1: protocol version (cmd 0), firmware version (cmd 1),
  device type (cmd 2); ch 0 platform commands (legacy arming, crash recovery).

cflib picks its emergency-stop route by the protocol version reported here
(>= 12: the supervisor port, below: the localization port; ``supervisor``).
"""

from __future__ import annotations

from sim.devices.crazyflie.crtp import MAX_DATA, Packet, Port
from sim.devices.crazyflie.firmware import Firmware

PROTOCOL_VERSION = 12  # what cflib 0.1.34 knows as current (supervisor port)
FIRMWARE_VERSION = "2025.12 (virtual)"
DEVICE_TYPE = "Crazyflie 2.1+ (virtual)"


class LinkService:
    """Port 15: echo, link source, sink."""

    port = Port.LINK

    def handle(self, pk: Packet, now: float) -> list[Packet]:
        if pk.channel == 0:  # echo
            return [Packet(Port.LINK, 0, pk.data)]
        if pk.channel == 1:  # link source: who is there
            return [Packet(Port.LINK, 1, b"Bitcraze Crazyflie".ljust(MAX_DATA, b"\0"))]
        return []  # ch 2: sink


class PlatformService:
    """Port 13: the versions and the device type (ch 1), legacy arming and crash recovery (ch 0).

    Parameters
    ----------
    protocol_version : the CRTP protocol version to report.
    firmware : the firmware that a legacy arming request arms or disarms.
    """

    port = Port.PLATFORM

    def __init__(self, protocol_version: int, firmware: Firmware) -> None:
        self.protocol_version = int(protocol_version)
        self.firmware = firmware

    def handle(self, pk: Packet, now: float) -> list[Packet]:
        data = pk.data
        if pk.channel == 1 and data:
            if data[0] == 0:
                return [Packet(Port.PLATFORM, 1, bytes((0, self.protocol_version)))]
            if data[0] == 1:
                return [Packet(Port.PLATFORM, 1, b"\x01" + FIRMWARE_VERSION.encode()[: MAX_DATA - 1])]
            if data[0] == 2:
                return [Packet(Port.PLATFORM, 1, b"\x02" + DEVICE_TYPE.encode()[: MAX_DATA - 1])]
        if pk.channel == 0 and data:
            if data[0] == 1 and len(data) > 1:  # legacy arming request
                self.firmware.arm(now, bool(data[1]))
            elif data[0] == 2:  # legacy crash recovery: nothing crashed that a reboot would not fix
                pass
        return []
