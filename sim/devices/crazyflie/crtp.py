"""CRTP, the Crazyflie's packet protocol, as the firmware side speaks it.

One CRTP packet is one header byte and 0 to 30 data bytes. Over cflib's UDP
driver (``udp://host:port``) each datagram carries exactly one packet, with
no other framing and no checksum (cflib/crtp/udpdriver.py). The header is::

    bits 7..4  port        bits 3..2  reserved, set to 1 (legacy bootloader)
    bits 1..0  channel

so the header byte is ``port << 4 | 0x0C | channel``; cflib reads only the port
and channel bits. The byte 0xFF (port 15, channel 3) is the "null packet" that
cflib's UDP scan sends as a probe.

This module is the codec, the type tables and the errno values replies carry;
it owns no socket. The tables of contents that log and param serve over it
are ``toc``'s.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum

MAX_DATA = 30  # bytes of data after the header (firmware CRTP_MAX_DATA_SIZE)
NULL_HEADER = 0xFF

# errno values the firmware answers with (cflib maps them to messages).
EPERM, ENOENT, E2BIG, ENOEXEC, ENOMEM, EEXIST = 1, 2, 7, 8, 12, 17


class Port(IntEnum):
    CONSOLE = 0x0
    PARAM = 0x2
    COMMANDER = 0x3
    MEM = 0x4
    LOG = 0x5
    LOCALIZATION = 0x6
    COMMANDER_GENERIC = 0x7
    SETPOINT_HL = 0x8
    SUPERVISOR = 0x9
    PLATFORM = 0xD
    LINK = 0xF


@dataclass(frozen=True)
class Packet:
    port: int
    channel: int
    data: bytes = b""

    @property
    def header(self) -> int:
        return ((self.port & 0x0F) << 4) | 0x0C | (self.channel & 0x03)

    def encode(self) -> bytes:
        if len(self.data) > MAX_DATA:
            raise ValueError(f"CRTP data is at most {MAX_DATA} bytes, not {len(self.data)}")
        return bytes((self.header,)) + bytes(self.data)

    @classmethod
    def decode(cls, datagram: bytes) -> "Packet":
        if not datagram:
            raise ValueError("an empty datagram is not a CRTP packet")
        header = datagram[0]
        return cls(port=(header >> 4) & 0x0F, channel=header & 0x03, data=bytes(datagram[1:]))


# -- variable types --------------------------------------------------------------------
# Log TOC type ids (cflib LogTocElement.types): name -> (id, struct format).
LOG_TYPES: dict[str, tuple[int, str]] = {
    "uint8_t": (0x01, "<B"),
    "uint16_t": (0x02, "<H"),
    "uint32_t": (0x03, "<L"),
    "int8_t": (0x04, "<b"),
    "int16_t": (0x05, "<h"),
    "int32_t": (0x06, "<i"),
    "float": (0x07, "<f"),
    "FP16": (0x08, "<e"),
}
LOG_TYPE_BY_ID: dict[int, str] = {type_id: name for name, (type_id, _) in LOG_TYPES.items()}

# Param TOC type ids (cflib ParamTocElement.types), low nibble of the metadata byte.
PARAM_TYPES: dict[str, tuple[int, str]] = {
    "int8_t": (0x00, "<b"),
    "int16_t": (0x01, "<h"),
    "int32_t": (0x02, "<i"),
    "int64_t": (0x03, "<q"),
    "FP16": (0x05, "<e"),
    "float": (0x06, "<f"),
    "double": (0x07, "<d"),
    "uint8_t": (0x08, "<B"),
    "uint16_t": (0x09, "<H"),
    "uint32_t": (0x0A, "<L"),
    "uint64_t": (0x0B, "<Q"),
}
PARAM_EXTENDED = 0x10  # metadata flag: ask for the extended type (persistence)
PARAM_READ_ONLY = 0x40  # metadata flag


def pack_value(fmt: str, value: float) -> bytes:
    """``value`` packed as struct format ``fmt``.

    Integers are rounded and saturate at the type's range (``struct.pack`` would
    raise), so an out-of-range value can never stop the firmware loop.
    """
    code = fmt[-1]
    if code in "fde":
        return struct.pack(fmt, float(value))
    size = struct.calcsize(fmt)
    if code.isupper():
        low, high = 0, (1 << (8 * size)) - 1
    else:
        low, high = -(1 << (8 * size - 1)), (1 << (8 * size - 1)) - 1
    number = float(value)
    integer = 0 if not math.isfinite(number) else int(min(max(round(number), low), high))
    return struct.pack(fmt, integer)


__all__ = [
    "E2BIG",
    "EEXIST",
    "ENOENT",
    "ENOEXEC",
    "ENOMEM",
    "EPERM",
    "LOG_TYPES",
    "LOG_TYPE_BY_ID",
    "MAX_DATA",
    "NULL_HEADER",
    "PARAM_TYPES",
    "Packet",
    "Port",
    "pack_value",
]
