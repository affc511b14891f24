"""The supervisor (port 9), and emergency stop by either of cflib's routes.

- supervisor port 9: ch 0 cmd 0x0C answers the state bit field
  (``Firmware.info_bits``); ch 1 cmd 1 arms or disarms, cmd 2 recovers from
  a crash (a locked vehicle needs a reboot), cmd 3 is emergency stop, cmd 4
  feeds its keepalive watchdog: cflib's route for protocol version >= 12.
- localization port 6 ch 1: bytes 3 (emergency stop) and 4 (keepalive), cflib's
  route below 12. The rest of localization is not modelled.
"""

from __future__ import annotations

import struct

from sim.devices.crazyflie.crtp import Packet, Port
from sim.devices.crazyflie.firmware import Firmware


class SupervisorService:
    """Port 9: the state, arming, crash recovery, emergency stop and its keepalive."""

    port = Port.SUPERVISOR

    def __init__(self, firmware: Firmware) -> None:
        self.firmware = firmware

    def handle(self, pk: Packet, now: float) -> list[Packet]:
        data = pk.data
        if not data:
            return []
        fw = self.firmware
        if pk.channel == 0 and data[0] == 0x0C:
            return [Packet(Port.SUPERVISOR, 0, bytes((0x8C,)) + struct.pack("<H", fw.info_bits()))]
        if pk.channel == 1:
            if data[0] == 0x01:
                success = fw.arm(now, bool(data[1]) if len(data) > 1 else True)
                return [Packet(Port.SUPERVISOR, 1, bytes((0x81, int(success), int(fw.armed))))]
            if data[0] == 0x02:  # crash recovery: a locked vehicle needs a reboot
                recovered = not fw.locked
                return [Packet(Port.SUPERVISOR, 1, bytes((0x82, int(recovered), int(recovered))))]
            if data[0] == 0x03:
                fw.emergency_stop(now, "emergency stop (supervisor port)")
            elif data[0] == 0x04:
                fw.feed_emergency_stop_watchdog(now)
        return []


class LocalizationService:
    """Port 6: only emergency stop and its keepalive (the route cflib takes below protocol version 12)."""

    port = Port.LOCALIZATION

    def __init__(self, firmware: Firmware) -> None:
        self.firmware = firmware

    def handle(self, pk: Packet, now: float) -> list[Packet]:
        if pk.channel == 1 and pk.data:
            if pk.data[0] == 3:
                self.firmware.emergency_stop(now, "emergency stop (localization port)")
            elif pk.data[0] == 4:
                self.firmware.feed_emergency_stop_watchdog(now)
        return []
