"""`gateway run` and `gateway bench` through cli.main, in-process so python-can's virtual bus is shared.

A listener bus on the same virtual channel sees everything the gateway sends. `gateway run` installs SIGINT and
SIGTERM handlers; the ``signals`` fixture puts pytest's back afterwards.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import can
import pytest

from gateway import cli
from verification.bench import SessionResult
from gateway.codec import GatewayDatabase, OtherFrame, ValveFrame
from gateway.safety import State


pytestmark = pytest.mark.usefixtures("restore_signals")      # gateway run installs SIGINT/SIGTERM handlers


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        out.append(msg)
    return out


def main(capsys, *argv: str) -> tuple[int, str, str]:
    try:
        code = cli.main(list(argv))
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


# ---- gateway run: bad input -> exit 2, nothing on the bus ---------------------------------------------------

@pytest.mark.parametrize("section, text, field", [
    ("loop", "cycle_s = 0.5", "loop.cycle_s"),
    ("safety", "joystick_timeout = 0.06", "safety.joystick_timeout"),
    ("addresses", "joystick_sa = 300", "addresses.joystick_sa"),
    ("coordination", "max_accel_m_s2 = -1.0", "coordination.max_accel_m_s2"),
    # the values that used to load without a word
    ("safety", "joystick_timeout_periods = 60", "safety.joystick_timeout_periods: 60 is outside 2..5"),
    ("safety", "sensor_timeout_periods = 60", "safety.sensor_timeout_periods: 60 is outside 2..8"),
    ("estimator", "nis_gate = 1e12", "estimator.nis_gate: 1e+12 is outside 6.63..30"),
    ("coordination", "singularity_slow_condition = 50", "coordination.singularity_slow_condition: 50 is outside 1..10"),
])
def test_run_bad_config_field_exit_2_names_file_and_field_sends_nothing(capsys, tmp_path, channel, listener,
                                                                          section, text, field):
    cfg = tmp_path / "gateway.toml"
    cfg.write_text(f'[bus]\ninterface = "virtual"\nchannel = "{channel}"\n\n[{section}]\n{text}\n', encoding="utf-8")
    code, out, err = main(capsys, "run", "--config", str(cfg), "--duration", "0.2", "--quiet")
    assert code == 2
    assert str(cfg) in err and field in err
    assert len(err.strip().splitlines()) == 1
    assert out == ""
    assert listener.recv(timeout=0.05) is None


def test_run_good_config_on_the_same_channel_does_send(capsys, tmp_path, channel, listener):
    """The control for the test above: the same file without the bad field puts frames on the listener's bus."""
    cfg = tmp_path / "gateway.toml"
    cfg.write_text(f'[bus]\ninterface = "virtual"\nchannel = "{channel}"\n\n[loop]\ncycle_s = 0.01\n',
                   encoding="utf-8")
    code, _, err = main(capsys, "run", "--config", str(cfg), "--duration", "0.1", "--quiet")
    assert code == 0, err
    assert len(drain(listener)) >= 3 * 5


def test_run_bad_interface_exit_2(capsys, channel, listener):
    code, out, err = main(capsys, "run", "--interface", "no-such-interface", "--channel", channel,
                          "--duration", "0.2", "--quiet")
    assert code == 2
    assert "no-such-interface" in err and err.startswith("gateway run: error:")
    assert listener.recv(timeout=0.05) is None


def test_run_bad_log_suffix_exit_2_sends_nothing(capsys, tmp_path, channel, listener):
    code, _, err = main(capsys, "run", "--interface", "virtual", "--channel", channel, "--duration", "0.2",
                        "--log", str(tmp_path / "frames.txt"), "--quiet")
    assert code == 2 and "frames.txt" in err
    assert listener.recv(timeout=0.05) is None


# ---- gateway run on a virtual bus --------------------------------------------------------------------------

def _run(capsys, channel, duration="0.3", *extra) -> str:
    code, _, err = main(capsys, "run", "--interface", "virtual", "--channel", channel, "--duration", duration,
                        "--quiet", *extra)
    assert code == 0, err
    return err


