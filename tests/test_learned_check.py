"""The learned check (gateway.adaptation.learned_check, GatewayCore._check_learned): once a rod's learner has
converged, its readings are also checked against the valve as learned, within the learner's own spread. It
catches a sensor whose scale goes wrong where the machine file's tolerances cannot, raises nothing on the
simulated machine's healthy mismatch, and ends with a fault of the rod."""

from __future__ import annotations

import copy
import logging
import math
from dataclasses import replace

import pytest

from gateway import adaptation as ad
from gateway import plausibility as pl
from gateway.config import GatewayConfig
from gateway.core import GatewayCore
from gateway.kinematics import modes
from gateway.plausibility import TwinConfig
from gateway.safety import Fault, State
from gateway.valve import machine_valves, velocity_for_flow_m_s
from sim.faults import parse_fault
from sim.scenarios import build_node
from verification.campaign import HoldOperator, draw, warm_learners
from verification.rig import Lockstep

from gateway_helpers import ENABLE, MODE, STAND_EXTEND, Bench, adopt_converged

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


@pytest.mark.parametrize("field, bound", [("gain", 1.0 + TWIN.gain_tolerance), ("gain", 1.0 - TWIN.gain_tolerance),
                                          ("deadband_permille", 80.0 + TWIN.deadband_tolerance_permille),
                                          ("deadband_permille", 80.0 - TWIN.deadband_tolerance_permille)])
def test_an_estimate_one_step_inside_the_learning_bound_arms_the_check(machine, field, bound):
    """The learner's clamp puts a held estimate exactly on the bound; the nearest float inside it is a learned
    value like any other: the check arms (either side)."""
    for side in (0, 1):
        learner = _converge(_learner(machine), 0.005, 1.0)
        setattr(learner.sides[side], field, math.nextafter(bound, 1.0 if field == "gain" else 80.0))
        assert ad.learned_check(learner, CFG, TWIN) is not None
        setattr(learner.sides[side], field, bound)
        assert ad.learned_check(learner, CFG, TWIN) is None


def test_a_spread_exactly_at_the_convergence_limits_counts_as_converged(machine):
    """Limits 1/64 and 2.5 per mille (exact in binary), each side's spread exactly on them: armed, with the
    tolerances three spreads (4.69 %, 7.5 per mille)."""
    cfg = replace(CFG, converged_gain_sd=1.0 / 64.0, converged_deadband_sd_permille=2.5)
    check = ad.learned_check(_converge(_learner(machine), 1.0 / 64.0, 2.5), cfg, TWIN)
    assert check is not None
    assert check.twin.gain_tolerance == 3.0 / 64.0 and check.twin.deadband_tolerance_permille == 7.5


def test_the_tolerances_follow_the_configured_sigmas_and_floors(machine):
    """check_sigmas 4 with spreads 0.5 % / 0.5 per mille: 2 % (four spreads) and the 3 per mille floor (four
    spreads are 2); floors 0.5 % / 0.5 per mille with spreads 0.1 % / 0.1 per mille: three spreads, 0.5 % and
    0.5 per mille (the floors), the deadband's speed from 0.5 per mille."""
    check = ad.learned_check(_converge(_learner(machine), 0.005, 0.5), replace(CFG, check_sigmas=4.0), TWIN)
    assert check.twin.gain_tolerance == pytest.approx(0.02)
    assert check.twin.deadband_tolerance_permille == 3.0
    low = replace(CFG, check_gain_floor=0.005, check_deadband_floor_permille=0.5)
    learner = _converge(_learner(machine), 0.001, 0.1)
    check = ad.learned_check(learner, low, TWIN)
    assert check.twin.gain_tolerance == 0.005 and check.twin.deadband_tolerance_permille == 0.5
    q = 1.03 * learner.nominal_full_l_min * 0.5 / (1000.0 - 85.0)
    assert check.open_speeds_m_s[0] == pytest.approx(velocity_for_flow_m_s(machine.cylinders[1], q))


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


@pytest.mark.parametrize("spool, reading, pump_limited, learned, speed", [
    (400.0, 0.7, False, True, 0.011),        # extending where the learner learns: its tolerances, its extend speed
    (-400.0, 0.7, False, True, 0.013),       # retracting: its retract speed
    (0.0, 0.7, False, True, 0.0),            # closed: no deadband speed
    (400.0, 0.03, False, False, 0.021),      # in a cushion: the machine file's twin, its extend speed
    (-400.0, 1.38, False, False, 0.023),     # ... its retract speed
    (-97.0, 0.7, False, False, 0.023),       # the deadband's uncertain zone
    (1.0, 0.7, False, False, 0.021),         # ... the smallest extend command in it
    (-400.0, 0.7, True, False, 0.023),       # the pump near its limit
    (0.0, 0.7, True, False, 0.0),
])
def test_each_cycle_is_judged_with_the_learners_rule_only_where_it_learns(machine, spool, reading, pump_limited,
                                                                        learned, speed):
    """learned_rule: the learned tolerances and deadband speeds where the learner learns, the machine file's
    twin's (TwinConfig, RodModel.deadband_speed_m_s) elsewhere; the speed of the side the spool opens (each
    side's differs: the annulus moves faster per flow), none with the valve closed."""
    learner = _converge(_learner(machine), 0.005, 1.0)
    check = replace(ad.learned_check(learner, CFG, TWIN), open_speeds_m_s=(0.011, 0.013))
    settings, got = ad.learned_rule(check, learner, CFG, TWIN, (0.021, 0.023), spool, reading, pump_limited)
    assert settings is (check.twin if learned else TWIN)
    assert got == speed


