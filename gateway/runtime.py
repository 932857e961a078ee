"""The thin shell around GatewayCore: the python-can bus, the cycle clock, and the frame log.

`run_realtime` is what `gateway run` does on a machine: a fixed cycle on time.monotonic(), every received
frame drained with non-blocking recv (one thread, so no receive thread to lose and no GIL contention),
every frame in and out written to a python-can log (.log candump text, .blf, .asc) when asked.

On SocketCAN the fixed-rate GatewayStatus, GatewayCounters and single-frame DM1 go through the kernel's
broadcast manager (`BcmPeriodic`, below: why, and why the valve setpoints do not); on every other
interface, and with LP19_GATEWAY_BCM=0, every frame is sent by the loop as before.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import socket
import stat
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import can

from . import addressing
from .config import BusConfig
from .core import GatewayCore
from .errors import BusUnavailable, InputError
from .j1939 import Frame
from .safety import Fault

LOG = logging.getLogger("gateway")
LOG_SUFFIXES = (".log", ".blf", ".asc", ".csv")
MAX_FRAMES_PER_CYCLE = 500
"""A cycle reads at most this many frames (250 kbit/s carries ~20 per 10 ms); a flood beyond what any CAN bus
carries then delays frames to the next cycle instead of stalling the cycle, and the timeouts act."""


def freeze_heap() -> None:
    """Collect once, then move every object alive after start-up out of the cyclic collector's generations.

    A cycle's own garbage dies by reference counting. Without this, the collector's occasional full pass
    walks the whole start-up heap (cantools, numpy, the machine) inside whichever cycle triggers it: a
    likely source of core.step's tail.
    """
    gc.collect()
    gc.freeze()


def open_bus(bus: BusConfig, *, receive_own_messages: bool = False) -> can.BusABC:
    """Open the configured bus; fields left as None come from python-can's own configuration."""
    kwargs: dict[str, object] = {}
    if bus.interface is not None:
        kwargs["interface"] = bus.interface
    if bus.channel is not None:
        kwargs["channel"] = bus.channel
    if bus.bitrate is not None:
        kwargs["bitrate"] = bus.bitrate
    where = f"interface={bus.interface or '(python-can config)'} channel={bus.channel or '(python-can config)'}"
    try:
        return can.Bus(receive_own_messages=receive_own_messages, **kwargs)  # type: ignore[arg-type]
    except (ValueError, ImportError, NotImplementedError) as exc:       # an interface python-can does not have
        raise InputError("bus", None, f"cannot open CAN bus {where}: {exc}") from None
    except (can.CanError, OSError) as exc:                              # the channel not there or not up (yet)
        raise BusUnavailable("bus", None, f"cannot open CAN bus {where}: {exc}") from None


LOG_MAX_BYTES = 50 * 2**20
"""A log file is rotated (renamed NAME.1, .2, ...) once it holds this much: ~30 min of a busy bus (~30 KB/s)."""
LOG_KEEP = 48
"""Rotated files kept (the oldest is deleted): with LOG_MAX_BYTES, 2.4 GB, about a day of frames."""
LOG_FLUSH_S = 1.0
"""At most this much of the log is lost when the process is killed (watchdog, power)."""
LOG_FILE_MODE = 0o640
"""The most a frame log file allows (owner read-write, group read): never world-readable, whatever the umask."""


