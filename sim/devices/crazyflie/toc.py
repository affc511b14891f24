"""A table of contents (TOC), as the firmware's log and param services serve it.

cflib reads both tables the same way on channel 0 of their port: an info
request (how many items, a CRC32 over them that keys cflib's TOC cache, and
for the log its limits), then every item by its index, with 1-byte ids (v1)
or 2-byte ids (v2). An item is its type byte, then group NUL name NUL.

This module owns no socket and no values: ``log`` and ``param`` say what is
in their tables and what the variables hold.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

from sim.devices.crazyflie.crtp import LOG_TYPES, PARAM_READ_ONLY, PARAM_TYPES, Packet, Port


@dataclass(frozen=True)
class TocEntry:
    """One variable of a log or param table of contents."""

    group: str
    name: str
    ctype: str
    read_only: bool = False

    @property
    def complete_name(self) -> str:
        return f"{self.group}.{self.name}"


def log_toc_item(entry: TocEntry) -> bytes:
    """The element description of a log TOC item: type id, group NUL, name NUL."""
    return bytes((LOG_TYPES[entry.ctype][0],)) + entry.group.encode() + b"\0" + entry.name.encode() + b"\0"


def param_toc_item(entry: TocEntry) -> bytes:
    """The element description of a param TOC item: metadata, group NUL, name NUL."""
    meta = PARAM_TYPES[entry.ctype][0] | (PARAM_READ_ONLY if entry.read_only else 0)
    return bytes((meta,)) + entry.group.encode() + b"\0" + entry.name.encode() + b"\0"


def toc_crc(items: list[bytes]) -> int:
    """A CRC32 over the TOC's item descriptions: cflib keys its TOC cache on it."""
    return zlib.crc32(b"".join(items)) & 0xFFFFFFFF


class Toc:
    """The TOC of one service: its item descriptions, their CRC, and the answers to cflib's requests.

    Parameters
    ----------
    port : the service's port (the answers go out on its channel 0).
    items : the item descriptions, in index order (``log_toc_item``, ``param_toc_item``).
    extra : what follows count and CRC in the info answer (the log's limits; none for param).
    """

    def __init__(self, port: Port, items: list[bytes], extra: bytes = b"") -> None:
        self.port = port
        self.items = items
        self.crc = toc_crc(items)
        self.extra = extra

    def answer(self, data: bytes) -> list[Packet]:
        """TOC info and items, v1 (1-byte ids) and v2 (2-byte ids); an unknown index gets an empty item."""
        if not data:
            return []
        port, items = self.port, self.items
        cmd = data[0]
        if cmd == 3:  # info v2: count (2), crc (4), then the log's limits
            return [Packet(port, 0, struct.pack("<BHI", 3, len(items), self.crc) + self.extra)]
        if cmd == 1:  # info v1
            return [Packet(port, 0, struct.pack("<BBI", 1, min(len(items), 255), self.crc) + self.extra)]
        if cmd == 2:  # item v2
            index = data[1] | (data[2] << 8)
            body = items[index] if index < len(items) else b""
            return [Packet(port, 0, struct.pack("<BH", 2, index) + body)]
        if cmd == 0:  # item v1
            index = data[1]
            body = items[index] if index < len(items) else b""
            return [Packet(port, 0, bytes((0, index)) + body)]
        return []
