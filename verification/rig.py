"""The lock-step rig: GatewayCore and SimNode on one simulated clock, over python-can's virtual bus or direct.

Each tick (SIM_STEP_S) the simulated machine steps with the frames that reached it and sends what it produced;
every cycle_s the gateway steps with what reached it and sends its frames. With ``bus=True`` the frames go
through python-can's in-process virtual bus, and a third endpoint sees every frame of both (and can inject, like
a foreign node): the same frames, in the same order, as two processes on a real bus at a perfect clock. With
``bus=False`` the same hand-over runs through lists (no bus objects, 3-4× cheaper per tick): what the unit
tests, the soak and the latency benchmark's recording use. Either way a ``tamper`` may rewrite what the gateway
receives and a ``history`` records every gateway cycle. One sub-step for every harness, so their figures are
comparable.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from typing import Callable, Iterable

import can

from gateway.core import CycleReport, GatewayCore
from gateway.j1939 import Frame

SIM_STEP_S = 0.002
"""The simulated machine's sub-step (2 ms: five per 10 ms gateway cycle)."""

BusFrame = tuple[int, bytes, bool]
"""(arbitration id, data, extended) as a receiver has it: what GatewayCore.step takes."""

Tamper = Callable[[float, list[BusFrame]], list[BusFrame]]
"""(t, frames the gateway is about to receive) -> the frames it receives instead."""


@dataclass
class Cycle:
    """One recorded gateway cycle: its time, what it received, what it sent and its report."""

    t: float
    received: list[BusFrame]
    sent: list[Frame]
    report: CycleReport


def drain(bus: can.BusABC) -> list[BusFrame]:
    """Every frame waiting at a bus endpoint, without blocking."""
    frames = []
    while True:
        msg = bus.recv(timeout=0.0)
        if msg is None:
            return frames
        frames.append((msg.arbitration_id, bytes(msg.data), msg.is_extended_id))


def send(bus: can.BusABC, frames: Iterable[Frame]) -> None:
    """Send frames (29-bit ids) from a bus endpoint."""
    for f in frames:
        bus.send(can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=True))


def _bus_frames(frames: Iterable[Frame]) -> list[BusFrame]:
    return [(f.arbitration_id, bytes(f.data), True) for f in frames]


class Lockstep:
    """One session's clock and hand-over. Call sim(), then gateway() where due, then observe(), then advance()."""

    def __init__(self, core: GatewayCore, node, *, sim_step_s: float = SIM_STEP_S, bus: bool = True,
                 name: str = "lp19-rig", observer: bool = False, record: bool = False) -> None:
        self.core = core
        self.node = node
        self.sim_step_s = sim_step_s
        self.per_cycle = max(1, round(core.config.loop.cycle_s / sim_step_s))
        if abs(self.per_cycle * sim_step_s - core.config.loop.cycle_s) > 1e-9:
            raise ValueError(f"the gateway's cycle {core.config.loop.cycle_s:g} s is not a whole number of "
                             f"sim sub-steps of {sim_step_s:g} s")
        self.tick = 0
        self.tamper: Tamper | None = None
        self.gateway_clock: Callable[[float], float] | None = None
        """What the gateway's clock reads at rig time t (None: t); a test makes it jump or go back."""
        self.history: list[Cycle] | None = [] if record else None
        self.bus = bus
        self.gw_bus = self.sim_bus = self.x_bus = None
        if bus:
            channel = f"{name}-{uuid.uuid4().hex[:8]}"
            self.gw_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
            self.sim_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
            if observer:
                self.x_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        self._to_gw: list[BusFrame] = []
        self._to_sim: list[BusFrame] = []
        self._seen: list[BusFrame] | None = [] if observer and not bus else None

    @property
    def t(self) -> float:
        """The current tick's time (s), at the microsecond: the frame log's resolution, so that a replay of the
        log gives the core exactly the times it had (tick x step can be 1 ulp off the logged decimal)."""
        return round(self.tick * self.sim_step_s, 6)

    @property
    def gateway_due(self) -> bool:
        """True on the ticks where the gateway's cycle falls."""
        return self.tick % self.per_cycle == 0

    def sim(self) -> tuple[list[BusFrame], list[Frame]]:
        """Step the machine with what reached it; send what it produced: (received, sent)."""
        if self.sim_bus is not None:
            received = drain(self.sim_bus)
        else:
            received, self._to_sim = self._to_sim, []
        out = self.node.step(self.t, [(i, d) for i, d, _ in received])
        self._deliver(self.sim_bus, out, self._to_gw)
        return received, out

    def _deliver(self, bus: can.BusABC | None, frames: list[Frame], direct: list[BusFrame]) -> None:
        """Send on the bus, or hand over directly (and to the observer, when there is one)."""
        if bus is not None:
            send(bus, frames)
            return
        sent = _bus_frames(frames)
        direct.extend(sent)
        if self._seen is not None:
            self._seen.extend(sent)

    def gateway(self, extra: Iterable[BusFrame] = ()) -> tuple[list[BusFrame], list[Frame]]:
        """One gateway cycle with what reached it (tampered, then extra appended); send its frames."""
        received = self.take_gateway_input()
        if self.tamper is not None:
            received = list(self.tamper(self.t, received))
        received.extend(extra)
        out = self.core.step(self.t if self.gateway_clock is None else self.gateway_clock(self.t), received)
        self._deliver(self.gw_bus, out, self._to_sim)
        if self.history is not None:
            assert self.core.report is not None
            self.history.append(Cycle(self.t, received, out, self.core.report))
        return received, out

    def take_gateway_input(self) -> list[BusFrame]:
        """What reached the gateway since its last cycle (a dead gateway's caller throws it away)."""
        if self.gw_bus is not None:
            return drain(self.gw_bus)
        received, self._to_gw = self._to_gw, []
        return received

    def inject(self, frames: Iterable[Frame]) -> None:
        """Frames from a third node (the observer endpoint)."""
        if self.x_bus is not None:
            send(self.x_bus, frames)
            return
        assert self._seen is not None, "inject needs Lockstep(observer=True)"
        sent = _bus_frames(frames)
        self._to_gw.extend(sent)
        self._to_sim.extend(sent)

    def observe(self) -> list[BusFrame]:
        """Every frame the gateway and the machine sent since the last call (the observer endpoint)."""
        if self.x_bus is not None:
            return drain(self.x_bus)
        if self._seen is None:
            return []
        seen, self._seen = self._seen, []
        return seen

    def advance(self) -> None:
        self.tick += 1

    def cycle(self, extra: Iterable[BusFrame] = ()) -> tuple[list[BusFrame], list[Frame]]:
        """Sim ticks up to and including the next gateway cycle, then that cycle: (received, sent)."""
        while True:
            self.sim()
            if self.gateway_due:
                result = self.gateway(extra)
                self.advance()
                return result
            self.advance()

    def close(self) -> None:
        for b in (self.gw_bus, self.sim_bus, self.x_bus):
            if b is not None:
                b.shutdown()
