"""The lock-step rig: GatewayCore and SimNode on one simulated clock over python-can's in-process virtual bus.

Each tick the simulated machine steps with the frames the bus delivered to it and sends what it produced; every
cycle_s the gateway steps with what the bus delivered to it and sends its frames; a third endpoint sees every
frame of both (and can inject, like a foreign node). The same frames, in the same order, as two processes on a
real bus at a perfect clock: what `gateway bench` and the fault matrix measure.
"""

from __future__ import annotations

import uuid
from typing import Iterable

import can

from gateway.core import GatewayCore
from gateway.j1939 import Frame

SIM_STEP_S = 0.002
"""The simulated machine's sub-step (2 ms: five per 10 ms gateway cycle)."""

BusFrame = tuple[int, bytes, bool]
"""(arbitration id, data, extended) as a receiver has it."""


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


class Lockstep:
    """One session's clock and buses. Call sim(), then gateway() where due, then observe(), then advance()."""

    def __init__(self, core: GatewayCore, node, *, sim_step_s: float = SIM_STEP_S, name: str = "lp19-rig",
                 observer: bool = False) -> None:
        self.core = core
        self.node = node
        self.sim_step_s = sim_step_s
        self.per_cycle = max(1, round(core.config.loop.cycle_s / sim_step_s))
        self.tick = 0
        channel = f"{name}-{uuid.uuid4().hex[:8]}"
        self.gw_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        self.sim_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        self.x_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True) if observer else None

    @property
    def t(self) -> float:
        """The current tick's time (s)."""
        return self.tick * self.sim_step_s

    @property
    def gateway_due(self) -> bool:
        """True on the ticks where the gateway's cycle falls."""
        return self.tick % self.per_cycle == 0

    def sim(self) -> tuple[list[BusFrame], list[Frame]]:
        """Step the machine with what reached it; send what it produced: (received, sent)."""
        received = drain(self.sim_bus)
        out = self.node.step(self.t, [(i, d) for i, d, _ in received])
        send(self.sim_bus, out)
        return received, out

    def gateway(self) -> tuple[list[BusFrame], list[Frame]]:
        """One gateway cycle with what reached it; send its frames: (received, sent)."""
        received = drain(self.gw_bus)
        out = self.core.step(self.t, received)
        send(self.gw_bus, out)
        return received, out

    def inject(self, frames: Iterable[Frame]) -> None:
        """Frames from a third node (the observer endpoint)."""
        assert self.x_bus is not None, "inject needs Lockstep(observer=True)"
        send(self.x_bus, frames)

    def observe(self) -> list[BusFrame]:
        """Every frame the gateway and the machine sent since the last call (the observer endpoint)."""
        return drain(self.x_bus) if self.x_bus is not None else []

    def advance(self) -> None:
        self.tick += 1

    def close(self) -> None:
        for bus in (self.gw_bus, self.sim_bus, self.x_bus):
            if bus is not None:
                bus.shutdown()
