"""Fault injection: a pure filter over the frames the simulated machine sends, driven by a schedule.

Each fault is data: kind, target (joystick, boom, arm, stand, or sensors = all three), a window
t_start_s <= t < t_end_s, and params. Frames outside every window pass unchanged. A fault that changes a
sensor frame's content re-seals its CRC (codec.frame_crc), so the gateway sees exactly the fault asked for:
a frozen value, noise, a bad counter, an out-of-range value; bad_crc alone leaves the checksum broken.

    kind            targets         params (defaults)                effect in the window
    drop            all             -                                frame not sent
    delay           all             delay_s (0.05)                   frame sent delay_s later
    freeze          sensors         -                                rod value stuck at its first value
    noise           sensors         std_m (0.005), seed (0)          Gaussian noise added to the rod value
    bad_crc         all             byte (7)                         that byte flipped (BJM1 has no CRC)
    out_of_range    joystick        raw (1022), axis (both: x|y|both) BJM1 position forced to raw
    out_of_range    sensors         rod_m (stroke + 0.05) or raw     rod beyond its stroke, or raw 0xFFFF...
    wrong_length    all             length (7)                       frame truncated
    counter_repeat  sensors         -                                counter held at its first value
    counter_skip    sensors         skip (1)                         each frame's counter jumps by 1 + skip
    offset          sensors         offset_m (0.01)                  offset_m added to the rod value
    drift           sensors         rate_m_s (0.005), cap_m (1.5)    rate_m_s x time in the window added (at most cap_m)
    gain            sensors         gain (1.1)                       the rod's motion since the window began x gain
    button          joystick        button (1), state (2)            that BJM1 button reports state (2 error, 3 n/a)
    stuck_valve     sections        spool_permille (0)               the valve section holds this spool, whatever
                                                                     the setpoints say (the machine, not a frame)
    creep           sections        rate_m_s (0.005)                 the rod moves at rate_m_s with no flow (a
                                                                     leaking cylinder or load-holding valve)

The sensor kinds change what the sensor reports; stuck_valve and creep change the machine itself (the node
applies them through spools() and creep_m_s()), so the sensor reports them truthfully.
"""

from __future__ import annotations

import enum
import random
from dataclasses import dataclass, field
from typing import Mapping

from gateway import actuators
from gateway.codec import COUNTER_MODULO, Frame, GatewayDatabase, JoystickFrame, frame_crc
from gateway.j1939 import parse_id
from gateway.kinematics.geometry import Machine

from .sensors import ROD_MAX_M


class InjectionKind(str, enum.Enum):
    """What a fault does to the frames of its target."""

    DROP = "drop"
    DELAY = "delay"
    FREEZE = "freeze"
    NOISE = "noise"
    BAD_CRC = "bad_crc"
    OUT_OF_RANGE = "out_of_range"
    WRONG_LENGTH = "wrong_length"
    COUNTER_REPEAT = "counter_repeat"
    COUNTER_SKIP = "counter_skip"
    OFFSET = "offset"
    DRIFT = "drift"
    GAIN = "gain"
    BUTTON = "button"
    STUCK_VALVE = "stuck_valve"
    CREEP = "creep"


TIME_EPS_S = 1e-9
"""A delayed frame is due when now is within this of its time (float sums like 0.1 + 0.05)."""
SENSOR_TARGETS: tuple[str, ...] = actuators.NAMES
TARGETS: tuple[str, ...] = ("joystick", *SENSOR_TARGETS, "sensors")
SENSOR_ONLY = frozenset({InjectionKind.FREEZE, InjectionKind.NOISE, InjectionKind.COUNTER_REPEAT, InjectionKind.COUNTER_SKIP,
                         InjectionKind.OFFSET, InjectionKind.DRIFT, InjectionKind.GAIN, InjectionKind.STUCK_VALVE,
                         InjectionKind.CREEP})
