"""Frame integrity of the protected profile: the CRC-8 (SAE J1850) over PGN and data, and rolling counters.

Pure functions and one small state holder per message stream; the codec seals and checks frames with them,
the simulator's fault injection re-seals tampered frames with the same code.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from gateway.j1939 import pgn_bytes
from gateway.protocol import COUNTER_MODULO


def _make_crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        reg = byte
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
        table.append(reg)
    return tuple(table)


_CRC8_TABLE: tuple[int, ...] = _make_crc8_table(0x1D)


def crc8_update(reg: int, data: bytes) -> int:
    """The CRC register after data (no init, no xorout): the codec keeps the PGN's register per message."""
    table = _CRC8_TABLE
    for byte in data:
        reg = table[reg ^ byte]
    return reg


def crc8_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xorout 0xFF, no reflection); b"123456789" gives 0x4B."""
    return crc8_update(0xFF, data) ^ 0xFF


def frame_crc(pgn: int, data: bytes) -> int:
    """Checksum byte of a sensor/valve frame: CRC-8 J1850 over the PGN as 3 LE bytes, then data bytes 0..6."""
    return crc8_j1850(pgn_bytes(pgn) + bytes(data[:7]))


class CounterResult(enum.Enum):
    """Outcome of one rolling-counter check."""

    OK = "ok"
    FIRST = "first"
    REPEAT = "repeat"
    JUMP = "jump"


@dataclass(slots=True)
class CounterCheck:
    """Rolling-counter state of one message stream: +1 (mod 16) is OK, same value a replay, any other step a jump."""

    modulo: int = COUNTER_MODULO
    last: int | None = None

    def check(self, counter: int) -> CounterResult:
        """Classify ``counter`` against the previous one and remember it (a jump resynchronises)."""
        if not 0 <= counter < self.modulo:
            raise ValueError(f"counter {counter} outside 0..{self.modulo - 1}")
        last, self.last = self.last, counter
        if last is None:
            return CounterResult.FIRST
        step = (counter - last) % self.modulo
        if step == 1:
            return CounterResult.OK
        if step == 0:
            return CounterResult.REPEAT
        return CounterResult.JUMP

    def reset(self) -> None:
        """Forget the last counter, e.g. after a timeout, so the next frame counts as FIRST."""
        self.last = None
