"""Where the view's frames come from: a live bus, a recorded log played back, or the bench feeding it directly.

Each source only reads: the bus reader opens the bus and calls recv(), never send(); the player reads a file.
Each runs on its own thread and hands frames to the hub (Hub.feed), which never blocks on a page.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from ..replay import LoggedFrame, read_log
from .hub import Hub

RECV_TIMEOUT_S = 0.1
PLAYER_TICK_S = 0.01
"""The player wakes at least this often while playing (frames are fed in batches between wakes)."""
MIN_SPEED, MAX_SPEED = 0.05, 64.0
TIMESTAMP_SKEW_S = 60.0
"""A bus timestamp within this of the host clock is taken as the frame's arrival time (virtual, socketcan);
otherwise (an interface with its own time base) the time the viewer received it."""


class LiveSource:
    """Follows a python-can bus: every frame received goes to the hub, stamped with its bus time."""

    def __init__(self, bus: Any, hub: Hub, description: str) -> None:
        self.bus = bus
        self.hub = hub
        self.description = description
        self.frames = 0
        self.errors = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="twin-bus-reader", daemon=True)

    def _run(self) -> None:
        """The reader loop: recv, feed, repeat; error frames counted and left out."""
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=RECV_TIMEOUT_S)
            except Exception:            # a bus that went away: count it, back off, keep the view up
                self.errors += 1
                self._stop.wait(0.5)
                continue
            if msg is None:
                continue
            if msg.is_error_frame or msg.is_remote_frame:
                self.errors += msg.is_error_frame
                continue
            now = time.time()
            stamp = msg.timestamp if abs(msg.timestamp - now) < TIMESTAMP_SKEW_S else now
            self.frames += 1
            self.hub.feed(msg.timestamp, msg.arbitration_id, bytes(msg.data), msg.is_extended_id, stamp)

    def status(self) -> dict[str, Any]:
        """What the page shows about the source."""
        return {"kind": "live", "bus": self.description, "frames": self.frames, "errors": self.errors}

    def start(self) -> None:
        """Start reading."""
        self._thread.start()

    def stop(self) -> None:
        """Stop reading (the caller shuts the bus down)."""
        self._stop.set()
        self._thread.join(timeout=2.0)


class ReplayError(ValueError):
    """A playback request that does not make sense (a seek outside the log, a speed out of range)."""


class ReplayPlayer:
    """Plays a recorded log into the hub at its own pace x speed, with pause, play, seek and speed changes."""

    def __init__(self, frames: list[LoggedFrame], hub: Hub, name: str, *, speed: float = 1.0,
                 start_s: float = 0.0, paused: bool = False) -> None:
        if not frames:
            raise ReplayError(f"{name}: no frames to play")
        self.frames = frames
        self.hub = hub
        self.name = name
        self.t0 = frames[0][0]
        self.t_end = frames[-1][0]
        self._cond = threading.Condition()
        self._idx = 0
        self._speed = self._check_speed(speed)
        self._paused = paused
        self._pos = self.t0
        self._origin = (time.monotonic(), self.t0)
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="twin-player", daemon=True)
        if start_s:
            self.seek(start_s)

    @classmethod
    def from_file(cls, path: str, hub: Hub, **kw: Any) -> "ReplayPlayer":
        """A player for a candump, ASC or BLF log (gateway.replay.read_log)."""
        return cls(read_log(path), hub, Path(path).name, **kw)

    @staticmethod
    def _check_speed(speed: float) -> float:
        """A playback speed in [MIN_SPEED, MAX_SPEED]."""
        if not MIN_SPEED <= speed <= MAX_SPEED:
            raise ReplayError(f"speed {speed:g}: expected {MIN_SPEED:g} .. {MAX_SPEED:g}")
        return float(speed)

    def _now_log(self) -> float:
        """The log time playback has reached (under the lock)."""
        if self._paused:
            return self._pos
        mono, log_t = self._origin
        return min(log_t + (time.monotonic() - mono) * self._speed, self.t_end)

    def _batch(self, until: float, wall_of: Any) -> list[tuple[float, int, bytes, bool, float]]:
        """The frames up to log time `until` from the current index, each with its wall time (under the lock)."""
        out = []
        frames, i = self.frames, self._idx
        while i < len(frames) and frames[i][0] <= until:
            t, aid, data, ext, _ = frames[i]
            out.append((t, aid, data, ext, wall_of(t)))
            i += 1
        self._idx = i
        return out

    def _run(self) -> None:
        """Feed what is due, sleep until the next frame is (or a control wakes the player)."""
        while True:
            with self._cond:
                while self._paused and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                now_log = self._now_log()
                mono, log_t = self._origin
                wall0 = time.time() - (time.monotonic() - mono)
                speed = self._speed
                batch = self._batch(now_log, lambda t: wall0 + (t - log_t) / speed)
                if self._idx >= len(self.frames):
                    self._pos, self._paused = self.t_end, True
                wait = PLAYER_TICK_S
                if self._idx < len(self.frames):
                    wait = min(PLAYER_TICK_S, max(0.0, (self.frames[self._idx][0] - now_log) / speed))
            if batch:
                self.hub.feed_many(batch)
            with self._cond:
                if not self._paused and not self._stop and wait > 0:
                    self._cond.wait(wait)

    def pause(self) -> None:
        """Hold playback where it is."""
        with self._cond:
            if not self._paused:
                self._pos = self._now_log()
                self._paused = True
            self._cond.notify_all()
        self.hub.touch()

    def play(self) -> None:
        """Go on from where playback is (from the start again after the end)."""
        with self._cond:
            if self._idx >= len(self.frames):
                self._seek_locked(self.t0)
            if self._paused:
                self._origin = (time.monotonic(), self._pos)
                self._paused = False
            self._cond.notify_all()
        self.hub.touch()

    def set_speed(self, speed: float) -> None:
        """Play at speed x the log's own pace from now on."""
        speed = self._check_speed(speed)
        with self._cond:
            pos = self._now_log()
            self._speed = speed
            self._pos = pos
            self._origin = (time.monotonic(), pos)
            self._cond.notify_all()
        self.hub.touch()

    def seek(self, t_s: float) -> None:
        """Jump to log time t_s (from the log's start): back means the view restarts and fast-forwards."""
        if not 0.0 <= t_s <= self.t_end - self.t0:
            raise ReplayError(f"seek {t_s:g} s: the log runs 0 .. {self.t_end - self.t0:.3f} s")
        with self._cond:
            self._seek_locked(self.t0 + t_s)
            self._cond.notify_all()

    def _seek_locked(self, target: float) -> None:
        """Move the view to log time target (under the lock)."""
        if self._idx and target < self.frames[self._idx - 1][0]:
            self.hub.reset()
            self._idx = 0
        now = time.time()
        self.hub.feed_many(self._batch(target, lambda t: now))
        self._pos = target
        self._origin = (time.monotonic(), target)

    def status(self) -> dict[str, Any]:
        """Playback position and controls, for the page."""
        with self._cond:
            pos = self._now_log()
            return {"kind": "replay", "log": self.name, "t_s": round(pos - self.t0, 3),
                    "duration_s": round(self.t_end - self.t0, 3), "paused": self._paused, "speed": self._speed,
                    "ended": self._idx >= len(self.frames)}

    def control(self, request: dict[str, Any]) -> dict[str, Any]:
        """Apply one playback request {"action": pause|play|seek|speed, "t_s" | "speed"}; ReplayError if bad."""
        action = request.get("action")
        if action == "pause":
            self.pause()
        elif action == "play":
            self.play()
        elif action in ("seek", "speed"):
            key = "t_s" if action == "seek" else "speed"
            value = request.get(key)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ReplayError(f"{action}: field {key!r} must be a number, got {value!r}")
            (self.seek if action == "seek" else self.set_speed)(float(value))
        else:
            raise ReplayError(f"field 'action' must be one of pause, play, seek, speed; got {action!r}")
        return self.status()

    def start(self) -> None:
        """Start playing (or wait, paused)."""
        self._thread.start()

    def stop(self) -> None:
        """Stop the player thread."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join(timeout=2.0)


class BenchTap:
    """The bench's hook: `gateway bench --twin` calls it with every frame the gateway received and sent."""

    def __init__(self, hub: Hub) -> None:
        self.hub = hub
        self.frames = 0

    def __call__(self, t_s: float, arbitration_id: int, data: bytes, is_extended: bool = True) -> None:
        """One frame of the running session, at its bench time t_s."""
        self.frames += 1
        self.hub.feed(t_s, arbitration_id, data, is_extended, time.time())

    def status(self) -> dict[str, Any]:
        """What the page shows about the source."""
        return {"kind": "bench", "frames": self.frames}

    def start(self) -> None:
        """Nothing to start: the bench calls the tap from its own loop."""

    def stop(self) -> None:
        """Nothing to stop."""
