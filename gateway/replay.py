"""Replay a recorded frame log through a fresh GatewayCore and compare what it sends with what was sent.

The log (candump -L text, BLF or ASC, as `gateway run --log` and `gateway bench` write it) holds every frame the
gateway received (R) and sent (T). Each run of consecutive sent frames is one cycle's output; the frames received
since the previous run are that cycle's input, and the first sent frame's timestamp its time. The core is pure
and deterministic, so a log of the same code, config and machine file replays identically; another config or
machine file shows, at the first differing frame, what the new version would have done on that day's log.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Sequence

from .core import GatewayCore

LoggedFrame = tuple[float, int, bytes, bool, bool]
"""(timestamp s, arbitration id, data, extended, received)."""


@dataclass(frozen=True)
class Cycle:
    """One recorded cycle: its time, the frames received before it, the frames it sent."""

    t_s: float
    received: tuple[tuple[int, bytes, bool, float], ...]
    """(id, data, extended, receive time): the core matches each reading at its receive time, as it did live."""
    sent: tuple[tuple[int, bytes], ...]


@dataclass(frozen=True)
class Difference:
    """The first frame where the replay and the recording part."""

    cycle: int
    t_s: float
    index: int
    recorded: tuple[int, bytes] | None
    replayed: tuple[int, bytes] | None


@dataclass
class ReplayResult:
    cycles: int = 0
    identical: int = 0
    frames_compared: int = 0
    first: Difference | None = None
    differing_cycles: list[int] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.cycles > 0 and self.identical == self.cycles


def cycles_of(frames: Iterable[LoggedFrame]) -> list[Cycle]:
    """Split a log into cycles: the received frames up to each run of sent frames, and that run."""
    out: list[Cycle] = []
    received: list[tuple[int, bytes, bool, float]] = []
    sent: list[tuple[int, bytes]] = []
    t_sent = 0.0
    for t, arbitration_id, data, extended, is_rx in frames:
        if is_rx:
            if sent:
                out.append(Cycle(t_sent, tuple(received), tuple(sent)))
                received, sent = [], []
            received.append((arbitration_id, bytes(data), extended, t))
        else:
            if not sent:
                t_sent = t
            sent.append((arbitration_id, bytes(data)))
    if sent:
        out.append(Cycle(t_sent, tuple(received), tuple(sent)))
    return out


def replay(core: GatewayCore, cycles: Sequence[Cycle], only_ids: frozenset[int] | None = None) -> ReplayResult:
    """Step the core through the recorded cycles; compare its frames with the recorded ones (only_ids: just those)."""
    result = ReplayResult()
    for k, c in enumerate(cycles):
        out = [(f.arbitration_id, bytes(f.data)) for f in core.step(c.t_s, list(c.received))]
        want = list(c.sent)
        if only_ids is not None:
            out = [f for f in out if f[0] in only_ids]
            want = [f for f in want if f[0] in only_ids]
        result.cycles += 1
        result.frames_compared += len(want)
        if out == want:
            result.identical += 1
            continue
        result.differing_cycles.append(k)
        if result.first is None:
            i = next((j for j, (a, b) in enumerate(zip(want, out)) if a != b), min(len(want), len(out)))
            result.first = Difference(k, c.t_s, i, want[i] if i < len(want) else None,
                                      out[i] if i < len(out) else None)
    return result


TIMESTAMP_DECIMALS = 6
"""Timestamps are read at the microsecond, the resolution of the gateway's own candump log: a BLF copy stores
nanoseconds and reads 2.109999999 s back for 2.11 s, which would move a frame due at 2.11 s into the next cycle."""


def read_log(path: str) -> list[LoggedFrame]:
    """Every frame of a python-can log file (its format from the suffix)."""
    import can

    return [(round(m.timestamp, TIMESTAMP_DECIMALS), m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_rx)
            for m in can.LogReader(path) if not (m.is_error_frame or m.is_remote_frame)]
