"""The learned check (gateway.adaptation.learned_check, GatewayCore._check_learned): once a rod's learner has
converged, its readings are also checked against the valve as learned, within the learner's own spread. It
catches a sensor whose scale goes wrong where the machine file's tolerances cannot, raises nothing on the
simulated machine's healthy mismatch, and ends with a fault of the rod."""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import pytest

from gateway import adaptation as ad
from gateway.config import GatewayConfig
from gateway.core import GatewayCore
from gateway.plausibility import TwinConfig
from gateway.safety import Fault, State
from gateway.valve import machine_valves, velocity_for_flow_m_s
from sim.faults import parse_fault
from sim.scenarios import build_node
from verification.campaign import HoldOperator, draw, warm_learners
from verification.rig import Lockstep

TWIN = TwinConfig()
CFG = ad.AdaptConfig()


@pytest.fixture(scope="module")
def warm(machine):
    """The learners after one approach session on the simulated machine (converged: spreads 0.3-0.6 %, 1 ‰)."""
    return warm_learners(machine)


def _learner(machine, section: int = 1) -> ad.RodLearner:
    nominal = machine_valves(machine)
    (learner,) = ad.learners(machine.cylinders[section:section + 1], nominal[section:section + 1],
                             nominal[section:section + 1], TWIN.gain_tolerance, TWIN.deadband_tolerance_permille)
    return learner


def _converge(learner: ad.RodLearner, gain_sd: float, deadband_sd: float, gains=(1.03, 0.98),
              deadbands=(85.0, 83.0)) -> ad.RodLearner:
    for side, g, d in zip(learner.sides, gains, deadbands):
        side.gain, side.deadband_permille = g, d
        side.p_gg, side.p_gd, side.p_dd = gain_sd ** 2, 0.0, deadband_sd ** 2
    return learner


def test_a_learner_with_its_prior_spread_arms_no_check(machine):
    """A fresh learner (4 %, 6 ‰ spread) is not trusted: no learned check until it has converged."""
    assert ad.learned_check(_learner(machine), CFG, TWIN) is None


def test_a_converged_learner_checks_within_three_of_its_spreads_never_below_the_floors(machine):
    """Spreads 0.9 % and 2 ‰: tolerances 2.7 % and 6 ‰ (three spreads); spreads 0.2 % and 0.5 ‰: the floors,
    2 % and 3 ‰. The deadband's speed is that side's own: its learned gain and deadband through its area."""
    learner = _converge(_learner(machine), 0.009, 2.0)
    check = ad.learned_check(learner, CFG, TWIN)
    assert check is not None
    assert check.twin.gain_tolerance == pytest.approx(0.027)
    assert check.twin.deadband_tolerance_permille == pytest.approx(6.0)
    assert check.twin.lag_tolerance_s == TWIN.lag_tolerance_s and check.twin.floor_m == TWIN.floor_m
    cyl, full = machine.cylinders[1], learner.nominal_full_l_min
    for k, (sign, g, d) in enumerate(((1.0, 1.03, 85.0), (-1.0, 0.98, 83.0))):
        q = g * full * 6.0 / (1000.0 - d)
        assert check.open_speeds_m_s[k] == pytest.approx(abs(velocity_for_flow_m_s(cyl, sign * q)))
    assert check.open_speeds_m_s[1] > check.open_speeds_m_s[0]      # the annulus side moves faster per flow
    tight = ad.learned_check(_converge(_learner(machine), 0.002, 0.5), CFG, TWIN)
    assert tight.twin.gain_tolerance == pytest.approx(0.02)
    assert tight.twin.deadband_tolerance_permille == pytest.approx(3.0)


@pytest.mark.parametrize("gain_sd, deadband_sd", [(0.0121, 1.0), (0.005, 2.51)])
def test_one_side_not_converged_arms_no_check(machine, gain_sd, deadband_sd):
    """Both sides must lie within 1.2 % and 2.5 ‰; one side just over either keeps the check off."""
    learner = _converge(_learner(machine), 0.005, 1.0)
    learner.sides[1].p_gg, learner.sides[1].p_dd = gain_sd ** 2, deadband_sd ** 2
    assert ad.learned_check(learner, CFG, TWIN) is None


