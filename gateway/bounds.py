"""Hard bounds of every safety-relevant setting: the range no configuration file can leave, with the reason.

A bound is data beside the dataclass it bounds (safety.LIMIT_BOUNDS, estimator.BOUNDS, coordinator.BOUNDS,
config.LOOP_BOUNDS). A bound stated in periods of a message (``per="BJM1"``) is resolved once at load from
the DBC's GenMsgCycleTime, the way opendbc's safety derives its lag limits from each message's frequency: a
timeout means "so many missed periods", whatever the period is.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from .errors import ConfigError


@dataclass(frozen=True)
class Bound:
    """lo <= value <= hi, in the field's unit, or in periods of message ``per``; ``why`` says where it comes from."""

    lo: float
    hi: float
    why: str
    per: str | None = None

    def resolve(self, periods_s: Mapping[str, float]) -> tuple[float, float]:
        """(lo, hi) in the field's own unit."""
        if self.per is None:
            return self.lo, self.hi
        p = periods_s[self.per]
        return self.lo * p, self.hi * p

    def text(self, periods_s: Mapping[str, float]) -> str:
        lo, hi = self.resolve(periods_s)
        per = f" ({self.lo:g}..{self.hi:g} periods of {self.per}, {periods_s[self.per] * 1e3:g} ms)" if self.per else ""
        return f"{lo:g}..{hi:g}{per}"


@functools.lru_cache(maxsize=1)
def message_periods_s() -> Mapping[str, float]:
    """Every cyclic message's period (s) from the packaged DBC's GenMsgCycleTime."""
    import cantools

    from dbc import DBC_PATH

    db = cantools.database.load_file(str(DBC_PATH))
    return {m.name: m.cycle_time / 1000.0 for m in db.messages if m.cycle_time}


def period_s(message: str) -> float:
    """One cyclic message's period (s) from the DBC."""
    return message_periods_s()[message]


def dbc_period(*messages: str) -> Callable[[], float]:
    """A dataclass default_factory: the longest DBC period of these messages, read when a default is needed."""
    return functools.partial(_longest_period_s, messages)


def _longest_period_s(messages: tuple[str, ...]) -> float:
    return max(period_s(m) for m in messages)


def check(obj: Any, bounds: Mapping[str, Bound], section: str, source: str,
          periods_s: Mapping[str, float] | None = None) -> None:
    """Raise ConfigError naming section.field, its value and its range for the first value out of bounds."""
    periods = message_periods_s() if periods_s is None else periods_s
    names = {f.name for f in dataclasses.fields(obj)}
    for name, b in bounds.items():
        if name not in names:
            raise KeyError(f"bound for unknown field {section}.{name}")
        value = getattr(obj, name)
        lo, hi = b.resolve(periods)
        if not lo - 1e-12 <= value <= hi + 1e-12:
            raise ConfigError(source, f"{section}.{name}", f"{value:g} is outside {b.text(periods)}: {b.why}")


def table_markdown(sections: Mapping[str, tuple[Any, Mapping[str, Bound]]],
                   periods_s: Mapping[str, float] | None = None) -> str:
    """Markdown table of every bounded field: default, range and reason (for docs/faults.md)."""
    periods = message_periods_s() if periods_s is None else periods_s
    lines = ["| setting | default | allowed | why |", "|---|---:|---|---|"]
    for section, (default, bounds) in sections.items():
        for name, b in bounds.items():
            lines.append(f"| `{section}.{name}` | {getattr(default, name):g} | {b.text(periods)} | {b.why} |")
    return "\n".join(lines) + "\n"
