"""Encode and decode the gateway's CAN frames (dbc/lp19_gateway.dbc) and classify every received frame.

``GatewayDatabase`` owns the cantools database and the configured source addresses; ``decode`` turns any frame
into a typed result and never raises, the ``encode_*`` methods validate their arguments (ValueError naming the
signal) and return ``Frame(arbitration_id, data)``. Pure code: no bus, no clock, no module state that changes.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import can
import cantools
from cantools.database.can import Message

from dbc import DBC_PATH
from gateway import actuators
from gateway.actuators import ACTUATORS
from gateway.kinematics.modes import Mode as UnfavourableFlag
from gateway.kinematics.modes import Recommendation
from gateway.j1939 import (
    DM1_PRIORITY,
    PGN_DM1,
    Dtc,
    Frame,
    Lamps,
    bam_frames,
    dm1_payload,
    make_id,
    parse_id,
    pgn_bytes,
)
from gateway.safety import State

__all__ = [
    "ActiveMode", "ButtonState", "CounterCheck", "CounterResult", "CylinderIndex", "Decoded", "Dtc", "Frame",
    "GatewayDatabase", "JoystickFrame", "Lamps", "OtherFrame", "Recommendation", "RejectReason",
    "Rejected", "SensorFrame", "SensorStatus", "SpeedMode", "UnfavourableFlag", "ValveFrame", "ValveState",
    "CGD_SPEED_M_S", "COUNTER_SATURATION", "COUNTER_SIGNALS", "UNFAV_SIGNALS", "crc8_j1850", "frame_crc",
]

PGN_MASK_ID: int = 0x1FFFFF00
"""Id bits a receiver matches on: priority and PGN (with PS), everything but the source address."""
JOYSTICK_FULL: int = 1000
"""BJM1 raw position at full deflection."""
JOYSTICK_ERROR: int = 1022
"""BJM1 raw position meaning error."""
JOYSTICK_NOT_AVAILABLE: int = 1023
"""BJM1 raw position meaning not available."""
ROD_NOT_AVAILABLE: int = 0xFFFF
"""Raw rod extension meaning not available."""
CGD_NOT_AVAILABLE: int = -0x8000
"""Raw CGD coordinate meaning no estimate."""
COUNTER_SATURATION: int = 250
"""GatewayCounters bytes stop at this value (J1939 keeps 251..255 for error/not available)."""
COUNTER_MODULO: int = 16
"""Rolling counters are 4 bits."""


CylinderIndex = enum.IntEnum("CylinderIndex", [(a.name.upper(), i) for i, a in enumerate(ACTUATORS)],
                             module=__name__)
CylinderIndex.__doc__ = "Cylinder / valve section index (gateway.actuators order), also the order of sensor_sas."


class RejectReason(enum.IntEnum):
    """Why a frame was ignored; the value is its byte in GatewayCounters (decode produces all but BAD_COUNTER)."""

    UNKNOWN_ID = 0
    OTHER_SOURCE = 1
    WRONG_LENGTH = 2
    BAD_CHECKSUM = 3
    BAD_COUNTER = 4
    OUT_OF_RANGE = 5
    NOT_AVAILABLE = 6
    INCONSISTENT = 7


class SensorStatus(enum.IntEnum):
    """Cylinder position sensor status field."""

    OK = 0
    DEGRADED = 1
    ERROR = 2
    NOT_AVAILABLE = 3


class ValveState(enum.IntEnum):
    """Valve section state as in the ISOBUS Auxiliary Valve Command."""

    BLOCK = 0
    EXTEND = 1
    RETRACT = 2
    FLOAT = 3


class ButtonState(enum.IntEnum):
    """BJM1 2-bit button state."""

    RELEASED = 0
    PRESSED = 1
    ERROR = 2
    NOT_AVAILABLE = 3


class ActiveMode(enum.IntEnum):
    """Control mode: coordinated crane-tip (CGD) control or manual per-cylinder control."""

    COORDINATED = 0
    MANUAL = 1


class SpeedMode(enum.IntEnum):
    """Hydraulic speed mode; CGD_SPEED_M_S gives the representative CGD speed of each."""

    STANDARD = 0
    DIVERTER = 1


CGD_SPEED_M_S: Mapping[SpeedMode, float] = {SpeedMode.STANDARD: 0.39, SpeedMode.DIVERTER: 0.67}
"""Representative CGD speed of each speed mode (paper: without / with diverter)."""


UNFAV_SIGNALS: tuple[str, ...] = (
    "UnfavRodAccel", "UnfavRodJerk", "UnfavMaxReach", "UnfavMinReach",
    "UnfavStrokeEnd", "UnfavPumpFlow", "UnfavSingularity", "UnfavVelocityRatio",
)
"""GatewayStatus 1-bit signal names in UnfavourableFlag bit order."""


COUNTER_SIGNALS: tuple[str, ...] = (
    "UnknownIdCount", "OtherSourceCount", "WrongLengthCount", "BadChecksumCount",
    "BadCounterCount", "OutOfRangeCount", "NotAvailableCount", "InconsistentCount",
)
"""GatewayCounters signal names indexed by RejectReason."""

BUTTON_SIGNALS: tuple[str, ...] = tuple(f"Button{n}" for n in range(1, 13))
"""BJM1 button signal names in J1939 button order."""

SENSOR_MESSAGES: tuple[str, ...] = actuators.SENSOR_MESSAGES
"""DBC message names indexed by CylinderIndex."""
VALVE_MESSAGES: tuple[str, ...] = actuators.VALVE_MESSAGES
"""DBC message names indexed by CylinderIndex."""


def _make_crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        reg = byte
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
        table.append(reg)
    return tuple(table)


_CRC8_TABLE: tuple[int, ...] = _make_crc8_table(0x1D)


def _crc8_update(reg: int, data: bytes) -> int:
    table = _CRC8_TABLE
    for byte in data:
        reg = table[reg ^ byte]
    return reg


def crc8_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xorout 0xFF, no reflection); b"123456789" gives 0x4B."""
    return _crc8_update(0xFF, data) ^ 0xFF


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


