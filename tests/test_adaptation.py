"""The online valve learner (gateway/adaptation.py): it finds a section's true gain and deadband from what was sent
and what the sensor showed, never leaves the twin's tolerances, learns nothing in unclean conditions, and forgets
what a faulty sensor may have taught it."""

from __future__ import annotations

import math

import pytest

from gateway import adaptation as ad
from gateway.config import GatewayConfig
from gateway.plausibility import TwinConfig
from gateway.safety import Fault, State
from gateway.valve import ValveCharacteristic, machine_valves, velocity_for_flow_m_s
from sim.faults import parse_fault
from sim.machine import TRUE_DEADBAND_PERMILLE, TRUE_GAIN

from gateway_helpers import ENABLE, ENABLED, Rig
from sim.operators import JoystickCommand

TWIN = TwinConfig()
DT = 0.01


def _learner(machine, section: int = 1) -> ad.RodLearner:
    nominal = machine_valves(machine)
    (learner,) = ad.learners(machine.cylinders[section:section + 1], nominal[section:section + 1],
                             nominal[section:section + 1], TWIN.gain_tolerance, TWIN.deadband_tolerance_permille)
    return learner


def _drive(learner: ad.RodLearner, true: ValveCharacteristic, cylinder, spools: list[tuple[float, float]],
           *, fit: bool = True, lag_s: float = 0.060, start_m: float = 0.3) -> int:
    """Hold each (spool, seconds) in turn on a rod whose true valve is `true`: its velocity lags the flow's by
    lag_s, a reading every cycle; the number of observations learned from."""
    x, v, t, n = start_m, 0.0, 0.0, 0
    decay = math.exp(-DT / lag_s)
    for spool, seconds in spools:
        for _ in range(round(seconds / DT)):
            target = velocity_for_flow_m_s(cylinder, true.flow_l_min(spool))
            x += target * DT + (v - target) * lag_s * (1.0 - decay)
            v = target + (v - target) * decay
            t += DT
            n += ad.step(learner, ad.AdaptConfig(), lag_s, TWIN.gain_tolerance, TWIN.deadband_tolerance_permille, DT,
                         spool, x, t, fit)
    return n


LEVELS = [(250.0, 1.0), (0.0, 0.5), (600.0, 0.6), (0.0, 0.5), (-300.0, 1.0), (0.0, 0.5), (-700.0, 0.5), (0.0, 0.3)]
"""Two levels per direction with rests: enough to tell a gain from a deadband (a fresh learner's whole input)."""


def test_it_learns_each_directions_gain_and_deadband(machine):
    """A section 5 % strong with a 90 ‰ deadband (the model says 1.00 and 80) is learned to 0.3 % and 1 ‰ per
    direction in under 5 s of motion."""
    nominal = machine_valves(machine)[1]
    true = ValveCharacteristic(nominal.flow_at_full_l_min * 1.05, 90.0)
    learner = _learner(machine)
    n = _drive(learner, true, machine.cylinders[1], LEVELS)
    assert n >= 30
    for side in learner.sides:
        assert side.gain == pytest.approx(1.05, abs=0.003)
        assert side.deadband_permille == pytest.approx(90.0, abs=1.0)
    learned = ad.valve(learner, nominal.min_flow_l_min)
    for flow in (20.0, -20.0, 60.0, -60.0):
        assert true.flow_l_min(learned.spool_permille(flow)) == pytest.approx(flow, rel=0.01)


def test_what_it_learns_stays_within_the_twins_tolerances(machine):
    """A section 30 % strong with a 40 ‰ deadband: the learned gain stops at +8 %, the deadband within 80 ± 12 ‰,
    where the twin (which keeps the machine file's valve) still accepts it: it never plans with a valve the twin
    would call faulty."""
    nominal = machine_valves(machine)[1]
    true = ValveCharacteristic(nominal.flow_at_full_l_min * 1.3, 40.0)
    learner = _learner(machine)
    _drive(learner, true, machine.cylinders[1], LEVELS * 3)
    for side in learner.sides:
        assert side.gain == pytest.approx(1.0 + TWIN.gain_tolerance)
        assert abs(side.deadband_permille - 80.0) <= TWIN.deadband_tolerance_permille + 1e-9


def test_nothing_is_learned_when_unfit_or_inside_the_deadbands_uncertain_zone(machine):
    """The caller's conditions (not ACTIVE, a fault, a twin alarm, the pump near its limit), spools within the
    deadband's uncertain zone (0 < |s| <= 97 ‰) and the 4 lag times after one teach nothing."""
    nominal = machine_valves(machine)[1]
    true = ValveCharacteristic(nominal.flow_at_full_l_min * 1.05, 90.0)
    learner = _learner(machine)
    assert _drive(learner, true, machine.cylinders[1], LEVELS, fit=False) == 0
    assert [(s.gain, s.deadband_permille) for s in learner.sides] == [(1.0, 80.0), (1.0, 80.0)]
    learner = _learner(machine)
    assert _drive(learner, true, machine.cylinders[1], [(95.0, 2.0), (-95.0, 2.0)]) == 0
    learner = _learner(machine)
    n = _drive(learner, true, machine.cylinders[1], [(95.0, 0.5), (300.0, 0.5)])
    assert 0 < n <= math.ceil((0.5 - 4 * 0.060) / ad.AdaptConfig().window_s)


