"""The gateway config file: defaults, the example in deploy/, and every error path naming file and field."""

from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path

import pytest

from gateway.config import NOT_SETTINGS, GatewayConfig, load_config, parse_config
from gateway.errors import ConfigError

EXAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "gateway.example.toml"
DERIVED = {section: {k for (sec, k) in NOT_SETTINGS if sec == section} for section, _ in NOT_SETTINGS}
"""Fields a file cannot set: the estimator's timeout is the sensor timeout, the periods are the DBC's."""


def test_defaults_match_the_brief():
    cfg = load_config(None)
    assert cfg.loop.cycle_s == 0.010
    assert cfg.bus.bitrate == 250_000
    assert cfg.safety.joystick_timeout_s == pytest.approx(0.060)
    assert (cfg.coordination.speed_standard_m_s, cfg.coordination.speed_diverter_m_s) == (0.39, 0.67)
    assert not cfg.diverter


def test_a_sensor_address_per_actuator_with_the_table_default():
    """addresses.NAME_sensor_sa for each row of gateway.actuators, defaulting to the row's address, and the DBC's
    sensor ids carry those addresses: a fourth actuator without its address field fails here."""
    from gateway.actuators import ACTUATORS
    from gateway.codec import GatewayDatabase

    fields = {f.name: f.default for f in dataclasses.fields(GatewayConfig().addresses)}
    assert {n for n in fields if n.endswith("_sensor_sa")} == {f"{a.name}_sensor_sa" for a in ACTUATORS}
    assert GatewayConfig().sensor_sas == tuple(a.sensor_sa for a in ACTUATORS)
    db = GatewayDatabase()
    assert [db.ids[a.sensor_message] & 0xFF for a in ACTUATORS] == [a.sensor_sa for a in ACTUATORS]
    moved = parse_config({"addresses": {"arm_sensor_sa": 0x41}}, "t.toml")
    assert moved.sensor_sas == (0x30, 0x41, 0x32)


def test_example_config_loads_and_lists_every_field_with_its_default():
    cfg = load_config(EXAMPLE)
    data = tomllib.loads(EXAMPLE.read_text())
    default = GatewayConfig()
    optional = {"j1939": {"serial_number", "unit_number"},  # empty defaults: a file cannot set an empty string
                "addresses": {"joystick_name", "boom_sensor_name", "arm_sensor_name", "stand_sensor_name"}}
    for section in ("bus", "addresses", "j1939", "joystick", "valves", "loop", "buttons", "coordination", "estimator", "twin", "safety"):
        names = ({f.name for f in dataclasses.fields(getattr(default, section))} - DERIVED.get(section, set())
                 - optional.get(section, set()))
        assert set(data[section]) == names, section
        if section != "bus":
            assert getattr(cfg, section) == getattr(default, section), section
    text = EXAMPLE.read_text()
    for line in text.splitlines():
        if re.match(r"^[a-z_]+ = ", line):
            assert "#" in line, f"uncommented field: {line}"


def test_example_mentions_machine_file():
    assert "machine_file" in EXAMPLE.read_text()


@pytest.mark.parametrize("text, field, words", [
    ("[coordination]\nmax_acel_m_s2 = 1\n", "coordination.max_acel_m_s2", "unknown setting"),
    ("[cordination]\n", "cordination", "unknown section"),
    ("[coordination]\nmax_accel_m_s2 = -1\n", "coordination.max_accel_m_s2", "positive"),
    ("[coordination]\nmax_accel_m_s2 = nan\n", "coordination.max_accel_m_s2", "finite"),
    ("[coordination]\nmax_accel_m_s2 = inf\n", "coordination.max_accel_m_s2", "finite"),
    ("[coordination]\nmax_accel_m_s2 = 'fast'\n", "coordination.max_accel_m_s2", "number"),
    ("[coordination]\nbrake_accel_m_s2 = 2.0\n", "coordination.brake_accel_m_s2", "must not exceed"),
    ("[coordination]\ndeadband = 0.6\n", "coordination.deadband", "0..0.5"),
    ("[estimator]\nmax_consecutive_rejections = 2.5\n", "estimator.max_consecutive_rejections", "integer"),
    ("[estimator]\nmax_consecutive_rejections = 0\n", "estimator.max_consecutive_rejections", "positive"),
    ("[safety]\njoystick_timeout_periods = 0\n", "safety.joystick_timeout_periods", "positive"),
    # timeouts are missed periods; the periods are the DBC's
    ("[safety]\njoystick_timeout_s = 0.06\n", "safety.joystick_timeout_s", "safety.joystick_timeout_periods"),
    ("[safety]\nsensor_period_s = 0.02\n", "safety.sensor_period_s", "GenMsgCycleTime"),
    ("[loop]\ndm1_period_s = 0.5\n", "loop.dm1_period_s", "GenMsgCycleTime of DM1"),
    # hard bounds: the values, each refused with its range
    ("[safety]\njoystick_timeout_periods = 60\n", "safety.joystick_timeout_periods", "60 is outside 2..5"),
    ("[safety]\nsensor_timeout_periods = 60\n", "safety.sensor_timeout_periods", "outside 2..8"),
    ("[safety]\nsensor_timeout_periods = 1.5\n", "safety.sensor_timeout_periods", "outside 2..8"),
    ("[estimator]\nnis_gate = 1e12\n", "estimator.nis_gate", "1e+12 is outside 6.63..30"),
    ("[estimator]\ntimeout_s = 0.05\n", "estimator.timeout_s", "safety.sensor_timeout_periods"),
    ("[estimator]\nmax_rejections_in_window = 9\nwindow_frames = 8\n", "estimator",
     "max_rejections_in_window <= window_frames"),
    ("[coordination]\nspeed_standard_m_s = 2.0\n", "coordination.speed_standard_m_s", "0.01..0.67"),
    ("[loop]\nbam_gap_s = 1.0\n", "loop.bam_gap_s", "0.01..0.2"),
    ("[bus]\nbitrate = 12345\n", "bus.bitrate", "CAN bitrate"),
    ("[bus]\ninterface = 3\n", "bus.interface", "string"),
    ("[addresses]\njoystick_sa = 300\n", "addresses.joystick_sa", "0..253"),
    ("[addresses]\njoystick_sa = 0x30\n", "addresses", "must differ"),
    ("[buttons]\nenable = 13\n", "buttons.enable", "1..12"),
    ("[buttons]\nenable = 2\n", "buttons", "own button"),
    ("[loop]\ncycle_s = 0.5\n", "loop.cycle_s", "0.001..0.1"),
    ("speed_mode = 'turbo'\n", "speed_mode", "standard, diverter"),
    ("bus = 3\n", "bus", "table"),
    ("machine_file = 3\n", "machine_file", "path"),
])
def test_bad_fields_name_file_and_field(text, field, words):
    with pytest.raises(ConfigError) as info:
        parse_config(tomllib.loads(text), "gw.toml")
    message = str(info.value)
    assert message.startswith(f"gw.toml: {field}")
    assert words in message