@dataclass(frozen=True, slots=True)
class JoystickFrame:
    """A decoded BJM1: x, y in -1..+1 (0.0 when not valid), raw positions, validity with reason, 12 button states."""

    x: float
    y: float
    x_raw: int
    y_raw: int
    valid: bool
    reason: RejectReason | None
    detail: str
    neutral: bool
    buttons: tuple[int, ...]
    x_detent: int
    y_detent: int

    def pressed(self, n: int) -> bool:
        """True if button ``n`` (1..12, J1939 numbering) reports pressed (01)."""
        if not 1 <= n <= len(self.buttons):
            raise ValueError(f"button {n} outside 1..{len(self.buttons)}")
        return self.buttons[n - 1] == ButtonState.PRESSED


@dataclass(frozen=True, slots=True)
class SensorFrame:
    """A decoded, checksum-valid cylinder position: rod extension in metres, status OK or DEGRADED, counter."""

    cylinder: CylinderIndex
    rod_m: float
    status: SensorStatus
    counter: int


@dataclass(frozen=True, slots=True)
class ValveFrame:
    """A decoded, checksum-valid valve setpoint (what the valve controller / simulator receives)."""

    section: CylinderIndex
    spool_permille: int
    state: ValveState
    failsafe: bool
    counter: int


@dataclass(frozen=True, slots=True)
class OtherFrame:
    """Any other DBC message from its expected sender (status, counters, DM1, TP): physical signal values."""

    message_name: str
    signals: dict[str, float | int]


@dataclass(frozen=True, slots=True)
class Rejected:
    """A frame the gateway must ignore, why, and of which message (None when the id is unknown)."""

    reason: RejectReason
    message_name: str | None
    detail: str


Decoded = JoystickFrame | SensorFrame | ValveFrame | OtherFrame | Rejected
"""Everything ``GatewayDatabase.decode`` returns."""


class _Kind(enum.Enum):
    JOYSTICK = "joystick"
    SENSOR = "sensor"
    VALVE = "valve"
    OTHER = "other"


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


@dataclass(frozen=True, slots=True)
class _Entry:
    message: Message
    kind: _Kind
    index: int
    sa: int
    crc_seed: int
    layout: RawLayout
    arbitration_id: int
    """At the configured source address."""
    raw_limits: tuple[tuple[str, int, int], ...] = field(default_factory=tuple)


def _raw_limits(message: Message) -> tuple[tuple[str, int, int], ...]:
    limits = []
    for sig in message.signals:
        if sig.minimum is None or sig.maximum is None:
            continue
        lo = math.ceil((sig.minimum - sig.offset) / sig.scale - 1e-9)
        hi = math.floor((sig.maximum - sig.offset) / sig.scale + 1e-9)
        limits.append((sig.name, lo, hi))
    return tuple(limits)


