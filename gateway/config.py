"""The gateway's configuration file (TOML): bus, addresses, loop timing, buttons, and every limit as data.

Each section maps onto a frozen dataclass of the module that owns it (CoordinatorConfig, EstimatorConfig,
safety Limits). Unknown keys are refused so a typo never silently leaves a default in force; every error
names the file and the dotted field. deploy/gateway.example.toml lists every field with a comment.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, TypeVar

from . import bounds
from .actuators import ACTUATORS
from .adaptation import BOUNDS as ADAPT_BOUNDS
from .adaptation import AdaptConfig
from .answers import NetworkConfig
from .bounds import Bound, dbc_period
from .calibration import Calibration, load_calibration, twin_problem, value_problem
from .codec import GatewayDatabase
from .protocol import JOYSTICK_FULL, NEUTRAL_BAND_RAW, VALVE_PROFILES
from .coordinator import BOUNDS as COORDINATION_BOUNDS
from .coordinator import CoordinatorConfig
from .errors import ConfigError, read_toml
from .estimator import BOUNDS as ESTIMATOR_BOUNDS
from .estimator import EstimatorConfig
from .plausibility import BOUNDS as TWIN_BOUNDS
from .plausibility import TwinConfig
from .safety import LIMIT_BOUNDS, Limits, limits_valid

T = TypeVar("T")
SPEED_MODES = ("standard", "diverter")


@dataclass(frozen=True)
class BusConfig:
    """python-can bus; a field left out (None) is taken from python-can's own configuration."""

    interface: str | None = None
    """The python-can interface (socketcan on the machine); None: python-can's own configuration names it."""
    channel: str | None = None
    """The CAN channel: can0 on the machine, vcan0 on the bench."""
    bitrate: int | None = 250_000
    """bit/s; 250 kbit/s is J1939's (checked against the CAN rates 125k / 250k / 500k / 1M)."""
    kernel_filters: bool = True
    """On SocketCAN, the kernel passes the gateway only the frames it consumes (GatewayCore.receive_filters): the
    other nodes' traffic of a busy machine bus costs it no CPU. false: everything is read, and foreign frames are
    counted (UnknownIdCount), for a diagnosis of the bus."""


@dataclass(frozen=True)
class AddressConfig:
    """J1939 source addresses: the joystick's (configurable per machine), the sensors', the gateway's."""

    joystick_sa: int = 0x13
    """The joystick's (BJM1's sender); it differs between machines, so it is set here rather than in the DBC."""
    boom_sensor_sa: int = 0x30
    """The boom cylinder's position sensor."""
    arm_sensor_sa: int = 0x31
    """The arm cylinder's position sensor."""
    stand_sensor_sa: int = 0x32
    """The stand cylinder's position sensor (the three are sensor_sas, in cylinder order)."""
    gateway_sa: int = 0x2A
    """The gateway's own: the source of its valve setpoints, GatewayStatus, GatewayCounters and DM1."""
    joystick_name: str = ""
    """The joystick's J1939 NAME ("0x" and 16 hex digits), if it claims its address: an Address Claimed for
    joystick_sa from another NAME, a Cannot Claim from this one, or no answer to the gateway's request is
    NAME_JOYSTICK. Empty: a static address, no NAME check (docs/security.md says what that cannot detect)."""
    boom_sensor_name: str = ""
    """The boom sensor's NAME, as joystick_name (empty: static address)."""
    arm_sensor_name: str = ""
    """The arm sensor's NAME, as joystick_name."""
    stand_sensor_name: str = ""
    """The stand sensor's NAME, as joystick_name."""

    def __post_init__(self) -> None:
        for f in ("joystick_name", *(f"{a.name}_sensor_name" for a in ACTUATORS)):
            text = getattr(self, f)
            if text and not (text[:2] in ("0x", "0X") and len(text) == 18 and _is_hex(text[2:])):
                raise ValueError(f"{f}: a NAME is 0x and 16 hex digits, got {text!r}")

    def input_names(self) -> dict[int, int]:
        """Input address -> configured NAME value, for the inputs that have one (joystick, then the sensors)."""
        pairs = [(self.joystick_sa, self.joystick_name),
                 *((getattr(self, f"{a.name}_sensor_sa"), getattr(self, f"{a.name}_sensor_name")) for a in ACTUATORS)]
        return {sa: int(text, 16) for sa, text in pairs if text}