class FrameLog:
    """Every frame in and out, in a python-can log format chosen by the file suffix (replayable by can.player).

    Evidence, never a hazard: an existing file is rotated away at start (a restart keeps the crash's log), the file
    is flushed every LOG_FLUSH_S and rotated by size, and any failure while running (a full disk, an I/O error, a
    removed medium) stops the logging with one error line and sets ``failed``; the loop goes on (the runner
    reports it as the advisory LOG_FAILED DTC). Received frames carry the interface's receive timestamp. Each file
    is at most LOG_FILE_MODE (0640): the frames show what the operator did, for the owner and its group only.
    """

    def __init__(self, path: str | Path, channel: str = "can0", *, max_bytes: int = LOG_MAX_BYTES,
                 keep: int = LOG_KEEP, flush_s: float = LOG_FLUSH_S, keep_previous: bool = True) -> None:
        self.path = Path(path)
        if self.path.suffix not in LOG_SUFFIXES:
            raise InputError(str(self.path), None, f"log format must be one of {', '.join(LOG_SUFFIXES)}")
        self.channel = channel
        self.max_bytes, self.keep, self.flush_s = max_bytes, keep, flush_s
        self.count = 0
        self.rotations = 0
        self.failed: str | None = None
        """Why the logging stopped (None while it runs)."""
        try:
            if keep_previous:
                self._rotate_existing()
            self._writer: can.Listener | None = can.Logger(str(self.path))
            self._restrict()
        except OSError as exc:
            raise InputError(str(self.path), None, f"cannot write the log: {exc}") from None
        self._last_flush = time.monotonic()

    def write_cycle(self, timestamp_s: float, received: Iterable[tuple[int, bytes, bool]],
                    sent: Iterable[Frame]) -> None:
        """Record one gateway cycle at its time: the frames it received (id, data, extended), then those it sent."""
        for arbitration_id, data, is_extended in received:
            self.write(timestamp_s, arbitration_id, data, is_extended, True)
        for frame in sent:
            self.write(timestamp_s, frame.arbitration_id, frame.data, True, False)

    def write(self, timestamp_s: float, arbitration_id: int, data: bytes, is_extended: bool, is_rx: bool) -> None:
        """Record one frame with its time; a failure stops the logging (see the class docstring), never raises."""
        if self._writer is None:
            return
        try:
            self._writer.on_message_received(can.Message(
                timestamp=timestamp_s, arbitration_id=arbitration_id, data=data, is_extended_id=is_extended,
                is_rx=is_rx, channel=self.channel))
            self.count += 1
            now = time.monotonic()
            if now - self._last_flush >= self.flush_s:
                self._last_flush = now
                self._flush()
                if self.path.stat().st_size >= self.max_bytes:
                    self._writer.stop()
                    self._rotate_existing()
                    self._writer = can.Logger(str(self.path))
                    self._restrict()
                    self.rotations += 1
        except (OSError, ValueError) as exc:
            self._fail(exc)

    def _restrict(self) -> None:
        """Take away every permission beyond LOG_FILE_MODE from the file just opened (never adds any)."""
        os.chmod(self.path, stat.S_IMODE(self.path.stat().st_mode) & LOG_FILE_MODE)

    def _flush(self) -> None:
        file = getattr(self._writer, "file", None)
        if file is not None:
            file.flush()

    def _rotate_existing(self) -> None:
        """NAME -> NAME.1 -> NAME.2 ...; the oldest beyond keep is deleted. A missing or empty file stays."""
        if not self.path.exists() or self.path.stat().st_size == 0:
            return
        oldest = self.path.with_name(f"{self.path.name}.{self.keep}")
        if oldest.exists():
            oldest.unlink()
        for k in range(self.keep - 1, 0, -1):
            older = self.path.with_name(f"{self.path.name}.{k}")
            if older.exists():
                older.rename(self.path.with_name(f"{self.path.name}.{k + 1}"))
        self.path.rename(self.path.with_name(f"{self.path.name}.1"))

    def _fail(self, exc: Exception) -> None:
        self.failed = f"{self.path}: {exc}"
        LOG.error("frame log stopped, control goes on: %s", self.failed)
        writer, self._writer = self._writer, None
        try:
            if writer is not None:
                writer.stop()
        except (OSError, ValueError):
            pass

    def close(self) -> None:
        """Flush and close the file (a failure here is logged, not raised)."""
        if self._writer is not None:
            try:
                self._writer.stop()
            except (OSError, ValueError) as exc:
                self._fail(exc)
            self._writer = None


def watchdog_every_cycles(cycle_s: float, environ: dict[str, str] | None = None) -> int:
    """How many cycles between WATCHDOG=1 pings: a quarter of systemd's WATCHDOG_USEC (the unit's WatchdogSec),
    so a ping late by a few cycles is still in time; 20 (200 ms) when systemd asks for no watchdog."""
    env = os.environ if environ is None else environ
    try:
        usec = int(env.get("WATCHDOG_USEC", "0"))
    except ValueError:
        usec = 0
    if usec <= 0:
        return 20
    return max(1, int(usec / 1e6 / 4 / cycle_s))


def status_text(core: GatewayCore) -> str:
    """The one line `systemctl status` shows (sd_notify STATUS=): state, mode, active faults."""
    r = core.report
    if r is None:
        return "starting"
    faults = ",".join(sorted(f.name for f in r.active_faults)) or "no faults"
    claim = "" if core.claim.on_preferred else f" ({addressing.describe(core.claim)})"
    return f"{r.state.name} {r.mode.name} {faults}{claim}"


