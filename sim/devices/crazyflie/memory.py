"""The memory service (port 4): a vehicle with no memories.

ch 0: the memory protocol's version, the count (0), and the details of a
memory that does not exist; ch 1 and 2: reads and writes answer ENOENT. cflib
asks for the count while it connects, so the service must answer it.
"""

from __future__ import annotations

from sim.devices.crazyflie.crtp import ENOENT, Packet, Port


class MemoryService:
    """Port 4: no memories; every read and write answers ENOENT."""

    port = Port.MEM

    def handle(self, pk: Packet, now: float) -> list[Packet]:
        data = pk.data
        if not data:
            return []
        if pk.channel == 0:
            if data[0] == 0:  # version of the memory protocol
                return [Packet(Port.MEM, 0, bytes((0, 1)))]
            if data[0] == 1:  # how many memories: none
                return [Packet(Port.MEM, 0, bytes((1, 0)))]
            if data[0] == 2:  # details of a memory that does not exist
                return [Packet(Port.MEM, 0, bytes((2, data[1] if len(data) > 1 else 0)))]
            return []
        if pk.channel in (1, 2):  # read / write: [id, addr (4)...] -> [id, addr, ENOENT]
            return [Packet(Port.MEM, pk.channel, bytes(data[:5]) + bytes((ENOENT,)))]
        return []