def _is_hex(text: str) -> bool:
    return all(c in "0123456789abcdefABCDEF" for c in text)


@dataclass(frozen=True)
class LoopConfig:
    """Cycle and transmit periods."""

    cycle_s: float = 0.010
    """The control cycle: valve setpoints go out every cycle, 10 ms like the position sensors' period."""
    bam_gap_s: float = 0.050
    """Spacing of a DM1's transport-protocol (BAM) packets when it needs more than 8 bytes: J1939-21's shortest."""
    status_period_s: float = field(default_factory=dbc_period("GatewayStatus"))
    """The gateway's own transmit periods are the DBC's GenMsgCycleTime (not settings: edit the DBC)."""
    counters_period_s: float = field(default_factory=dbc_period("GatewayCounters"))
    """GatewayCounters' period (the DBC's 1 s): the count of rejected frames by reason, for a monitor."""
    dm1_period_s: float = field(default_factory=dbc_period("DM1"))
    """DM1's period (the DBC's 1 s); a change of the active faults sends it at once as well."""


LOOP_BOUNDS: dict[str, Bound] = {
    "cycle_s": Bound(0.001, 0.1, "the control cycle: at most the valve controller's 100 ms setpoint timeout"),
    "bam_gap_s": Bound(0.01, 0.2, "J1939-21: 50..200 ms between a BAM's packets (10 ms at the least)"),
}


JOYSTICK_TIMEOUT_MAX_S = 0.3
"""The longest joystick timeout any setting may give: a joystick that falls silent mid-motion is caught before the
CGD runs 0.2 m on a command nobody confirms at the diverter's 0.67 m/s, less than a normal controlled stop
(0.27 m, tests/test_controlled_stop.py); the valve controller's own 100 ms timeout stays the independent channel."""


@dataclass(frozen=True)
class JoystickConfig:
    """[joystick]: how this machine's joystick sends BJM1. Joysticks differ (Danfoss JS6000 every 20 ms, Omnex and
    others a configurable repetition interval, some also on change); the timeout follows the period."""

    period_s: float = field(default_factory=dbc_period("BJM1"))
    """BJM1's repetition period (the DBC's 20 ms by default); JOYSTICK_TIMEOUT is safety.joystick_timeout_periods
    of it, and at most JOYSTICK_TIMEOUT_MAX_S."""
    on_change: bool = False
    """The joystick also sends when its inputs change, between periods (frames may come faster than period_s)."""
    neutral_band: float = NEUTRAL_BAND_RAW / 1000
    """Fraction of full deflection within which the joystick may report neutral (status 01) at a position other
    than 0 (its own tolerance, from its manual): such a frame is neutral; neutral status beyond it is inconsistent
    (JOYSTICK_ERROR). At most the coordination deadband, so a stick reported neutral never moves anything."""


JOYSTICK_BOUNDS: dict[str, Bound] = {
    "period_s": Bound(0.01, 0.1, "J1939 joysticks repeat BJM1 every 10..100 ms; a slower one leaves a command "
                                 "unconfirmed too long for the safety case (a 100 ms one: timeout_periods ≤ 3)"),
    "neutral_band": Bound(0, 0.05, "a few counts of a stick at rest; at most the default coordination deadband (5 %)"),
}


@dataclass(frozen=True)
class ValveConfig:
    """[valves]: how setpoints go to this machine's valve controller (docs/j1939.md)."""

    profile: str = "protected"
    """"protected": ValveBoomSetpoint.. (spool per mille, state, fail-safe bit, CRC-8 and rolling counter; the
    valve contract in deploy/); "avc": the ISOBUS / J1939 Auxiliary Valve Command of stock valve controllers
    (valve numbers 0, 1, 2 for boom, arm, stand; port flow 0.4 %/bit, state, fail-safe mode block; no CRC and no
    counter, so a stale frame cannot be told from a fresh one by the valve controller: its timeout is all)."""

    def __post_init__(self) -> None:
        if self.profile not in VALVE_PROFILES:
            raise ValueError(f"profile: must be one of {', '.join(VALVE_PROFILES)}, got {self.profile!r}")


@dataclass(frozen=True)
class ButtonConfig:
    """Which BJM1 button (1..12) does what; the simulator's operators press the same ones."""

    enable: int = 1
    """Dead-man: held pressed while moving."""
    mode_toggle: int = 2
    """A press toggles coordinated / manual mode."""
    stand_extend: int = 3
    """Manual mode: held, the stand cylinder extends (coordinated mode levels the CGD itself)."""
    stand_retract: int = 4
    """Manual mode: held, the stand cylinder retracts; both held cancel out."""