def _check_sa(name: str, sa: int) -> int:
    if not isinstance(sa, int) or not 0 <= sa <= 0xFD:
        raise ValueError(f"{name} {sa!r} is not a J1939 source address 0..253")
    return sa


def _check_int(name: str, value: int, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{name} = {value!r} outside {lo}..{hi}")
    return int(value)


def _check_float(name: str, value: float, lo: float, hi: float) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not lo <= value <= hi:
        raise ValueError(f"{name} = {value!r} outside {lo}..{hi}")
    return float(value)


class GatewayDatabase:
    """The LP-19 gateway's CAN database: cantools DBC plus run-time source addresses; owns encode and decode."""

    def __init__(
        self,
        dbc_path: Path | str = DBC_PATH,
        joystick_sa: int = 0x13,
        sensor_sas: Sequence[int] = actuators.SENSOR_SAS,
        gateway_sa: int = 0x2A,
    ) -> None:
        self.joystick_sa = _check_sa("joystick_sa", joystick_sa)
        if len(sensor_sas) != len(CylinderIndex):
            raise ValueError(f"sensor_sas needs {len(CylinderIndex)} addresses, got {len(sensor_sas)}")
        self.sensor_sas: tuple[int, ...] = tuple(_check_sa("sensor_sas", sa) for sa in sensor_sas)
        self.gateway_sa = _check_sa("gateway_sa", gateway_sa)
        self.db = cantools.database.load_file(str(dbc_path), strict=True)
        self._by_key: dict[int, _Entry] = {}
        self._by_name: dict[str, _Entry] = {}
        for message in self.db.messages:
            kind, index, sa = self._role(message.name)
            pgn = parse_id(message.frame_id).pgn
            entry = _Entry(
                message=message, kind=kind, index=index, sa=sa,
                crc_seed=_crc8_update(0xFF, pgn_bytes(pgn)), layout=RawLayout.of(message),
                arbitration_id=(message.frame_id & PGN_MASK_ID) | sa, raw_limits=_raw_limits(message),
            )
            self._by_key[message.frame_id & PGN_MASK_ID] = entry
            self._by_name[message.name] = entry
        self.ids: dict[str, int] = {name: e.arbitration_id for name, e in self._by_name.items()}
        """Arbitration id of every DBC message at the configured source addresses, by message name."""
        self._rod_scale_mm: tuple[float, ...] = tuple(
            self._by_name[name].message.get_signal_by_name("RodExtension").scale for name in SENSOR_MESSAGES)
        """RodExtension scale (mm per bit) by CylinderIndex."""

    def _role(self, name: str) -> tuple[_Kind, int, int]:
        if name == "BJM1":
            return _Kind.JOYSTICK, 0, self.joystick_sa
        if name in SENSOR_MESSAGES:
            i = SENSOR_MESSAGES.index(name)
            return _Kind.SENSOR, i, self.sensor_sas[i]
        if name in VALVE_MESSAGES:
            return _Kind.VALVE, VALVE_MESSAGES.index(name), self.gateway_sa
        return _Kind.OTHER, 0, self.gateway_sa

    # ---- decode -------------------------------------------------------------------------------------------

    def decode(self, arbitration_id: int, data: bytes, is_extended: bool = True) -> Decoded:
        """Classify one received frame; never raises. Checks: id (priority+PGN), source address, DLC 8, CRC, values."""
        if not is_extended or not isinstance(arbitration_id, int) or not 0 <= arbitration_id <= 0x1FFFFFFF:
            return Rejected(RejectReason.UNKNOWN_ID, None, f"not a 29-bit id: {arbitration_id!r} ext={is_extended}")
        entry = self._by_key.get(arbitration_id & PGN_MASK_ID)
        if entry is None:
            return Rejected(RejectReason.UNKNOWN_ID, None, f"id {arbitration_id:#010x}")
        name = entry.message.name
        sa = arbitration_id & 0xFF
        if sa != entry.sa:
            return Rejected(RejectReason.OTHER_SOURCE, name, f"source address {sa:#04x}, expected {entry.sa:#04x}")
        if len(data) != 8:
            return Rejected(RejectReason.WRONG_LENGTH, name, f"length {len(data)}, expected 8")
        payload = bytes(data)
        if entry.kind is _Kind.JOYSTICK:
            return self._decode_joystick(entry, payload)
        if entry.kind in (_Kind.SENSOR, _Kind.VALVE):
            expected = _crc8_update(entry.crc_seed, payload[:7]) ^ 0xFF
            if payload[7] != expected:
                return Rejected(RejectReason.BAD_CHECKSUM, name, f"crc {payload[7]:#04x}, expected {expected:#04x}")
            raw = entry.layout.decode(payload)
            if entry.kind is _Kind.SENSOR:
                return self._decode_sensor(entry, raw)
            return self._decode_valve(entry, raw)
        bad = self._out_of_range(entry, entry.layout.decode(payload))
        if bad is not None:
            return bad
        return OtherFrame(name, dict(entry.message.decode(payload, decode_choices=False)))

    def decode_message(self, msg: can.Message) -> Decoded:
        """``decode`` for a python-can message."""
        return self.decode(msg.arbitration_id, msg.data, msg.is_extended_id)

    @staticmethod
    def _out_of_range(entry: _Entry, raw: Mapping[str, int | float]) -> Rejected | None:
        for sig_name, lo, hi in entry.raw_limits:
            value = raw[sig_name]
            if not lo <= value <= hi:
                return Rejected(RejectReason.OUT_OF_RANGE, entry.message.name, f"{sig_name} raw {value} outside {lo}..{hi}")
        return None

    @staticmethod
    def _axis(axis: str, neutral: int, neg: int, pos: int, raw: int) -> tuple[float, RejectReason | None, str]:
        if raw == JOYSTICK_ERROR:
            return 0.0, RejectReason.NOT_AVAILABLE, f"{axis} position 1022 (error)"
        if raw == JOYSTICK_NOT_AVAILABLE:
            return 0.0, RejectReason.NOT_AVAILABLE, f"{axis} position 1023 (not available)"
        if raw > JOYSTICK_FULL:
            return 0.0, RejectReason.OUT_OF_RANGE, f"{axis} position {raw} above {JOYSTICK_FULL}"
        if neutral >= 2 or neg >= 2 or pos >= 2:
            return 0.0, RejectReason.NOT_AVAILABLE, f"{axis} status error/not available (n{neutral} -{neg} +{pos})"
        if raw == 0:
            if (neutral, neg, pos) != (1, 0, 0):
                return 0.0, RejectReason.INCONSISTENT, f"{axis} position 0 with status n{neutral} -{neg} +{pos}"
            return 0.0, None, ""
        if neutral != 0 or neg + pos != 1:
            return 0.0, RejectReason.INCONSISTENT, f"{axis} position {raw} with status n{neutral} -{neg} +{pos}"
        value = raw / JOYSTICK_FULL
        return (value if pos else -value), None, ""

    def _decode_joystick(self, entry: _Entry, payload: bytes) -> JoystickFrame:
        raw = entry.layout.decode(payload)
        x_raw, y_raw = int(raw["XPosition"]), int(raw["YPosition"])
        x, x_reason, x_detail = self._axis(
            "X", raw["XNeutralStatus"], raw["XLeftNegativeStatus"], raw["XRightPositiveStatus"], x_raw)
        y, y_reason, y_detail = self._axis(
            "Y", raw["YNeutralStatus"], raw["YBackNegativeStatus"], raw["YForwardPositiveStatus"], y_raw)
        reason = x_reason if x_reason is not None else y_reason
        valid = reason is None
        detail = "; ".join(d for d in (x_detail, y_detail) if d)
        buttons = tuple(raw[name] for name in BUTTON_SIGNALS)
        return JoystickFrame(
            x=x if valid else 0.0, y=y if valid else 0.0, x_raw=x_raw, y_raw=y_raw, valid=valid, reason=reason,
            detail=detail, neutral=valid and x_raw == 0 and y_raw == 0, buttons=buttons,
            x_detent=int(raw["XDetentStatus"]), y_detent=int(raw["YDetentStatus"]),
        )

    def _decode_sensor(self, entry: _Entry, raw: Mapping[str, int | float]) -> SensorFrame | Rejected:
        name = entry.message.name
        rod_raw = raw["RodExtension"]
        status = raw["SensorStatus"]
        if rod_raw == ROD_NOT_AVAILABLE:
            return Rejected(RejectReason.NOT_AVAILABLE, name, "rod extension not available (0xFFFF)")
        if status >= SensorStatus.ERROR:
            return Rejected(RejectReason.NOT_AVAILABLE, name, f"sensor status {SensorStatus(status).name}")
        bad = self._out_of_range(entry, raw)
        if bad is not None:
            return bad
        rod_m = self._rod_scale_mm[entry.index] * rod_raw * 1e-3
        return SensorFrame(CylinderIndex(entry.index), rod_m, SensorStatus(status), int(raw["Counter"]))

    def _decode_valve(self, entry: _Entry, raw: Mapping[str, int | float]) -> ValveFrame | Rejected:
        bad = self._out_of_range(entry, raw)
        if bad is not None:
            return bad
        spool, state, failsafe = int(raw["SpoolCommand"]), ValveState(raw["ValveState"]), bool(raw["FailSafe"])
        problem = _valve_inconsistency(spool, state, failsafe)
        if problem:
            return Rejected(RejectReason.INCONSISTENT, entry.message.name, problem)
        return ValveFrame(CylinderIndex(entry.index), spool, state, failsafe, int(raw["Counter"]))

    # ---- encode -------------------------------------------------------------------------------------------

    @staticmethod
    def _encode(entry: _Entry, raw: dict[str, int]) -> Frame:
        return Frame(entry.arbitration_id, entry.layout.encode(raw))

    @staticmethod
    def _encode_sealed(entry: _Entry, raw: dict[str, int]) -> Frame:
        raw["Crc"] = 0
        head = entry.layout.encode(raw)[:7]
        return Frame(entry.arbitration_id, head + bytes((_crc8_update(entry.crc_seed, head) ^ 0xFF,)))

    def encode_valve(
        self, section: int, spool_permille: float, state: ValveState, failsafe: bool, counter: int,
    ) -> Frame:
        """Valve setpoint frame; spool rounded to 1 ‰ in -1000..1000 and consistent with ``state`` and ``failsafe``."""
        section = _check_int("section", int(section), 0, len(CylinderIndex) - 1)
        if not isinstance(spool_permille, (int, float)) or not math.isfinite(spool_permille):
            raise ValueError(f"SpoolCommand = {spool_permille!r} is not a finite number")
        spool = round(spool_permille)
        _check_int("SpoolCommand", spool, -1000, 1000)
        state = ValveState(_check_int("ValveState", int(state), 0, 3))
        problem = _valve_inconsistency(spool, state, bool(failsafe))
        if problem:
            raise ValueError(problem)
        raw = {"SpoolCommand": spool, "ValveState": int(state), "FailSafe": int(bool(failsafe)),
               "Counter": _check_int("Counter", counter, 0, COUNTER_MODULO - 1)}
        return self._encode_sealed(self._by_name[VALVE_MESSAGES[section]], raw)

    def encode_sensor(self, cylinder: int, rod_m: float | None, status: SensorStatus, counter: int) -> Frame:
        """Cylinder position frame (simulator side); ``rod_m`` None sends raw 0xFFFF (not available)."""
        cylinder = _check_int("cylinder", int(cylinder), 0, len(CylinderIndex) - 1)
        entry = self._by_name[SENSOR_MESSAGES[cylinder]]
        sig = entry.message.get_signal_by_name("RodExtension")
        if rod_m is None:
            rod_raw = ROD_NOT_AVAILABLE
        else:
            rod_m = _check_float("RodExtension", rod_m, sig.minimum * 1e-3, sig.maximum * 1e-3)
            rod_raw = round(rod_m * 1e3 / sig.scale)
        raw = {"RodExtension": rod_raw, "SensorStatus": _check_int("SensorStatus", int(status), 0, 3),
               "Counter": _check_int("Counter", counter, 0, COUNTER_MODULO - 1)}
        return self._encode_sealed(entry, raw)

    def encode_joystick(
        self,
        x: float,
        y: float,
        buttons: Mapping[int, int] | Sequence[int] | None = None,
        x_raw_override: int | None = None,
        y_raw_override: int | None = None,
        x_detent: int = 3,
        y_detent: int = 3,
    ) -> Frame:
        """BJM1 frame (simulator / tests): x, y in -1..1 set position and status bits; overrides force the raw position."""
        raw: dict[str, int] = {}
        for axis, value, override, neg, pos in (
            ("X", x, x_raw_override, "XLeftNegativeStatus", "XRightPositiveStatus"),
            ("Y", y, y_raw_override, "YBackNegativeStatus", "YForwardPositiveStatus"),
        ):
            value = _check_float(axis.lower(), value, -1.0, 1.0)
            position = round(abs(value) * JOYSTICK_FULL)
            raw[f"{axis}NeutralStatus"] = int(position == 0)
            raw[neg] = int(position > 0 and value < 0)
            raw[pos] = int(position > 0 and value > 0)
            if override is not None:
                position = _check_int(f"{axis}Position", override, 0, 1023)
            raw[f"{axis}Position"] = position
        raw["XDetentStatus"] = _check_int("XDetentStatus", x_detent, 0, 3)
        raw["YDetentStatus"] = _check_int("YDetentStatus", y_detent, 0, 3)
        states = [0] * 12
        if isinstance(buttons, Mapping):
            for n, state in buttons.items():
                _check_int("button number", n, 1, 12)
                states[n - 1] = state
        elif buttons is not None:
            if len(buttons) != 12:
                raise ValueError(f"buttons needs 12 states, got {len(buttons)}")
            states = list(buttons)
        for n, state in enumerate(states, start=1):
            raw[f"Button{n}"] = _check_int(f"Button{n}", int(state), 0, 3)
        return self._encode(self._by_name["BJM1"], raw)

    def encode_status(
        self,
        state: State,
        mode: ActiveMode,
        speed_mode: SpeedMode,
        speed_cap: float,
        cgd_x_m: float | None,
        cgd_y_m: float | None,
        flags: int | Iterable[UnfavourableFlag] = UnfavourableFlag(0),
        recommendation: Recommendation = Recommendation.NONE,
    ) -> Frame:
        """GatewayStatus frame; speed_cap 0..1, CGD position in metres (None = no estimate), flags as IntFlag or set."""
        if isinstance(flags, int):
            flags = UnfavourableFlag(_check_int("flags", int(flags), 0, 0xFF))
        else:
            combined = UnfavourableFlag(0)
            for f in flags:
                combined |= UnfavourableFlag(f)
            flags = combined
        raw = {
            "GatewayState": _check_int("GatewayState", int(state), 0, len(State) - 1),
            "ActiveMode": _check_int("ActiveMode", int(mode), 0, 1),
            "SpeedMode": _check_int("SpeedMode", int(speed_mode), 0, 1),
            "SpeedCapFactor": round(_check_float("SpeedCapFactor", speed_cap, 0.0, 1.0) / 0.005),
            "Recommendation": _check_int("Recommendation", int(recommendation), 0, len(Recommendation) - 1),
        }
        for name, value_m in (("CgdX", cgd_x_m), ("CgdY", cgd_y_m)):
            if value_m is None:
                raw[name] = CGD_NOT_AVAILABLE
            else:
                raw[name] = round(_check_float(name, value_m, -32.0, 32.0) * 1e3)
        for bit, name in enumerate(UNFAV_SIGNALS):
            raw[name] = (int(flags) >> bit) & 1
        return self._encode(self._by_name["GatewayStatus"], raw)

    def encode_counters(self, counts: Mapping[RejectReason, int]) -> Frame:
        """GatewayCounters frame: one byte per RejectReason, missing reasons 0, saturating at COUNTER_SATURATION."""
        raw = {name: 0 for name in COUNTER_SIGNALS}
        for reason, count in counts.items():
            reason = RejectReason(reason)
            if isinstance(count, bool) or not isinstance(count, int) or count < 0:
                raise ValueError(f"{COUNTER_SIGNALS[reason]} = {count!r} is not a count")
            raw[COUNTER_SIGNALS[reason]] = min(count, COUNTER_SATURATION)
        return self._encode(self._by_name["GatewayCounters"], raw)

    def encode_dm1(self, lamps: Lamps, dtcs: Sequence[Dtc | tuple[int, int, int]]) -> list[Frame]:
        """DM1: one frame for 0 or 1 DTC, else TP.CM BAM + TP.DT frames (send them 50..200 ms apart)."""
        payload = dm1_payload(lamps, dtcs)
        if len(payload) == 8:
            return [Frame(make_id(DM1_PRIORITY, PGN_DM1, self.gateway_sa), payload)]
        return bam_frames(PGN_DM1, payload, self.gateway_sa)


def _valve_inconsistency(spool: int, state: ValveState, failsafe: bool) -> str:
    if failsafe and (spool != 0 or state is not ValveState.BLOCK):
        return f"FailSafe with SpoolCommand {spool} and ValveState {state.name} (needs 0 and BLOCK)"
    if state in (ValveState.BLOCK, ValveState.FLOAT) and spool != 0:
        return f"ValveState {state.name} with SpoolCommand {spool} (needs 0)"
    if state is ValveState.EXTEND and spool < 0:
        return f"ValveState EXTEND with SpoolCommand {spool} (needs >= 0)"
    if state is ValveState.RETRACT and spool > 0:
        return f"ValveState RETRACT with SpoolCommand {spool} (needs <= 0)"
    return ""
