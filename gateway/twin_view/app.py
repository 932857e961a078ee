"""The shell of `gateway twin` and `gateway bench --twin`: a source, the hub, the server, started and stopped.

Viewer puts them together for any source (bus reader, log player, bench tap); run_twin and run_bench_twin are
what the command line calls (gateway.cli imports this module only for those two commands).
"""

from __future__ import annotations

import argparse
import dataclasses
import secrets
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from ..config import GatewayConfig, load_config
from ..errors import InputError
from ..kinematics import Machine, load_machine
from .hub import DEFAULT_RATE_HZ, Hub
from .model import TwinModel, scene
from .server import TwinServer, is_loopback
from .sources import BenchTap, LiveSource, ReplayError, ReplayPlayer


class Viewer:
    """A running view: its source feeding the hub, the publisher, and the HTTP server on its own thread."""

    def __init__(self, machine: Machine, config: GatewayConfig, make_source: Callable[[Hub], Any], *,
                 bind: str = "127.0.0.1", port: int = 0, token: str | None = None,
                 rate_hz: float = DEFAULT_RATE_HZ) -> None:
        self.hub = Hub(TwinModel(machine, config), rate_hz=rate_hz)
        self.source = make_source(self.hub)
        self.hub.source_status = self.source.status
        self.server = TwinServer(bind, port, self.hub, scene(machine), token=token,
                                 control=getattr(self.source, "control", None))
        self._thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="twin-http", daemon=True)

    @property
    def url(self) -> str:
        """Where the page is (with the token when one is needed)."""
        return self.server.url()

    def start(self) -> "Viewer":
        """Start the source, the publisher and the server."""
        self.source.start()
        self.hub.start()
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving, publishing and reading (in that order: no page waits on a stopped source)."""
        self.server.shutdown()
        self.server.server_close()
        self.hub.stop()
        self.source.stop()


def _listen_error(args: argparse.Namespace, exc: OSError) -> InputError:
    """The one-line error for an address or port the viewer cannot listen on."""
    return InputError(f"--bind {args.bind} --port {args.port}", None, f"cannot listen there: {exc.strerror or exc}")


def _token(args: argparse.Namespace) -> tuple[str | None, bool]:
    """The access token: --token, or one generated for a non-loopback bind; (token, generated)."""
    if args.token is not None:
        if len(args.token) < 8:
            raise InputError("--token", None, "must be at least 8 characters")
        return args.token, False
    if is_loopback(args.bind):
        return None, False
    return secrets.token_urlsafe(18), True


def _announce(viewer: Viewer, what: str, generated: bool) -> None:
    """Print where the view is, and the token when one was generated."""
    print(f"gateway twin: {what}; the view is at {viewer.url}", file=sys.stderr, flush=True)
    if generated:
        print(f"gateway twin: access token {viewer.server.token} (generated; every request and the stream need it)",
              file=sys.stderr, flush=True)


def _wait(duration_s: float | None, until: Callable[[], bool] = lambda: False) -> None:
    """Block until SIGINT/SIGTERM, duration_s, or until() is true."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    end = None if duration_s is None else time.monotonic() + duration_s
    while not stop.is_set() and not until() and (end is None or time.monotonic() < end):
        stop.wait(0.1 if end is None else max(0.0, min(0.1, end - time.monotonic())))


def run_twin(args: argparse.Namespace) -> int:
    """`gateway twin`: follow a bus or play a log, serve the view until stopped (or --duration)."""
    from .. import runtime

    cfg = load_config(args.config)
    machine = load_machine(args.geometry or cfg.machine_file)
    token, generated = _token(args)
    bus = None
    if args.replay is not None:
        path = Path(args.replay)
        if not path.is_file():
            raise InputError(f"--replay {args.replay}", None, "no such file")
        try:
            from ..replay import read_log

            frames = read_log(str(path))
        except (OSError, ValueError) as exc:
            raise InputError(f"--replay {args.replay}", None, f"cannot read it as a frame log: {exc}") from None
        if not frames:
            raise InputError(f"--replay {args.replay}", None, "no frames in it")

        def make_source(hub: Hub) -> Any:
            """The log player (a bad --speed or --start is one line, exit 2)."""
            try:
                return ReplayPlayer(frames, hub, path.name, speed=args.speed, start_s=args.start,
                                    paused=args.paused)
            except ReplayError as exc:
                raise InputError("--speed/--start", None, str(exc)) from None

        what = f"playing {path} at {args.speed:g}x" + (" (paused)" if args.paused else "")
    else:
        bus_cfg = dataclasses.replace(cfg.bus, **{k: v for k, v in (
            ("interface", args.interface), ("channel", args.channel), ("bitrate", args.bitrate)) if v is not None})
        bus = runtime.open_bus(bus_cfg)
        description = f"{bus_cfg.interface or '(python-can config)'} {bus_cfg.channel or ''}".strip()

        def make_source(hub: Hub) -> Any:
            """The bus reader."""
            return LiveSource(bus, hub, description)

        what = f"following {description} (read only: nothing is sent)"
    try:
        try:
            viewer = Viewer(machine, cfg, make_source, bind=args.bind, port=args.port, token=token,
                            rate_hz=args.rate)
        except OSError as exc:
            raise _listen_error(args, exc) from None
        viewer.start()
        _announce(viewer, what, generated)
        try:
            _wait(args.duration)
        finally:
            viewer.stop()
    finally:
        if bus is not None:
            bus.shutdown()
    return 0


def start_bench_viewer(args: argparse.Namespace) -> Viewer:
    """`gateway bench --twin [PORT]`: the view served on 127.0.0.1:PORT, fed by the bench's tap (viewer.source)."""
    try:
        viewer = Viewer(load_machine(args.geometry), GatewayConfig(), BenchTap, port=args.twin)
    except OSError as exc:
        raise _listen_error(argparse.Namespace(bind="127.0.0.1", port=args.twin), exc) from None
    viewer.start()
    _announce(viewer, "gateway bench in real time", False)
    return viewer