@dataclass(frozen=True)
class GatewayConfig:
    """The whole gateway configuration."""

    source: str = "<defaults>"
    """The file the config was loaded from, named in every ConfigError ("<defaults>" when built in code)."""
    machine_file: str | None = None
    """The machine file, resolved against the config file's folder; None: the packaged LP-19 (lp19.toml)."""
    calibration_file: str | None = None
    """The calibration file (`gateway calibrate`; docs/calibration.md), resolved against the config file's folder;
    None: the machine file's nominal valves."""
    learned_file: str | None = None
    """Where `gateway run` keeps the valves the coordinator learned (gateway.adaptation; calibration format), resolved
    against the config file's folder: read at start, written at rest (at most once a minute) and at stop; None:
    every start learns from the calibration's or the machine file's valves."""
    dbc_file: str | None = None
    """The machine's own CAN database (docs/j1939.md), resolved against the config file's folder; None: the packaged
    dbc/lp19_gateway.dbc. It must hold every message and signal the gateway uses under the same names (ids,
    priorities, scaling, ranges and periods may differ); the periods and ranges are taken from it."""
    calibration: Calibration | None = None
    """The loaded calibration: load_config reads calibration_file, `--calibration FILE` overrides (not a key)."""
    speed_mode: str = "standard"
    """One of SPEED_MODES: "standard" (0.39 m/s at full deflection) or "diverter" (0.67 m/s, pump + diverter)."""
    bus: BusConfig = BusConfig()
    """[bus]: where python-can finds the CAN bus."""
    addresses: AddressConfig = AddressConfig()
    """[addresses]: the J1939 source addresses, all different."""
    j1939: NetworkConfig = NetworkConfig()
    """[j1939]: the gateway's NAME (address claim), identification and addressing option (gateway.answers)."""
    loop: LoopConfig = LoopConfig()
    """[loop]: the control cycle and the BAM packet spacing."""
    valves: ValveConfig = ValveConfig()
    """[valves]: the valve controller's frame profile (protected, or the ISOBUS Auxiliary Valve Command)."""
    joystick: JoystickConfig = field(default_factory=JoystickConfig)
    """[joystick]: the joystick's BJM1 period (the supervisor's safety.joystick_period_s is set from it) and whether
    it also sends on change."""
    buttons: ButtonConfig = ButtonConfig()
    """[buttons]: which BJM1 button does what, each its own."""
    coordination: CoordinatorConfig = CoordinatorConfig()
    """[coordination]: the coordinator's shaping, speeds and limits (gateway.coordinator)."""
    estimator: EstimatorConfig = EstimatorConfig()
    """[estimator]: each cylinder's Kalman filter; its timeout is the safety section's sensor timeout."""
    twin: TwinConfig = TwinConfig()
    """[twin]: the plausibility twin's uncertainties and windows (gateway.plausibility)."""
    adaptation: AdaptConfig = AdaptConfig()
    """[adaptation]: the coordinator's online valve learner (gateway.adaptation), bounded by the twin's tolerances."""
    safety: Limits = field(default_factory=Limits)
    """[safety]: the supervisor's timeouts and error counters (gateway.safety)."""

    @property
    def diverter(self) -> bool:
        """True in the diverter speed mode (0.67 m/s)."""
        return self.speed_mode == "diverter"

    @property
    def sensor_sas(self) -> tuple[int, ...]:
        """Sensor source addresses in cylinder order (gateway.actuators): addresses.NAME_sensor_sa."""
        return tuple(getattr(self.addresses, f"{a.name}_sensor_sa") for a in ACTUATORS)


