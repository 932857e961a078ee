"""Fail-safe supervisor: pure state machine from per-cycle inputs to motion permission and DM1.

Safe state: no motion (valves to neutral), reached in the same cycle a fault condition
appears. Motion is allowed only in ACTIVE, entered by a deliberate operator action
(enable rising edge at neutral), and after any fault only through FAULT → READY → ACTIVE,
i.e. neutral seen with the fault gone, enable pressed to acknowledge, then pressed again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum, IntEnum
from typing import Mapping

from gateway.actuators import ACTUATORS, SENSOR_MESSAGES
from gateway.bounds import Bound, dbc_period
from gateway.protocol import State
from gateway.estimator import EstimatorConfig
from gateway.j1939 import Lamps
from gateway.kinematics.modes import Recommendation
from gateway.talkers import CLEAR_S, TalkerParams, params as _talker_params

SPN_PROPRIETARY_MIN = 520192
SPN_PROPRIETARY_MAX = 524287
OCCURRENCE_COUNT_MAX = 126
"""J1939 occurrence counts are 7 bits; 127 means 'not available'."""


Source = IntEnum("Source", [("JOYSTICK", 0), *((a.name.upper(), i + 1) for i, a in enumerate(ACTUATORS))],
                 module=__name__)
Source.__doc__ = "Message sources the gateway receives and checks: the joystick, then each actuator's sensor."

CYLINDERS: tuple[Source, ...] = tuple(Source[a.name.upper()] for a in ACTUATORS)
"""Order of CycleInputs.sensors."""


class EventKind(IntEnum):
    """Result of the integrity checks on one received frame."""

    GOOD = 0
    BAD_CHECKSUM = 1
    BAD_COUNTER = 2
    WRONG_LENGTH = 3
    OUT_OF_RANGE = 4
    NOT_AVAILABLE = 5


class FaultKind(Enum):
    """Failure class; with the source it identifies a Fault."""

    TIMEOUT = "timeout"
    CHECKSUM = "checksum"
    COUNTER = "counter"
    WRONG_LENGTH = "wrong length"
    OUT_OF_RANGE = "out of range"
    NOT_AVAILABLE = "not available"
    DEVICE_ERROR = "device error"
    INNOVATION = "innovation"
    OUT_OF_STROKE = "out of stroke"
    NOT_RESPONDING = "not responding"
    SECOND_TALKER = "second talker"
    NAME = "name"
    NOT_FINITE = "not finite"
    COMPUTE = "compute"
    CONFIG = "config"
    CLOCK = "clock"
    LOG = "log"
    ADDRESS = "address"


@dataclass(frozen=True)
class FaultClass:
    """One row of the fault table: a failure class, its DTC numbering and texts, for the joystick and/or each
    actuator's sensor (None: the class does not exist for it)."""

    kind: FaultKind
    spn_base: int
    """SPN of the class: + 0 for the joystick, + 1.. for the actuators in gateway.actuators order."""
    fmi: int
    joystick: tuple[str, str] | None
    """(member name, text) for the joystick."""
    sensor: tuple[str, str] | None
    """(member name, text) templates for an actuator: {NAME} upper-case name, {Title} its title."""


FAULT_CLASSES: tuple[FaultClass, ...] = (
    FaultClass(FaultKind.TIMEOUT, 520200, 9, ("JOYSTICK_TIMEOUT", "Joystick message not received"),
               ("SENSOR_TIMEOUT_{NAME}", "{Title} rod sensor: no accepted measurement")),
    FaultClass(FaultKind.CHECKSUM, 520210, 2, None,
               ("CHECKSUM_{NAME}", "{Title} sensor message checksum errors")),
    FaultClass(FaultKind.COUNTER, 520220, 9, None,
               ("COUNTER_{NAME}", "{Title} sensor message counter repeated or skipped")),
    FaultClass(FaultKind.WRONG_LENGTH, 520230, 2, ("WRONG_LENGTH_JOYSTICK", "Joystick message with wrong length"),
               ("WRONG_LENGTH_{NAME}", "{Title} sensor message with wrong length")),
    FaultClass(FaultKind.OUT_OF_RANGE, 520240, 2,
               ("OUT_OF_RANGE_JOYSTICK", "Joystick signal outside its valid range"),
               ("OUT_OF_RANGE_{NAME}", "{Title} sensor signal outside its valid range")),
    FaultClass(FaultKind.NOT_AVAILABLE, 520250, 31,
               ("JOYSTICK_NOT_AVAILABLE", "Joystick reports not available (a position 1023, or the enable or mode "
                                          "button 11)"),
               ("SENSOR_NOT_AVAILABLE_{NAME}", "{Title} sensor reports not available")),
    FaultClass(FaultKind.DEVICE_ERROR, 520260, 19,
               ("JOYSTICK_ERROR", "Joystick reports an error (a position 1022, the enable or mode button 10, or "
                                  "an active DTC in its own DM1)"),
               None),
    FaultClass(FaultKind.INNOVATION, 520270, 2, None,
               ("SENSOR_INNOVATION_{NAME}", "{Title} rod reading inconsistent with its motion")),
    FaultClass(FaultKind.OUT_OF_STROKE, 520280, 13, None,
               ("ROD_OUT_OF_STROKE_{NAME}", "{Title} rod position outside the cylinder stroke")),
    FaultClass(FaultKind.NOT_RESPONDING, 520290, 7, None,
               ("NOT_RESPONDING_{NAME}", "{Title} rod does not move as its valve command says (stalled, creeping, "
                                         "wrong way or speed: the twin)")),
    FaultClass(FaultKind.SECOND_TALKER, 520310, 2, ("SECOND_TALKER_JOYSTICK", "Another node sends as the joystick"),
               ("SECOND_TALKER_{NAME}", "Another node sends as the {Title} sensor")),
    FaultClass(FaultKind.NAME, 520320, 31,
               ("NAME_JOYSTICK", "The joystick's address is claimed by another NAME, or its NAME lost it or did not "
                                 "answer"),
               ("NAME_{NAME}", "The {Title} sensor's address is claimed by another NAME, or its NAME lost it or did "
                               "not answer")),
)
"""Faults of a message source: SPN = 520200 + 10·class + source (0 joystick, 1.. the actuators)."""

