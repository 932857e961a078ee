"""A recorded frame log as arrays: the spools each valve section held and the rod readings, on one time grid.

What `gateway calibrate` and `gateway validate` learn from: the valve setpoint frames (whoever sent them: the
gateway's own log, or a logger's of any controller using the DBC's frames) and the position frames, decoded and
integrity-checked through the DBC (gateway.codec). The grid is every time a setpoint or a reading was stamped;
a section holds the spool of its last accepted setpoint frame from that frame's time until its next (the valve
contract's neutral on FailSafe, BLOCK and FLOAT included), 0 before its first. The speed mode comes from the
gateway's GatewayStatus frames where the log has them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

from .actuators import ACTUATORS
from .codec import GatewayDatabase, OtherFrame, SensorFrame, SpeedMode, ValveFrame, ValveState

LoggedFrame = tuple[float, int, bytes, bool, bool]
"""(timestamp s, arbitration id, data, extended, received): what gateway.replay.read_log returns."""


@dataclass(frozen=True)
class Recording:
    """One log on its event grid (N points, times ascending)."""

    source: str
    """The log's file name (named in every message about it)."""
    t_s: np.ndarray
    """(N,) the grid: every distinct time a setpoint or a reading was stamped."""
    spool_permille: np.ndarray
    """(N, 3) the spool each section holds from t_s[k] until t_s[k + 1]."""
    reading_m: np.ndarray
    """(N, 3) each sensor's reading stamped at t_s[k]; NaN where it sent none then."""
    diverter: np.ndarray
    """(N,) True where the gateway reported the diverter speed mode (forward-filled; False before any status)."""
    has_status: bool
    """Whether the log holds GatewayStatus frames (else the speed mode is the caller's assumption)."""

    @property
    def duration_s(self) -> float:
        """From the first to the last grid point."""
        return float(self.t_s[-1] - self.t_s[0]) if self.t_s.size else 0.0


def recording_of(frames: Iterable[LoggedFrame], source: str, db: GatewayDatabase | None = None,
                 diverter: bool | None = None) -> Recording:
    """Decode a log's frames into a Recording; diverter overrides (or, without status frames, sets) the mode."""
    db = db or GatewayDatabase()
    n = len(ACTUATORS)
    events: list[tuple[float, int, int, float]] = []
    """(t, kind 0 spool / 1 reading / 2 mode, index, value)."""
    for t, arbitration_id, data, extended, _ in frames:
        d = db.decode(arbitration_id, data, extended)
        if isinstance(d, ValveFrame):
            neutral = d.failsafe or d.state in (ValveState.BLOCK, ValveState.FLOAT)
            events.append((t, 0, int(d.section), 0.0 if neutral else float(d.spool_permille)))
        elif isinstance(d, SensorFrame):
            events.append((t, 1, int(d.cylinder), d.rod_m))
        elif isinstance(d, OtherFrame) and d.message_name == "GatewayStatus":
            events.append((t, 2, 0, float(int(d.signals["SpeedMode"]) == int(SpeedMode.DIVERTER))))
    times = np.unique(np.fromiter((e[0] for e in events), dtype=float, count=len(events)))
    spool = np.full((times.size, n), np.nan)
    reading = np.full((times.size, n), np.nan)
    mode = np.full(times.size, np.nan)
    has_status = False
    for t, kind, i, value in events:
        k = int(np.searchsorted(times, t))
        if kind == 0:
            spool[k, i] = value
        elif kind == 1:
            reading[k, i] = value
        else:
            mode[k] = value
            has_status = True
    spool = _forward_fill(spool, 0.0)
    mode = _forward_fill(mode[:, None], 0.0)[:, 0] > 0.5
    if diverter is not None:
        mode = np.full(times.size, diverter)
    return Recording(source, times, spool, reading, mode, has_status)


def _forward_fill(a: np.ndarray, before: float) -> np.ndarray:
    """Each NaN replaced by the last value above it in its column (before where there is none)."""
    out = a.copy()
    idx = np.where(np.isnan(out), 0, np.arange(out.shape[0])[:, None])
    np.maximum.accumulate(idx, axis=0, out=idx)
    filled = out[idx, np.arange(out.shape[1])]
    never = np.isnan(filled)
    filled[never] = before
    return filled


def read_recording(path: str, db: GatewayDatabase | None = None, diverter: bool | None = None) -> Recording:
    """Read a frame log (candump -L text, BLF, ASC: gateway.replay.read_log) into a Recording."""
    from .replay import read_log

    return recording_of(read_log(path), path, db, diverter)