def test_run_sends_neutral_setpoints_every_cycle(capsys, channel, listener):
    err = _run(capsys, channel)
    db = GatewayDatabase()
    msgs = drain(listener)
    valves = [db.decode_message(m) for m in msgs if (m.arbitration_id & 0x1FFFFF00) in
              {db.ids[n] & 0x1FFFFF00 for n in ("ValveBoomSetpoint", "ValveArmSetpoint", "ValveStandSetpoint")}]
    assert all(isinstance(v, ValveFrame) for v in valves)
    # 0.3 s at 10 ms: about 30 cycles of 3 setpoints, plus the 3 fail-safe frames at the stop
    assert 3 * 20 <= len(valves) <= 3 * 32 + 3 and len(valves) % 3 == 0
    assert all(v.spool_permille == 0 for v in valves)
    assert [v.failsafe for v in valves[-3:]] == [True] * 3
    assert sorted(int(v.section) for v in valves[-3:]) == [0, 1, 2]
    status = [db.decode_message(m) for m in msgs if m.arbitration_id == db.ids["GatewayStatus"]]
    assert 2 <= len(status) <= 4  # 100 ms period
    assert all(isinstance(s, OtherFrame) and s.signals["GatewayState"] == State.INIT for s in status)
    # the closing line reports what was sent
    cycles = len(valves) // 3 - 1
    assert f"{cycles} cycles" in err and f"out {len(msgs)}" in err


def _read_log(path: Path) -> list[can.Message]:
    with can.LogReader(str(path)) as reader:
        return list(reader)


def test_run_log_is_candump_format_with_the_frames_sent(capsys, tmp_path, channel, listener):
    path = tmp_path / "run.log"
    _run(capsys, channel, "0.3", "--log", str(path))
    sent = drain(listener)
    first = path.read_text(encoding="utf-8").splitlines()[0]
    assert first.startswith("(") and "#" in first  # candump -L: (time) channel ID#DATA
    logged = _read_log(path)
    assert logged, "empty log"
    assert all(not m.is_rx for m in logged)  # nothing else on the bus: every line is a frame sent
    assert len(logged) >= len(sent) - 3
    pairs = list(zip(logged, sent))
    assert all(a.arbitration_id == b.arbitration_id and bytes(a.data) == bytes(b.data) and a.is_extended_id
               for a, b in pairs)
    assert logged[-1].timestamp >= logged[0].timestamp


def test_run_log_holds_every_frame_sent_including_the_stop(capsys, tmp_path, channel, listener):
    path = tmp_path / "run.log"
    _run(capsys, channel, "0.2", "--log", str(path))
    sent = drain(listener)
    assert len(_read_log(path)) == len(sent)


# ---- gateway bench -----------------------------------------------------------------------------------------

SUMMARY_KEYS = {f.name for f in dataclasses.fields(SessionResult)} - {"trace", "learned", "learners"}


def test_bench_json_summary_and_log(capsys, tmp_path):
    out_dir = tmp_path / "bench"
    code, out, err = main(capsys, "bench", "--session", "approach-standard", "--json", "--no-plots",
                          "--out", str(out_dir))
    assert code == 0, err
    doc = json.loads(out)  # stdout is the JSON and nothing else; progress went to stderr
    assert "== session approach-standard" in err
    assert set(doc["sessions"]) == {"approach-standard"}
    s = doc["sessions"]["approach-standard"]
    assert set(s) == SUMMARY_KEYS
    assert s["faults"] == [] and s["rejected"] == {} and s["final_state"] == "READY"
    assert 7.99 <= s["peak_reach_m"] <= 8.0
    assert s["approach_time_s"] == pytest.approx(s["predicted_time_s"], rel=0.10)
    assert doc["plots"] == []
    log = out_dir / "bench_approach-standard.log"
    assert doc["logs"] == [str(log)]
    assert not list(out_dir.glob("*.png"))
    frames = _read_log(log)
    assert len(frames) == s["frames_gateway_rx"] + s["frames_gateway_tx"]
    assert sum(1 for m in frames if m.is_rx) == s["frames_gateway_rx"]


def test_bench_out_is_a_file_exit_2(capsys, tmp_path):
    f = tmp_path / "not-a-dir"
    f.write_text("x", encoding="utf-8")
    code, out, err = main(capsys, "bench", "--session", "approach-standard", "--no-plots", "--out", str(f))
    assert code == 2
    assert str(f) in err and "--out" in err
    assert out == ""
    assert f.read_text(encoding="utf-8") == "x"


