"""The commanders: the legacy setpoint (port 3) and the generic commander (port 7).

- commander port 3 ch 0: the legacy setpoint ``<fffH`` (roll, -pitch, yaw
  rate, thrust); the firmware applies its thrust lock, low-thrust cut and
  clip (``Firmware.legacy_setpoint``).
- generic commander port 7: ch 0 setpoints (type 0 stop; other types are not
  modelled by an altitude plant and act as stop), ch 1 meta (notify setpoint
  stop, with how long the last setpoint stays valid).

Neither answers: cflib sends setpoints without waiting for a reply.
"""

from __future__ import annotations

import struct

from sim.devices.crazyflie.crtp import Packet, Port
from sim.devices.crazyflie.firmware import Firmware


class CommanderService:
    """Port 3: legacy roll, pitch, yaw rate and thrust setpoints, to the firmware."""

    port = Port.COMMANDER

    def __init__(self, firmware: Firmware) -> None:
        self.firmware = firmware

    def handle(self, pk: Packet, now: float) -> list[Packet]:
        if pk.channel == 0 and len(pk.data) >= 14:
            roll, minus_pitch, yawrate, thrust = struct.unpack("<fffH", pk.data[:14])
            self.firmware.legacy_setpoint(now, roll, -minus_pitch, yawrate, thrust)
        return []


class GenericCommanderService:
    """Port 7: the generic commander's setpoints (stop; the rest act as stop) and notify-stop."""

    port = Port.COMMANDER_GENERIC

    def __init__(self, firmware: Firmware) -> None:
        self.firmware = firmware

    def handle(self, pk: Packet, now: float) -> list[Packet]:
        data = pk.data
        if not data:
            return []
        if pk.channel == 0:
            if data[0] == 0:
                self.firmware.stop_setpoint(now)
            else:
                self.firmware.unsupported_setpoint(now, data[0])
        elif pk.channel == 1 and data[0] == 0:  # meta: notify setpoint stop
            remain_ms = struct.unpack("<I", data[1:5])[0] if len(data) >= 5 else 0
            self.firmware.notify_setpoint_stop(now, remain_ms)
        return []
