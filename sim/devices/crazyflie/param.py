"""The param service (port 2): the param TOC, and reading and writing params.

- ch 0: TOC info and items (v1 and v2; ``toc``).
- ch 1: read, answered ``[id_lo, id_hi, 0, value]`` (v1: ``[id, value]``).
- ch 2: write, echoed with the value then stored.
- ch 3: misc: set by name, extended type, default value, persistence (none
  of ours is persistent).

Ids are 2 bytes from protocol version 4 on, 1 byte below. The service keeps
the values; what a write does to the vehicle (``stabilizer.stop``, the
virtual vehicle's ``sim.vbatSag``) is the device's, through ``on_write``.
"""

from __future__ import annotations

import struct
from collections.abc import Callable

from sim.devices.crazyflie.crtp import ENOENT, EPERM, PARAM_TYPES, Packet, Port, pack_value
from sim.devices.crazyflie.toc import Toc, TocEntry, param_toc_item

# The param TOC, with default values. sim.vbatSag exists only on the virtual vehicle.
PARAM_TOC: tuple[tuple[TocEntry, float], ...] = (
    (TocEntry("stabilizer", "estimator", "uint8_t"), 2),  # 2: Kalman
    (TocEntry("stabilizer", "controller", "uint8_t"), 1),  # 1: PID
    (TocEntry("stabilizer", "stop", "uint8_t"), 0),  # non-zero: emergency stop
    (TocEntry("commander", "enHighLevel", "uint8_t"), 0),
    (TocEntry("supervisor", "tmblChckEn", "uint8_t"), 1),
    (TocEntry("deck", "bcFlow2", "uint8_t", read_only=True), 1),  # a flow deck: range.zrange
    (TocEntry("sim", "vbatSag", "float"), 0.0),  # battery sag (V at full thrust), fault injection
)


class ParamService:
    """Port 2: the TOC, read, write and misc.

    Parameters
    ----------
    protocol_version : the reported CRTP protocol version (>= 4: 2-byte ids).
    on_write : ``on_write(complete_name, value, now)``, called for every write a
        client makes; it acts on the vehicle and returns the value the param then holds.
    """

    port = Port.PARAM

    def __init__(self, protocol_version: int, on_write: Callable[[str, float, float], float]) -> None:
        self.v2 = int(protocol_version) >= 4
        self._on_write = on_write
        self.toc = Toc(Port.PARAM, [param_toc_item(entry) for entry, _ in PARAM_TOC])
        self.values = [value for _, value in PARAM_TOC]

    def reset(self) -> None:
        """Every param back to its default (a reboot)."""
        self.values = [value for _, value in PARAM_TOC]

    def store(self, complete_name: str, value: float) -> None:
        """Set a param's value from the vehicle's side (no ``on_write``)."""
        index = next(i for i, (entry, _) in enumerate(PARAM_TOC) if entry.complete_name == complete_name)
        self.values[index] = value

    # -- requests ---------------------------------------------------------------------------
    def handle(self, pk: Packet, now: float) -> list[Packet]:
        data = pk.data
        v2 = self.v2
        if pk.channel == 0:
            return self.toc.answer(data)
        if pk.channel == 1:  # read
            index, key = self._index(data, v2)
            if index is None:
                return [Packet(Port.PARAM, 1, key + bytes((ENOENT,)))]
            value = self._bytes(index)
            return [Packet(Port.PARAM, 1, key + (b"\0" if v2 else b"") + value)]
        if pk.channel == 2:  # write, answered with the value now stored
            index, key = self._index(data, v2)
            if index is None:
                return [Packet(Port.PARAM, 2, key)]
            entry, _ = PARAM_TOC[index]
            if not entry.read_only:
                fmt = PARAM_TYPES[entry.ctype][1]
                raw = data[len(key):len(key) + struct.calcsize(fmt)]
                self._set(index, struct.unpack(fmt, raw)[0], now)
            return [Packet(Port.PARAM, 2, key + self._bytes(index))]
        if pk.channel == 3 and data:
            return self._misc(data, now)
        return []

    def _index(self, data: bytes, v2: bool) -> tuple[int | None, bytes]:
        key = bytes(data[:2] if v2 else data[:1])
        index = struct.unpack("<H", key)[0] if v2 else key[0]
        return (index if index < len(PARAM_TOC) else None), key

    def _bytes(self, index: int) -> bytes:
        entry, _ = PARAM_TOC[index]
        return pack_value(PARAM_TYPES[entry.ctype][1], self.values[index])

    def _set(self, index: int, value: float, now: float) -> None:
        entry, _ = PARAM_TOC[index]
        self.values[index] = self._on_write(entry.complete_name, value, now)

    def _misc(self, data: bytes, now: float) -> list[Packet]:
        cmd = data[0]
        if cmd == 0:  # set by name: [0, group NUL name NUL, type, value] -> [0, group NUL name NUL, errno]
            parts = data[1:].split(b"\0", 2)
            if len(parts) < 3 or not parts[2]:
                return []
            names = parts[0] + b"\0" + parts[1] + b"\0"
            complete = f"{parts[0].decode(errors='replace')}.{parts[1].decode(errors='replace')}"
            index = next((i for i, (e, _) in enumerate(PARAM_TOC) if e.complete_name == complete), None)
            if index is None:
                return [Packet(Port.PARAM, 3, b"\0" + names + bytes((ENOENT,)))]
            entry, _ = PARAM_TOC[index]
            if entry.read_only:
                return [Packet(Port.PARAM, 3, b"\0" + names + bytes((EPERM,)))]
            fmt = PARAM_TYPES[entry.ctype][1]
            raw = parts[2][1:1 + struct.calcsize(fmt)]
            self._set(index, struct.unpack(fmt, raw)[0], now)
            return [Packet(Port.PARAM, 3, b"\0" + names + b"\0")]
        key = bytes(data[1:3])
        index = struct.unpack("<H", key)[0] if len(key) == 2 else len(PARAM_TOC)
        known = index < len(PARAM_TOC)
        if cmd == 7:  # extended type v2: none of ours is persistent
            return [Packet(Port.PARAM, 3, bytes((7,)) + key + (b"\0\0" if known else bytes((ENOENT,))))]
        if cmd == 2:  # extended type v1
            return [Packet(Port.PARAM, 3, bytes((2,)) + key + b"\0")]
        if cmd in (6, 8):  # default value
            if not known:
                return [Packet(Port.PARAM, 3, bytes((cmd,)) + key + bytes((ENOENT,)))]
            entry, default = PARAM_TOC[index]
            value = pack_value(PARAM_TYPES[entry.ctype][1], default)
            return [Packet(Port.PARAM, 3, bytes((cmd,)) + key + (b"\0" if cmd == 8 else b"") + value)]
        if cmd in (3, 4, 5):  # persistent store / state / clear: nothing is persistent
            return [Packet(Port.PARAM, 3, bytes((cmd,)) + key + bytes((ENOENT,)))]
        return []
