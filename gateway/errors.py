"""Input errors that name their source: the CLI turns them into one clear line and exit code 2."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any


class InputError(Exception):
    """A bad file, field, argument or frame: the message names where and what was wrong."""

    exit_code = 2

    def __init__(self, source: str, field: str | None, problem: str) -> None:
        self.source = source
        self.field = field
        self.problem = problem
        where = f"{source}: {field}" if field else source
        super().__init__(f"{where}: {problem}")


class BusUnavailable(InputError):
    """The CAN bus could not be opened (the interface not up yet, a transient error): exit 75 (EX_TEMPFAIL),
    which the systemd unit restarts, unlike a bad input (2)."""

    exit_code = 75


class ConfigError(InputError):
    """A machine or gateway configuration file (TOML) that cannot be used."""


def require_plotting(what: str) -> None:
    """Raise InputError (exit 2) naming the option when matplotlib, the optional `plots` extra, is missing."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise InputError(what, None, "plots need matplotlib, which the crane's install leaves out: "
                                     "pip install 'lp19-gateway[plots]' (make bench does), or run without "
                                     "plots") from None


class WorkspaceError(ValueError):
    """A requested CGD position or motion the mechanism cannot realise (out of reach, singular)."""


def parse_toml(text: str, source: str) -> dict[str, Any]:
    """Parse TOML text, raising ConfigError naming the source when it is not valid TOML."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, None, f"not valid TOML: {exc}") from None


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read and parse a TOML file, raising ConfigError naming the file when it is missing, unreadable or bad."""
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(source, None, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(source, None, f"cannot read: {exc}") from None
    return parse_toml(text, source)