MACHINE_FAULTS: tuple[tuple[str, int, int, FaultKind, str], ...] = (
    ("NOT_FINITE", 520300, 2, FaultKind.NOT_FINITE, "NaN or infinity in inputs or computed commands"),
    ("COMPUTE", 520301, 14, FaultKind.COMPUTE, "Coordinator exception or kinematic singularity"),
    ("CONFIG", 520302, 13, FaultKind.CONFIG, "Invalid configuration or limits"),
    ("CLOCK", 520303, 2, FaultKind.CLOCK, "Gateway clock went backwards"),
    ("LOG_FAILED", 520304, 14, FaultKind.LOG, "Frame log could not be written: logging stopped, control goes on "
                                              "(advisory: amber lamp, no stop)"),
    ("ADDRESS_LOST", 520305, 31, FaultKind.ADDRESS, "J1939 address lost to a node with a lower NAME (or not yet "
                                                    "claimed): no valve setpoints from the gateway"),
)
"""Faults of the gateway itself (no source): name, SPN, FMI, class, text."""


def _fault_members() -> list[tuple[str, tuple[int, int, FaultKind, Source | None, str]]]:
    """(name, value) of every Fault, class by class: the joystick's, then each actuator's; then the machine's."""
    if len(ACTUATORS) > 9:
        raise ValueError(f"{len(ACTUATORS)} actuators: the DTC numbering (10 SPNs a class) has room for 9")
    members: list[tuple[str, tuple[int, int, FaultKind, Source | None, str]]] = []
    for c in FAULT_CLASSES:
        if c.joystick is not None:
            members.append((c.joystick[0], (c.spn_base, c.fmi, c.kind, Source.JOYSTICK, c.joystick[1])))
        if c.sensor is not None:
            for source, a in zip(CYLINDERS, ACTUATORS):
                fill = {"NAME": a.name.upper(), "Title": a.title}
                members.append((c.sensor[0].format(**fill),
                                (c.spn_base + int(source), c.fmi, c.kind, source, c.sensor[1].format(**fill))))
    members += [(name, (spn, fmi, kind, None, text)) for name, spn, fmi, kind, text in MACHINE_FAULTS]
    return members


class _FaultBase(Enum):
    """A fault with its J1939 DTC (spn, fmi), its class and source, and the text docs/faults.md gives it."""

    def __init__(self, spn: int, fmi: int, kind: FaultKind, source: Source | None, text: str) -> None:
        self.spn = spn
        self.fmi = fmi
        self.kind = kind
        self.source = source
        self.text = text


Fault = _FaultBase("Fault", _fault_members(), module=__name__)  # type: ignore[call-overload]
Fault.__doc__ = ("Fault with its J1939 DTC, generated from FAULT_CLASSES x the sources and MACHINE_FAULTS: "
                 "SPN = 520200 + 10·class + source (0 joystick, 1.. the actuators).")


_FAULT_BY_KIND_SOURCE: dict[tuple[FaultKind, Source | None], Fault] = {(f.kind, f.source): f for f in Fault}


def fault_for(kind: FaultKind, source: Source | None = None) -> Fault:
    """The Fault of a failure class at a source (KeyError if that pair does not exist)."""
    return _FAULT_BY_KIND_SOURCE[(kind, source)]