def test_bench_unknown_session_is_a_usage_error(capsys, tmp_path):
    code, _, err = main(capsys, "bench", "--session", "no-such", "--out", str(tmp_path))
    assert code == 2 and "no-such" in err


def test_a_frame_log_on_a_full_disk_stops_the_logging_not_the_loop(tmp_path, channel, listener):
    """The log on /dev/full (every write fails with ENOSPC): the loop keeps its period, valve setpoints keep flowing,
    the logging stops with one error, and the DM1 carries the advisory LOG_FAILED without a FAULT (issue 14)."""
    import can

    from gateway import runtime
    from gateway.codec import GatewayDatabase
    from gateway.config import GatewayConfig
    from gateway.core import GatewayCore
    from gateway.j1939 import read_dm1s
    from gateway.kinematics import load_machine
    from gateway.safety import Fault, State

    full = tmp_path / "frames.log"
    full.symlink_to("/dev/full")
    log = runtime.FrameLog(full, channel=channel, flush_s=0.0)
    core = GatewayCore(GatewayConfig(), load_machine())
    bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    try:
        stats = runtime.run_realtime(core, bus, log=log, duration_s=1.2, bcm=False)
    finally:
        bus.shutdown()
        log.close()
    assert log.failed is not None and "No space left" in log.failed
    assert stats.cycles >= 60                    # the loop ran its 1.2 s (a log error used to end it at once)
    db = GatewayDatabase()
    seen = []
    while (m := listener.recv(timeout=0.0)) is not None:
        seen.append((m.timestamp, m.arbitration_id, bytes(m.data)))
    valves = [s for s in seen if s[1] == db.ids["ValveBoomSetpoint"]]
    assert len(valves) >= 60
    from gateway.j1939 import Frame
    dm1 = read_dm1s([(t, Frame(i, d)) for t, i, d in seen], 0x2A)
    assert any((Fault.LOG_FAILED.spn, Fault.LOG_FAILED.fmi) in d.codes for d in dm1), dm1
    assert core.report.state != State.FAULT      # nothing stops for a log (no sensors here: INIT)


def test_a_restart_keeps_the_previous_log_and_rotation_keeps_a_bounded_set(tmp_path):
    from gateway import runtime

    path = tmp_path / "frames.log"
    path.write_text("the crash's evidence\n")
    log = runtime.FrameLog(path, max_bytes=2000, keep=3, flush_s=0.0)
    for k in range(400):
        log.write(1.0 + k * 0.01, 0x18FF1030, bytes(8), True, True)
    log.close()
    rotated = sorted(p.name for p in tmp_path.iterdir())
    assert rotated == ["frames.log", "frames.log.1", "frames.log.2", "frames.log.3"], rotated
    assert log.rotations >= 3 and log.failed is None
    assert all((tmp_path / n).stat().st_size <= 2000 + 200 for n in rotated)


