"""`gateway calibrate`, the calibration file and how a calibration is applied; `gateway validate` (issue 15)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from gateway import cli
from gateway.calibrate import EXIT_UNIDENTIFIED, calibrate
from gateway.calibration import (Calibration, Side, calibrated_valves, calibration_toml, load_calibration,
                                 parse_calibration, twin_problem)
from gateway.codec import GatewayDatabase, SensorStatus, ValveState
from gateway.config import GatewayConfig, config_problem, parse_config
from gateway.core import GatewayCore
from gateway.errors import ConfigError
from gateway.kinematics import load_machine
from gateway.recording import read_recording, recording_of
from gateway.valve import machine_valves
from gateway.validate import validate
from sim import machine as mach
from sim.calibration import CalibrationOperator, calibration_script
from sim.machine import TRUE_DEADBAND_PERMILLE, TRUE_GAIN, VELOCITY_LAG_S
from sim.sensors import SensorConfig, SensorState, sample
from verification.bench import run_session

ROOT = Path(__file__).resolve().parents[1]
MACHINE = load_machine()
NAMES = ("boom", "arm", "stand")


@pytest.fixture(scope="module")
def session_log(tmp_path_factory) -> Path:
    """The bench's calibration session (seed 0) recorded as the gateway logs it."""
    path = tmp_path_factory.mktemp("cal") / "bench_calibration.log"
    run_session("calibration", machine=MACHINE, log_path=path)
    return path


@pytest.fixture(scope="module")
def result(session_log):
    return calibrate(MACHINE, [read_recording(str(session_log))])


def _true(name: str) -> float:
    if name == "lag_s":
        return VELOCITY_LAG_S
    section, _, key = name.split(".")
    i = NAMES.index(section)
    return TRUE_GAIN[i] if key == "gain" else TRUE_DEADBAND_PERMILLE[i]


def test_the_calibration_session_identifies_the_simulated_machine(result):
    """Gains within 2 %, deadbands within 5 per mille, the lag within 10 ms of the sim's true values, each within
    three standard errors (on seed 0, 12 of the 13 lie inside their 95 % interval; docs/calibration.md)."""
    assert result.exit_code == 0, [f"{e.name}: {e.reason}" for e in result.unidentified]
    tolerance = {"gain": 0.02, "deadband_permille": 5.0, "lag_s": 0.010}
    for name, e in result.estimates.items():
        if name.startswith("pump."):
            continue
        truth = _true(name)
        key = name.split(".")[-1]
        assert e.identified, name
        assert abs(e.value - truth) <= tolerance[key] * (truth if key == "gain" else 1.0), (name, e.value)
        assert abs(e.value - truth) <= 3.0 * e.se, (name, e.value, e.se)
        lo, hi = e.ci95
        assert lo < e.value < hi
    for s in result.sections:
        assert s.rms_m < 0.05e-3 and s.nominal_rms_m > 1e-3 and s.r2 > 0.9999, s


def test_the_pump_and_offsets_are_reported_not_reached_on_a_gateway_recording(result):
    pump = result.estimates["pump.standard_l_min"]
    assert not pump.identified and pump.reason.startswith("not reached")
    assert [o.identified for o in result.offsets] == [False, False, False]
    assert any("end-stop" in n for n in result.notes)


