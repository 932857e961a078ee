"""What the gateway answers on the network: J1939-21 Requests and Acknowledgements, its identification, DM2.

Pure builders and parsers over bytes; the core decides what a request does to its state (DM3, DM11) and sends the
answer as one frame, a BAM (global request) or an RTS/CTS transfer (gateway.transport) to the requester.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import NamedTuple, Sequence

from .addressing import NAME_FIELDS, PGN_ADDRESS_CLAIMED, PGN_REQUEST, Name
from .j1939 import GLOBAL_ADDRESS, PGN_DM1, Frame, make_id, parse_id

PGN_ACK: int = 0xE800
"""Acknowledgement (59392): ACK / NACK / access denied / cannot respond to a request."""
PGN_SOFT: int = 0xFEDA
"""Software identification (65242)."""
PGN_CI: int = 0xFEEB
"""Component identification (65259)."""
PGN_DM2: int = 0xFECB
"""DM2 previously active DTCs (65227)."""
PGN_DM3: int = 0xFECC
"""DM3 clear previously active DTCs (65228)."""
PGN_DM11: int = 0xFED3
"""DM11 clear active DTCs (65235)."""
ACK_PRIORITY: int = 6
"""Priority of Acknowledgement and of the answers (J1939-21's default for non-control messages)."""
REQUESTS_PER_CYCLE: int = 4
"""Requests answered per gateway cycle at most; more are dropped and counted (a flood of requests cannot crowd the
valve frames off the bus or the cycle's time budget; a requester that gets nothing asks again)."""
SUPPORTED: tuple[int, ...] = (PGN_ADDRESS_CLAIMED, PGN_SOFT, PGN_CI, PGN_DM1, PGN_DM2, PGN_DM3, PGN_DM11)
"""PGNs the gateway answers a Request for; a destination-specific request for any other is NACKed."""


class AckControl(enum.IntEnum):
    """Acknowledgement control byte (J1939-21)."""

    ACK = 0
    NACK = 1
    ACCESS_DENIED = 2
    CANNOT_RESPOND = 3


class Request(NamedTuple):
    """One received Request: who asks, whom (255: everyone), for which PGN."""

    requester: int
    da: int
    pgn: int

    @property
    def is_global(self) -> bool:
        """A request to every node (J1939-21: no NACK is sent to those)."""
        return self.da == GLOBAL_ADDRESS


def parse_request(arbitration_id: int, data: bytes) -> Request | None:
    """A Request frame's fields, or None if it is not one (wrong PGN, fewer than 3 data bytes)."""
    jid = parse_id(arbitration_id)
    if jid.pgn != PGN_REQUEST or len(data) < 3:
        return None
    return Request(jid.sa, jid.da, int.from_bytes(data[:3], "little"))


def ack_frame(control: AckControl, pgn: int, requester: int, sa: int) -> Frame:
    """Acknowledgement of a request for `pgn` by `requester`, sent to every node with the requester in byte 4."""
    data = bytes((int(control), 0xFF, 0xFF, 0xFF, requester)) + pgn.to_bytes(3, "little")
    return Frame(make_id(ACK_PRIORITY, PGN_ACK, sa, GLOBAL_ADDRESS), data)


def parse_ack(data: bytes) -> tuple[AckControl, int, int]:
    """(control, requester, PGN) of an Acknowledgement's 8 data bytes."""
    if len(data) != 8:
        raise ValueError(f"an Acknowledgement has 8 bytes, got {len(data)}")
    return AckControl(data[0]), data[4], int.from_bytes(data[5:8], "little")


def _field(text: str, what: str) -> bytes:
    """One '*'-terminated ASCII field."""
    if not text.isascii() or "*" in text:
        raise ValueError(f"{what} {text!r} must be ASCII without '*'")
    return text.encode("ascii") + b"*"


def software_id(fields: Sequence[str]) -> bytes:
    """SOFT (65242): the number of fields, then each field '*'-terminated."""
    if not 1 <= len(fields) <= 255:
        raise ValueError(f"SOFT carries 1..255 fields, got {len(fields)}")
    return bytes((len(fields),)) + b"".join(_field(f, "software field") for f in fields)


def parse_software_id(payload: bytes) -> list[str]:
    """The fields of a SOFT payload."""
    count = payload[0]
    return payload[1:].decode("ascii").split("*")[:count]


@dataclass(frozen=True)
class NetworkConfig:
    """[j1939]: the gateway's NAME and identification (what a service tool reads), and its addressing option."""

    identity_number: int = 0x01939
    """NAME identity number (21 bits): unique per unit; set it per machine."""
    manufacturer_code: int = 0
    """NAME manufacturer code (11 bits), SAE-assigned; 0 until the machine builder sets its own."""
    function: int = 128
    """NAME function (8 bits; 128..253 are industry-group specific)."""
    function_instance: int = 0
    """NAME function instance (5 bits)."""
    ecu_instance: int = 0
    """NAME ECU instance (3 bits)."""
    vehicle_system: int = 0
    """NAME vehicle system (7 bits)."""
    vehicle_system_instance: int = 0
    """NAME vehicle system instance (4 bits)."""
    industry_group: int = 2
    """NAME industry group (3 bits); 2 is agricultural and forestry equipment."""
    arbitrary_address_capable: bool = False
    """If the configured address is lost, claim a free one in 128..247 (for diagnostics only: valve setpoints go
    out from the configured address alone, so motion stays off until restart)."""
    make: str = "LP19"
    """Component identification: make."""
    model: str = "operator-assist gateway"
    """Component identification: model."""
    serial_number: str = ""
    """Component identification: serial number; empty: the NAME identity number in decimal."""
    unit_number: str = ""
    """Component identification: unit number (the machine's), may be empty."""

    def __post_init__(self) -> None:
        _ = self.name, self.component_id()   # each NAME field's width, each field's text: ValueError names it

    @property
    def name(self) -> Name:
        """The NAME these settings give."""
        return Name(**{f: int(getattr(self, f)) for f, _ in NAME_FIELDS if f != "reserved"})

    def component_id(self) -> bytes:
        """CI (65259): make*model*serial number*unit number*."""
        serial = self.serial_number or str(self.identity_number)
        return b"".join(_field(t, w) for t, w in ((self.make, "make"), (self.model, "model"),
                                                   (serial, "serial_number"), (self.unit_number, "unit_number")))


def digest16(data: bytes) -> str:
    """A file's identity as SOFT and `gateway --version` state it: the first 16 hex digits of its sha256."""
    import hashlib

    return hashlib.sha256(data).hexdigest()[:16]


def software_fields(dbc_path: str, dbc_version: str) -> tuple[str, str]:
    """SOFT's fields: the package version, and the DBC the frames follow (name, version, sha256 prefix)."""
    from . import __version__

    with open(dbc_path, "rb") as f:
        digest = digest16(f.read())
    return f"lp19-gateway {__version__}", f"DBC {dbc_path.rsplit('/', 1)[-1]} {dbc_version} sha256 {digest}"