class SystemdNotifier:
    """sd_notify over $NOTIFY_SOCKET (READY, WATCHDOG, STATUS, STOPPING); a no-op when not started by systemd."""

    def __init__(self) -> None:
        addr = os.environ.get("NOTIFY_SOCKET")
        self._sock: socket.socket | None = None
        self._addr = ""
        if addr:
            self._addr = "\0" + addr[1:] if addr.startswith("@") else addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            # never wait for systemd: a full notify queue would block sendto and stall the control loop
            self._sock.setblocking(False)

    def notify(self, message: str) -> None:
        """Send one notification without blocking; failures (a full queue included) are ignored: a missed
        WATCHDOG=1 is what systemd's watchdog is for, a stalled loop is not."""
        if self._sock is not None:
            try:
                self._sock.sendto(message.encode(), self._addr)
            except OSError:
                pass


@dataclass
class LoopStats:
    """Timing of a real-time run: cycles, overruns and the measured cycle period."""

    cycles: int = 0
    """Gateway cycles run (core.step calls)."""
    overruns: int = 0
    """Times the loop fell more than a whole cycle behind its schedule: the schedule restarts then, not caught up."""
    frames_in: int = 0
    """Frames handed to the gateway (error and remote frames, and our own BCM echoes, are not)."""
    frames_out: int = 0
    """Frames sent: directly, or by the kernel's broadcast manager."""
    send_errors: int = 0
    """Sends the bus (or the broadcast manager) refused: counted and passed over, the valves time out on their own."""
    periods_s: list[float] = field(default_factory=list)
    """The measured time between cycle starts (s), the first keep_periods of them."""
    bcm_frames: int = 0
    """Frames the kernel's broadcast manager sent for us (seen as their loopback; counted in frames_out too)."""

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


BCM_ENV = "LP19_GATEWAY_BCM"
"""0: never use the broadcast manager; 1: always (fails off SocketCAN); unset/auto: on SocketCAN only."""
BCM_LEASE_PERIODS = 3
"""Frames the kernel may still send for a BCM task after the loop last renewed it (a hung process goes silent)."""


