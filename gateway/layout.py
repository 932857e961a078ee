"""Bit-field layouts of DBC messages, derived from cantools at load: the codec's fast pack and unpack."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

from cantools.database.can import Message


@dataclass(frozen=True, slots=True)
class RawLayout:
    """A DBC message's integer signals as bit fields of the payload read as one little-endian integer.

    Built from the cantools message at load (the DBC stays the one definition); packing a frame is then a
    few shifts instead of cantools' per-frame encode/decode, with the same raw values and the
    same padding (unused bits set from the message's unused-bit pattern, as cantools' ``padding=True``).
    """

    fields: tuple[tuple[str, int, int, int], ...]
    """(signal name, shift, mask, sign bit or 0 when unsigned) per signal, in the DBC's order."""
    fill: int
    """The unused bits, already set to the message's unused-bit pattern."""
    length: int

    @classmethod
    def of(cls, message: Message) -> RawLayout:
        """The layout of a message with little-endian integer signals only; ValueError for anything else."""
        fields = []
        used = 0
        for sig in message.signals:
            if sig.byte_order != "little_endian" or sig.is_float or sig.is_multiplexer or sig.multiplexer_ids:
                raise ValueError(f"{message.name}.{sig.name}: only little-endian, integer, non-multiplexed "
                                 f"signals have a RawLayout")
            mask = (1 << sig.length) - 1
            fields.append((sig.name, sig.start, mask, 1 << (sig.length - 1) if sig.is_signed else 0))
            used |= mask << sig.start
        pattern = int.from_bytes(bytes([message.unused_bit_pattern]) * message.length, "little")
        return cls(tuple(fields), pattern & ~used & ((1 << 8 * message.length) - 1), message.length)

    def decode(self, payload: bytes) -> dict[str, int]:
        """Raw signal values of a payload of the message's length (cantools ``decode(scaling=False)``)."""
        bits = int.from_bytes(payload, "little")
        raw = {}
        for name, shift, mask, sign in self.fields:
            value = (bits >> shift) & mask
            raw[name] = value - (sign << 1) if value & sign else value
        return raw

    def encode(self, raw: Mapping[str, int]) -> bytes:
        """Payload of raw signal values, each masked to its width (cantools ``encode(scaling=False,
        padding=True, strict=False)``); KeyError for a missing signal."""
        bits = self.fill
        for name, shift, mask, _ in self.fields:
            bits |= (raw[name] & mask) << shift
        return bits.to_bytes(self.length, "little")