@pytest.fixture(scope="module")
def bench_log(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bench")
    assert cli.main(["bench", "--session", "approach-standard", "--no-plots", "--out", str(out)]) == 0
    return out / "bench_approach-standard.log"


def test_replay_of_a_bench_log_is_identical_and_another_config_shows_where_it_parts(capsys, bench_log, tmp_path):
    """gateway replay (issue 14): every cycle of the recorded session reproduced frame for frame by a fresh core;
    with a slower standard speed the first differing frame is named and the exit code is 1."""
    capsys.readouterr()
    code, out, err = main(capsys, "replay", str(bench_log))
    assert code == 0, out + err
    cycles = int(out.split(" cycles")[0].split()[-1])
    assert cycles > 2000 and f"{cycles} cycles, {cycles} identical" in out
    slow = tmp_path / "slow.toml"
    slow.write_text("[coordination]\nspeed_standard_m_s = 0.3\n", encoding="utf-8")
    code, out, err = main(capsys, "replay", str(bench_log), "--config", str(slow))
    assert code == 1 and "first difference: cycle " in out and "recorded 0CFF" in out, out


@pytest.mark.parametrize("session", ["approach-diverter", "manual-diagonal", "square-standard"])
def test_replay_of_other_bench_sessions_is_identical(capsys, tmp_path, session):
    """Each kind of session (the diverter mode, a long manual job of 11,000 cycles, a coordinated job) replays
    cycle for cycle; manual-diagonal differed in one cycle before the rig's clock was kept at the log's
    microsecond (a time 1 ulp off flipped a flag's threshold)."""
    from verification.bench import SESSIONS

    assert cli.main(["bench", "--session", session, "--no-plots", "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    code, out, err = main(capsys, "replay", str(tmp_path / f"bench_{session}.log"), "--speed-mode",
                          SESSIONS[session][1])
    cycles = int(out.split(" cycles")[0].split()[-1])
    assert code == 0 and f"{cycles} cycles, {cycles} identical" in out, out + err


@pytest.mark.parametrize("suffix", ["asc", "blf"])
def test_replay_of_the_same_log_as_asc_or_blf_is_identical(capsys, bench_log, tmp_path, suffix):
    """The log converted by python-can's own writers (Vector ASC, BLF with its nanosecond timestamps) replays
    cycle for cycle like the candump original."""
    import can

    copy = tmp_path / f"session.{suffix}"
    with can.Logger(str(copy)) as writer:
        for msg in can.LogReader(str(bench_log)):
            writer.on_message_received(msg)
    capsys.readouterr()
    code, out, err = main(capsys, "replay", str(copy))
    cycles = int(out.split(" cycles")[0].split()[-1])
    assert code == 0 and cycles > 2000 and f"{cycles} cycles, {cycles} identical" in out, out + err


def test_replay_of_something_that_is_not_a_gateway_log_is_a_clear_error(capsys, tmp_path):
    empty = tmp_path / "frames.log"
    empty.write_text("(0.000000) vcan0 0CFF1030#D54BFCFFFFFFF0B3 R\n", encoding="utf-8")
    code, _, err = main(capsys, "replay", str(empty))
    assert code == 2 and "no frames the gateway sent" in err
    code, _, err = main(capsys, "replay", str(tmp_path / "absent.log"))
    assert code == 2 and "no such file" in err


def test_monitor_view_of_a_bench_session_names_state_faults_and_rates(bench_log):
    """gateway monitor's view, fed the frames of a recorded session: what a technician beside the machine sees."""
    from gateway import replay as rp
    from gateway.monitor import MonitorView

    view = MonitorView()
    for t, i, d, ext, _ in rp.read_log(str(bench_log))[:6000]:
        view.feed(t, i, d, ext)
    text = view.render()
    assert text.startswith("gateway: ACTIVE  COORDINATED  STANDARD  CGD x=")
    assert "DTCs (amber 0 red 0): none" in text
    assert "ValveBoomSetpoint 100" in text and "BJM1 50" in text and "GatewayStatus 10" in text
    assert "rejected:    none" in text
    assert "J1939:       0x2a NAME 0x2000800000001939" in text       # its address claim, not a rejected frame


def test_monitor_shows_a_dm1s_codes_with_their_text():
    from gateway.codec import GatewayDatabase
    from gateway.j1939 import Lamps
    from gateway.monitor import MonitorView
    from gateway.safety import Fault

    db = GatewayDatabase()
    view = MonitorView(db)
    dtcs = [(Fault.SENSOR_TIMEOUT_ARM.spn, Fault.SENSOR_TIMEOUT_ARM.fmi, 1), (Fault.CLOCK.spn, Fault.CLOCK.fmi, 2)]
    for k, f in enumerate(db.encode_dm1(Lamps(amber_warning=1, red_stop=1), dtcs)):
        view.feed(1.0 + 0.05 * k, f.arbitration_id, f.data)
    text = view.render()
    assert "DTCs (amber 1 red 1)" in text
    assert "520202/9 x1  SENSOR_TIMEOUT_ARM: Arm rod sensor: no accepted measurement" in text
    assert "520303/2 x2  CLOCK: Gateway clock went backwards" in text


def test_monitor_runs_beside_a_bus_and_sends_nothing(capsys, channel, listener):
    code, out, err = main(capsys, "monitor", "--interface", "virtual", "--channel", channel, "--duration", "0.3",
                          "--period", "0.1")
    assert code == 0 and "gateway: no GatewayStatus seen" in out
    assert listener.recv(timeout=0.05) is None
