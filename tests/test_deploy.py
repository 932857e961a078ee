"""What a machine installs: the systemd unit verifies clean and is hardened, exit codes tell a bad input from a
bus that is not up yet (issue 14). Skipped only where systemd-analyze is absent."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "deploy" / "lp19-gateway@.service"
EXPOSURE_MAX = 3.5
needs_analyze = pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")


def _instance(tmp_path: Path) -> Path:
    """The template as instance @can0, its ExecStart pointed at an executable that exists here (verify checks it)."""
    text = UNIT.read_text(encoding="utf-8").replace("/opt/lp19-gateway/.venv/bin/gateway", "/bin/true")
    path = tmp_path / "lp19-gateway@can0.service"
    path.write_text(text, encoding="utf-8")
    return path


@needs_analyze
def test_the_unit_verifies_clean(tmp_path):
    r = subprocess.run(["systemd-analyze", "verify", str(_instance(tmp_path))], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr


@needs_analyze
def test_the_unit_is_hardened(tmp_path):
    r = subprocess.run(["systemd-analyze", "security", "--offline=true", str(_instance(tmp_path))],
                       capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", r.stdout + r.stderr)
    assert m, r.stdout[-2000:]
    exposure = float(m.group(1))
    print(f"systemd-analyze security: exposure {exposure}")
    assert exposure <= EXPOSURE_MAX


def test_the_unit_takes_its_channel_from_the_instance_and_keeps_bad_config_down():
    text = UNIT.read_text(encoding="utf-8")
    assert "BindsTo=sys-subsystem-net-devices-%i.device" in text and "--channel %i" in text
    assert "RestartPreventExitStatus=2" in text and "DynamicUser=yes" in text
    service = text.split("[Service]", 1)[1].split("[Install]", 1)[0]
    assert "StartLimitIntervalSec" not in service and "Nice=" not in service


def test_a_channel_that_is_not_there_exits_75_a_bad_interface_2(capsys):
    from gateway import cli

    code = cli.main(["run", "--interface", "socketcan", "--channel", "nosuchcan9", "--duration", "0.1", "--quiet"])
    err = capsys.readouterr().err
    assert code == 75 and "nosuchcan9" in err, err
    code = cli.main(["run", "--interface", "no-such-interface", "--channel", "x", "--duration", "0.1", "--quiet"])
    assert code == 2


def test_version_names_the_package_the_dbc_and_the_machine_file(capsys):
    import hashlib

    from dbc import DBC_PATH
    from gateway import cli

    assert cli.main(["--version"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("lp19-gateway ")
    assert out[1].endswith(hashlib.sha256(Path(DBC_PATH).read_bytes()).hexdigest()[:16])
    assert out[2].startswith("machine file <package>/lp19.toml sha256 ")


def test_under_systemd_the_log_carries_journald_priorities_and_no_timestamp():
    import os
    import sys

    env = dict(os.environ, JOURNAL_STREAM="8:12345")
    code = ("import logging\nfrom gateway.cli import setup_logging\nsetup_logging('info')\n"
            "log = logging.getLogger('gateway')\nlog.info('state READY')\nlog.warning('faults: X')\n"
            "log.debug('hidden')\nlog.error('bad')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60, cwd=ROOT)
    assert r.stderr.splitlines() == ["<6>gateway: state READY", "<4>gateway: faults: X", "<3>gateway: bad"]


def test_a_notify_socket_nobody_reads_never_stalls_the_loop(tmp_path, monkeypatch):
    """systemd busy or gone: its datagram queue fills (about ten messages) and a blocking sendto would stop the
    control loop. The notifier never waits: the loop runs its time and its cycles."""
    import socket

    import can

    from gateway import runtime
    from gateway.config import GatewayConfig
    from gateway.core import GatewayCore
    from gateway.kinematics import load_machine

    path = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "40000")                       # a ping every cycle: ~100 messages
    bus = can.Bus(interface="virtual", channel=f"notify-full-{os.getpid()}", ignore_config=True)
    import threading

    result: dict = {}
    core = GatewayCore(GatewayConfig(), load_machine())
    loop = threading.Thread(target=lambda: result.update(stats=runtime.run_realtime(core, bus, duration_s=1.0,
                                                                                    bcm=False)), daemon=True)
    try:
        loop.start()
        loop.join(10.0)
        assert not loop.is_alive(), "the control loop is stuck in sd_notify"
        stats = result["stats"]
    finally:
        bus.shutdown()
        sock.close()
    assert stats.cycles >= 50


def test_the_watchdog_is_pinged_at_a_quarter_of_systemds_period():
    from gateway.runtime import watchdog_every_cycles

    assert watchdog_every_cycles(0.01, {"WATCHDOG_USEC": "2000000"}) == 50      # WatchdogSec=2s: every 0.5 s
    assert watchdog_every_cycles(0.01, {"WATCHDOG_USEC": "100000"}) == 2
    assert watchdog_every_cycles(0.01, {}) == 20 and watchdog_every_cycles(0.01, {"WATCHDOG_USEC": "x"}) == 20


def test_run_tells_systemd_ready_status_watchdog_and_stopping(tmp_path, monkeypatch):
    """sd_notify as the unit's Type=notify expects: READY=1, STATUS= when the state changes, WATCHDOG=1 within
    the period systemd asked for, STOPPING=1 at the end."""
    import socket

    import can

    from gateway import runtime
    from gateway.config import GatewayConfig
    from gateway.core import GatewayCore
    from gateway.kinematics import load_machine

    import threading

    path = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.2)
    got: list[str] = []
    done = threading.Event()

    def read() -> None:                                 # systemd's side: it reads as the messages come
        while not done.is_set():
            try:
                got.append(sock.recv(4096).decode())
            except socket.timeout:
                pass

    reader = threading.Thread(target=read)
    reader.start()
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    bus = can.Bus(interface="virtual", channel=f"notify-{os.getpid()}", ignore_config=True)
    try:
        runtime.run_realtime(GatewayCore(GatewayConfig(), load_machine()), bus, duration_s=1.2, bcm=False)
    finally:
        bus.shutdown()
        done.set()
        reader.join()
        sock.close()
    assert got[0] == "READY=1" and got[-1] == "STOPPING=1"
    assert "STATUS=INIT COORDINATED no faults" in got
    assert got.count("WATCHDOG=1") >= 15                # every 50 ms (a quarter of 200 ms) for 1.2 s
