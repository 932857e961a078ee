"""The learned file: what the coordinator learned of the valves (gateway.adaptation) kept across restarts.

`gateway run` reads it at start (config `learned_file`), so a machine's gateway starts each day with the valves
it learned the day before, and writes it when the coordinator has taken newly learned valves at rest, at most
every SAVE_EVERY_S, and at stop. It is the calibration format (gateway.calibration: `[valves.<section>.<direction>]
gain`, `deadband_permille`), so an engineer can read it and `gateway validate --calibration` can judge it.

Nothing unsafe follows from a bad file: one that does not parse, leaves a bound, or lies beyond the twin's
tolerances is named in an error line and not used (the coordinator then learns from the calibration's or the
machine file's valves, as with no file); one that cannot be written stops the writing with one error line, never
the loop. Writes are atomic (a temporary file in the same folder, fsync, rename), so a power cut leaves the old
file or the new one. File I/O only here: the core takes the loaded Calibration and stays pure.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

from .actuators import NAMES
from .calibration import Calibration, Side, calibration_toml, load_calibration
from .core import GatewayCore
from .errors import ConfigError

LOG = logging.getLogger("gateway")
SAVE_EVERY_S = 60.0
"""At most one write a minute (a flash medium's wear), and one at stop."""
FILE_MODE = 0o640


def load(path: str | None) -> Calibration | None:
    """The learned valves of an earlier run, or None (no path, no file yet, or a bad one: named in an error line)."""
    if path is None:
        return None
    if not Path(path).exists():
        LOG.info("learned file %s: none yet, the coordinator learns from its starting valves", path)
        return None
    try:
        cal = load_calibration(path)
    except ConfigError as exc:
        LOG.error("%s: not used, the coordinator learns from its starting valves again", exc)
        return None
    LOG.info("learned file %s: the coordinator starts from the valves learned before", path)
    return cal


def as_calibration(core: GatewayCore, source: str) -> Calibration:
    """What the core's learners hold now, as a calibration (valves only)."""
    from .adaptation import learned_sides

    valves = tuple(tuple(Side(g, d) for g, d in sides) for sides in learned_sides(core.learners))
    assert len(valves) == len(NAMES)
    return Calibration(source=source, valves=valves)


def write(path: str | Path, cal: Calibration) -> None:
    """Write atomically (temporary file, fsync, rename) with FILE_MODE; OSError on failure."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    text = calibration_toml(cal, "written by gateway run: the valves its coordinator learned (gateway.adaptation)")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, FILE_MODE)
    try:
        os.write(fd, text.encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


class Saver:
    """Writes the learned file when the core took newly learned valves, at most every SAVE_EVERY_S; `flush` at stop."""

    def __init__(self, path: str | None, clock=time.monotonic) -> None:
        self.path = path
        self.clock = clock
        self.saved_version: int | None = None
        self.saved_at = -SAVE_EVERY_S
        self.failed: str | None = None
        """Why the writing stopped (None while it works)."""

    def tick(self, core: GatewayCore, force: bool = False) -> bool:
        """Write if due; True if it wrote."""
        if self.path is None or self.failed is not None or not core.learners:
            return False
        if self.saved_version is None:                  # the start: what it started from is on file already
            self.saved_version = core.learned_version
        if core.learned_version == self.saved_version:
            return False
        now = self.clock()
        if not force and now - self.saved_at < SAVE_EVERY_S:
            return False
        try:
            write(self.path, as_calibration(core, self.path))
        except OSError as exc:
            self.failed = str(exc)
            LOG.error("learned file %s: cannot write (%s); no more attempts until restart", self.path, exc)
            return False
        self.saved_version, self.saved_at = core.learned_version, now
        return True

    def flush(self, core: GatewayCore) -> bool:
        """The last write, at stop."""
        return self.tick(core, force=True)


__all__ = ["FILE_MODE", "SAVE_EVERY_S", "Saver", "as_calibration", "load", "write"]