_EVENT_FAULT_KIND = {
    EventKind.BAD_CHECKSUM: FaultKind.CHECKSUM,
    EventKind.BAD_COUNTER: FaultKind.COUNTER,
    EventKind.WRONG_LENGTH: FaultKind.WRONG_LENGTH,
    EventKind.OUT_OF_RANGE: FaultKind.OUT_OF_RANGE,
    EventKind.NOT_AVAILABLE: FaultKind.NOT_AVAILABLE,
}
_COUNTED = (EventKind.BAD_CHECKSUM, EventKind.BAD_COUNTER)
_IMMEDIATE = (EventKind.WRONG_LENGTH, EventKind.OUT_OF_RANGE, EventKind.NOT_AVAILABLE)
_COUNTER_FAULT: dict[tuple[Source, EventKind], Fault] = {
    (s, k): fault_for(_EVENT_FAULT_KIND[k], s) for s in CYLINDERS for k in _COUNTED}
"""The fault each up/down error counter raises: the sensors' (BJM1 carries no checksum or counter, so the
joystick has neither counter; such a verdict on it is a decoding error, raised at once as JOYSTICK_ERROR)."""
_COUNTER_KEYS: dict[Source, tuple[tuple[Source, EventKind], ...]] = {
    s: tuple((s, k) for k in _COUNTED) for s in Source}
"""The keys of each source's error counters (a good frame counts both down)."""


@dataclass(frozen=True)
class Limits:
    """Supervisor thresholds, stated as data; the timeouts as missed periods of the DBC's cycle times."""

    joystick_timeout_periods: float = 3.0
    """Missed BJM1 periods (20 ms in the DBC) before JOYSTICK_TIMEOUT."""
    sensor_timeout_periods: float = 5.0
    """Missed position-message periods (10 ms) before a sensor's TIMEOUT (age of the last accepted measurement)."""
    startup_timeout_s: float = 2.0
    """After boot, sources still silent after this long raise their faults."""
    integrity_count_up: int = 1
    """Checksum/counter error counter increment per bad frame."""
    integrity_count_down: int = 1
    """Decrement per good frame (floor 0)."""
    integrity_fault_threshold: int = 5
    """Counter value that raises the CHECKSUM/COUNTER fault."""
    integrity_count_max: int = 5
    """Counter saturation: recovery needs at most this many good frames."""
    occurrence_count_max: int = OCCURRENCE_COUNT_MAX
    """Where each DTC's DM1 occurrence count saturates (7 bits, and 127 means 'not available')."""
    joystick_period_s: float = field(default_factory=dbc_period("BJM1"))
    """BJM1's GenMsgCycleTime, resolved once when the limits are made: not a setting (the DBC is the source)."""
    sensor_period_s: float = field(default_factory=dbc_period(*SENSOR_MESSAGES))
    """The longest position message's GenMsgCycleTime; not a setting either."""

    @property
    def joystick_timeout_s(self) -> float:
        """The joystick timeout in seconds: periods × the DBC's period."""
        return self.joystick_timeout_periods * self.joystick_period_s

    @property
    def sensor_timeout_s(self) -> float:
        """The sensor timeout in seconds (also the estimator's)."""
        return self.sensor_timeout_periods * self.sensor_period_s


LIMIT_BOUNDS: Mapping[str, Bound] = {
    "joystick_timeout_periods": Bound(2, 5, "more than one period, or every frame trips it; at most 5 missed "
                                            "periods: at the diverter's 0.67 m/s, 5 × 20 ms is 67 mm on a command "
                                            "nobody confirms"),
    "sensor_timeout_periods": Bound(2, 8, "more than one period; at most 8 missed periods: at a rod's 0.3 m/s, "
                                          "8 × 10 ms is 24 mm of dead reckoning"),
    "startup_timeout_s": Bound(0.1, 10.0, "long enough for the nodes to boot, short enough that a missing one is "
                                          "reported before an operator waits on it"),
    "integrity_count_up": Bound(1, 5, "a bad frame counts at least once"),
    "integrity_count_down": Bound(1, 5, "a good frame forgives at least once"),
    "integrity_fault_threshold": Bound(1, 10, "at most 10 bad frames (100 ms of sensor data) before the fault"),
    "integrity_count_max": Bound(1, 20, "recovery needs at most 20 good frames"),
    "occurrence_count_max": Bound(1, OCCURRENCE_COUNT_MAX, "J1939 occurrence counts are 7 bits, 127 is n/a"),
}
"""Hard bounds of the supervisor's thresholds (gateway.bounds); the config loader refuses a value outside."""