def test_a_rod_in_its_cushions_teaches_nothing(machine):
    """Within cushion_m of a stroke end (end cushions slow a rod whatever the spool) nothing is learned."""
    nominal = machine_valves(machine)[1]
    true = ValveCharacteristic(nominal.flow_at_full_l_min * 1.05, 90.0)
    learner = _learner(machine)
    assert _drive(learner, true, machine.cylinders[1], [(-150.0, 1.0)], start_m=0.05) == 0


def _active(machine, config: GatewayConfig | None = None, faults: tuple = ()) -> Rig:
    rig = Rig(machine, config=config or GatewayConfig(), start_reach_m=5.0, faults=faults)
    rig.to_ready()
    rig.run_until(lambda c: c.report.state == State.ACTIVE, 0.2, ENABLED)
    return rig


def _flows(valve: ValveCharacteristic, spools) -> list[float]:
    return [valve.flow_l_min(float(x)) for x in spools]


def test_on_the_simulated_machine_the_coordinator_plans_with_what_was_learned(machine):
    """Out and back at 60 % on the simulated machine (gains 0.94 / 1.05 / 0.97, deadband 90 ‰, the model 1.00 and
    80): once at rest the coordinator's valves give each section's true flow at the spools it used within 2 % and
    less than half the machine file's error (3-27 %); with [adaptation] enabled = false it keeps the machine
    file's valves.
    (At one spool level per side a gain and a deadband are not told apart: the flow there is what is learned.)"""
    nominal = machine_valves(machine)[0]
    sim_valves = [ValveCharacteristic(nominal.flow_at_full_l_min * g, d) for g, d in zip(TRUE_GAIN,
                                                                                    TRUE_DEADBAND_PERMILLE)]
    for enabled in (True, False):
        cfg = GatewayConfig(adaptation=ad.AdaptConfig(enabled=enabled))
        rig = _active(machine, cfg)
        t0 = rig.t
        rig.run(3.0, JoystickCommand(0.0, 0.6, {ENABLE: 1}))
        rig.run(3.0, JoystickCommand(0.0, -0.6, {ENABLE: 1}))
        used = [sorted(s[i] for _, s in rig.spools_since(t0 + 0.5) if abs(s[i]) > 100) for i in range(3)]
        rig.run(0.5, ENABLED)
        valves = rig.core.coordinator.valves
        if not enabled:
            assert rig.core.learners == ()
            assert all(_flows(v, range(-1000, 1001, 25)) == _flows(nominal, range(-1000, 1001, 25)) for v in valves)
            continue
        for i, (valve, true) in enumerate(zip(valves, sim_valves)):
            levels = used[i][len(used[i]) // 4::len(used[i]) // 2]           # one level per direction
            assert len(levels) == 2 and levels[0] < 0 < levels[1], levels
            for q_learned, q_true, q_nominal in zip(_flows(valve, levels), _flows(true, levels),
                                                    _flows(nominal, levels)):
                assert q_learned == pytest.approx(q_true, rel=0.02), (i, levels)
                assert abs(q_learned / q_true - 1.0) < abs(q_nominal / q_true - 1.0) / 2.0, (i, levels)


def test_a_sensor_fault_resets_that_rods_learning(machine):
    """A frozen arm sensor latches NOT_RESPONDING_ARM: the arm's learner is back at the machine file's valve (what
    the fault may have taught is forgotten), the boom's keeps what it learned."""
    rig = _active(machine, faults=(parse_fault("freeze:arm:4.0:30"),))
    rig.run(4.0 - rig.t, JoystickCommand(0.0, 0.6, {ENABLE: 1}))
    assert all(learner.updates > 5 for learner in rig.core.learners)
    rig.run_until(lambda c: c.report.state == State.FAULT, 1.0, JoystickCommand(0.0, 0.6, {ENABLE: 1}))
    assert Fault.NOT_RESPONDING_ARM in rig.last.report.active_faults
    rig.run(0.1, ENABLED)
    boom, arm, _ = rig.core.learners
    assert arm.updates == 0 and [(s.gain, s.deadband_permille) for s in arm.sides] == [(1.0, 80.0), (1.0, 80.0)]
    assert boom.updates > 5 and any(s.gain != 1.0 for s in boom.sides)
    spools = range(-1000, 1001, 25)
    assert _flows(rig.core.coordinator.valves[1], spools) == _flows(machine_valves(machine)[1], spools)


def test_the_learned_file_carries_what_was_learned_into_the_next_start(machine, tmp_path):
    """gateway run's learned file: written when the coordinator took learned valves (atomically, 0640), read at the
    next start, where the coordinator plans with them from the first cycle; a fault still resets a rod to the
    machine file's valve, not to the file's."""
    from gateway import learned

    path = tmp_path / "learned.toml"
    rig = _active(machine)
    saver = learned.Saver(str(path), clock=lambda: rig.t)
    saver.tick(rig.core)
    rig.run(3.0, JoystickCommand(0.0, 0.6, {ENABLE: 1}))
    rig.run(0.5, ENABLED)
    assert saver.tick(rig.core) and path.exists() and (path.stat().st_mode & 0o777) == learned.FILE_MODE
    before = rig.core.coordinator.valves
    cal = learned.load(str(path))
    assert cal is not None
    warm = GatewayConfig()
    from gateway.core import GatewayCore

    core = GatewayCore(warm, machine, learned=cal)
    spools = range(-1000, 1001, 50)
    for a, b in zip(core.coordinator.valves, before):
        assert _flows(a, spools) == pytest.approx(_flows(b, spools), rel=1e-5, abs=1e-6)
    assert all(s.p_gg == pytest.approx((TWIN.gain_tolerance / 2) ** 2) for ln in core.learners for s in ln.sides)
    assert core.learners[0].start == ((1.0, 80.0), (1.0, 80.0))


def test_a_bad_learned_file_is_named_and_not_used(machine, tmp_path, caplog):
    """A learned file that does not parse, leaves a bound or lies beyond the twin's tolerances: an error line naming
    the file and the field, and the coordinator starts from the machine file's valves (what it uses without one)."""
    from gateway import learned
    from gateway.core import GatewayCore

    nominal = machine_valves(machine)
    spools = range(-1000, 1001, 50)
    for text, field in (("format = 1\n[valves.boom.extend]\ngain = 7.0\n", "valves.boom.extend.gain"),
                        ("format = 1\n[valves.arm.retract]\ngain = 1.2\n", "valves.arm.retract.gain"),
                        ("not toml ][", "")):
        path = tmp_path / "learned.toml"
        path.write_text(text)
        caplog.clear()
        core = GatewayCore(GatewayConfig(), machine, learned=learned.load(str(path)))
        assert any(str(path) in r.getMessage() and field in r.getMessage() for r in caplog.records
                   if r.levelname == "ERROR"), [r.getMessage() for r in caplog.records]
        assert all(_flows(v, spools) == _flows(n, spools) for v, n in zip(core.coordinator.valves, nominal))
    assert learned.load(str(tmp_path / "none.toml")) is None


def test_a_learned_file_that_cannot_be_written_stops_the_writing_not_the_loop(machine, tmp_path):
    from gateway import learned

    rig = _active(machine)
    saver = learned.Saver(str(tmp_path / "no" / "such" / "dir" / "learned.toml"), clock=lambda: rig.t)
    saver.tick(rig.core)
    rig.run(3.0, JoystickCommand(0.0, 0.6, {ENABLE: 1}))
    rig.run(0.5, ENABLED)
    assert not saver.tick(rig.core) and saver.failed
    assert not saver.flush(rig.core)


def test_late_cycles_do_not_bias_what_is_learned(machine):
    """The gateway's cycles 3-43 ms apart (a loaded real-time host), the sensor on its own 10 ms clock: each reading
    matched at its receive time (the cycle split where it arrived, the rest carried into the next window), the
    section is learned as well as on a steady clock (0.3 %, 1 ‰)."""
    nominal = machine_valves(machine)[1]
    true = ValveCharacteristic(nominal.flow_at_full_l_min * 1.05, 90.0)
    cyl = machine.cylinders[1]
    learner = _learner(machine)
    lag, cfg = 0.060, ad.AdaptConfig()
    gaps = [0.010, 0.028, 0.043, 0.003, 0.010, 0.021, 0.006, 0.009]
    x = v = t = 0.0
    x = 0.3
    sample_x, sample_t = x, 0.0
    k = 0
    for spool, seconds in LEVELS:
        end = t + seconds
        while t < end:
            dt = gaps[k % len(gaps)]
            k += 1
            n_sub = max(1, round(dt / 0.001))
            for _ in range(n_sub):                      # the true rod, 1 ms steps; a sample every 10 ms
                target = velocity_for_flow_m_s(cyl, true.flow_l_min(spool))
                h = dt / n_sub
                d = math.exp(-h / lag)
                x += target * h + (v - target) * lag * (1.0 - d)
                v = target + (v - target) * d
                t += h
                if math.floor(t / 0.010 + 1e-9) > math.floor(sample_t / 0.010 + 1e-9):
                    sample_x, sample_t = x, t
            fresh = t - sample_t < dt
            ad.step(learner, cfg, lag, TWIN.gain_tolerance, TWIN.deadband_tolerance_permille, dt, spool,
                    sample_x if fresh else None, t, True, t - sample_t)
    for side in learner.sides:
        assert side.gain == pytest.approx(1.05, abs=0.003)
        assert side.deadband_permille == pytest.approx(90.0, abs=1.0)
