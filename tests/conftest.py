"""Shared fixtures of the test suite."""

from __future__ import annotations

import signal
import uuid

import can
import pytest

from gateway.kinematics import Machine, load_machine


@pytest.fixture(scope="session")
def machine() -> Machine:
    """The packaged LP-19 default machine (frozen: safe to share across tests)."""
    return load_machine()


@pytest.fixture
def channel() -> str:
    """A virtual-bus channel of its own for one test (python-can's virtual buses meet by channel name)."""
    return f"lp19-test-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def listener(channel):
    """A second node on that channel: what a test's gateway sends arrives here."""
    bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    yield bus
    bus.shutdown()


@pytest.fixture
def restore_signals():
    """Put SIGINT/SIGTERM's handlers back after a test that ran `gateway run` in-process (it installs its own)."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in saved.items():
        signal.signal(s, h)