JOYSTICK_ONLY = frozenset({InjectionKind.BUTTON})
MACHINE_KINDS = frozenset({InjectionKind.STUCK_VALVE, InjectionKind.CREEP})
"""Faults of the machine (valve section, cylinder), not of a frame: applied by the node, not by apply()."""
PARAMS: Mapping[InjectionKind, frozenset[str]] = {
    InjectionKind.DROP: frozenset(),
    InjectionKind.DELAY: frozenset({"delay_s"}),
    InjectionKind.FREEZE: frozenset(),
    InjectionKind.NOISE: frozenset({"std_m", "seed"}),
    InjectionKind.BAD_CRC: frozenset({"byte"}),
    InjectionKind.OUT_OF_RANGE: frozenset({"raw", "axis", "rod_m"}),
    InjectionKind.WRONG_LENGTH: frozenset({"length"}),
    InjectionKind.COUNTER_REPEAT: frozenset(),
    InjectionKind.COUNTER_SKIP: frozenset({"skip"}),
    InjectionKind.OFFSET: frozenset({"offset_m"}),
    InjectionKind.DRIFT: frozenset({"rate_m_s", "cap_m"}),
    InjectionKind.GAIN: frozenset({"gain"}),
    InjectionKind.BUTTON: frozenset({"button", "state"}),
    InjectionKind.STUCK_VALVE: frozenset({"spool_permille"}),
    InjectionKind.CREEP: frozenset({"rate_m_s"}),
}
SENSOR_MESSAGE = {"boom": "CylBoomPosition", "arm": "CylArmPosition", "stand": "CylStandPosition"}


