"""The one fault catalogue: keys unique, every sim fault a valid injection, each harness's share as documented."""

from __future__ import annotations

import pytest

from verification import catalogue as cat


def test_keys_are_unique_and_every_sim_fault_parses():
    cases = cat.catalogue()
    assert len({c.key for c in cases}) == len(cases)
    for c in cases:
        if not c.special:
            spec = c.spec(1.0, 1.5)
            assert (spec.kind.value, spec.target, dict(spec.params)) == (c.kind, c.target, dict(c.params)), c.key


def test_vcan_runs_a_subset_of_the_matrix_so_its_rows_compare():
    matrix = {c.key for c in cat.for_harness(cat.MATRIX)}
    vcan = {c.key for c in cat.for_harness(cat.VCAN)}
    assert vcan and vcan <= matrix
    assert all(not cat.by_key(k).special for k in vcan)


def test_soak_draws_only_sim_faults():
    soak = cat.for_harness(cat.SOAK)
    assert len(soak) == 20 and all(not c.special for c in soak)


def test_latencies_follow_the_limits():
    from gateway.safety import Limits

    slow = cat.by_key("joystick_timeout")
    assert slow.detect_s == pytest.approx(Limits().joystick_timeout_s - cat.JOYSTICK_PERIOD_S)
    custom = {c.key: c for c in cat.catalogue(Limits(joystick_timeout_periods=5))}
    assert custom["joystick_timeout"].detect_s == pytest.approx(0.1 - cat.JOYSTICK_PERIOD_S)


def test_bad_harness_and_unknown_key_are_named():
    with pytest.raises(ValueError, match="harness 'bus'"):
        cat.for_harness("bus")
    with pytest.raises(KeyError, match="no fault case 'nope'"):
        cat.by_key("nope")
    with pytest.raises(ValueError, match="unknown harness"):
        cat.FaultCase("x", "x", "drop", "boom", harnesses=frozenset({"bus"}))