def limits_valid(limits: Limits) -> bool:
    """True if every threshold is finite, positive and mutually consistent."""
    times = (limits.joystick_timeout_s, limits.sensor_timeout_s, limits.startup_timeout_s)
    return (all(math.isfinite(t) and t > 0.0 for t in times)
            and limits.integrity_count_up >= 1 and limits.integrity_count_down >= 1
            and 1 <= limits.integrity_fault_threshold <= limits.integrity_count_max
            and 1 <= limits.occurrence_count_max <= OCCURRENCE_COUNT_MAX)


@dataclass(frozen=True)
class JoystickInput:
    """Latest joystick frame as decoded by the gateway; age_s None until the first frame."""

    age_s: float | None = None
    """Time since the latest BJM1 frame (s); older than joystick_timeout_s: JOYSTICK_TIMEOUT."""
    error: bool = False
    """The latest frame, or one of this cycle, said error (1022, a watched button at 10, invalid): JOYSTICK_ERROR."""
    not_available: bool = False
    """The latest frame, or one of this cycle, said not available (1023, a watched button at 11)."""
    neutral: bool = True
    """The latest frame is valid with the stick at neutral: needed to arm, to acknowledge and to toggle the mode."""
    enable_pressed: bool = False
    """The enable (dead-man) button is held: its rising edge arms or acknowledges, its release ends ACTIVE."""
    mode_toggle_pressed: bool = False
    """The mode button is held: its rising edge in READY, at rest, toggles coordinated / manual."""
    second_talker: bool = False
    """Another node sends BJM1 at the joystick's address (gateway.talkers: rate, content), now or within its
    clear time: SECOND_TALKER_JOYSTICK."""


@dataclass(frozen=True)
class SensorInput:
    """One cylinder's estimator outputs; age_s (of the last accepted measurement) None until one."""

    age_s: float | None = None
    """Age of the last accepted measurement (s); older than sensor_timeout_s: the sensor's TIMEOUT."""
    innovation_fault: bool = False
    """The filter rejected too many readings, in a row or within its window: the sensor's INNOVATION fault."""
    in_stroke: bool = True
    """The filtered rod lies within its stroke (± gateway.core.STROKE_TOLERANCE_M); False: OUT_OF_STROKE."""
    responding: bool = True
    """False when the twin sees the rod not moving as its valve command says (gateway.plausibility)."""
    agrees_with_twin: bool = True
    """False while this rod's readings do not (yet) agree with the twin's position after one of its faults
    latched: its active faults stay present, so they cannot be acknowledged."""
    second_talker: bool = False
    """Another node sends this sensor's message at its address (gateway.talkers: rate, interleaved counters),
    now or within its clear time: the sensor's SECOND_TALKER."""


@dataclass(frozen=True)
class IntegrityEvent:
    """The integrity-check verdict on one frame received since the last cycle."""

    source: Source
    kind: EventKind


_EVENTS: dict[tuple[Source, EventKind], IntegrityEvent] = {
    (s, k): IntegrityEvent(s, k) for s in Source for k in EventKind}


def integrity_event(source: Source, kind: EventKind) -> IntegrityEvent:
    """The verdict on one frame, shared: the event is immutable, so it is built once, not per received frame."""
    return _EVENTS[(source, kind)]


@dataclass(frozen=True)
class CycleInputs:
    """Everything the supervisor looks at in one cycle; sensors ordered as CYLINDERS."""

    now_s: float
    joystick: JoystickInput = JoystickInput()
    sensors: tuple[SensorInput, SensorInput, SensorInput] = (SensorInput(), SensorInput(), SensorInput())
    events: tuple[IntegrityEvent, ...] = ()
    command_finite: bool = True
    compute_ok: bool = True
    config_ok: bool = True
    clock_ok: bool = True
    """False in the cycle whose time lies before the previous cycle's (a clock that went backwards)."""
    address_ok: bool = True
    """False once the gateway's configured J1939 address is lost (gateway.addressing): no motion until restart."""
    can_send: bool = True
    """False until the address claim has settled (J1939-81's 250 ms): INIT waits for it, so the valves have seen
    neutral setpoints before anything can move them."""
    name_faults: frozenset[Source] = frozenset()
    """Inputs with a configured NAME whose address another NAME claims, whose NAME lost it, or did not answer the
    gateway's request for Address Claimed (gateway.addressing.name_problems): their NAME fault."""
    names_pending: bool = False
    """The inputs' NAMEs have not all answered the first request yet (at most NAME_ANSWER_S): INIT waits."""
    advisories: frozenset[Fault] = frozenset()
    """Conditions the DM1 reports (amber lamp) that do not stop the machine: the frame log failing."""

    def __post_init__(self) -> None:
        if len(self.sensors) != len(CYLINDERS):
            raise ValueError(f"{len(CYLINDERS)} sensor inputs expected, got {len(self.sensors)}")