def _convert(source: str, dotted: str, value: Any, kind: Any, default: Any) -> Any:
    """Check one TOML value against the dataclass field's type; positive numbers unless the default is 0."""
    text = kind if isinstance(kind, str) else getattr(kind, "__name__", str(kind))
    if "bool" in text:
        if not isinstance(value, bool):
            raise ConfigError(source, dotted, f"must be true or false, got {value!r}")
        return value
    if "float" in text:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(source, dotted, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(source, dotted, f"must be finite, got {value}")
        if value < 0.0 or (value == 0.0 and default not in (0, 0.0)):
            raise ConfigError(source, dotted, f"must be positive, got {value:g}")
        return value
    if "int" in text:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(source, dotted, f"must be an integer, got {value!r}")
        if value < 0 or (value == 0 and default != 0):
            raise ConfigError(source, dotted, f"must be positive, got {value}")
        return value
    if "str" in text:
        if not isinstance(value, str) or not value:
            raise ConfigError(source, dotted, f"must be a non-empty string, got {value!r}")
        return value
    raise ConfigError(source, dotted, f"unsupported setting type {text}")


def _section(cls: type[T], table: Any, source: str, name: str) -> T:
    """Build a dataclass from a TOML table, refusing unknown keys and badly typed values."""
    if not isinstance(table, dict):
        raise ConfigError(source, name, "must be a table (a [section])")
    fields = {f.name: f for f in dataclasses.fields(cls)  # type: ignore[arg-type]
              if (name, f.name) not in NOT_SETTINGS}
    values: dict[str, Any] = {}
    for key, value in table.items():
        if key not in fields:
            raise ConfigError(source, f"{name}.{key}", f"unknown setting (known: {', '.join(sorted(fields))})")
        f = fields[key]
        values[key] = _convert(source, f"{name}.{key}", value, f.type, f.default)
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(source, name, str(exc)) from None


NOT_SETTINGS: dict[tuple[str, str], str] = {
    ("estimator", "timeout_s"): "not a setting of its own: the filter uses the safety section's sensor timeout "
                                "(safety.sensor_timeout_periods; one timeout per sensor)",
    **{("safety", f"{src}_timeout_s"): f"the timeout is written in missed periods now: "
                                       f"safety.{src}_timeout_periods (the period is the DBC's)"
       for src in ("joystick", "sensor")},
    **{(section, key): f"the DBC's GenMsgCycleTime of {message} (edit dbc/lp19_gateway.dbc, not the config)"
       for section, key, message in (("safety", "joystick_period_s", "BJM1"),
                                     ("safety", "sensor_period_s", "the position messages"),
                                     ("loop", "status_period_s", "GatewayStatus"),
                                     ("loop", "counters_period_s", "GatewayCounters"),
                                     ("loop", "dm1_period_s", "DM1"))},
}
"""Keys a file cannot set, and why: values derived from another source, and renamed settings."""


def parse_config(data: dict[str, Any], source: str) -> GatewayConfig:
    """Build and check a GatewayConfig from parsed TOML."""
    sections = {"bus": BusConfig, "addresses": AddressConfig, "j1939": NetworkConfig, "joystick": JoystickConfig,
                "valves": ValveConfig,
                "loop": LoopConfig, "buttons": ButtonConfig,
                "coordination": CoordinatorConfig, "estimator": EstimatorConfig, "twin": TwinConfig,
                "adaptation": AdaptConfig, "safety": Limits}
    top = {"machine_file", "speed_mode", "calibration_file", "learned_file", "dbc_file"}
    for key in data:
        if key not in sections and key not in top:
            raise ConfigError(source, key, f"unknown section (known: {', '.join(sorted(set(sections) | top))})")
    for (section, key), why in NOT_SETTINGS.items():
        if isinstance(data.get(section), dict) and key in data[section]:
            raise ConfigError(source, f"{section}.{key}", why)
    built = {name: _section(cls, data[name], source, name) for name, cls in sections.items() if name in data}
    speed_mode = data.get("speed_mode", "standard")
    if "joystick" in built:
        built["safety"] = dataclasses.replace(built.get("safety", Limits()),
                                              joystick_period_s=built["joystick"].period_s)
    if "safety" in built:
        est = built.get("estimator", EstimatorConfig())
        built["estimator"] = dataclasses.replace(est, timeout_s=built["safety"].sensor_timeout_s)
    if speed_mode not in SPEED_MODES:
        raise ConfigError(source, "speed_mode", f"must be one of {', '.join(SPEED_MODES)}, got {speed_mode!r}")
    machine_file = _file_key(data, "machine_file", source)
    calibration_file = _file_key(data, "calibration_file", source)
    dbc_file = _file_key(data, "dbc_file", source)
    cfg = GatewayConfig(source=source, machine_file=machine_file, calibration_file=calibration_file,
                        learned_file=_file_key(data, "learned_file", source), dbc_file=dbc_file,
                        speed_mode=speed_mode, **built)
    if dbc_file is not None:
        cfg = _with_dbc(cfg, joystick_set="joystick" in built)
    _check(cfg)
    return cfg


@functools.lru_cache(maxsize=4)
def _load_dbc(path: str) -> Any:
    """A CAN database file, parsed strictly (ConfigError naming the file if it cannot be)."""
    import cantools

    try:
        return cantools.database.load_file(path, strict=True)
    except (OSError, ValueError, KeyError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise ConfigError(path, "", f"cannot be read as a CAN database: {exc}".replace("\n", " ")) from None


REQUIRED_PGNS: dict[str, int] = {"BJM1": 0xFDD6, "DM1": 0xFECA, "TP_CM_BAM": 0xEC00, "TP_DT": 0xEB00}
"""Messages whose PGN J1939 fixes: a machine's DBC may move the proprietary ones, not these."""


def dbc_problem(path: str) -> ConfigError | None:
    """What a machine's DBC lacks that the gateway needs (None if nothing): every message of the packaged DBC by
    name, 8 bytes, extended ids, the same signals, periods on the periodic ones, and J1939's own PGNs unchanged."""
    from dbc import DBC_PATH

    from .j1939 import parse_id

    packaged, machine = _load_dbc(str(DBC_PATH)), _load_dbc(path)
    for want in packaged.messages:
        try:
            m = machine.get_message_by_name(want.name)
        except KeyError:
            return ConfigError(path, want.name, "missing: the gateway sends or reads this message")
        missing = sorted({sg.name for sg in want.signals} - {sg.name for sg in m.signals})
        if missing:
            return ConfigError(path, f"{want.name}.{missing[0]}", "missing: the gateway reads or writes this signal")
        if m.length != 8 or not m.is_extended_frame:
            return ConfigError(path, want.name, f"must be an 8-byte frame with a 29-bit id, got {m.length} bytes, "
                                                f"{'extended' if m.is_extended_frame else 'standard'} id")
        pgn = parse_id(m.frame_id).pgn
        if want.name in REQUIRED_PGNS and pgn != REQUIRED_PGNS[want.name]:
            return ConfigError(path, want.name, f"PGN {pgn:#06x}: J1939 fixes it at {REQUIRED_PGNS[want.name]:#06x}")
        if bool(want.cycle_time) != bool(m.cycle_time):
            return ConfigError(path, want.name, "needs a GenMsgCycleTime" if want.cycle_time else
                               "is event-driven for the gateway: no GenMsgCycleTime")
    return None


def dbc_periods(cfg: GatewayConfig) -> Mapping[str, float]:
    """Every cyclic message's period (s) from the config's CAN database (the packaged one's when none is set)."""
    if cfg.dbc_file is None:
        return bounds.message_periods_s()
    return {m.name: m.cycle_time / 1000.0 for m in _load_dbc(cfg.dbc_file).messages if m.cycle_time}


def _with_dbc(cfg: GatewayConfig, joystick_set: bool) -> GatewayConfig:
    """The config with a machine's DBC checked and its periods in force (the joystick's unless [joystick] sets it)."""
    assert cfg.dbc_file is not None
    problem = dbc_problem(cfg.dbc_file)
    if problem is not None:
        raise problem
    periods = dbc_periods(cfg)
    joystick = cfg.joystick if joystick_set else dataclasses.replace(cfg.joystick, period_s=periods["BJM1"])
    safety = dataclasses.replace(cfg.safety, joystick_period_s=joystick.period_s,
                                 sensor_period_s=max(periods[a.sensor_message] for a in ACTUATORS))
    loop = dataclasses.replace(cfg.loop, status_period_s=periods["GatewayStatus"],
                               counters_period_s=periods["GatewayCounters"], dm1_period_s=periods["DM1"])
    estimator = dataclasses.replace(cfg.estimator, timeout_s=safety.sensor_timeout_s)
    return dataclasses.replace(cfg, joystick=joystick, safety=safety, loop=loop, estimator=estimator)


def _check(cfg: GatewayConfig) -> None:
    """Cross-field rules that a single value cannot express."""
    src = cfg.source
    for name in (f.name for f in dataclasses.fields(cfg.addresses) if f.name.endswith("_sa")):
        sa = getattr(cfg.addresses, name)
        if not 0 <= sa <= 253:
            raise ConfigError(src, f"addresses.{name}", f"a J1939 source address is 0..253, got {sa}")
    sas = [cfg.addresses.joystick_sa, *cfg.sensor_sas, cfg.addresses.gateway_sa]
    if len(set(sas)) != len(sas):
        raise ConfigError(src, "addresses", f"source addresses must differ, got {[hex(s) for s in sas]}")
    buttons = dataclasses.asdict(cfg.buttons)
    for name, n in buttons.items():
        if not 1 <= n <= 12:
            raise ConfigError(src, f"buttons.{name}", f"BJM1 has buttons 1..12, got {n}")
    if len(set(buttons.values())) != len(buttons):
        raise ConfigError(src, "buttons", f"each function needs its own button, got {buttons}")
    periods = dbc_periods(cfg)
    for section, obj, table in BOUNDED(cfg):
        bounds.check(obj, table, section, src, periods)
    c = cfg.coordination
    if c.brake_accel_m_s2 > c.max_accel_m_s2:
        raise ConfigError(src, "coordination.brake_accel_m_s2",
                          f"must not exceed max_accel_m_s2 ({c.max_accel_m_s2:g}), got {c.brake_accel_m_s2:g}")
    if c.stroke_cushion_m < c.stroke_stop_margin_m + 0.01:
        raise ConfigError(src, "coordination.stroke_cushion_m",
                          f"must be at least 10 mm longer than stroke_stop_margin_m ({c.stroke_stop_margin_m:g}), "
                          f"got {c.stroke_cushion_m:g}")
    problem = joystick_problem(cfg)
    if problem is not None:
        raise problem
    if cfg.joystick.neutral_band > cfg.coordination.deadband:
        raise ConfigError(src, "joystick.neutral_band", f"{cfg.joystick.neutral_band:g} exceeds coordination.deadband "
                                                        f"({cfg.coordination.deadband:g}): a stick the joystick calls "
                                                        f"neutral would move the crane")
    if not limits_valid(cfg.safety):
        raise ConfigError(src, "safety", "thresholds inconsistent: need 1 <= integrity_fault_threshold <= "
                                         "integrity_count_max and occurrence_count_max <= 126")
    lp = cfg.loop
    for name in ("status_period_s", "counters_period_s", "dm1_period_s"):
        if getattr(lp, name) < lp.cycle_s:
            raise ConfigError(src, f"loop.{name}", f"must be at least the cycle ({lp.cycle_s:g} s)")
    if cfg.bus.bitrate is not None and cfg.bus.bitrate not in (125_000, 250_000, 500_000, 1_000_000):
        raise ConfigError(src, "bus.bitrate", f"must be a CAN bitrate (125000, 250000, 500000, 1000000), "
                                              f"got {cfg.bus.bitrate}")


def _file_key(data: dict[str, Any], key: str, source: str) -> str | None:
    """A file named by the config (None if absent), a relative path taken from the config file's folder."""
    value = data.get(key)
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise ConfigError(source, key, f"must be a path, got {value!r}")
    path = Path(value)
    if not path.is_absolute() and source not in ("<defaults>",):
        path = Path(source).parent / path
    return str(path)


def frame_database(cfg: GatewayConfig) -> GatewayDatabase:
    """The CAN database at the config's source addresses: what the core, the monitor, calibrate and the twin view
    encode and decode with (the machine's own DBC when the config names one)."""
    from dbc import DBC_PATH

    a = cfg.addresses
    return GatewayDatabase(dbc_path=cfg.dbc_file or DBC_PATH, joystick_sa=a.joystick_sa, sensor_sas=cfg.sensor_sas,
                           gateway_sa=a.gateway_sa,
                           joystick_neutral_band_raw=round(cfg.joystick.neutral_band * JOYSTICK_FULL),
                           valve_profile=cfg.valves.profile)


def BOUNDED(cfg: GatewayConfig) -> tuple[tuple[str, Any, dict[str, Bound] | Any], ...]:
    """(section, its values, its hard bounds) of every bounded section of a config."""
    return (("safety", cfg.safety, LIMIT_BOUNDS), ("estimator", cfg.estimator, ESTIMATOR_BOUNDS),
            ("coordination", cfg.coordination, COORDINATION_BOUNDS), ("twin", cfg.twin, TWIN_BOUNDS),
            ("adaptation", cfg.adaptation, ADAPT_BOUNDS), ("loop", cfg.loop, LOOP_BOUNDS), ("joystick", cfg.joystick, JOYSTICK_BOUNDS))


def machine_problem(cfg: GatewayConfig, machine: Any) -> ConfigError | None:
    """A setting the machine file makes unsafe (None if none): the slow-down must begin before the stop."""
    limit = machine.limits.singularity_condition
    if cfg.calibration is not None:
        problem = value_problem(cfg.calibration) or twin_problem(
            cfg.calibration, cfg.twin.gain_tolerance, cfg.twin.deadband_tolerance_permille, machine)
        if problem is not None:
            return problem
    if not cfg.coordination.singularity_slow_condition < limit:
        return ConfigError(cfg.source, "coordination.singularity_slow_condition",
                           f"{cfg.coordination.singularity_slow_condition:g} is outside 1..{limit:g} (below the "
                           f"machine file's modes.singularity_condition, where motion stops)")
    return None


def frame_problem(db: GatewayDatabase, machine: Any) -> ConfigError | None:
    """A cylinder whose stroke the CAN database cannot report (None if every range covers its stroke): the readings
    near the stroke's end would be rejected as out of range, a sensor fault in the middle of normal work."""
    for i, (a, cyl) in enumerate(zip(ACTUATORS, machine.cylinders)):
        lo, hi = db.rod_range_m(i)
        if lo > 0.0 or hi < cyl.stroke_m:
            return ConfigError(machine.source, f"cylinders.{a.name}.stroke_mm",
                               f"{cyl.stroke_m * 1e3:g} mm is beyond {a.sensor_message}.RodExtension's range "
                               f"{lo * 1e3:g}..{hi * 1e3:g} mm in {db.dbc_path.name}: readings near the end of the stroke "
                               f"would be rejected; use a CAN database whose range covers the stroke")
    return None


def joystick_problem(cfg: GatewayConfig) -> ConfigError | None:
    """The joystick timeout beyond JOYSTICK_TIMEOUT_MAX_S, or the supervisor's period not the [joystick] one."""
    lim = cfg.safety
    if abs(lim.joystick_period_s - cfg.joystick.period_s) > 1e-12:
        return ConfigError(cfg.source, "safety.joystick_period_s",
                           f"{lim.joystick_period_s:g} s differs from joystick.period_s ({cfg.joystick.period_s:g} s): "
                           f"the timeout must follow the joystick's period")
    if lim.joystick_timeout_s > JOYSTICK_TIMEOUT_MAX_S + 1e-12:
        return ConfigError(cfg.source, "safety.joystick_timeout_periods",
                           f"{lim.joystick_timeout_periods:g} periods of {cfg.joystick.period_s * 1e3:g} ms is a "
                           f"{lim.joystick_timeout_s * 1e3:g} ms joystick timeout, above {JOYSTICK_TIMEOUT_MAX_S * 1e3:g}"
                           f" ms: a joystick this slow needs fewer periods (or is too slow for the safety case)")
    return None


def config_problem(cfg: GatewayConfig, machine: Any) -> ConfigError | None:
    """The first hard bound a config (built in code, not only loaded) leaves, or the machine's limit it crosses."""
    try:
        periods = dbc_periods(cfg)
        for section, obj, table in BOUNDED(cfg):
            bounds.check(obj, table, section, cfg.source, periods)
    except ConfigError as exc:
        return exc
    return joystick_problem(cfg) or machine_problem(cfg, machine)


def bounds_markdown() -> str:
    """The hard bounds of every bounded setting, with the defaults (docs/faults.md)."""
    d = GatewayConfig()
    return bounds.table_markdown({name: (obj, table) for name, obj, table in BOUNDED(d)})


def refresh_bounds_doc(doc: str) -> str:
    """Return doc with its bounds_markdown() section holding the current table."""
    from .docsection import replace_section

    return replace_section(doc, "bounds_markdown()", bounds_markdown())


def load_config(path: str | Path | None = None) -> GatewayConfig:
    """Load a gateway config file; None gives the defaults. Bad input raises ConfigError (exit code 2)."""
    if path is None:
        return GatewayConfig()
    source = str(path)
    data = read_toml(path)
    cfg = parse_config(data, source)
    return with_calibration(cfg, cfg.calibration_file) if cfg.calibration_file else cfg


def with_calibration(cfg: GatewayConfig, path: str | Path) -> GatewayConfig:
    """The config with a calibration file loaded and checked (ConfigError names the file and the field)."""
    return dataclasses.replace(cfg, calibration_file=str(path), calibration=load_calibration(path))