class BcmPeriodic:
    """Kernel-timed fixed-rate frames (SocketCAN broadcast manager) with a lease, for status, counters and DM1.

    Decision (see deploy/hil/README.md, "Broadcast manager"):

    * **GatewayStatus (100 ms), GatewayCounters (1 s) and the single-frame DM1 (1 s)** are BCM tasks
      (`bus.send_periodic`, python-can's BCM-backed CyclicSendTask). The kernel's hrtimer sends them at the
      exact period whatever the Python loop's jitter. Each time GatewayCore.step emits one of them, its new
      data goes to the kernel with TX_SETUP + SETTIMER only: the data and the repeat count are renewed, the
      timer's phase is left alone, so the period on the bus stays the kernel's.
    * **Lease, not forever:** every task runs with count = BCM_LEASE_PERIODS, ival1 = period, ival2 = 0, so
      the kernel sends at most that many more frames after the last renewal and then stops. A gateway that
      hangs but stays alive (SIGSTOP, a stuck loop) stops announcing a stale ACTIVE state and a stale DTC
      list within 3 periods instead of lying to the display for ever; a gateway process that dies has its
      BCM socket closed by the kernel, which deletes the tasks at once. If the loop was so late that the
      lease may have run out, the next update restarts the timer (STARTTIMER, which also sends at once).
    * **A DM1 whose content changed** is restarted with STARTTIMER, i.e. sent at once (J1939-73: DM1 on
      change) and the 1 s period counted from then, as GatewayCore schedules it. While two or more DTCs need
      TP BAM, the single-frame task is deleted (the kernel must not repeat a DM1 that is no longer true)
      and the BAM frames go out from the loop as GatewayCore times them.
    * **The valve setpoints (10 ms) are NOT BCM tasks.** Each carries a fresh rolling counter and CRC and is
      the decision of one cycle. A kernel repeat of the last frame is either a replay (same counter: a
      conforming valve controller rejects it, so it gains nothing) or, on a valve controller that does not
      check the counter, a moving command kept alive by a process that no longer computes: exactly what
      the 100 ms setpoint timeout of deploy/VALVE_CONTRACT.md exists to catch, and a BCM repeat would
      defeat it. A pre-built tail of neutral frames would turn every late cycle into a neutral pulse and
      a counter clash (a jerk) and make a hung gateway look alive. So the loop sends them, and when it
      stops, they stop, and the valve controller's own timeout takes the valves to neutral.

    The gateway's own raw socket receives what the BCM socket sends (loopback between sockets): those
    echoes are recognised here (same id, data we gave the kernel), kept out of GatewayCore, counted as
    sent and written to the frame log as Tx at the cycle that sees them.
    """

    def __init__(self, bus: can.BusABC, periods_s: dict[int, float], dm1_id: int, bam_ids: tuple[int, ...],
                 lease_periods: int = BCM_LEASE_PERIODS) -> None:
        from can.interfaces.socketcan import constants as bcm_c
        from can.interfaces.socketcan import socketcan as bcm_s

        self._c, self._s = bcm_c, bcm_s
        self.bus = bus
        self.periods_s = dict(periods_s)
        self.dm1_id = dm1_id
        self.bam_ids = frozenset(bam_ids)
        self.lease = lease_periods
        self.tasks: dict[int, can.broadcastmanager.CyclicSendTaskABC] = {}
        self.data: dict[int, bytes] = {}
        self.renewed_s: dict[int, float] = {}
        self.recent: dict[int, tuple[bytes, ...]] = {}
        """Data the kernel may be sending or have sent lately, per id (to recognise the loopback echoes)."""

    def owns(self, frame: Frame) -> bool:
        """True for frames this sender takes over (the periodic ids; the BAM ids only stop the DM1 task)."""
        return frame.arbitration_id in self.periods_s

    def is_echo(self, arbitration_id: int, data: bytes) -> bool:
        """True when a received frame is the loopback of a frame the kernel sent for one of our tasks."""
        recent = self.recent.get(arbitration_id)
        return recent is not None and data in recent

    def _message(self, frame: Frame) -> can.Message:
        return can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=True)

    def _setup(self, task: can.broadcastmanager.CyclicSendTaskABC, frame: Frame, period_s: float,
               start: bool) -> None:
        """TX_SETUP: new data, count = lease, ival1 = period, ival2 = 0; STARTTIMER (send now) only if start."""
        c, s = self._c, self._s
        flags = c.SETTIMER | (c.STARTTIMER if start else 0)
        sec = int(period_s)
        usec = int(round((period_s - sec) * 1e6))
        header = s.build_bcm_header(c.CAN_BCM_TX_SETUP, flags, self.lease, sec, usec, 0, 0,
                                    task.task_id, 1)  # type: ignore[attr-defined]
        s.send_bcm(task.bcm_socket, header + s.build_can_frame(self._message(frame)))  # type: ignore[attr-defined]

    def _remember(self, arbitration_id: int, data: bytes) -> None:
        self.recent[arbitration_id] = (data, *self.recent.get(arbitration_id, ())[:2])

    def submit(self, now_s: float, frame: Frame) -> None:
        """Hand one periodic frame (as GatewayCore emitted it) to the kernel; may raise can.CanError."""
        fid = frame.arbitration_id
        period = self.periods_s[fid]
        self._remember(fid, frame.data)
        task = self.tasks.get(fid)
        if task is None:
            # python-can: TX_SETUP with SETTIMER|STARTTIMER (sent at once), count, ival1 = period, ival2 = 0
            self.tasks[fid] = self.bus.send_periodic(self._message(frame), period,
                                                     duration=(self.lease + 0.5) * period)
        else:
            changed_dm1 = fid == self.dm1_id and frame.data != self.data.get(fid)
            lapsed = now_s - self.renewed_s.get(fid, now_s) >= (self.lease - 1) * period
            self._setup(task, frame, period, start=changed_dm1 or lapsed)
        self.data[fid] = frame.data
        self.renewed_s[fid] = now_s

    def bam_started(self) -> None:
        """DM1 went multi-frame: stop the single-frame DM1 task (it would repeat a DM1 that is no longer true)."""
        self.stop_task(self.dm1_id)

    def stop_task(self, arbitration_id: int) -> None:
        """Delete one task in the kernel (TX_DELETE)."""
        task = self.tasks.pop(arbitration_id, None)
        self.data.pop(arbitration_id, None)
        if task is not None:
            try:
                task.stop()
            except can.CanError:
                pass

    def stop(self) -> None:
        """Delete every task (the kernel also does this when the process's BCM socket closes)."""
        for fid in list(self.tasks):
            self.stop_task(fid)


def bcm_wanted(bus: can.BusABC, setting: str | None = None) -> bool:
    """Whether to use the broadcast manager: LP19_GATEWAY_BCM=0/1, else only when the bus is SocketCAN."""
    value = (os.environ.get(BCM_ENV, "auto") if setting is None else setting).strip().lower()
    if value in ("0", "no", "off", "false"):
        return False
    is_socketcan = type(bus).__name__ == "SocketcanBus"
    if value in ("1", "yes", "on", "true"):
        if not is_socketcan:
            raise InputError(BCM_ENV, None, f"the broadcast manager needs SocketCAN, not {type(bus).__name__}")
        return True
    return is_socketcan