_LAMPS: dict[tuple[bool, bool], Lamps] = {(amber, red): Lamps(amber_warning=int(amber), red_stop=int(red))
                                           for amber in (False, True) for red in (False, True)}
"""The four DM1 lamp states the supervisor can report, built once (the lamps are immutable)."""


def _zero_counts() -> dict[tuple[Source, EventKind], int]:
    return {key: 0 for key in _COUNTER_FAULT}


@dataclass(frozen=True)
class SupervisorState:
    """Everything the supervisor remembers between cycles."""

    state: State = State.INIT
    active: frozenset[Fault] = frozenset()
    occurrences: Mapping[Fault, int] = field(default_factory=dict)
    error_counts: Mapping[tuple[Source, EventKind], int] = field(default_factory=_zero_counts)
    pending: frozenset[Fault] = frozenset()
    seen: frozenset[Source] = frozenset()
    boot_s: float | None = None
    enable_prev: bool = True
    toggle_prev: bool = True
    rest_seen: bool = False
    reset_armed: bool = False
    dm1_prev: tuple[tuple[tuple[int, int, int], ...], Lamps] = ((), Lamps())
    advisories: frozenset[Fault] = frozenset()


@dataclass(frozen=True)
class Decision:
    """The supervisor's verdict for this cycle."""

    state: State
    motion_allowed: bool
    active_faults: frozenset[Fault]
    present_faults: frozenset[Fault]
    recommendation: Recommendation
    dm1_changed: bool
    dtcs: tuple[tuple[int, int, int], ...]
    lamps: Lamps
    error_counts: Mapping[tuple[Source, EventKind], int]
    occurrence_counts: Mapping[Fault, int]
    reset_estimators: bool
    """Re-initialise each estimator at its latest received measurement, stamped with that frame's time."""
    toggle_mode: bool
    """Switch the joystick mode now: only in READY (this cycle and the last), at neutral with the enable released,
    on the toggle's rising edge."""


def dm1_dtcs(active_faults: frozenset[Fault] | set[Fault],
             occurrence_counts: Mapping[Fault, int]) -> list[tuple[int, int, int]]:
    """Active DTCs as (SPN, FMI, occurrence count ≤ 126), sorted by SPN."""
    return [(f.spn, f.fmi, max(0, min(OCCURRENCE_COUNT_MAX, occurrence_counts.get(f, 0))))
            for f in sorted(active_faults, key=lambda f: f.spn)]


def dm1_lamps(active_faults: frozenset[Fault] | set[Fault],
              present_faults: frozenset[Fault] | set[Fault]) -> Lamps:
    """Amber: a fault is active (latched). Red: an active fault's cause is still present."""
    return _LAMPS[(bool(active_faults), bool(set(active_faults) & set(present_faults)))]


def previously_active_dtcs(state: SupervisorState) -> list[tuple[int, int, int]]:
    """DM2's DTCs: every fault that occurred since start (or the last DM3) and is not active now, with its count."""
    current = state.active | state.advisories
    return dm1_dtcs(frozenset(f for f, n in state.occurrences.items() if n > 0 and f not in current),
                    state.occurrences)


def clear_previously_active(state: SupervisorState) -> SupervisorState:
    """DM3: forget the previously active DTCs and their counts; active ones keep theirs."""
    current = state.active | state.advisories
    return replace(state, occurrences={f: n for f, n in state.occurrences.items() if f in current})


def clear_active(state: SupervisorState, present: frozenset[Fault]) -> tuple[SupervisorState, frozenset[Fault]]:
    """DM11: drop the active DTCs whose cause is gone (they become previously active); those still present stay.

    Only the DTC list changes: the state does not, so a FAULT still needs the operator's neutral → enable (DM11 is
    never a way around the operator's recovery). Returns the new state and the faults it cleared."""
    cleared = state.active - present
    return replace(state, active=state.active - cleared), cleared


def _finite(value: float | None) -> bool:
    return value is None or math.isfinite(value)


def _stale(age_s: float | None, timeout_s: float) -> bool:
    """Too old, missing, or from the future (the clock went back since it was stamped); NaN counts as stale."""
    return age_s is None or not 0.0 <= age_s <= timeout_s


