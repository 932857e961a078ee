"""Hardware-in-the-loop bench: tests that need a real SocketCAN ``vcan`` interface.

They carry the ``hil`` marker, which the default pytest run deselects.  Run them
inside the user-mode-Linux bench guest::

    deploy/hil/run-in-guest -- .venv/bin/python -m pytest -m hil tests/hil -q

or directly on a Linux box that has ``vcan0`` up (see deploy/hil/README.md).
Where there is no ``vcan0`` they are skipped with a message saying so.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

HIL_CHANNEL = os.environ.get("LP19_HIL_CHANNEL", "vcan0")


def socketcan_available(channel: str = HIL_CHANNEL) -> str | None:
    """None when ``channel`` is a usable SocketCAN interface, else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return f"the kernel has no SocketCAN ({exc})"
    if not Path("/sys/class/net", channel).exists():
        return f"no network interface {channel}"
    return None


def in_bench_guest() -> bool:
    """True inside the guest started by deploy/hil/run-in-guest."""
    return os.environ.get("LP19_HIL_GUEST") == "1"


_WHY_NOT = socketcan_available()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if _WHY_NOT is None:
        return
    skip = pytest.mark.skip(
        reason=f"HIL: {_WHY_NOT}; run via deploy/hil/run-in-guest or on a host with vcan0 up"
    )
    for item in items:
        if item.get_closest_marker("hil") is not None:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    """Name of the SocketCAN interface the HIL tests use (``vcan0``)."""
    if _WHY_NOT is not None:
        pytest.skip(f"HIL: {_WHY_NOT}")
    return HIL_CHANNEL


# --------------------------------------------------------------------------- gateway/sim HIL fixtures
@pytest.fixture(scope="session", autouse=True)
def _hil_figures_file(request):
    """out/hil_figures.json starts afresh in a session that runs HIL tests (not in the normal run)."""
    if _WHY_NOT is None and any(i.get_closest_marker("hil") for i in request.session.items):
        import platform
        import time as _time

        from helpers import start_figures_file

        import json

        host = os.environ.get("LP19_HIL_HOST_SCHED_FIGURES", "")
        check = os.environ.get("LP19_HIL_CHECK_FIGURES", "").strip()
        start_figures_file({"kernel": platform.release(), "machine": platform.machine(),
                            "guest": in_bench_guest(), "cpus": os.cpu_count(),
                            "host_sched": os.environ.get("LP19_HIL_HOST_SCHED_CHOSEN"),
                            "host_sched_calibration": json.loads(host) if host.startswith("{") else None,
                            "bench_health_at_start": json.loads(check) if check.startswith("{") else None,
                            "started": _time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    yield


@pytest.fixture
def bench(vcan_channel, tmp_path):
    """A Bench (tests/hil/helpers.py) on vcan0: every process it starts is stopped at teardown."""
    from helpers import Bench

    b = Bench(tmp_path, vcan_channel)
    try:
        yield b
    finally:
        b.close()


@pytest.fixture
def figures(request, capsys):
    """figures(dict): print the measured figures to the terminal (CI log) and record them in out/hil_figures.json."""
    from helpers import record_figures

    def _record(values: dict, key: str | None = None) -> None:
        with capsys.disabled():
            record_figures(key or request.node.name, values)

    return _record
