"""Shared fixtures of the test suite."""

from __future__ import annotations

import pytest

from gateway.kinematics import Machine, load_machine


@pytest.fixture(scope="session")
def machine() -> Machine:
    """The packaged LP-19 default machine (frozen: safe to share across tests)."""
    return load_machine()