@pytest.mark.parametrize("field, value", [("gain", 1.08), ("gain", 0.92), ("deadband_permille", 92.0),
                                          ("deadband_permille", 68.0)])
def test_an_estimate_held_at_the_learning_bound_arms_no_check(machine, field, value):
    """At the bound of what may be learned (±8 %, ±12 ‰ of the machine file's 80 ‰) the spread no longer says
    where the truth lies: no check."""
    learner = _converge(_learner(machine), 0.005, 1.0)
    setattr(learner.sides[0], field, value)
    assert ad.learned_check(learner, CFG, TWIN) is None


def test_the_check_can_be_switched_off(machine):
    learner = _converge(_learner(machine), 0.005, 1.0)
    assert ad.learned_check(learner, replace(CFG, check=False), TWIN) is None


@pytest.mark.parametrize("spool, reading, pump_limited, holds", [
    (400.0, 0.7, False, True),            # open beyond the uncertain zone, mid-stroke, pump free
    (0.0, 0.7, False, True),              # closed: the floor alone, as the twin's
    (97.1, 0.7, False, True),             # just beyond 80 + 12 + 5 per mille
    (-97.0, 0.7, False, False),           # at the uncertain zone's edge, either side
    (400.0, 0.0599, False, False),        # in the retracted end's 60 mm cushion
    (400.0, 1.4 - 0.0599, False, False),  # in the extended end's
    (400.0, 0.06, False, True),           # at the cushion's edge
    (400.0, None, False, True),           # no reading yet
    (400.0, 0.7, True, False),            # the pump near its limit
])
def test_the_learned_model_is_trusted_only_where_the_learner_learns(machine, spool, reading, pump_limited, holds):
    """Near the deadband's edge, in the end cushions and at the pump's limit the learner does not learn, so there
    the learned check allows what the machine file's twin allows (the arm: 1.4 m stroke, 80 per mille deadband)."""
    learner = _learner(machine, 1)
    assert ad.learned_model_holds(learner, CFG, TWIN.deadband_tolerance_permille, spool, reading,
                                  pump_limited) is holds


def _case(machine, warm, index: int, *, check: bool = True):
    """Campaign case `index` (seed 0) on a warm gateway: (first FAULT time after the injection, its faults, core)."""
    case = draw(index, 0, machine)
    config = GatewayConfig(speed_mode="diverter" if case.diverter else "standard",
                           adaptation=replace(GatewayConfig().adaptation, check=check))
    core = GatewayCore(config, machine)
    core.adopt_learners(warm)
    node = build_node("approach-diverter" if case.diverter else "approach", machine=machine,
                      start_reach_m=case.start_reach_m, faults=[parse_fault(case.fault)], seed=case.seed,
                      trace_period_s=1e12)
    node.operator = HoldOperator(case.stick_x, case.stick_y, case.release_at_s)
    node.operator_state = node.operator.start()
    rig = Lockstep(core, node, bus=False)
    first = None
    faults: tuple[str, ...] = ()
    while rig.t < case.release_at_s + 2.0:
        rig.cycle()
        if first is None and core.report.state == State.FAULT:
            first, faults = rig.t - case.inject_at_s, tuple(sorted(f.name for f in core.report.active_faults))
    return first, faults, core


def test_a_warm_gateway_arms_the_check_on_every_rod(machine, warm):
    core = GatewayCore(GatewayConfig(), machine)
    assert core.learned_twins == [None, None, None]
    core.adopt_learners(warm)
    assert all(t is not None for t in core.learned_twins)
    assert all(c.twin.gain_tolerance <= 0.02 + 1e-12 for c in core._learned_checks)
    assert warm[0].sides[0] is not core.learners[0].sides[0]          # copied: the source learns on alone


def test_a_gateway_without_the_learner_adopts_nothing(machine, warm):
    """[adaptation] enabled = false: adopting learners leaves the coordinator on its starting valves, no check."""
    core = GatewayCore(GatewayConfig(adaptation=replace(GatewayConfig().adaptation, enabled=False)), machine)
    before = core.coordinator.valves
    core.adopt_learners(warm)
    assert core.coordinator.valves == before and core.learned_twins == [None, None, None]
    assert core.learned_version == 0


