"""The hub between the frame sources and the page streams: one model behind a lock, one publisher, N subscribers.

A source (bus reader, log player, bench tap) calls feed(): the model takes the frame under the lock, nothing
else happens on the source's thread: no JSON, no socket. The publisher thread turns the model into a snapshot
at most `rate_hz` times a second (only when a frame came in, else a keep-alive each second), encodes it once
and appends it to each subscriber's bounded queue; a subscriber that does not keep up loses its oldest events
(counted), never anyone else's, and the source never waits for a page.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from typing import Any, Callable

from .model import TwinModel

DEFAULT_RATE_HZ = 20.0
QUEUE_EVENTS = 64
"""Events a subscriber may fall behind (about 3 s at 20 Hz) before its oldest are dropped."""
KEEPALIVE_S = 1.0


class Subscriber:
    """One page's stream: a bounded queue of encoded events, filled by the publisher, emptied by its thread."""

    def __init__(self, maxlen: int = QUEUE_EVENTS) -> None:
        self._events: deque[bytes] = deque(maxlen=maxlen)
        self._cond = threading.Condition()
        self.dropped = 0
        self.closed = False

    def push(self, event: bytes) -> None:
        """Queue an event; a full queue drops its oldest (a slow page skips, the publisher never waits)."""
        with self._cond:
            if len(self._events) == self._events.maxlen:
                self.dropped += 1
            self._events.append(event)
            self._cond.notify()

    def take(self, timeout_s: float) -> list[bytes]:
        """Every queued event, waiting up to timeout_s for one; [] on timeout or when closed."""
        with self._cond:
            if not self._events and not self.closed:
                self._cond.wait(timeout_s)
            out = list(self._events)
            self._events.clear()
            return out

    def close(self) -> None:
        """Wake the stream's thread so it ends."""
        with self._cond:
            self.closed = True
            self._cond.notify()


class Hub:
    """The model, its lock, the publisher thread and the subscribers."""

    def __init__(self, model: TwinModel, *, rate_hz: float = DEFAULT_RATE_HZ,
                 source_status: Callable[[], dict[str, Any]] | None = None) -> None:
        if not 0.5 <= rate_hz <= 100.0:
            raise ValueError(f"rate_hz {rate_hz}: expected 0.5 .. 100 updates per second")
        self.model = model
        self.rate_hz = rate_hz
        self.source_status = source_status or (lambda: {"kind": "none"})
        self.lock = threading.Lock()
        self._dirty = True
        self._subs: set[Subscriber] = set()
        self._subs_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.seq = 0
        self.latest: bytes = b"{}"
        self.published = 0
        self.publish_s: deque[float] = deque(maxlen=200)

    def feed(self, t_s: float, arbitration_id: int, data: bytes, is_extended: bool = True,
             wall_s: float | None = None) -> None:
        """One frame from a source (its thread): into the model, nothing more."""
        with self.lock:
            self.model.feed(t_s, arbitration_id, data, is_extended, time.time() if wall_s is None else wall_s)
            self._dirty = True

    def feed_many(self, frames: list[tuple[float, int, bytes, bool, float]]) -> None:
        """Frames (t, id, data, extended, wall time) in one go under one lock (a player's batch, a seek)."""
        with self.lock:
            for t, i, d, ext, wall in frames:
                self.model.feed(t, i, d, ext, wall)
            self._dirty = True

    def touch(self) -> None:
        """Something the page shows changed outside the model (the playback paused, sped up): publish it."""
        self._dirty = True

    def reset(self) -> None:
        """Forget everything (a seek back)."""
        with self.lock:
            self.model.reset()
            self._dirty = True

    def history(self) -> list[dict[str, Any]]:
        """The model's plot samples (for /api/history)."""
        with self.lock:
            return self.model.history()

    def subscribe(self) -> Subscriber:
        """A new stream, starting with the latest event."""
        sub = Subscriber()
        sub.push(self._event(self.latest))
        with self._subs_lock:
            self._subs.add(sub)
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        """Forget a stream (its page went away)."""
        with self._subs_lock:
            self._subs.discard(sub)
        sub.close()

    @property
    def subscribers(self) -> int:
        """Open streams."""
        with self._subs_lock:
            return len(self._subs)

    def publish(self) -> bytes:
        """Snapshot the model now, encode it once, queue it to every stream; returns the JSON."""
        with self.lock:
            doc = self.model.snapshot()
            self._dirty = False
        self.seq += 1
        doc["seq"] = self.seq
        doc["wall_s"] = round(time.time(), 6)
        doc["source"] = self.source_status()
        doc["rate_hz"] = self.rate_hz
        doc["subscribers"] = self.subscribers
        data = json.dumps(doc, allow_nan=False, separators=(",", ":")).encode()
        self.latest = data
        self.published += 1
        event = self._event(data)
        with self._subs_lock:
            subs = list(self._subs)
        for s in subs:
            s.push(event)
        return data

    def _event(self, data: bytes) -> bytes:
        """One server-sent event carrying a snapshot (id = its seq)."""
        return b"event: state\nid: " + str(self.seq).encode() + b"\ndata: " + data + b"\n\n"

    def _run(self) -> None:
        """The publisher: at rate_hz when frames came in, else a keep-alive snapshot each KEEPALIVE_S."""
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        last_pub = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self._dirty or now - last_pub >= KEEPALIVE_S:
                t0 = time.perf_counter()
                self.publish()
                self.publish_s.append(time.perf_counter() - t0)
                last_pub = now
            next_t += period
            if next_t < now:
                next_t = now + period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def start(self) -> None:
        """Start the publisher thread."""
        self.publish()
        self._thread = threading.Thread(target=self._run, name="twin-publisher", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop publishing and end every stream."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self._subs_lock:
            subs, self._subs = list(self._subs), set()
        for s in subs:
            s.close()