def _integrity(state: SupervisorState, events: tuple[IntegrityEvent, ...], limits: Limits
               ) -> tuple[dict[tuple[Source, EventKind], int], frozenset[Fault], set[Fault]]:
    """Run the frame verdicts through the up/down counters and immediate latches."""
    counts = dict(state.error_counts)
    peak = dict(counts)
    pending = set(state.pending)
    hits: set[Fault] = set()
    for ev in events:
        if ev.kind == EventKind.GOOD:
            for key in _COUNTER_KEYS[ev.source]:
                if counts.get(key):                     # 0 stays 0, a source without the counter has none
                    counts[key] = max(0, counts[key] - limits.integrity_count_down)
            if pending:
                pending = {f for f in pending if f.source != ev.source}
        elif ev.kind in _COUNTED and (ev.source, ev.kind) not in counts:
            hits.add(Fault.JOYSTICK_ERROR)
        elif ev.kind in _COUNTED:
            key = (ev.source, ev.kind)
            counts[key] = min(limits.integrity_count_max, counts[key] + limits.integrity_count_up)
            peak[key] = max(peak[key], counts[key])
        else:
            f = fault_for(_EVENT_FAULT_KIND[ev.kind], ev.source)
            pending.add(f)
            hits.add(f)
    present = set(hits | pending)
    for key, n in counts.items():
        f = _COUNTER_FAULT[key]
        if peak[key] >= limits.integrity_fault_threshold or (n > 0 and f in state.active):
            present.add(f)
    return counts, frozenset(pending), present


def _conditions(state: SupervisorState, inputs: CycleInputs, limits: Limits, startup_over: bool,
                joystick_present: bool) -> tuple[set[Fault], dict, frozenset[Fault]]:
    """All fault conditions present this cycle, before boot-silence filtering."""
    present: set[Fault] = set()
    js = inputs.joystick
    floats = [inputs.now_s, js.age_s] + [s.age_s for s in inputs.sensors]
    if not all(map(_finite, floats)) or not inputs.command_finite:
        present.add(Fault.NOT_FINITE)
    if not inputs.compute_ok:
        present.add(Fault.COMPUTE)
    if not inputs.config_ok or not limits_valid(limits):
        present.add(Fault.CONFIG)
    if not inputs.clock_ok:
        present.add(Fault.CLOCK)
    if not inputs.address_ok:
        present.add(Fault.ADDRESS_LOST)
    for source in inputs.name_faults:
        present.add(fault_for(FaultKind.NAME, source))
    if _stale(js.age_s, limits.joystick_timeout_s) and (joystick_present or startup_over):
        present.add(Fault.JOYSTICK_TIMEOUT)
    if js.age_s is not None and js.error:
        present.add(Fault.JOYSTICK_ERROR)
    if js.age_s is not None and js.not_available:
        present.add(Fault.JOYSTICK_NOT_AVAILABLE)
    if js.second_talker:
        present.add(Fault.SECOND_TALKER_JOYSTICK)
    sensor_timeout_s = limits.sensor_timeout_s
    for source, s in zip(CYLINDERS, inputs.sensors):
        if _stale(s.age_s, sensor_timeout_s):
            present.add(fault_for(FaultKind.TIMEOUT, source))
        if s.innovation_fault:
            present.add(fault_for(FaultKind.INNOVATION, source))
        if s.age_s is not None and not s.in_stroke:
            present.add(fault_for(FaultKind.OUT_OF_STROKE, source))
        if not s.responding:
            present.add(fault_for(FaultKind.NOT_RESPONDING, source))
        if s.second_talker:
            present.add(fault_for(FaultKind.SECOND_TALKER, source))
        if not s.agrees_with_twin:
            present.update(f for f in state.active if f.source == source)
    counts, pending, integrity = _integrity(state, inputs.events, limits)
    return present | integrity, counts, pending