def test_json_has_the_issue_shape(session_log, tmp_path, capsys):
    out = tmp_path / "cal.toml"
    code = cli.main(["calibrate", str(session_log), "--out", str(out), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 0
    assert set(doc) == {"valves", "lag_s", "sensors", "fit"}
    assert set(doc["valves"]) == set(NAMES)
    for name in NAMES:
        assert set(doc["valves"][name]) == {"extend", "retract"}
        for side in doc["valves"][name].values():
            assert set(side) == {"gain", "deadband_permille"}
        assert set(doc["sensors"][name]) == {"offset_m", "identified"}
    assert doc["valves"]["arm"]["extend"]["gain"] == pytest.approx(1.05, abs=0.02)
    assert doc["lag_s"] == pytest.approx(0.060, abs=0.01)
    assert doc["sensors"]["boom"] == {"offset_m": None, "identified": False}
    cal = load_calibration(out)
    assert cal.valves[0][0].gain == pytest.approx(0.94, abs=1e-3)
    assert cal.sensor_offsets_m == (None, None, None)


def test_a_section_never_moved_is_refused_with_exit_code_3(tmp_path, capsys):
    """The stand left out of the script: its four parameters are unidentified, named on stderr, exit 3; the file
    holds the boom and arm only (the stand keeps the machine file's valve)."""
    operator = CalibrationOperator(MACHINE, bursts=tuple(b for b in calibration_script() if b.section != 2))
    log = tmp_path / "no_stand.log"
    _run_operator(operator, log)
    out = tmp_path / "cal.toml"
    code = cli.main(["calibrate", str(log), "--out", str(out)])
    captured = capsys.readouterr()
    assert code == EXIT_UNIDENTIFIED == 3
    for side in ("extend", "retract"):
        assert f"unidentified stand.{side}.gain: stand never moved" in captured.err
    cal = load_calibration(out)
    assert cal.valves[2] == (Side(), Side())
    assert cal.valves[1][0].gain == pytest.approx(1.05, abs=0.02)


def _run_operator(operator, log: Path) -> None:
    """A bench session with a custom operator, logged like gateway bench logs."""
    from gateway.runtime import FrameLog
    from sim.node import NodeConfig, SimNode
    from sim.scenarios import start_point
    from verification.rig import Lockstep

    x, y = start_point("calibration", MACHINE, None)
    node = SimNode(mach.initial_state_at(MACHINE, x, y), operator, config=NodeConfig(pump_capacity_l_min=300.0))
    core = GatewayCore(GatewayConfig(), MACHINE)
    rig = Lockstep(core, node, bus=False)
    frame_log = FrameLog(log, channel="vcan0", keep_previous=False)
    try:
        while node.operator_state.phase != "done" and rig.t < 200.0:
            t = rig.t
            rig.sim()
            if rig.gateway_due:
                received, sent = rig.gateway()
                frame_log.write_cycle(t, received, sent)
            rig.advance()
    finally:
        frame_log.close()


def logger_recording(schedule, *, offsets_m=(0.0, 0.0, 0.0), start=(0.55, 0.7, 0.7), pump_l_min=300.0, seed=1):
    """A logger's recording of a machine driven by another controller: (spools, seconds) held in turn, valve
    and position frames every 10 ms (spools applied at once, as the gateway's are on the rig)."""
    db = GatewayDatabase()
    state = mach.SimMachine(mach.machine_params(MACHINE), start)
    rng = np.random.default_rng(seed)
    sensors = SensorState()
    frames, t, counter = [], 0.0, 0
    for spools, seconds in schedule:
        for _ in range(int(round(seconds / 0.01))):
            shifted = tuple(x + o for x, o in zip(state.extension_m, offsets_m))
            sensors, out = sample(db, SensorConfig(), sensors, shifted, rng)
            frames += [(round(t, 6), f.arbitration_id, bytes(f.data), True, True) for f in out]
            for i, s in enumerate(spools):
                vs = ValveState.EXTEND if s > 0 else ValveState.RETRACT if s < 0 else ValveState.BLOCK
                f = db.encode_valve(i, s, vs, False, counter)
                frames.append((round(t, 6), f.arbitration_id, bytes(f.data), True, False))
            counter = (counter + 1) % 16
            for _ in range(10):
                state = mach.step(state, 0.001, spools, pump_l_min)
            t += 0.01
    return recording_of(frames, "logger")


REST = ((0, 0, 0), 0.8)


def _levels(section: int, levels=(300, 600, 1000), seconds=0.4):
    out = [REST]
    for s in levels:
        for sign in (1, -1):
            spools = [0, 0, 0]
            spools[section] = sign * s
            out += [(tuple(spools), seconds), REST]
    return out


def test_a_logger_recording_identifies_the_pump_limit_where_it_was_reached():
    """Boom and arm at full spool together ask 497 L/min of the 300 L/min pump: the limit is identified there."""
    schedule = _levels(0) + _levels(1) + _levels(2)
    for _ in range(3):
        schedule += [((1000, 1000, 0), 0.6), REST, ((-1000, -1000, 0), 0.4), REST]
    r = calibrate(MACHINE, [logger_recording(schedule)])
    pump = r.estimates["pump.standard_l_min"]
    assert pump.identified, pump.reason
    assert abs(pump.value - 300.0) <= max(3.0 * pump.se, 1.0)
    assert r.value("arm.extend.gain") == pytest.approx(1.05, abs=0.005)


def test_a_single_spool_level_leaves_the_deadband_unidentified():
    """Only full-spool steps: the flow there is gain x full flow whatever the deadband, so the deadband is refused
    (too little excitation) and the gain still identified."""
    schedule = [REST]
    for _ in range(3):
        schedule += [((1000, 0, 0), 0.4), REST, ((-1000, 0, 0), 0.3), REST]
    r = calibrate(MACHINE, [logger_recording(schedule)])
    dead = r.estimates["boom.extend.deadband_permille"]
    assert not dead.identified and "too little excitation" in dead.reason
    assert r.estimates["boom.extend.gain"].identified
    assert r.value("boom.extend.gain") == pytest.approx(0.94, abs=0.002)
    assert r.exit_code == EXIT_UNIDENTIFIED


def test_sensor_offsets_from_end_stop_contacts():
    """The boom driven into both end stops with a +2 mm sensor offset: the offset is identified there; the other
    sensors, never at a stop, are not."""
    schedule = _levels(0) + [((-1000, 0, 0), 3.0), REST, ((1000, 0, 0), 5.5), REST, ((-1000, 0, 0), 1.2), REST]
    r = calibrate(MACHINE, [logger_recording(schedule, offsets_m=(0.002, 0.0, 0.0))])
    boom, arm, stand = r.offsets
    assert boom.identified and boom.value == pytest.approx(0.002, abs=0.1e-3)
    assert not arm.identified and not stand.identified
    assert r.value("boom.extend.gain") == pytest.approx(0.94, abs=0.005)


# the calibration file


def test_file_round_trip_and_per_direction_valves():
    cal = Calibration("x", ((Side(0.94, 90.0), Side(0.9, 95.0)), (Side(1.05, None), Side()), (Side(), Side())),
                      0.061, (0.001, None, None), (("standard", 290.0),), ("a.log",))
    back = parse_calibration(tomllib.loads(calibration_toml(cal, "header\nline")), "y")
    assert dataclasses.replace(back, source="x") == cal
    boom, arm, stand = calibrated_valves(MACHINE, cal)
    assert boom.full_flow_l_min(1.0) == pytest.approx(250 * 0.94) and boom.full_flow_l_min(-1.0) == pytest.approx(225)
    assert boom.spool_permille(-10.0) == pytest.approx(-(95.0 + 905.0 * 10.0 / 225.0))
    assert boom.flow_l_min(500) == pytest.approx(235.0 * 410 / 910)
    assert arm.side(-1.0) == (250.0, 80.0)
    assert stand == dataclasses.replace(machine_valves(MACHINE)[2], retract_flow_at_full_l_min=250.0,
                                        retract_deadband_permille=80.0)
    assert cal.pump_capacity_l_min(MACHINE, False) == 290.0 and cal.pump_capacity_l_min(MACHINE, True) == 520.0


@pytest.mark.parametrize("text, field, words", [
    ("format = 2\n", "format", "must be 1"),
    ("lag_s = 0.06\n", "format", "must be 1"),
    ("format = 1\nlag_s = 0.9\n", "lag_s", "0.9 is outside 0.005..0.5"),
    ("format = 1\n[valves.boom.extend]\ngain = 2.0\n", "valves.boom.extend.gain", "2 is outside 0.5..1.5"),
    ("format = 1\n[valves.boom.extend]\ndeadband_permille = -1\n", "valves.boom.extend.deadband_permille",
     "-1 is outside 0..300"),
    ("format = 1\n[valves.boom.sideways]\ngain = 1.0\n", "valves.boom.sideways", "unknown key"),
    ("format = 1\n[valves.bom.extend]\ngain = 1.0\n", "valves.bom", "unknown key"),
    ("format = 1\n[valves.boom.extend]\ngian = 1.0\n", "valves.boom.extend.gian", "unknown key"),
    ("format = 1\n[valves.boom.extend]\ngain = 'big'\n", "valves.boom.extend.gain", "must be a number"),
    ("format = 1\n[sensors.arm]\noffset_m = 0.2\n", "sensors.arm.offset_m", "0.2 is outside -0.025..0.025"),
    ("format = 1\n[pump]\nstandard_l_min = 5000\n", "pump.standard_l_min", "5000 is outside 10..2000"),
    ("format = 1\nextra = 1\n", "extra", "unknown key"),
])
def test_bad_calibration_files_name_file_field_value_and_range(tmp_path, text, field, words):
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_calibration(path)
    assert info.value.field == field and words in str(info.value) and str(path) in str(info.value)


def test_gateway_toml_key_and_the_twins_tolerance(tmp_path):
    cal = tmp_path / "cal.toml"
    cal.write_text("format = 1\n[valves.arm.extend]\ngain = 1.12\n")
    cfg_path = tmp_path / "gateway.toml"
    cfg_path.write_text('calibration_file = "cal.toml"\n')
    from gateway.config import load_config

    cfg = load_config(cfg_path)
    assert cfg.calibration_file == str(cal) and cfg.calibration.valves[1][0].gain == 1.12
    problem = config_problem(cfg, MACHINE)
    assert problem is not None and problem.field == "valves.arm.extend.gain" and "gain_tolerance" in str(problem)
    assert GatewayCore(cfg, MACHINE).config_problem is not None        # CONFIG fault: no motion
    assert parse_config({"calibration_file": "x.toml"}, "<defaults>").calibration is None
    ok = Calibration(valves=((Side(0.94, 90.0), Side(0.94, 90.0)),) * 3)
    assert twin_problem(ok, 0.08, 12.0, MACHINE) is None


def test_without_a_calibration_the_gateway_runs_the_machine_files_valves():
    core = GatewayCore(GatewayConfig(), MACHINE)
    assert core.coordinator.valves == machine_valves(MACHINE)
    assert all(v.retract_flow_at_full_l_min is None for v in core.coordinator.valves)
    assert core._offsets_m is None


def test_a_calibration_reaches_the_coordinator_and_the_sensor_readings():
    cal = Calibration(valves=((Side(0.94, 90.0), Side(0.95, 91.0)),) * 3, sensor_offsets_m=(0.001, None, None))
    core = GatewayCore(GatewayConfig(calibration=cal), MACHINE)
    boom = core.coordinator.valves[0]
    assert boom.side(1.0) == (235.0, 90.0) and boom.side(-1.0) == pytest.approx((237.5, 91.0))
    assert core._offsets_m == (0.001, 0.0, 0.0)
    f = GatewayDatabase().encode_sensor(0, 0.5, SensorStatus.OK, 0)
    core.step(0.0, [(f.arbitration_id, bytes(f.data), True)])
    assert core.last_sensor[0][0] == pytest.approx(0.499, abs=1e-6)


def test_validate_shows_the_calibrated_twin_closer_to_the_machine(session_log, result):
    v = validate(MACHINE, read_recording(str(session_log)), result.calibration())
    nominal, calibrated = v.models
    for i in range(3):
        assert calibrated.rod_rms_m[i] < 0.1e-3 < 1e-3 < nominal.rod_rms_m[i]
    assert calibrated.cgd_rms_m < 0.1 * nominal.cgd_rms_m


def test_validate_cli_text_json_and_plot(session_log, tmp_path, capsys):
    out = tmp_path / "cal.toml"
    assert cli.main(["calibrate", str(session_log), "--out", str(out)]) == 0
    capsys.readouterr()
    plot = tmp_path / "v.png"
    assert cli.main(["validate", str(session_log), "--calibration", str(out), "--plot", str(plot), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["models"]) == {"nominal", "calibrated"} and plot.stat().st_size > 10_000
    assert doc["models"]["calibrated"]["rod_rms_m"]["stand"] < doc["models"]["nominal"]["rod_rms_m"]["stand"]
    assert cli.main(["validate", str(tmp_path / "missing.log")]) == 2


def test_calibrate_refuses_a_log_without_motion(tmp_path, capsys):
    log = tmp_path / "idle.log"
    log.write_text("(0.000000) vcan0 18EFFF2A#0000000000000000 T\n")
    assert cli.main(["calibrate", str(log), "--out", str(tmp_path / "c.toml")]) == 2
    assert "no valve setpoints with motion" in capsys.readouterr().err


def test_gateway_run_imports_no_scipy():
    code = ("import sys\nfrom gateway import cli\n"
            "try:\n    cli.main(['run', '--help'])\nexcept SystemExit:\n    pass\n"
            "print('scipy' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0 and r.stdout.strip().splitlines()[-1] == "False", r.stderr


def test_scipy_is_an_extra_that_the_make_install_includes():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    assert any(d.startswith("scipy") for d in extras["calibrate"])
    assert any(d.startswith("scipy") for d in extras["test"])
    assert not any(d.startswith("scipy") for d in project["dependencies"])
