"""Input errors that name their source: the CLI turns them into one clear line and exit code 2."""

from __future__ import annotations


class InputError(Exception):
    """A bad file, field, argument or frame: the message names where and what was wrong."""

    exit_code = 2

    def __init__(self, source: str, field: str | None, problem: str) -> None:
        self.source = source
        self.field = field
        self.problem = problem
        where = f"{source}: {field}" if field else source
        super().__init__(f"{where}: {problem}")


class ConfigError(InputError):
    """A machine or gateway configuration file (TOML) that cannot be used."""


class WorkspaceError(ValueError):
    """A requested CGD position or motion the mechanism cannot realise (out of reach, singular)."""
