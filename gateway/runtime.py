"""The thin shell around GatewayCore: the python-can bus, the cycle clock, and the frame log.

`run_realtime` is what `gateway run` does on a machine: a fixed cycle on time.monotonic(), every received
frame drained with non-blocking recv (one thread, so no receive thread to lose and no GIL contention),
every frame in and out written to a python-can log (.log candump text, .blf, .asc) when asked.
"""

from __future__ import annotations

import math
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import can

from .config import BusConfig
from .core import GatewayCore
from .errors import InputError
from .j1939 import Frame

LOG_SUFFIXES = (".log", ".blf", ".asc", ".csv")


def open_bus(bus: BusConfig, *, receive_own_messages: bool = False) -> can.BusABC:
    """Open the configured bus; fields left as None come from python-can's own configuration."""
    kwargs: dict[str, object] = {}
    if bus.interface is not None:
        kwargs["interface"] = bus.interface
    if bus.channel is not None:
        kwargs["channel"] = bus.channel
    if bus.bitrate is not None:
        kwargs["bitrate"] = bus.bitrate
    try:
        return can.Bus(receive_own_messages=receive_own_messages, **kwargs)  # type: ignore[arg-type]
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
        where = f"interface={bus.interface or '(python-can config)'} channel={bus.channel or '(python-can config)'}"
        raise InputError("bus", None, f"cannot open CAN bus {where}: {exc}") from None


class FrameLog:
    """Every frame in and out, in a python-can log format chosen by the file suffix (replayable by can.player)."""

    def __init__(self, path: str | Path, channel: str = "can0") -> None:
        path = Path(path)
        if path.suffix not in LOG_SUFFIXES:
            raise InputError(str(path), None, f"log format must be one of {', '.join(LOG_SUFFIXES)}")
        try:
            self._writer = can.Logger(str(path))
        except OSError as exc:
            raise InputError(str(path), None, f"cannot write the log: {exc}") from None
        self.channel = channel
        self.count = 0

    def write(self, timestamp_s: float, arbitration_id: int, data: bytes, is_extended: bool, is_rx: bool) -> None:
        """Record one frame with its time."""
        self._writer.on_message_received(can.Message(
            timestamp=timestamp_s, arbitration_id=arbitration_id, data=data, is_extended_id=is_extended,
            is_rx=is_rx, channel=self.channel))
        self.count += 1

    def close(self) -> None:
        """Flush and close the file."""
        self._writer.stop()


class SystemdNotifier:
    """sd_notify over $NOTIFY_SOCKET (READY, WATCHDOG); a no-op when not started by systemd."""

    def __init__(self) -> None:
        addr = os.environ.get("NOTIFY_SOCKET")
        self._sock: socket.socket | None = None
        self._addr = ""
        if addr:
            self._addr = "\0" + addr[1:] if addr.startswith("@") else addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)

    def notify(self, message: str) -> None:
        """Send one notification; failures are ignored (systemd's watchdog then acts)."""
        if self._sock is not None:
            try:
                self._sock.sendto(message.encode(), self._addr)
            except OSError:
                pass


@dataclass
class LoopStats:
    """Timing of a real-time run: cycles, overruns and the measured cycle period."""

    cycles: int = 0
    overruns: int = 0
    frames_in: int = 0
    frames_out: int = 0
    send_errors: int = 0
    periods_s: list[float] = field(default_factory=list)

    def period_summary(self) -> dict[str, float]:
        """Mean, standard deviation and worst cycle period (s)."""
        p = self.periods_s
        if not p:
            return {"mean_s": math.nan, "std_s": math.nan, "max_s": math.nan}
        mean = sum(p) / len(p)
        var = sum((x - mean) ** 2 for x in p) / len(p)
        return {"mean_s": mean, "std_s": math.sqrt(var), "max_s": max(p)}


def send_frames(bus: can.BusABC, frames: list[Frame], stats: LoopStats) -> None:
    """Send frames; a bus error is counted, never allowed to stop the loop (the valve side times out)."""
    for f in frames:
        try:
            bus.send(can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=True), timeout=0.005)
            stats.frames_out += 1
        except can.CanError:
            stats.send_errors += 1


def run_realtime(core: GatewayCore, bus: can.BusABC, *, log: FrameLog | None = None,
                 duration_s: float | None = None, should_stop: Callable[[], bool] = lambda: False,
                 on_cycle: Callable[[GatewayCore], None] | None = None,
                 clock: Callable[[], float] = time.monotonic, keep_periods: int = 100_000) -> LoopStats:
    """Run the gateway at its fixed cycle until duration_s has passed or should_stop() is true."""
    cycle = core.config.loop.cycle_s
    stats = LoopStats()
    systemd = SystemdNotifier()
    systemd.notify("READY=1")
    start = clock()
    deadline = start
    last = None
    while not should_stop() and (duration_s is None or clock() - start < duration_s):
        now = clock()
        if last is not None and len(stats.periods_s) < keep_periods:
            stats.periods_s.append(now - last)
        last = now
        received = []
        while True:
            msg = bus.recv(timeout=0.0)
            if msg is None:
                break
            if msg.is_error_frame or msg.is_remote_frame:
                continue
            received.append((msg.arbitration_id, bytes(msg.data), msg.is_extended_id))
            if log is not None:
                log.write(now, msg.arbitration_id, bytes(msg.data), msg.is_extended_id, True)
        stats.frames_in += len(received)
        out = core.step(now, received)
        send_frames(bus, out, stats)
        if log is not None:
            for f in out:
                log.write(now, f.arbitration_id, f.data, True, False)
        stats.cycles += 1
        if stats.cycles % 20 == 0:
            systemd.notify("WATCHDOG=1")
        if on_cycle is not None:
            on_cycle(core)
        deadline += cycle
        pause = deadline - clock()
        if pause > 0:
            time.sleep(pause)
        elif pause < -cycle:
            stats.overruns += 1
            deadline = clock()
    return stats
