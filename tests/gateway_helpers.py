"""Shared helpers for the gateway-level tests: the lock-step rig around GatewayCore.step and frame utilities.

``Rig`` puts one GatewayCore and one sim.node.SimNode (the simulated LP-19: sim.machine hydraulics, the
valve controller, the noisy CRC-sealed sensors) on the one lock-step rig of the verification layer
(``verification.rig.Lockstep`` without a bus: the same 2 ms sim sub-step as the bench, the fault matrix, the
soak and the latency benchmark), one gateway cycle (10 ms) per ``cycle()``. The joystick is a
``StickOperator`` whose command the test sets; the SimNode sends it as BJM1 every 20 ms. A test injects faults
with ``rig.tamper``, a function ``(t, frames) -> frames`` applied to the frames the gateway receives each
cycle, built from the helpers below (which encode with GatewayDatabase, so the frames are exactly as the DBC
defines them), or with sim fault specs on the node (``Rig(faults=...)``).

Every cycle is recorded: ``rig.history`` holds (t, frames received, frames sent, CycleReport), from which
``valve_spools``, ``dm1_messages`` and ``counters_frames`` read back what went on the bus.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

from gateway import plausibility as pl
from gateway.codec import SENSOR_MESSAGES, GatewayDatabase, OtherFrame, SensorStatus, ValveFrame, frame_crc
from gateway.config import GatewayConfig, frame_database
from gateway.core import GatewayCore
from gateway.j1939 import Dm1Message, Frame, parse_id, read_dm1s
from gateway.kinematics.geometry import Machine
from gateway.safety import State
from sim import machine as mach
from sim.machine import extensions_at
from sim.node import NodeConfig, SimNode
from sim.operators import JoystickCommand, OperatorState
from sim.scenarios import pump_capacity_l_min
from sim.sensors import SensorConfig
from verification.rig import Cycle, Lockstep, Tamper

CYCLE_S = 0.010
ENABLE = 1
"""BJM1 button of the enable (dead-man) function in the default config."""
RawFrame = tuple[int, bytes, bool]
"""(arbitration id, data, is_extended): what GatewayCore.step takes."""

NEUTRAL = JoystickCommand()
ENABLED = JoystickCommand(0.0, 0.0, {ENABLE: 1})
PUSH = JoystickCommand(0.0, 1.0, {ENABLE: 1})
"""Y full forward with enable held: the CGD moves out toward the tree in coordinated mode."""


MODE = 2
"""BJM1 button of the mode toggle in the default config (ENABLE: the enable's)."""
STAND_EXTEND, STAND_RETRACT = 3, 4


class Bench:
    """One GatewayCore stepped by hand, without the simulated machine: three healthy sensors every cycle at a pose
    that moves as the sent valve frames ask (the twin's own rod models), the BJM1 every other cycle (20 ms)."""

    def __init__(self, machine, config: GatewayConfig | None = None, reach_m: float = 6.0,
                 height_m: float | None = None) -> None:
        self.machine = machine
        self.core = GatewayCore(config or GatewayConfig(), machine)
        self.db = self.core.db
        h = machine.approach.height_m if height_m is None else height_m
        self.rods = list(extensions_at(machine, reach_m, h))
        self.v = [0.0, 0.0, 0.0]
        self.k = 0
        self.counter = 0
        self.x, self.y, self.buttons = 0.0, 0.0, {}
        self.sensors_on = [True, True, True]
        self.joystick_on = True
        self.history: list[tuple[float, list]] = []

    @property
    def t(self) -> float:
        return round(self.k * CYCLE_S, 9)

    def raw(self, frame) -> tuple[int, bytes, bool]:
        return frame.arbitration_id, frame.data, True

    def inputs(self) -> list[tuple[int, bytes, bool]]:
        frames = [self.raw(self.db.encode_sensor(i, self.rods[i], SensorStatus.OK, self.counter))
                  for i in range(3) if self.sensors_on[i]]
        self.counter = (self.counter + 1) % 16
        if self.joystick_on and self.k % 2 == 0:
            frames.append(self.raw(self.db.encode_joystick(self.x, self.y, self.buttons)))
        return frames

    def cycle(self, extra=(), replace=None, t: float | None = None) -> list:
        frames = self.inputs() if replace is None else list(replace)
        frames += list(extra)
        now = self.t if t is None else t
        out = self.core.step(now, frames)
        self.history.append((now, out))
        self.k += 1
        # the rods move as the valve frames sent ask (the twin's own rod models, first-order lag)
        spools = [f.spool_permille for f in self.valves(out)] or [0, 0, 0]
        cap = self.machine.hydraulics.pump_capacity_l_min(self.core.config.diverter)
        decay = math.exp(-CYCLE_S / self.core.twin_cfg.lag_s)
        for i, target in enumerate(pl.target_velocities(self.core.rod_models, spools, cap)):
            self.v[i] = target + (self.v[i] - target) * decay
            if self.v[i]:
                self.rods[i] = min(max(self.rods[i] + self.v[i] * CYCLE_S, 0.0), self.machine.cylinders[i].stroke_m)
        return out

    def run(self, seconds: float, **stick) -> list:
        if stick:
            self.stick(**stick)
        out = []
        for _ in range(round(seconds / CYCLE_S)):
            out = self.cycle()
        return out

    def stick(self, x: float | None = None, y: float | None = None, buttons: dict | None = None) -> None:
        if x is not None:
            self.x = x
        if y is not None:
            self.y = y
        if buttons is not None:
            self.buttons = buttons

    @property
    def state(self) -> State:
        return self.core.report.state

    @property
    def faults(self) -> frozenset:
        return self.core.report.active_faults

    def to_ready(self) -> None:
        self.run(0.05, x=0.0, y=0.0, buttons={})
        assert self.state is State.READY, self.faults

    def to_active(self) -> None:
        self.to_ready()
        self.run(0.04, buttons={ENABLE: 1})
        assert self.state is State.ACTIVE, self.faults

    def valves(self, out) -> list[ValveFrame]:
        got = [self.db.decode(f.arbitration_id, f.data) for f in out if f.arbitration_id in self.db.valve_ids]
        assert all(isinstance(v, ValveFrame) for v in got), got
        return got

    def named(self, out, name: str) -> list:
        return [f for f in out if f.arbitration_id == self.db.ids[name]]

    def signals(self, frame) -> dict:
        d = self.db.decode(frame.arbitration_id, frame.data)
        assert isinstance(d, OtherFrame), d
        return d.signals

    def sent_since(self, t0: float) -> list:
        return [(t, f) for t, out in self.history if t >= t0 - 1e-9 for f in out]

    def last_status(self) -> dict:
        return self.signals([f for _, out in self.history for f in self.named(out, "GatewayStatus")][-1])


def same_message(db: GatewayDatabase, arbitration_id: int, name: str) -> bool:
    """True if the id is message ``name`` (priority + PGN) from its configured source address."""
    return arbitration_id == db.ids[name]


def seal(db: GatewayDatabase, name: str, raw: dict[str, int], sa: int | None = None) -> RawFrame:
    """A CRC-sealed sensor frame with any raw values (even outside the DBC range) and any source address."""
    msg = db.db.get_message_by_name(name)
    data = bytearray(msg.encode(dict(raw, Crc=0), scaling=False, padding=True, strict=False))
    data[7] = frame_crc(parse_id(msg.frame_id).pgn, bytes(data))
    arb = db.ids[name] if sa is None else (db.ids[name] & ~0xFF) | sa
    return arb, bytes(data), True


def sensor_fields(db: GatewayDatabase, data: bytes, name: str) -> dict[str, int]:
    """Raw signal values of a sensor frame."""
    return dict(db.db.get_message_by_name(name).decode(bytes(data), decode_choices=False, scaling=False))


class StickOperator:
    """A sim operator whose joystick command is whatever the test last set (``command``)."""

    def __init__(self, command: JoystickCommand = NEUTRAL) -> None:
        self.command = command

    def start(self) -> OperatorState:
        return OperatorState("test", (("test", 0.0),))

    def step(self, state: OperatorState, t_s: float, pose, gateway=None) -> tuple[OperatorState, JoystickCommand]:
        return replace(state, last_t_s=t_s), self.command


@dataclass
class Rig:
    """GatewayCore + SimNode in lock-step on a simulated clock (see the module docstring)."""

    machine: Machine
    config: GatewayConfig = field(default_factory=GatewayConfig)
    start_reach_m: float | None = None
    start_height_m: float | None = None
    """None: on the approach line."""
    seed: int = 0
    sensor_noise_m: float = 0.03e-3

    faults: tuple = ()
    """sim.faults.FaultSpec schedule for the node's injector (times in s of the rig's clock)."""
    node_options: Mapping[str, Any] = field(default_factory=dict)
    """More sim.node.NodeConfig fields (e.g. joystick_period_s, joystick_on_change, joystick_priority)."""

    def __post_init__(self) -> None:
        self.core = GatewayCore(self.config, self.machine)
        self.db = frame_database(self.config)
        self.stick = StickOperator()
        start = self.machine.approach.min_reach_m if self.start_reach_m is None else self.start_reach_m
        params = mach.machine_params(self.machine)
        height = self.machine.approach.height_m if self.start_height_m is None else self.start_height_m
        state = mach.initial_state_at(self.machine, start, height, params)
        scenario = "approach-diverter" if self.config.diverter else "approach"
        node_cfg = NodeConfig(pump_capacity_l_min=pump_capacity_l_min(scenario, self.machine),
                              sensor=SensorConfig(noise_std_m=self.sensor_noise_m), **self.node_options)
        self.node = SimNode(state, self.stick, db=self.db, seed=self.seed, config=node_cfg, faults=self.faults)
        self.lockstep = Lockstep(self.core, self.node, bus=False, record=True)

    # ---- driving ----------------------------------------------------------------------------------------

    @property
    def tamper(self) -> Tamper | None:
        return self.lockstep.tamper

    @tamper.setter
    def tamper(self, fn: Tamper | None) -> None:
        self.lockstep.tamper = fn

    @property
    def history(self) -> list[Cycle]:
        assert self.lockstep.history is not None
        return self.lockstep.history

    @property
    def t(self) -> float:
        """Time of the next cycle."""
        return len(self.history) * self.core.config.loop.cycle_s

    @property
    def last(self) -> Cycle:
        return self.history[-1]

    @property
    def state(self) -> State:
        return self.last.report.state

    def cycle(self, extra: Iterable[RawFrame] = ()) -> Cycle:
        """One gateway cycle: the sim's sub-steps since the last, tamper, extra frames appended, core.step, record."""
        if self.lockstep.core is not self.core:
            self.lockstep.core = self.core
        self.lockstep.cycle(extra)
        return self.history[-1]

    def run(self, seconds: float, command: JoystickCommand | None = None) -> list[Cycle]:
        """Run for ``seconds`` (whole cycles), optionally setting the joystick first."""
        if command is not None:
            self.stick.command = command
        n = round(seconds / CYCLE_S)
        return [self.cycle() for _ in range(n)]

    def steps(self, seconds: float, command: JoystickCommand | None = None) -> Iterator[Cycle]:
        """Like run, but yields each cycle as it ends, so a check sees the simulated machine at that cycle
        (run's list is only complete when the machine has moved on to its last cycle)."""
        if command is not None:
            self.stick.command = command
        for _ in range(round(seconds / CYCLE_S)):
            yield self.cycle()

    def run_until(self, pred: Callable[[Cycle], bool], timeout_s: float,
                  command: JoystickCommand | None = None) -> Cycle:
        """Run until pred(cycle) holds; AssertionError after timeout_s."""
        if command is not None:
            self.stick.command = command
        for _ in range(round(timeout_s / CYCLE_S)):
            c = self.cycle()
            if pred(c):
                return c
        raise AssertionError(f"condition not reached within {timeout_s} s (state {self.state.name}, "
                             f"faults {sorted(f.name for f in self.last.report.active_faults)})")

    def to_ready(self) -> None:
        """Boot with the joystick neutral until the gateway is READY."""
        self.run_until(lambda c: c.report.state == State.READY, 1.0, NEUTRAL)

    def to_moving(self, push_s: float = 1.0) -> None:
        """READY, enable pressed -> ACTIVE, then the joystick pushed for push_s: the CGD is moving."""
        self.to_ready()
        self.run_until(lambda c: c.report.state == State.ACTIVE, 0.2, ENABLED)
        self.run(push_s, PUSH)
        assert self.state == State.ACTIVE, self.last.report.active_faults
        assert any(s != 0 for s in valve_spools(self.db, self.last.sent)), "not moving"
        assert self.node.machine.velocity_m_s != (0.0, 0.0, 0.0)

    # ---- reading back -------------------------------------------------------------------------------------

    def spools_since(self, t0: float) -> list[tuple[float, tuple[int, int, int]]]:
        """(t, spools) of every cycle at or after t0."""
        return [(c.t, valve_spools(self.db, c.sent)) for c in self.history if c.t >= t0 - 1e-9]

    def sent_since(self, t0: float) -> list[tuple[float, Frame]]:
        return [(c.t, f) for c in self.history if c.t >= t0 - 1e-9 for f in c.sent]


def valve_frames(db: GatewayDatabase, frames: Iterable[Frame]) -> list[ValveFrame]:
    """The decoded valve setpoints among frames (checksum-valid by construction of decode)."""
    out = []
    for f in frames:
        d = db.decode(f.arbitration_id, f.data)
        if isinstance(d, ValveFrame):
            out.append(d)
    return out


def valve_spools(db: GatewayDatabase, frames: Iterable[Frame]) -> tuple[int, int, int]:
    """SpoolCommand of boom, arm, stand in one cycle's frames; AssertionError unless each appears once."""
    vf = valve_frames(db, frames)
    assert sorted(int(v.section) for v in vf) == [0, 1, 2], f"valve frames {vf}"
    by = {int(v.section): v.spool_permille for v in vf}
    return by[0], by[1], by[2]


def dm1_messages(sent: Sequence[tuple[float, Frame]], gateway_sa: int = 0x2A) -> list[Dm1Message]:
    """Every complete DM1 the gateway sent, in order (gateway.j1939.read_dm1s)."""
    return read_dm1s(sent, gateway_sa)


def counters_frames(db: GatewayDatabase, sent: Iterable[tuple[float, Frame]]) -> list[tuple[float, dict]]:
    """(t, signals) of every GatewayCounters frame sent."""
    out = []
    for t, f in sent:
        if same_message(db, f.arbitration_id, "GatewayCounters"):
            d = db.decode(f.arbitration_id, f.data)
            assert isinstance(d, OtherFrame), d
            out.append((t, d.signals))
    return out


# ---- tamper building blocks --------------------------------------------------------------------------------

def is_sensor(db: GatewayDatabase, frame: RawFrame, cylinder: int) -> bool:
    return same_message(db, frame[0], SENSOR_MESSAGES[cylinder])


def is_joystick(db: GatewayDatabase, frame: RawFrame) -> bool:
    return same_message(db, frame[0], "BJM1")


def map_frames(pred: Callable[[RawFrame], bool], fn: Callable[[float, RawFrame], RawFrame | None]
               ) -> Callable[[float, list[RawFrame]], list[RawFrame]]:
    """A tamper applying fn to the frames pred selects (fn returns None to drop the frame)."""
    def tamper(t: float, frames: list[RawFrame]) -> list[RawFrame]:
        out = []
        for fr in frames:
            if pred(fr):
                new = fn(t, fr)
                if new is not None:
                    out.append(new)
            else:
                out.append(fr)
        return out
    return tamper


def resealed_sensor(db: GatewayDatabase, frame: RawFrame, cylinder: int, *, add_m: float = 0.0,
                    counter: int | None = None, raw_rod: int | None = None) -> RawFrame:
    """The same sensor frame with its rod reading shifted / replaced or its counter replaced, CRC re-sealed."""
    name = SENSOR_MESSAGES[cylinder]
    raw = sensor_fields(db, frame[1], name)
    if raw_rod is not None:
        raw["RodExtension"] = raw_rod
    elif add_m:
        raw["RodExtension"] = raw["RodExtension"] + round(add_m * 1e3 / 0.05)
    if counter is not None:
        raw["Counter"] = counter
    return seal(db, name, raw)


def bad_crc(frame: RawFrame) -> RawFrame:
    data = bytearray(frame[1])
    data[7] ^= 0x5A
    return frame[0], bytes(data), frame[2]


__all__ = [
    "CYCLE_S", "ENABLE", "ENABLED", "NEUTRAL", "PUSH", "Cycle", "Rig", "RawFrame", "StickOperator",
    "bad_crc", "counters_frames", "dm1_messages", "is_joystick", "is_sensor", "map_frames", "resealed_sensor",
    "same_message", "seal", "sensor_fields", "valve_frames", "valve_spools",
]


def adopt_converged(core: GatewayCore, gain: float = 1.0, deadband_permille: float = 80.0) -> GatewayCore:
    """core from learners converged (0.4 % and 0.8 per mille spread) on `gain` x the machine file's flow and
    `deadband_permille`, both sides of every rod: the learned check armed on every rod, at its 2 % / 3 per mille
    floors (adaptation.learned_check)."""
    import copy

    learners = copy.deepcopy(core.learners)
    for learner in learners:
        for side in learner.sides:
            side.gain, side.deadband_permille = gain, deadband_permille
            side.p_gg, side.p_gd, side.p_dd = 0.004 ** 2, 0.0, 0.8 ** 2
        learner.updates = 50
    core.adopt_learners(learners)
    assert all(t is not None for t in core.learned_twins)
    return core