@dataclass(frozen=True)
class FaultSpec:
    """One scheduled fault: kind, target, window [t_start_s, t_end_s) and its params."""

    kind: InjectionKind
    target: str
    t_start_s: float
    t_end_s: float
    params: Mapping[str, float | str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", InjectionKind(self.kind))
        if self.target not in TARGETS:
            raise ValueError(f"fault target {self.target!r}: expected one of {', '.join(TARGETS)}")
        if self.kind in SENSOR_ONLY and self.target == "joystick":
            raise ValueError(f"fault {self.kind.value} applies to sensors only, not the joystick")
        if self.kind in JOYSTICK_ONLY and self.target != "joystick":
            raise ValueError(f"fault {self.kind.value} applies to the joystick only, not {self.target}")
        if not self.t_end_s > self.t_start_s >= 0.0:
            raise ValueError(f"fault window {self.t_start_s:g}..{self.t_end_s:g} s: need 0 <= start < end")
        unknown = set(self.params) - PARAMS[self.kind]
        if unknown:
            allowed = ", ".join(sorted(PARAMS[self.kind])) or "none"
            raise ValueError(f"fault {self.kind.value}: unknown param(s) {', '.join(sorted(unknown))} "
                             f"(allowed: {allowed})")

    def active(self, t_s: float) -> bool:
        """True inside the window."""
        return self.t_start_s <= t_s < self.t_end_s

    def targets(self) -> tuple[str, ...]:
        """The single targets this fault acts on."""
        return SENSOR_TARGETS if self.target == "sensors" else (self.target,)


def parse_fault(text: str) -> FaultSpec:
    """Parse KIND:TARGET:T0:T1[:k=v,k=v] (times in s), e.g. drop:boom:2:2.5 or delay:joystick:1:3:delay_s=0.08."""
    parts = text.split(":")
    if len(parts) not in (4, 5):
        raise ValueError(f"fault {text!r}: expected KIND:TARGET:T0:T1[:k=v,...]")
    kind_s, target, t0_s, t1_s = parts[:4]
    kinds = [k.value for k in InjectionKind]
    if kind_s not in kinds:
        raise ValueError(f"fault {text!r}: kind {kind_s!r} is not one of {', '.join(kinds)}")
    try:
        t0, t1 = float(t0_s), float(t1_s)
    except ValueError:
        raise ValueError(f"fault {text!r}: times {t0_s!r}, {t1_s!r} are not numbers") from None
    params: dict[str, float | str] = {}
    if len(parts) == 5 and parts[4]:
        for item in parts[4].split(","):
            key, sep, value = item.partition("=")
            if not sep or not key:
                raise ValueError(f"fault {text!r}: param {item!r} is not k=v")
            try:
                params[key] = float(value) if key != "axis" else value
            except ValueError:
                raise ValueError(f"fault {text!r}: param {key} = {value!r} is not a number") from None
    return FaultSpec(InjectionKind(kind_s), target, t0, t1, params)


@dataclass(frozen=True)
class InjectorState:
    """Frames held back by delay faults, values held by freeze/repeat faults, and what each fault did."""

    delayed: tuple[tuple[float, Frame], ...] = ()
    held: Mapping[tuple[int, int], int] = field(default_factory=dict)
    """(fault index, arbitration id) -> held raw rod value, held counter, or frames skipped so far."""
    affected: tuple[int, ...] = ()
    """Frames each fault changed, dropped or delayed, in schedule order."""
    noise_draws: int = 0


def _rod_raw(data: bytes | bytearray) -> int:
    return data[0] | (data[1] << 8)


def _set_rod_raw(data: bytearray, raw: int) -> None:
    data[0], data[1] = raw & 0xFF, (raw >> 8) & 0xFF


@dataclass(frozen=True)
class FaultInjector:
    """The schedule and what the filter needs to rebuild frames: the codec and the machine (strokes)."""

    db: GatewayDatabase
    machine: Machine
    faults: tuple[FaultSpec, ...] = ()

    def start(self) -> InjectorState:
        """State before the first frame."""
        return InjectorState(affected=(0,) * len(self.faults))

    def _ids(self, spec: FaultSpec) -> dict[int, str]:
        names = {t: ("BJM1" if t == "joystick" else SENSOR_MESSAGE[t]) for t in spec.targets()}
        return {self.db.ids[name]: target for target, name in names.items()}

    def apply(self, state: InjectorState, now_s: float, frames: list[Frame]) -> tuple[InjectorState, list[Frame]]:
        """Filter the frames sent at now_s; delayed frames whose time has come are sent first."""
        due = [f for t, f in state.delayed if t <= now_s + TIME_EPS_S]
        delayed = [(t, f) for t, f in state.delayed if t > now_s + TIME_EPS_S]
        held = dict(state.held)
        affected = list(state.affected)
        draws = state.noise_draws
        out: list[Frame] = list(due)
        for frame in frames:
            data = bytearray(frame.data)
            fate = "send"
            changed_by: list[int] = []
            for i, spec in enumerate(self.faults):
                if not spec.active(now_s) or spec.kind in MACHINE_KINDS:
                    continue
                target = self._ids(spec).get(frame.arbitration_id)
                if target is None:
                    continue
                changed_by.append(i)
                kind = spec.kind
                if kind is InjectionKind.DROP:
                    fate = "drop"
                    break
                if kind is InjectionKind.DELAY:
                    release_s = now_s + float(spec.params.get("delay_s", 0.05))
                    delayed.append((release_s, Frame(frame.arbitration_id, bytes(data))))
                    fate = "delayed"
                    break
                if target == "joystick":
                    data = self._joystick(spec, data)
                    continue
                data, draws = self._sensor(spec, (i, frame.arbitration_id), target, data, held, draws, now_s)
            for i in changed_by:
                affected[i] += 1
            if fate == "send":
                out.append(Frame(frame.arbitration_id, bytes(data)))
        for i, spec in enumerate(self.faults):
            if not spec.active(now_s) and spec.kind in (InjectionKind.FREEZE, InjectionKind.COUNTER_REPEAT,
                                                        InjectionKind.COUNTER_SKIP, InjectionKind.GAIN):
                for key in [k for k in held if k[0] == i]:
                    del held[key]
        return InjectorState(tuple(delayed), held, tuple(affected), draws), out

    def _sensor(self, spec: FaultSpec, key: tuple[int, int], target: str, data: bytearray,
                held: dict[tuple[int, int], int], draws: int, now_s: float) -> tuple[bytearray, int]:
        """Sensor faults: change the content (re-sealing the CRC) or break the frame on purpose."""
        kind = spec.kind
        if kind is InjectionKind.BAD_CRC:
            b = int(spec.params.get("byte", 7))
            if 0 <= b < len(data):
                data[b] ^= 0xFF
            return data, draws
        if kind is InjectionKind.WRONG_LENGTH:
            return data[:int(spec.params.get("length", 7))], draws
        if len(data) != 8:
            return data, draws
        if kind is InjectionKind.FREEZE:
            held.setdefault(key, _rod_raw(data))
            _set_rod_raw(data, held[key])
        elif kind in (InjectionKind.OFFSET, InjectionKind.DRIFT, InjectionKind.GAIN):
            step_m = self._rod_scale_m(target)
            raw = _rod_raw(data)
            if kind is InjectionKind.OFFSET:
                add_m = float(spec.params.get("offset_m", 0.01))
            elif kind is InjectionKind.DRIFT:
                add_m = min(float(spec.params.get("rate_m_s", 0.005)) * (now_s - spec.t_start_s),
                            float(spec.params.get("cap_m", ROD_MAX_M)))
            else:
                held.setdefault(key, raw)
                add_m = (float(spec.params.get("gain", 1.1)) - 1.0) * (raw - held[key]) * step_m
            _set_rod_raw(data, min(max(raw + round(add_m / step_m), 0), round(ROD_MAX_M / step_m)))
        elif kind is InjectionKind.NOISE:
            rng = random.Random(int(spec.params.get("seed", 0)) * 1_000_003 + draws)
            draws += 1
            step_m = self._rod_scale_m(target)
            noise = round(rng.gauss(0.0, float(spec.params.get("std_m", 0.005))) / step_m)
            _set_rod_raw(data, min(max(_rod_raw(data) + noise, 0), round(ROD_MAX_M / step_m)))
        elif kind is InjectionKind.OUT_OF_RANGE:
            if "raw" in spec.params:
                raw = int(spec.params["raw"])
            else:
                stroke = self.machine.cylinders[SENSOR_TARGETS.index(target)].stroke_m
                raw = round(float(spec.params.get("rod_m", stroke + 0.05)) / self._rod_scale_m(target))
            _set_rod_raw(data, raw)
        elif kind is InjectionKind.COUNTER_REPEAT:
            held.setdefault(key, data[6] & 0x0F)
            data[6] = (data[6] & 0xF0) | held[key]
        elif kind is InjectionKind.COUNTER_SKIP:
            n = held.get(key, 0) + 1
            held[key] = n
            data[6] = (data[6] & 0xF0) | ((data[6] & 0x0F) + n * int(spec.params.get("skip", 1))) % COUNTER_MODULO
        data[7] = frame_crc(parse_id(key[1]).pgn, bytes(data))
        return data, draws

    def spools(self, now_s: float, spools: tuple[int, int, int]) -> tuple[int, int, int]:
        """The spools the valve sections hold: a stuck section holds its stuck spool."""
        out = list(spools)
        for spec in self.faults:
            if spec.kind is InjectionKind.STUCK_VALVE and spec.active(now_s):
                for t in spec.targets():
                    out[SENSOR_TARGETS.index(t)] = int(spec.params.get("spool_permille", 0))
        return out[0], out[1], out[2]

    def creep_m_s(self, now_s: float) -> tuple[float, float, float]:
        """Each rod's uncommanded velocity (a leaking cylinder) at now_s."""
        out = [0.0, 0.0, 0.0]
        for spec in self.faults:
            if spec.kind is InjectionKind.CREEP and spec.active(now_s):
                for t in spec.targets():
                    out[SENSOR_TARGETS.index(t)] += float(spec.params.get("rate_m_s", 0.005))
        return out[0], out[1], out[2]

    def _rod_scale_m(self, target: str) -> float:
        """Metres per raw bit of the rod extension signal (0.05 mm)."""
        message = self.db.db.get_message_by_name(SENSOR_MESSAGE[target])
        return message.get_signal_by_name("RodExtension").scale * 1e-3

    def _joystick(self, spec: FaultSpec, data: bytearray) -> bytearray:
        """Joystick faults that change content: bad byte, truncation, raw position override."""
        if spec.kind is InjectionKind.BAD_CRC:
            b = int(spec.params.get("byte", 7))
            if 0 <= b < len(data):
                data[b] ^= 0xFF
            return data
        if spec.kind is InjectionKind.WRONG_LENGTH:
            return data[:int(spec.params.get("length", 7))]
        decoded = self.db.decode(self.db.ids["BJM1"], bytes(data)) if len(data) == 8 else None
        if not isinstance(decoded, JoystickFrame):
            return data
        if spec.kind is InjectionKind.BUTTON:
            buttons = list(decoded.buttons)
            buttons[int(spec.params.get("button", 1)) - 1] = int(spec.params.get("state", 2))
            frame = self.db.encode_joystick(decoded.x, decoded.y, buttons=buttons, x_detent=decoded.x_detent,
                                            y_detent=decoded.y_detent)
            return bytearray(frame.data)
        raw = int(spec.params.get("raw", 1022))
        axis = str(spec.params.get("axis", "both"))
        frame = self.db.encode_joystick(
            decoded.x, decoded.y, buttons=decoded.buttons,
            x_raw_override=raw if axis in ("x", "both") else None,
            y_raw_override=raw if axis in ("y", "both") else None,
            x_detent=decoded.x_detent, y_detent=decoded.y_detent)
        return bytearray(frame.data)
