"""Example tests that kill the mutants of gateway/safety.py that survived tests/test_safety.py (issue 5).

Each one closes a gap benchmarks/mutation.sh showed (docs/verification.md lists them): limits_valid
boundaries, the Supervisor class's own limits, refresh_fault_doc with two marked sections, dm1_dtcs without
an occurrence count, the start-up timer, when the estimators are reset, and what INIT remembers.
"""

from __future__ import annotations

import math

import pytest

from gateway.safety import (
    CycleInputs, Fault, JoystickInput, Limits, SensorInput, State, SupervisorState, dm1_dtcs, step,
)


@pytest.mark.parametrize("kw, valid", [
    (dict(), True),
    (dict(integrity_fault_threshold=1, integrity_count_max=1), True),
    (dict(integrity_fault_threshold=0), False),
    (dict(integrity_fault_threshold=6, integrity_count_max=5), False),
    (dict(integrity_count_up=0), False),
    (dict(integrity_count_down=0), False),
    (dict(occurrence_count_max=1), True),
    (dict(occurrence_count_max=0), False),
    (dict(occurrence_count_max=127), False),
    (dict(joystick_timeout_periods=math.inf), False),
    (dict(sensor_timeout_periods=-5), False),
    (dict(sensor_period_s=0.0), False),
    (dict(startup_timeout_s=0.0), False),
    (dict(startup_timeout_s=1e-9), True),
])
def test_limits_valid_boundaries(kw, valid):
    from gateway.safety import limits_valid
    assert limits_valid(Limits(**kw)) == valid


def test_supervisor_class_uses_its_own_limits():
    from gateway.safety import Supervisor
    lim = Limits(joystick_timeout_periods=10)
    sup, s = Supervisor(lim), SupervisorState()
    for k in range(3):
        c = CycleInputs(k * 0.01, JoystickInput(age_s=0.1), (SensorInput(0.0),) * 3)
        d1 = sup.step(c)
        s, d2 = step(s, c, lim)
        assert d1 == d2 and Fault.JOYSTICK_TIMEOUT not in d1.present_faults


def test_refresh_fault_doc_rewrites_only_the_first_marked_table():
    from gateway.docsection import markers
    from gateway.safety import fault_table_markdown, refresh_fault_doc

    DOC_BEGIN, DOC_END = markers("fault_table_markdown()")
    doc = "A\n" + DOC_BEGIN + "old\n" + DOC_END + "\nB\n" + DOC_BEGIN + "keep\n" + DOC_END + "\nC\n"
    assert refresh_fault_doc(doc) == ("A\n" + DOC_BEGIN + fault_table_markdown() + DOC_END + "\nB\n" + DOC_BEGIN
                                      + "keep\n" + DOC_END + "\nC\n")


def test_cycle_inputs_name_the_sensor_count():
    with pytest.raises(ValueError, match="3 sensor inputs expected, got 2"):
        CycleInputs(0.0, sensors=(SensorInput(), SensorInput()))  # type: ignore[arg-type]


def test_dm1_dtcs_occurrence_count_missing_is_0_and_clamped_at_0():
    assert dm1_dtcs({Fault.CONFIG}, {}) == [(520302, 13, 0)]
    assert dm1_dtcs({Fault.CONFIG}, {Fault.CONFIG: -3}) == [(520302, 13, 0)]


def _cyc(now_s, js_age=0.01, sensors=(SensorInput(0.005),) * 3, **js_kw) -> CycleInputs:
    return CycleInputs(now_s, JoystickInput(age_s=js_age, **js_kw), sensors)  # type: ignore[arg-type]


def test_startup_timeout_is_strictly_after_2_s_and_survives_a_nan_first_timestamp():
    silent = (SensorInput(0.005), SensorInput(), SensorInput(0.005))
    s, d = step(SupervisorState(), _cyc(0.0, sensors=silent))
    s, d = step(s, _cyc(2.0, sensors=silent))
    assert d.state == State.INIT and not d.present_faults
    s, d = step(s, _cyc(2.0 + 1e-9, sensors=silent))
    assert d.present_faults == {Fault.SENSOR_TIMEOUT_ARM}
    # a NaN clock at boot is a NOT_FINITE fault, and must not leave the start-up timer disarmed
    s, d = step(SupervisorState(), _cyc(math.nan, sensors=silent))
    assert Fault.NOT_FINITE in d.present_faults and s.boot_s is None
    s, d = step(s, _cyc(10.0, sensors=silent))
    s, d = step(s, _cyc(12.5, sensors=silent))
    assert Fault.SENSOR_TIMEOUT_ARM in d.present_faults


@pytest.mark.parametrize("bad", [dict(error=True), dict(js_age=0.1)])
def test_estimators_are_reset_only_at_a_valid_neutral_stick(bad):
    """In FAULT the filters are re-initialised at rest; a stick in error or timed out is not at rest."""
    s = SupervisorState()
    for k, kw in enumerate([{}, {}, dict(enable=True)]):
        s, d = step(s, _cyc(k * 0.01, **{("enable_pressed" if a == "enable" else a): v for a, v in kw.items()}))
    assert d.state == State.ACTIVE
    s, d = step(s, _cyc(0.03, enable_pressed=True, neutral=False, sensors=(SensorInput(0.005, innovation_fault=True),
                                                                        SensorInput(0.005), SensorInput(0.005))))
    assert d.state == State.FAULT and not d.reset_estimators
    for k in range(3):
        s, d = step(s, _cyc(0.04 + k * 0.01, **bad))
        assert d.state == State.FAULT and not d.reset_estimators
    s, d = step(s, _cyc(0.08))
    assert d.reset_estimators


def test_a_fault_that_appears_at_rest_resets_the_estimators_in_that_cycle():
    s = SupervisorState()
    for k in range(3):
        s, d = step(s, _cyc(k * 0.01))
    assert d.state == State.READY
    bad = (SensorInput(0.005), SensorInput(0.005, innovation_fault=True), SensorInput(0.005))
    s, d = step(s, _cyc(0.03, sensors=bad))
    assert d.state == State.FAULT and d.reset_estimators
    s, d = step(s, _cyc(0.04, sensors=bad))
    assert not d.reset_estimators


def test_joystick_seen_then_not_available_during_boot_is_a_fault():
    """Start-up silence is forgiven only for sources never seen: once BJM1 came, 1023 is a fault even in INIT."""
    none = (SensorInput(), SensorInput(), SensorInput())
    s, d = step(SupervisorState(), _cyc(0.0, sensors=none))
    assert d.state == State.INIT and not d.present_faults
    s, d = step(s, _cyc(0.01, sensors=none, not_available=True))
    assert d.state == State.FAULT and d.present_faults == {Fault.JOYSTICK_NOT_AVAILABLE}