def test_a_sensor_reading_20_percent_short_is_caught_by_the_learned_check_only(machine, warm):
    """The arm's reading scaled by 0.8 from 1.08 s (campaign case 625, dangerous: 42 mm of gap if nothing stops
    it). The machine file's twin lets it pass (its ±8 % and ±12 ‰ hide it at that speed); the learned check
    raises NOT_RESPONDING_ARM within 0.5 s."""
    assert draw(625, 0, machine).fault == "gain:arm:1.08:600.0:gain=0.798"
    first, faults, _ = _case(machine, warm, 625)
    assert first is not None and first < 0.5
    assert faults == ("NOT_RESPONDING_ARM",)
    off, _, _ = _case(machine, warm, 625, check=False)
    assert off is None


def test_the_healthy_simulated_machine_raises_nothing_and_keeps_a_margin(machine, warm):
    """No fault, the simulated machine's model mismatch and noise: the learned check stays quiet on every rod
    through the stick's hold and the stop (its largest ratio below 0.8)."""
    config = GatewayConfig()
    core = GatewayCore(config, machine)
    core.adopt_learners(warm)
    node = build_node("approach", machine=machine, start_reach_m=5.0, seed=3, trace_period_s=1e12)
    node.operator = HoldOperator(0.6, -0.3, 4.0)
    node.operator_state = node.operator.start()
    rig = Lockstep(core, node, bus=False)
    worst = 0.0
    moving = 0
    while rig.t < 6.0:
        rig.cycle()
        assert core.report.state != State.FAULT, core.report.active_faults
        worst = max(worst, *(v.ratio for v in core.learned_verdicts))
        moving += any(core.report.spool_permille)
    assert moving > 300
    assert 0.05 < worst < 0.8


def test_a_fault_of_the_rod_ends_its_check_until_its_learner_has_converged_again(machine, warm, caplog):
    """After NOT_RESPONDING_ARM latches, the arm's learner starts over and its check is off; the boom and the stand
    keep theirs. The journal names the rod and both ratios, once."""
    with caplog.at_level(logging.ERROR, logger="gateway"):
        first, faults, core = _case(machine, warm, 625)
    assert faults == ("NOT_RESPONDING_ARM",)
    assert core.learned_twins[1] is None and core._learned_checks[1] is None
    assert core.learned_twins[0] is not None and core.learned_twins[2] is not None
    assert math.sqrt(core.learners[1].sides[0].p_gg) == pytest.approx(TWIN.gain_tolerance / 2.0)
    lines = [r.getMessage() for r in caplog.records if "learned valve" in r.getMessage()]
    assert len(lines) == 1 and lines[0].startswith("t=1.")
    assert " s the arm rod disagrees with its learned valve (ratio 1." in lines[0]
    assert lines[0].endswith(" against the machine file's): NOT_RESPONDING")


def test_a_rod_is_checked_although_the_rod_before_it_is_not_armed(machine, warm):
    """The boom's learner not converged (its check off), the arm's and the stand's armed: case 625's arm fault is
    still caught by the arm's learned check within 0.5 s."""
    import copy

    partial = copy.deepcopy(warm)
    for side in partial[0].sides:
        side.p_gg, side.p_dd = 0.04 ** 2, 6.0 ** 2
    first, faults, core = _case(machine, partial, 625)
    assert first is not None and first < 0.5 and faults == ("NOT_RESPONDING_ARM",)


def test_manual_mode_arms_the_check_mid_motion_without_a_false_alarm(machine, monkeypatch):
    """Manual mode holds no line, so the coordinator takes learned valves, and the check is armed, while the rods
    move (the manual square job: the boom at 0.23 m/s). The new check starts from the twin's rod velocity, not
    from rest: no fault in the whole job (from rest, the boom's armed check alarmed 60 ms later)."""
    from verification.bench import run_session

    armed: list[tuple[float, float]] = []
    apply = GatewayCore._apply_learned

    def spy(self):
        before = [t is not None for t in self.learned_twins]
        apply(self)
        for i, t in enumerate(self.learned_twins):
            if t is not None and not before[i]:
                armed.append((i, self.estimators[i].velocity_m_s))

    monkeypatch.setattr(GatewayCore, "_apply_learned", spy)
    result = run_session("manual-square", machine=machine)
    assert result.faults == [] and result.final_state == "READY"
    assert any(abs(v) > 0.1 for _, v in armed), armed