def test_the_estimators_timeout_is_the_sensor_timeout():
    cfg = parse_config({"safety": {"sensor_timeout_periods": 7}}, "gw.toml")
    assert cfg.estimator.timeout_s == cfg.safety.sensor_timeout_s == pytest.approx(0.07)


def test_singularity_slow_down_must_begin_below_the_machines_limit(machine):
    from gateway.config import machine_problem

    assert machine_problem(GatewayConfig(), machine) is None
    bad = parse_config({"coordination": {"singularity_slow_condition": 50.0}}, "gw.toml")
    err = machine_problem(bad, machine)
    assert err is not None and str(err).startswith("gw.toml: coordination.singularity_slow_condition: 50 is outside")


def test_integrity_threshold_above_max_is_refused():
    with pytest.raises(ConfigError, match="safety"):
        parse_config(tomllib.loads("[safety]\nintegrity_fault_threshold = 9\n"), "gw.toml")


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "absent.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[bus\n")
    with pytest.raises(ConfigError, match="not valid TOML") as info:
        load_config(bad)
    assert str(bad) in str(info.value)


def test_relative_machine_file_is_relative_to_the_config(tmp_path):
    cfg_file = tmp_path / "gw.toml"
    cfg_file.write_text('machine_file = "m.toml"\n')
    assert load_config(cfg_file).machine_file == str(tmp_path / "m.toml")


def test_the_bounds_table_in_docs_is_up_to_date():
    from gateway.config import bounds_markdown, refresh_bounds_doc

    doc = (Path(__file__).resolve().parents[1] / "docs" / "faults.md").read_text()
    assert refresh_bounds_doc(doc) == doc and bounds_markdown() in doc


def test_every_default_lies_inside_its_bounds():
    from gateway import bounds
    from gateway.config import BOUNDED

    for section, obj, table in BOUNDED(GatewayConfig()):
        bounds.check(obj, table, section, "<defaults>")


def test_a_calibration_built_in_code_is_bounded_like_a_file(machine):
    """A Calibration made in code (not parsed) with a non-finite offset or gain: a CONFIG fault naming the field,
    and the cycle neither raises nor moves (it used to raise ValueError from the estimator's reset)."""
    import math

    from gateway.calibration import Calibration, Side
    from gateway.codec import SensorStatus
    from gateway.core import GatewayCore
    from gateway.safety import Fault, State

    nominal = (Side(), Side())
    for cal, field in ((Calibration(sensor_offsets_m=(math.nan, 0.0, 0.0)), "sensors.boom.offset_m"),
                       (Calibration(valves=((Side(math.nan), Side()), nominal, nominal)), "valves.boom.extend.gain")):
        core = GatewayCore(GatewayConfig(calibration=cal), machine)
        assert core.config_problem is not None and core.config_problem.field == field
        frames = [core.db.encode_sensor(i, 0.5, SensorStatus.OK, 0) for i in range(3)]
        for k in range(20):
            out = core.step(k * 0.01, [(f.arbitration_id, f.data, True) for f in frames])
        assert core.report.state is State.FAULT and Fault.CONFIG in core.report.active_faults
        assert all(s == 0 for s in core.report.spool_permille) and out
