"""The calibration file (TOML): a machine's identified valve sections, flow lag, pump limit and sensor offsets.

`gateway calibrate` writes it from recorded logs (gateway/calibrate.py, the fit); `gateway run`, `bench`, `replay`
and `validate` load it (`--calibration FILE`, or `calibration_file` in gateway.toml). Like every config file it
is checked at load: unknown keys are refused and every value must lie in its range, each error naming the file,
the dotted field, the value and the range. No scipy here: the crane loads a calibration, it never fits one.

    format = 1
    lag_s = 0.060                       # the rods' first-order flow lag
    [valves.boom.extend]                # per section (gateway.actuators) and direction (extend, retract)
    gain = 0.94                         # flow at full spool relative to the machine file's valve_flow_l_min
    deadband_permille = 90.0            # absolute
    [sensors.boom]
    offset_m = 0.0                      # subtracted from every reading (only where the fit could observe it)
    [pump]
    standard_l_min = 300.0              # the pump limit where the recording reached it (diverter_l_min likewise)

A section or direction left out keeps the machine file's valve (the nominal model). How a calibration is applied
(gateway.core): the coordinator's valve characteristics per section and direction (calibrated_valves) and the
sensor offsets; the plausibility twin keeps the machine file's model (docs/calibration.md says why).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from .actuators import NAMES
from .bounds import Bound
from .errors import ConfigError, read_toml
from .kinematics.geometry import Machine
from .valve import ValveCharacteristic, machine_valves

FORMAT = 1
DIRECTIONS: tuple[str, str] = ("extend", "retract")
SPEED_MODES: tuple[str, str] = ("standard", "diverter")

BOUNDS: Mapping[str, Bound] = {
    "gain": Bound(0.5, 1.5, "a section more than 50 % off the machine file's valve is the wrong valve, not a "
                            "calibration"),
    "deadband_permille": Bound(0.0, 300.0, "a proportional section's deadband: at most 30 % of the spool travel"),
    "lag_s": Bound(0.005, 0.5, "a hydraulic rod's velocity lag (the twin's own lag_s range)"),
    "offset_m": Bound(-0.025, 0.025, "a position sensor's zero offset, at most the 25 mm stroke stop margin (a "
                                     "wrong one cannot drive a rod onto its end stop); beyond it is a mounting "
                                     "fault to fix, not to calibrate away"),
    "pump_l_min": Bound(10.0, 2000.0, "a pump's flow limit, L/min"),
}
"""Hard bounds of every calibrated value (gateway.bounds' Bound: lo, hi, why)."""


@dataclass(frozen=True)
class Side:
    """One direction of one valve section: gain relative to the nominal valve, absolute deadband; None: nominal."""

    gain: float | None = None
    deadband_permille: float | None = None


NOMINAL_SIDE = Side()


@dataclass(frozen=True)
class Calibration:
    """A loaded (or freshly fitted) calibration; every value None is the machine file's nominal one."""

    source: str = "<calibration>"
    """The file it was loaded from, named in every error about it."""
    valves: tuple[tuple[Side, Side], ...] = tuple((NOMINAL_SIDE, NOMINAL_SIDE) for _ in NAMES)
    """Per section in gateway.actuators order: (extend, retract)."""
    lag_s: float | None = None
    """The rods' first-order flow lag (validate's twin; the coordinator has no lag term)."""
    sensor_offsets_m: tuple[float | None, ...] = tuple(None for _ in NAMES)
    """Per sensor: the reading's constant zero offset, subtracted from every reading; None: not identified."""
    pump_l_min: tuple[tuple[str, float], ...] = ()
    """Pump flow limit per speed mode where a recording reached it ((("standard", 300.0),)); empty: none."""
    logs: tuple[str, ...] = ()
    """The recordings it was identified from (informative)."""

    @property
    def has_offsets(self) -> bool:
        """True when any sensor offset is set (the core then corrects the readings)."""
        return any(o is not None and o != 0.0 for o in self.sensor_offsets_m)

    def offsets_m(self) -> tuple[float, ...]:
        """The offsets to subtract, 0.0 where none was identified."""
        return tuple(0.0 if o is None else o for o in self.sensor_offsets_m)

    def pump_capacity_l_min(self, machine: Machine, diverter: bool) -> float:
        """The pump limit of a speed mode: the calibration's where it has one, else the machine file's."""
        return dict(self.pump_l_min).get(SPEED_MODES[int(diverter)], machine.hydraulics.pump_capacity_l_min(diverter))


def side_valve(nominal: ValveCharacteristic, extend: Side, retract: Side) -> ValveCharacteristic:
    """A section's characteristic with each direction's calibrated gain and deadband (nominal where None)."""
    def full(s: Side) -> float:
        return nominal.flow_at_full_l_min * (1.0 if s.gain is None else s.gain)

    def deadband(s: Side) -> float:
        return nominal.deadband_permille if s.deadband_permille is None else s.deadband_permille

    return ValveCharacteristic(full(extend), deadband(extend), nominal.min_flow_l_min,
                               retract_flow_at_full_l_min=full(retract), retract_deadband_permille=deadband(retract))


def calibrated_valves(machine: Machine, calibration: Calibration | None
                      ) -> tuple[ValveCharacteristic, ValveCharacteristic, ValveCharacteristic] | None:
    """The coordinator's valves with a calibration applied; None without one (Coordinator then builds the
    machine file's own, so the uncalibrated path is exactly what it was)."""
    if calibration is None:
        return None
    return tuple(side_valve(v, ext, ret) for v, (ext, ret)  # type: ignore[return-value]
                 in zip(machine_valves(machine), calibration.valves))


def _number(source: str, dotted: str, value: Any, bound: Bound) -> float:
    """A TOML number inside its bound, or ConfigError naming the field, the value and the range."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(source, dotted, f"must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(source, dotted, f"must be finite, got {v}")
    if not bound.lo <= v <= bound.hi:
        raise ConfigError(source, dotted, f"{v:g} is outside {bound.lo:g}..{bound.hi:g}: {bound.why}")
    return v


def _table(source: str, dotted: str, value: Any, known: tuple[str, ...]) -> dict[str, Any]:
    """A TOML table whose keys are all known, or ConfigError naming the first unknown one."""
    if not isinstance(value, dict):
        raise ConfigError(source, dotted, "must be a table")
    for key in value:
        if key not in known:
            where = f"{dotted}.{key}" if dotted else key
            raise ConfigError(source, where, f"unknown key (known: {', '.join(known)})")
    return value


def parse_calibration(data: Mapping[str, Any], source: str) -> Calibration:
    """Build and check a Calibration from parsed TOML."""
    top = _table(source, "", dict(data), ("format", "lag_s", "valves", "sensors", "pump", "logs"))
    fmt = top.get("format")
    if fmt != FORMAT or isinstance(fmt, bool):
        raise ConfigError(source, "format", f"must be {FORMAT} (this gateway's calibration format), got {fmt!r}")
    lag = _number(source, "lag_s", top["lag_s"], BOUNDS["lag_s"]) if "lag_s" in top else None
    valves_in = _table(source, "valves", top.get("valves", {}), NAMES)
    valves = []
    for name in NAMES:
        sides = _table(source, f"valves.{name}", valves_in.get(name, {}), DIRECTIONS)
        pair = []
        for direction in DIRECTIONS:
            where = f"valves.{name}.{direction}"
            t = _table(source, where, sides.get(direction, {}), ("gain", "deadband_permille"))
            pair.append(Side(*(_number(source, f"{where}.{k}", t[k], BOUNDS[k]) if k in t else None
                               for k in ("gain", "deadband_permille"))))
        valves.append(tuple(pair))
    sensors_in = _table(source, "sensors", top.get("sensors", {}), NAMES)
    offsets = []
    for name in NAMES:
        t = _table(source, f"sensors.{name}", sensors_in.get(name, {}), ("offset_m",))
        offsets.append(_number(source, f"sensors.{name}.offset_m", t["offset_m"], BOUNDS["offset_m"])
                       if "offset_m" in t else None)
    pump_in = _table(source, "pump", top.get("pump", {}), tuple(f"{m}_l_min" for m in SPEED_MODES))
    pump = tuple((k.removesuffix("_l_min"), _number(source, f"pump.{k}", v, BOUNDS["pump_l_min"]))
                 for k, v in pump_in.items())
    logs = top.get("logs", [])
    if not isinstance(logs, list) or not all(isinstance(s, str) for s in logs):
        raise ConfigError(source, "logs", f"must be a list of file names, got {logs!r}")
    return Calibration(source, tuple(valves), lag, tuple(offsets), pump, tuple(logs))


def load_calibration(path: str | Path) -> Calibration:
    """Read and check a calibration file; ConfigError (exit code 2) names the file and field when it is bad."""
    return parse_calibration(read_toml(path), str(path))


def value_problem(calibration: Calibration) -> ConfigError | None:
    """A value outside its BOUNDS (or not finite), or None: what the file parser checks, for a calibration built in
    code (the bench's, the learned valves) too."""
    values: list[tuple[str, float | None, str]] = [("lag_s", calibration.lag_s, "lag_s")]
    for name, sides in zip(NAMES, calibration.valves):
        for direction, side in zip(DIRECTIONS, sides):
            values += [(f"valves.{name}.{direction}.gain", side.gain, "gain"),
                       (f"valves.{name}.{direction}.deadband_permille", side.deadband_permille, "deadband_permille")]
    values += [(f"sensors.{n}.offset_m", v, "offset_m") for n, v in zip(NAMES, calibration.sensor_offsets_m)]
    values += [(f"pump.{m}_l_min", v, "pump_l_min") for m, v in calibration.pump_l_min]
    for dotted, v, key in values:
        if v is None:
            continue
        b = BOUNDS[key]
        if not (math.isfinite(v) and b.lo <= v <= b.hi):
            return ConfigError(calibration.source, dotted, f"{v:g} is outside {b.lo:g}..{b.hi:g}: {b.why}")
    return None


def twin_problem(calibration: Calibration, gain_tolerance: float, deadband_tolerance_permille: float,
                 machine: Machine) -> ConfigError | None:
    """A calibrated section farther from the machine file than the plausibility twin's tolerances, or None.

    The twin predicts with the machine file's valve (its independent second channel); a machine whose sections
    lie beyond its tolerances would have it raise NOT_RESPONDING in normal motion, so such a calibration is
    refused with what to change instead.
    """
    for name, nominal, sides in zip(NAMES, machine_valves(machine), calibration.valves):
        for direction, side in zip(DIRECTIONS, sides):
            where = f"valves.{name}.{direction}"
            if side.gain is not None and abs(side.gain - 1.0) > gain_tolerance + 1e-12:
                return ConfigError(calibration.source, f"{where}.gain",
                                   f"{side.gain:g} is {abs(side.gain - 1.0) * 100:.1f} % from the machine file's "
                                   f"valve, beyond the twin's twin.gain_tolerance ({gain_tolerance * 100:g} %): "
                                   "correct the machine file's valve_flow_l_min or widen the tolerance")
            d = side.deadband_permille
            if d is not None and abs(d - nominal.deadband_permille) > deadband_tolerance_permille + 1e-9:
                return ConfigError(calibration.source, f"{where}.deadband_permille",
                                   f"{d:g} is {abs(d - nominal.deadband_permille):.1f} per mille from the machine "
                                   f"file's {nominal.deadband_permille:g}, beyond the twin's "
                                   f"twin.deadband_tolerance_permille ({deadband_tolerance_permille:g}): correct "
                                   "the machine file's valve_deadband_permille or widen the tolerance")
    return None


def _fmt(v: float) -> str:
    return f"{v:.6g}" if abs(v) >= 1e-3 or v == 0.0 else f"{v:.3e}"


def calibration_toml(calibration: Calibration, header: str = "") -> str:
    """The calibration as a TOML file that parse_calibration reads back to the same values (6 significant
    digits); header lines become comments at the top."""
    lines = [f"# {h}" if h else "#" for h in header.splitlines()]
    lines += [f"format = {FORMAT}"]
    if calibration.logs:
        lines.append("logs = [" + ", ".join(_quote(s) for s in calibration.logs) + "]")
    if calibration.lag_s is not None:
        lines.append(f"lag_s = {_fmt(calibration.lag_s)}")
    for name, sides in zip(NAMES, calibration.valves):
        for direction, side in zip(DIRECTIONS, sides):
            if side == NOMINAL_SIDE:
                continue
            lines += ["", f"[valves.{name}.{direction}]"]
            if side.gain is not None:
                lines.append(f"gain = {_fmt(side.gain)}")
            if side.deadband_permille is not None:
                lines.append(f"deadband_permille = {_fmt(side.deadband_permille)}")
    for name, offset in zip(NAMES, calibration.sensor_offsets_m):
        if offset is not None:
            lines += ["", f"[sensors.{name}]", f"offset_m = {_fmt(offset)}"]
    if calibration.pump_l_min:
        lines += ["", "[pump]"] + [f"{m}_l_min = {_fmt(v)}" for m, v in calibration.pump_l_min]
    return "\n".join(lines) + "\n"


def _quote(text: str) -> str:
    """A TOML basic string."""
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


__all__ = ["BOUNDS", "Calibration", "DIRECTIONS", "Side", "calibrated_valves", "calibration_toml",
           "load_calibration", "parse_calibration", "side_valve", "twin_problem", "value_problem"]