def _bench_with_learned_gain(machine, gain: float, **config):
    """gateway_helpers.Bench (the rods move as the machine file's valves say) with converged learners that
    hold every section `gain` times the machine file's flow: the learned check is armed and the truth lies
    (gain - 1) outside it."""
    b = Bench(machine, GatewayConfig(**config))
    adopt_converged(b.core, gain)
    return b


def _manual_full_levers(b, seconds: float) -> tuple[int, float]:
    """Manual mode, the boom and arm levers and the stand's extend button full: (cycles the pump shared its flow,
    the learned check's largest ratio)."""
    b.to_ready()
    b.run(0.04, buttons={MODE: 1})
    b.run(0.04, buttons={})
    b.run(0.04, buttons={ENABLE: 1})
    b.stick(x=-1.0, y=1.0, buttons={ENABLE: 1, STAND_EXTEND: 1})
    shared, worst = 0, 0.0
    for _ in range(round(seconds / 0.01)):
        b.cycle()
        assert b.state is State.ACTIVE, b.faults
        shared += bool(b.core.report.flags & int(modes.Mode.PUMP_FLOW))
        worst = max(worst, *(v.ratio for v in b.core.learned_verdicts))
    return shared, worst


def test_where_the_pump_shares_its_flow_the_learned_check_allows_what_the_twin_allows(machine):
    """Learned valves 7.5 % stronger than the sections really are. Manual mode, all three levers full in the
    standard speed mode: the 300 L/min pump is shared for the first 0.6 s, where the learned model (no pump
    sharing learned) is not trusted: no fault in 1 s, the largest ratio near 0.5 (judged by the learned spread,
    NOT_RESPONDING at 0.7 s). The same learned valves on a coordinated line, pump free: NOT_RESPONDING."""
    shared, worst = _manual_full_levers(_bench_with_learned_gain(machine, 1.075), 1.0)
    assert shared > 40 and 0.3 < worst < 0.7
    b = _bench_with_learned_gain(machine, 1.075)
    b.to_active()
    b.run(2.5, x=1.0)
    assert b.state is State.FAULT and b.faults & {Fault.NOT_RESPONDING_BOOM, Fault.NOT_RESPONDING_ARM,
                                                  Fault.NOT_RESPONDING_STAND}


def test_in_a_cylinders_own_end_cushion_the_learned_check_allows_what_the_twin_allows(machine):
    """The cylinders throttle their last 60 mm (the rods 15 % slower there than the valve says), which the learner
    does not learn. Learned valves equal to the machine file's; the stand retracts into its end cushion down to the
    coordinator's stop margin: no fault (the largest learned ratio 0.66, judged by the machine file's tolerances
    there; by the learned spread, NOT_RESPONDING_STAND at 1.56 s)."""
    class Cushioned(Bench):
        def cycle(self, *args, **kwargs):
            before = list(self.rods)
            out = super().cycle(*args, **kwargs)
            for i, cyl in enumerate(self.machine.cylinders):
                if before[i] < 0.06 or before[i] > cyl.stroke_m - 0.06:
                    self.rods[i] = before[i] + (self.rods[i] - before[i]) * 0.85
            return out

    b = Cushioned(machine)
    adopt_converged(b.core)
    b.rods[2] = 0.12
    b.to_active()
    b.stick(x=-1.0)                                     # at this pose, pulling in retracts the stand
    worst = 0.0
    for _ in range(250):
        b.cycle()
        assert b.state is State.ACTIVE, b.faults
        worst = max(worst, b.core.learned_verdicts[2].ratio)
    assert b.rods[2] < 0.035 and b.core.learned_twins[2] is not None
    assert 0.4 < worst < 0.85


def test_a_check_whose_learner_no_longer_counts_as_converged_ends_quietly(machine):
    """Armed on every rod while a line runs (ratios above 0), the coordinator then takes learners of which the
    arm's retract spread has grown past the 1.2 % limit: the arm's check ends (no twin, the quiet verdict), the
    boom's and the stand's go on with their own windows and ratios, and nothing is raised."""
    b = _bench_with_learned_gain(machine, 1.0)
    b.to_active()
    b.run(1.0, x=0.5)
    twins = list(b.core.learned_twins)
    assert min(v.ratio for v in b.core.learned_verdicts) > 0.0
    learners = copy.deepcopy(b.core.learners)
    learners[1].sides[1].p_gg = 0.013 ** 2
    b.core.adopt_learners(learners)
    assert b.core.learned_twins[1] is None and b.core.learned_verdicts[1] is pl.QUIET
    assert b.core.learned_twins[0] is twins[0] and b.core.learned_twins[2] is twins[2]
    assert b.core.learned_verdicts[0].ratio > 0.0 and b.core.learned_verdicts[2].ratio > 0.0
    b.run(0.5)
    assert b.state is State.ACTIVE and b.core.learned_verdicts[1] is pl.QUIET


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