def make_bcm(core: GatewayCore, bus: can.BusABC) -> BcmPeriodic:
    """The broadcast-manager sender for this core's status, counters and DM1 ids and periods."""
    ids, lp = core.db.ids, core.config.loop
    return BcmPeriodic(bus, {ids["GatewayStatus"]: lp.status_period_s, ids["GatewayCounters"]: lp.counters_period_s,
                             ids["DM1"]: lp.dm1_period_s}, dm1_id=ids["DM1"],
                       bam_ids=(ids["TP_CM_BAM"], ids["TP_DT"]))


def send_cycle(bus: can.BusABC, frames: list[Frame], stats: LoopStats, now_s: float,
               bcm: BcmPeriodic | None) -> list[Frame]:
    """Send one cycle's frames in order: periodic ones to the BCM, the rest directly; returns the direct ones."""
    if bcm is None:
        send_frames(bus, frames, stats)
        return frames
    direct: list[Frame] = []
    for f in frames:
        if bcm.owns(f):
            try:
                bcm.submit(now_s, f)
            except can.CanError:
                stats.send_errors += 1
            continue
        if f.arbitration_id in bcm.bam_ids:
            bcm.bam_started()
        send_frames(bus, [f], stats)
        direct.append(f)
    return direct


def run_realtime(core: GatewayCore, bus: can.BusABC, *, log: FrameLog | None = None,
                 duration_s: float | None = None, should_stop: Callable[[], bool] = lambda: False,
                 on_cycle: Callable[[GatewayCore], None] | None = None,
                 clock: Callable[[], float] = time.monotonic, keep_periods: int = 100_000,
                 bcm: bool | None = None) -> LoopStats:
    """Run the gateway at its fixed cycle until duration_s has passed or should_stop() is true.

    bcm: None decides by bcm_wanted() (SocketCAN and LP19_GATEWAY_BCM); True/False force it.
    """
    cycle = core.config.loop.cycle_s
    stats = LoopStats()
    use_bcm = bcm_wanted(bus) if bcm is None else bcm
    periodic = make_bcm(core, bus) if use_bcm else None
    systemd = SystemdNotifier()
    ping_every = watchdog_every_cycles(cycle)
    status_every = max(1, round(1.0 / cycle))
    last_status = ""
    freeze_heap()
    systemd.notify("READY=1")
    start = clock()
    deadline = start
    last = None
    try:
        while not should_stop() and (duration_s is None or clock() - start < duration_s):
            now = clock()
            wall_offset = time.time() - now     # receive stamps are the interface's (wall clock): onto now's clock
            if last is not None and len(stats.periods_s) < keep_periods:
                stats.periods_s.append(now - last)
            last = now
            received = []
            for _ in range(MAX_FRAMES_PER_CYCLE):
                msg = bus.recv(timeout=0.0)
                if msg is None:
                    break
                if msg.is_error_frame or msg.is_remote_frame:
                    continue
                if periodic is not None and msg.is_extended_id and periodic.is_echo(msg.arbitration_id,
                                                                                     bytes(msg.data)):
                    stats.bcm_frames += 1
                    stats.frames_out += 1
                    if log is not None:
                        log.write(msg.timestamp, msg.arbitration_id, bytes(msg.data), True, False)
                    continue
                received.append((msg.arbitration_id, bytes(msg.data), msg.is_extended_id,
                                 (msg.timestamp or now + wall_offset) - wall_offset))
                if log is not None:
                    log.write(msg.timestamp, msg.arbitration_id, bytes(msg.data), msg.is_extended_id, True)
            stats.frames_in += len(received)
            out = core.step(now, received)
            if periodic is not None and periodic.tasks and not core.claim.on_preferred:
                periodic.stop()   # the address is lost: the kernel must not go on sending from it (J1939-81)
            sent = send_cycle(bus, out, stats, now, periodic)
            if log is not None:
                for f in sent:          # at the cycle's time, so that a replay gives each reading the same age
                    log.write(now + wall_offset, f.arbitration_id, f.data, True, False)
                if log.failed is not None and Fault.LOG_FAILED not in core.advisories:
                    core.advisories.add(Fault.LOG_FAILED)
            stats.cycles += 1
            if stats.cycles % ping_every == 0:
                systemd.notify("WATCHDOG=1")
            if stats.cycles % status_every == 0:
                text = status_text(core)
                if text != last_status:
                    last_status = text
                    systemd.notify(f"STATUS={text}")
            if on_cycle is not None:
                on_cycle(core)
            deadline += cycle
            pause = deadline - clock()
            if pause > 0:
                time.sleep(pause)
            elif pause < -cycle:
                stats.overruns += 1
                deadline = clock()
    finally:
        systemd.notify("STOPPING=1")
        if periodic is not None:
            periodic.stop()
    return stats
