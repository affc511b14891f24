"""The log service (port 5): the log TOC, log blocks, and their streaming.

- ch 0: TOC info and items (v1 and v2; ``toc``), the info answer ending in
  the limits (16 blocks, 128 variables).
- ch 1: create, append, delete, start, stop, reset (v1 and v2), each answered
  ``[cmd, id, errno]``.
- ch 2: every started block streams as ``[id, t0, t1, t2, values...]`` with
  a 24-bit millisecond timestamp, at its requested period (10 ms minimum).

The service owns the table and the blocks; the values come from the vehicle
(a ``sample`` callable, read once per pass in which a block is due).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

from sim.devices.crazyflie.crtp import (
    E2BIG,
    EEXIST,
    ENOENT,
    ENOEXEC,
    ENOMEM,
    LOG_TYPE_BY_ID,
    LOG_TYPES,
    MAX_DATA,
    Packet,
    Port,
    pack_value,
)
from sim.devices.crazyflie.toc import Toc, TocEntry, log_toc_item

MIN_LOG_PERIOD_S = 0.01
LOG_MAX_BLOCKS = 16
LOG_MAX_OPS = 128
LOG_BLOCK_BYTES = MAX_DATA - 4  # 26: id and the 3-byte timestamp come first

# The log TOC: what a flight reads. Values come from ``VirtualCrazyflie._log_values`` (``device``).
LOG_TOC: tuple[TocEntry, ...] = (
    TocEntry("stateEstimate", "x", "float"),
    TocEntry("stateEstimate", "y", "float"),
    TocEntry("stateEstimate", "z", "float"),
    TocEntry("stateEstimate", "vz", "float"),
    TocEntry("kalman", "varZ", "float"),
    TocEntry("range", "zrange", "uint16_t"),
    TocEntry("pm", "vbat", "float"),
    TocEntry("acc", "z", "float"),
    TocEntry("pm", "state", "int8_t"),
    TocEntry("supervisor", "info", "uint16_t"),
    TocEntry("stabilizer", "roll", "float"),
    TocEntry("stabilizer", "pitch", "float"),
    TocEntry("stabilizer", "yaw", "float"),
    TocEntry("stabilizer", "thrust", "float"),
    TocEntry("motor", "m1", "uint32_t"),
    TocEntry("motor", "m2", "uint32_t"),
    TocEntry("motor", "m3", "uint32_t"),
    TocEntry("motor", "m4", "uint32_t"),
)


@dataclass
class LogBlock:
    """One log block: its variables, and when it streams."""

    ops: list[tuple[int, str]]  # (TOC index, fetch-as type)
    period_s: float = 0.1
    started: bool = False
    next_due_s: float = 0.0

    def size(self) -> int:
        return sum(_size(fetch) for _, fetch in self.ops)


def _size(ctype: str) -> int:
    return struct.calcsize(LOG_TYPES[ctype][1])


class LogService:
    """Port 5: the TOC, the blocks' control, and the blocks' stream.

    Parameters
    ----------
    sample : the values of every ``LOG_TOC`` variable now, by complete name (``group.name``).
    """

    port = Port.LOG

    def __init__(self, sample: Callable[[], dict[str, float]]) -> None:
        self._sample = sample
        self.toc = Toc(Port.LOG, [log_toc_item(entry) for entry in LOG_TOC], extra=bytes((LOG_MAX_BLOCKS, LOG_MAX_OPS)))
        self.blocks: dict[int, LogBlock] = {}

    @property
    def blocks_started(self) -> int:
        return sum(1 for b in self.blocks.values() if b.started)

    def reset(self) -> None:
        """Every block goes (a reboot)."""
        self.blocks.clear()

    def next_due_s(self) -> float:
        """When the next started block streams (inf: none is started)."""
        return min((block.next_due_s for block in self.blocks.values() if block.started), default=math.inf)

    # -- requests ---------------------------------------------------------------------------
    def handle(self, pk: Packet, now: float) -> list[Packet]:
        data = pk.data
        if pk.channel == 0:
            return self.toc.answer(data)
        if pk.channel != 1 or not data:
            return []
        cmd = data[0]
        if cmd == 5:  # reset: every block goes
            self.blocks.clear()
            return [Packet(Port.LOG, 1, bytes((5, 0, 0)))]
        block_id = data[1]
        if cmd in (0, 6, 1, 7):
            err = self._add(cmd, block_id, data[2:])
        elif cmd == 2:  # delete
            err = 0 if self.blocks.pop(block_id, None) is not None else ENOENT
        elif cmd == 3:  # start, period in 10 ms units
            block = self.blocks.get(block_id)
            if block is None:
                err = ENOENT
            else:
                block.period_s = max(MIN_LOG_PERIOD_S, data[2] * 0.01 if len(data) > 2 else 0.0)
                block.started = True
                block.next_due_s = now + block.period_s
                err = 0
        elif cmd == 4:  # stop
            block = self.blocks.get(block_id)
            err = ENOENT if block is None else 0
            if block is not None:
                block.started = False
        else:
            err = ENOEXEC
        return [Packet(Port.LOG, 1, bytes((cmd, block_id, err)))]

    def _add(self, cmd: int, block_id: int, items: bytes) -> int:
        """Create (cmd 0, v2 6) or append to (1, v2 7) a block; the errno to answer."""
        v2 = cmd in (6, 7)
        width = 3 if v2 else 2
        ops: list[tuple[int, str]] = []
        for i in range(0, len(items) - width + 1, width):
            type_byte = items[i]
            index = items[i + 1] | (items[i + 2] << 8) if v2 else items[i + 1]
            fetch = LOG_TYPE_BY_ID.get(type_byte & 0x0F)
            if index >= len(LOG_TOC) or fetch is None:
                return ENOENT  # raw memory addresses are not modelled either
            ops.append((index, fetch))
        if cmd in (0, 6):  # create
            if block_id in self.blocks:
                return EEXIST
            if len(self.blocks) >= LOG_MAX_BLOCKS:
                return ENOMEM
            block = LogBlock(ops=ops)
        else:  # append
            block = self.blocks.get(block_id)
            if block is None:
                return ENOENT
            block = LogBlock(ops=block.ops + ops, period_s=block.period_s, started=block.started, next_due_s=block.next_due_s)
        if block.size() > LOG_BLOCK_BYTES:
            return E2BIG
        if sum(len(b.ops) for i, b in self.blocks.items() if i != block_id) + len(block.ops) > LOG_MAX_OPS:
            return ENOMEM
        self.blocks[block_id] = block
        return 0

    # -- the stream ---------------------------------------------------------------------------
    def stream(self, now: float) -> list[Packet]:
        """The packets of every started block that is due at ``now``, each block's next time set."""
        due = [(block_id, b) for block_id, b in self.blocks.items() if b.started and b.next_due_s <= now]
        if not due:
            return []
        values = self._sample()
        sample = [values[entry.complete_name] for entry in LOG_TOC]
        stamp = int(now * 1000.0) & 0xFFFFFF
        header = struct.pack("<I", stamp)[:3]
        packets = []
        for block_id, block in due:
            payload = b"".join(pack_value(LOG_TYPES[fetch][1], sample[index]) for index, fetch in block.ops)
            packets.append(Packet(Port.LOG, 2, bytes((block_id,)) + header + payload))
            block.next_due_s += block.period_s
            if block.next_due_s <= now:  # fell behind (a stalled thread): skip, do not burst
                block.next_due_s = now + block.period_s
        return packets