def step(state: SupervisorState, inputs: CycleInputs, limits: Limits = Limits()
         ) -> tuple[SupervisorState, Decision]:
    """Advance the supervisor by one cycle; pure."""
    js = inputs.joystick
    boot_s = state.boot_s if state.boot_s is not None else (inputs.now_s if math.isfinite(inputs.now_s) else None)
    startup_over = (boot_s is not None and math.isfinite(inputs.now_s)
                    and inputs.now_s - boot_s > limits.startup_timeout_s)
    seen = set(state.seen)
    if js.age_s is not None and not js.not_available:
        seen.add(Source.JOYSTICK)
    seen.update(src for src, s in zip(CYLINDERS, inputs.sensors) if s.age_s is not None)
    present, counts, pending = _conditions(state, inputs, limits, startup_over, Source.JOYSTICK in seen)
    if state.state == State.INIT and not startup_over:
        present = {f for f in present if f.source is None or f.source in seen}

    joystick_ok = (Source.JOYSTICK in seen and not _stale(js.age_s, limits.joystick_timeout_s)
                   and not js.error and not js.not_available)
    at_rest = joystick_ok and js.neutral and not js.enable_pressed
    rising = js.enable_pressed and not state.enable_prev
    occurrences = dict(state.occurrences)
    active = state.active
    rest_seen = state.rest_seen
    reset_armed = state.reset_armed
    new = state.state

    if present:
        for f in set(present) - active:
            occurrences[f] = min(limits.occurrence_count_max, occurrences.get(f, 0) + 1)
        active = active | frozenset(present)
        if new != State.FAULT:
            reset_armed = True
        new = State.FAULT
        rest_seen = False
    elif new == State.FAULT:
        if rest_seen and rising and joystick_ok and js.neutral:
            new, active, rest_seen = State.READY, frozenset(), False
        elif at_rest:
            rest_seen = True
    elif new == State.INIT:
        if seen >= set(Source) and inputs.can_send and not inputs.names_pending:
            new = State.WAIT_NEUTRAL
    elif new == State.WAIT_NEUTRAL:
        if at_rest:
            new = State.READY
    elif new == State.READY:
        if rising and joystick_ok and js.neutral:
            new = State.ACTIVE
    elif new == State.ACTIVE:
        if not js.enable_pressed:
            new = State.READY

    reset_estimators = False
    if new == State.FAULT:
        if at_rest and reset_armed:
            reset_estimators, reset_armed = True, False
        elif not at_rest:
            reset_armed = True
    toggle_mode = (new == State.READY and state.state == State.READY and at_rest
                   and js.mode_toggle_pressed and not state.toggle_prev)

    present_f = frozenset(present)
    for f in inputs.advisories - state.advisories:
        occurrences[f] = min(limits.occurrence_count_max, occurrences.get(f, 0) + 1)
    reported = active | inputs.advisories
    dtcs = tuple(dm1_dtcs(reported, occurrences))
    lamps = dm1_lamps(reported, present_f)
    new_state = SupervisorState(state=new, active=active, occurrences=occurrences, error_counts=counts,
                                pending=pending, seen=frozenset(seen), boot_s=boot_s,
                                enable_prev=js.enable_pressed, toggle_prev=js.mode_toggle_pressed,
                                rest_seen=rest_seen, reset_armed=reset_armed, dm1_prev=(dtcs, lamps),
                                advisories=inputs.advisories)
    decision = Decision(
        state=new,
        motion_allowed=new == State.ACTIVE,
        active_faults=active,
        present_faults=present_f,
        recommendation=_recommend(new, present_f, rest_seen, at_rest),
        dm1_changed=(dtcs, lamps) != state.dm1_prev,
        dtcs=dtcs,
        lamps=lamps,
        error_counts=counts,
        occurrence_counts=occurrences,
        reset_estimators=reset_estimators,
        toggle_mode=toggle_mode,
    )
    return new_state, decision


def _recommend(new: State, present: frozenset[Fault], rest_seen: bool, at_rest: bool) -> Recommendation:
    """Operator prompt for the cab display; NONE in INIT, where the state on the bus already says why."""
    if new == State.FAULT:
        if present:
            return Recommendation.FAULT
        return Recommendation.PRESS_ENABLE if rest_seen else Recommendation.RELEASE_TO_NEUTRAL
    if new == State.READY and at_rest:
        return Recommendation.PRESS_ENABLE
    if new in (State.INIT, State.ACTIVE):
        return Recommendation.NONE
    return Recommendation.RELEASE_TO_NEUTRAL


class Supervisor:
    """Convenience holder of a SupervisorState around the pure step()."""

    def __init__(self, limits: Limits = Limits()) -> None:
        self.limits = limits
        self.state = SupervisorState()

    def step(self, inputs: CycleInputs) -> Decision:
        """Advance one cycle and return the decision."""
        self.state, decision = step(self.state, inputs, self.limits)
        return decision


ON_CHANGE_MIN_GAP_S = 0.01
"""The fastest a joystick that sends on change repeats BJM1 (joysticks rate-limit their on-change frames, 10 ms
on the ones this was checked with): its second-talker rate rule counts with this, not its period."""


def talker_params(limits: Limits, source: Source, cycle_s: float, joystick_on_change: bool = False) -> TalkerParams:
    """The second-talker thresholds of a source (gateway.talkers), from its DBC period, its timeout and the cycle; a
    joystick that also sends on change (config joystick.on_change) may send every ON_CHANGE_MIN_GAP_S, so the rule
    allows that (weaker: an impostor beside it is found by content, or by a rate above that)."""
    if source == Source.JOYSTICK:
        period = min(limits.joystick_period_s, ON_CHANGE_MIN_GAP_S) if joystick_on_change else limits.joystick_period_s
        return _talker_params(period, limits.joystick_timeout_s, cycle_s)
    return _talker_params(limits.sensor_period_s, limits.sensor_timeout_s, cycle_s)


DOC_CYCLE_S = 0.010
"""The cycle docs/faults.md states the second-talker thresholds at (config.LoopConfig's default)."""


def _threshold(f: Fault, limits: Limits, est: EstimatorConfig) -> str:
    """Human-readable trigger threshold of a fault under the given limits."""
    k = f.kind
    if k == FaultKind.SECOND_TALKER:
        p = talker_params(limits, f.source, DOC_CYCLE_S)
        rule = ("excursions (half the stick's travel or any button, out and back within one frame)"
                if f.source == Source.JOYSTICK else "interleaved counters (c = c[-2] + 1 ≠ c[-1] + 1)")
        return (f"rate: more than W / {p.min_period_s * 1e3:g} ms + {p.burst_frames:.1f} frames in a window W "
                f"(a burst after a gap fits the gap); or {p.evidence_count} {rule} within {p.window_s:g} s; "
                f"at the {DOC_CYCLE_S * 1e3:g} ms cycle, see gateway/talkers.py")
    if k == FaultKind.TIMEOUT:
        t = limits.joystick_timeout_s if f.source == Source.JOYSTICK else limits.sensor_timeout_s
        return f"age > {t * 1e3:g} ms, or not seen {limits.startup_timeout_s:g} s after boot"
    if k in (FaultKind.CHECKSUM, FaultKind.COUNTER):
        return (f"error counter ≥ {limits.integrity_fault_threshold} "
                f"(+{limits.integrity_count_up} bad, −{limits.integrity_count_down} good, "
                f"max {limits.integrity_count_max})")
    if k == FaultKind.INNOVATION:
        return (f"{est.max_consecutive_rejections} consecutive (or {est.max_rejections_in_window} of the last "
                f"{est.window_frames}) frames with NIS > {est.nis_gate:g}")
    if k == FaultKind.NAME:
        from gateway.addressing import NAME_ANSWER_S, NAME_CHECK_PERIOD_S

        return (f"with a NAME configured for the input: another NAME's Address Claimed for its address, or a Cannot "
                f"Claim from its NAME (at once); no claim within {NAME_ANSWER_S:g} s of the gateway's request (at "
                f"start-up and every {NAME_CHECK_PERIOD_S:g} s)")
    if k == FaultKind.NOT_RESPONDING:
        return ("the twin: measured − predicted rod displacement beyond its allowance (gain, deadband and lag "
                "tolerance, plus a floor) over 0.25 s, 1 s or 4 s, at any command including zero; once the rod's "
                "valve learner has converged, also against the learned valve within the learner's spread; see "
                "docs/plausibility.md")
    return "first frame or cycle present (immediate)"


_RECOVERY = {
    FaultKind.TIMEOUT: "frames received again within the timeout",
    FaultKind.CHECKSUM: "good frames count the error counter back to 0",
    FaultKind.COUNTER: "good frames count the error counter back to 0",
    FaultKind.WRONG_LENGTH: "next good frame from the source",
    FaultKind.OUT_OF_RANGE: "next good frame from the source",
    FaultKind.NOT_AVAILABLE: "next good frame from the source",
    FaultKind.DEVICE_ERROR: "joystick frames without error",
    FaultKind.INNOVATION: "filter reset at neutral in FAULT, then measurements accepted",
    FaultKind.OUT_OF_STROKE: "rod position back inside the stroke",
    FaultKind.NOT_RESPONDING: "the rod moves as commanded again, and its readings agree with the twin's position "
                              "for agree_s",
    FaultKind.SECOND_TALKER: f"no sign of a second sender (rate, content, counters) for {CLEAR_S:g} s",
    FaultKind.NOT_FINITE: "all inputs and commands finite",
    FaultKind.COMPUTE: "coordinator computes without error",
    FaultKind.CONFIG: "valid configuration loaded",
    FaultKind.CLOCK: "the next cycle (the new time base is used; stale data stays stale until new frames)",
    FaultKind.LOG: "advisory only, never FAULT: until the gateway is restarted with a writable log",
    FaultKind.NAME: "the configured NAME holds the address again (it answers the gateway's next request)",
    FaultKind.ADDRESS: "never while running: a lost address is not taken back (J1939-81); restart the gateway once "
                       "the other node is gone",
}


def fault_table_markdown(limits: Limits = Limits(), est: EstimatorConfig = EstimatorConfig()) -> str:
    """Markdown table of every Fault's DTC, condition, threshold and recovery (for docs/faults.md)."""
    lines = ["| SPN | FMI | Name | Condition | Threshold | Recovers when (then neutral, enable → READY) |",
             "|---:|---:|---|---|---|---|"]
    for f in sorted(Fault, key=lambda f: f.spn):
        lines.append(f"| {f.spn} | {f.fmi} | {f.name} | {f.text} | {_threshold(f, limits, est)} "
                     f"| {_RECOVERY[f.kind]} |")
    return "\n".join(lines) + "\n"


def refresh_fault_doc(doc: str) -> str:
    """Return doc with its fault_table_markdown() section holding the current table."""
    from gateway.docsection import replace_section

    return replace_section(doc, "fault_table_markdown()", fault_table_markdown())
