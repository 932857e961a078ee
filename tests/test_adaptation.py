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
           *, fit: bool = True, lag_s: float = 0.060, start_m: float = 0.3, t0: float = 0.0) -> int:
    """Hold each (spool, seconds) in turn on a rod whose true valve is `true`: its velocity lags the flow's by
    lag_s, a reading every cycle, the clock from t0; the number of observations learned from."""
    x, v, t, n = start_m, 0.0, t0, 0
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


# --- what the mutation run of gateway/adaptation.py and gateway/learned.py showed untested -----------------------

def _true_valve(machine, gain: float = 1.05, deadband: float = 90.0) -> ValveCharacteristic:
    return ValveCharacteristic(machine_valves(machine)[1].flow_at_full_l_min * gain, deadband)


def _sides_of(learner: ad.RodLearner) -> list[tuple[float, float, float, float]]:
    return [(s.gain, s.deadband_permille, s.p_gg, s.p_dd) for s in learner.sides]


def test_a_reset_learner_learns_exactly_as_a_new_one(machine):
    """After a reset mid-motion (a fault on the rod) nothing of the old motion lingers: fed the same motion, the
    reset learner ends bit for bit where a new one does (its lagged spool, window and cleanliness all start over),
    and a new learner's prior is half the twin's tolerance in gain and in deadband."""
    true, cyl = _true_valve(machine), machine.cylinders[1]
    fresh = _learner(machine)
    assert [(s.p_gg, s.p_dd) for s in fresh.sides] == [((TWIN.gain_tolerance / 2) ** 2,
                                                        (TWIN.deadband_tolerance_permille / 2) ** 2)] * 2
    used = _learner(machine)
    _drive(used, true, cyl, [(600.0, 0.7), (-450.0, 0.4)])
    ad.reset(used)
    used.updates = 0
    n_used = _drive(used, true, cyl, LEVELS)
    n_fresh = _drive(fresh, true, cyl, LEVELS)
    assert n_used == n_fresh == fresh.updates == used.updates
    assert _sides_of(used) == _sides_of(fresh)


def test_the_deadbands_uncertain_zone_ends_at_its_stated_edge(machine):
    """Spools up to and including deadband + tolerance + margin (80 + 12 + 5 = 97 ‰) teach nothing; 98 ‰ does."""
    true, cyl = _true_valve(machine, deadband=85.0), machine.cylinders[1]
    zone = 80.0 + TWIN.deadband_tolerance_permille + ad.AdaptConfig().uncertain_margin_permille
    assert _drive(_learner(machine), true, cyl, [(zone, 1.0)]) == 0
    assert _drive(_learner(machine), true, cyl, [(zone + 1.0, 1.0)]) > 0


def test_a_rod_near_either_stroke_end_teaches_nothing(machine):
    """Within cushion_m (60 mm) of the far end as of the near one; 80 mm from it the learner learns."""
    true, cyl = _true_valve(machine), machine.cylinders[1]
    assert _drive(_learner(machine), true, cyl, [(150.0, 1.0)], start_m=cyl.stroke_m - 0.055) == 0
    assert _drive(_learner(machine), true, cyl, [(-150.0, 1.0)], start_m=cyl.stroke_m - 0.20) > 0


def test_a_window_with_both_sides_open_teaches_nothing(machine):
    """A rod reversing every 40 ms (each 0.1 s window sees both sides open) gives no observation in 2 s of it,
    where the same learner, moving one way first, learned from every window after the 4 lag times' settling."""
    true, cyl = _true_valve(machine), machine.cylinders[1]
    learner = _learner(machine)
    assert _drive(learner, true, cyl, [(300.0, 0.51)]) == 2
    assert _drive(learner, true, cyl, [(400.0, 0.04), (-400.0, 0.04)] * 25, t0=0.51) == 0
    assert learner.updates == 2


def test_the_learner_follows_a_valve_that_changes(machine):
    """Converged on a section at 1.00 / 80 ‰, the section then turns 4 % stronger (a warming oil), later its
    deadband 8 ‰ wider: the random walk keeps the learner open, so within a minute (130 windows of motion) it is
    within 0.5 % of the new gain, and within two minutes 2.5 ‰ of the new deadband (a filter whose uncertainty
    only shrinks would stay near the old values)."""
    cyl = machine.cylinders[1]
    learner = _learner(machine)
    def work(true: ValveCharacteristic, minutes: float, t0: float) -> int:
        """Repeat LEVELS (4.8 s each) for this long, the rod back at mid-stroke before each (no cushion)."""
        n = 0
        for k in range(round(minutes * 60.0 / 4.8)):
            learner.reading_m = None                           # each motion starts a window of its own
            n += _drive(learner, true, cyl, LEVELS, t0=t0 + 10.0 * k)
        return n

    work(_true_valve(machine, 1.0, 80.0), 0.1, 0.0)
    assert work(_true_valve(machine, 1.04, 80.0), 1.0, 100.0) > 100
    for side in learner.sides:
        assert side.gain == pytest.approx(1.04, abs=0.005)
        assert side.deadband_permille == pytest.approx(80.0, abs=2.0)
    work(_true_valve(machine, 1.04, 88.0), 2.0, 1000.0)          # then its deadband wears 8 per mille wider
    for side in learner.sides:
        assert side.deadband_permille == pytest.approx(88.0, abs=2.5)


def test_a_reading_closes_its_window_at_its_receive_time(machine):
    """A late cycle (20 ms) whose reading arrived 7 ms before it: the window closes at the reading's time, and the
    last 7 ms of the lagged spool's integral open the next window (the exact integral of the first-order lag)."""
    learner = _learner(machine)
    cfg, lag, s = ad.AdaptConfig(), 0.060, 500.0
    x, t = 0.3, 0.0
    for _ in range(40):                                           # settled, a window open
        t += 0.01
        x += 0.001
        ad.step(learner, cfg, lag, TWIN.gain_tolerance, TWIN.deadband_tolerance_permille, 0.01, s, x, t, True)
    while t - learner.window_start_s < cfg.window_s - 0.015:
        t += 0.01
        ad.step(learner, cfg, lag, TWIN.gain_tolerance, TWIN.deadband_tolerance_permille, 0.01, s, None, t, True)
    u0 = list(learner.lagged)
    dt, age = 0.020, 0.007
    t += dt
    updates = learner.updates
    ad.step(learner, cfg, lag, TWIN.gain_tolerance, TWIN.deadband_tolerance_permille, dt, s, x + 0.002, t, True, age)
    assert learner.updates == updates + 1
    assert learner.window_start_s == pytest.approx(t - age)
    for k, w in enumerate((s / 1000.0, 1.0, 0.0, 0.0)):           # integral of w + (u0 - w) e^(-tau/lag), last 7 ms
        tail = w * age + (u0[k] - w) * lag * (math.exp(-(dt - age) / lag) - math.exp(-dt / lag))
        assert learner.integral[k] == pytest.approx(tail, abs=1e-12)
        assert learner.after[k] == pytest.approx(tail, abs=1e-12)


def test_the_saver_writes_what_is_new_at_most_once_a_minute_and_at_stop(machine, tmp_path):
    """Nothing new: no write. Newly learned valves: written at once the first time (the header says by whom; read
    back, the file is its source); after that not within SAVE_EVERY_S of the last write, except by flush (the
    stop). No path, or no learner (adaptation off): never."""
    from gateway import learned

    def learn(stick_y: float) -> None:
        rig.run(2.0, JoystickCommand(0.0, stick_y, {ENABLE: 1}))
        rig.run(0.3, ENABLED)

    path = tmp_path / "learned.toml"
    rig = _active(machine)
    now = {"t": 0.0}
    saver = learned.Saver(str(path), clock=lambda: now["t"])
    assert not saver.tick(rig.core) and not path.exists()                      # the start: on file already
    learn(0.6)
    now["t"] = 1.0
    assert saver.tick(rig.core) and path.read_text().startswith("# written by gateway run")
    assert learned.load(str(path)).source == str(path)
    assert not saver.tick(rig.core)                                             # nothing new since
    learn(-0.6)
    now["t"] = 11.0
    assert not saver.tick(rig.core)                                             # new, but within the minute
    assert saver.flush(rig.core)                                                # the stop writes it
    learn(0.6)
    now["t"] = 11.0 + learned.SAVE_EVERY_S
    assert saver.tick(rig.core)
    assert not learned.Saver(None).flush(rig.core)
    off = GatewayCore_off(machine)
    assert not learned.Saver(str(tmp_path / "off.toml")).flush(off) and not (tmp_path / "off.toml").exists()


def GatewayCore_off(machine):
    from gateway.core import GatewayCore

    return GatewayCore(GatewayConfig(adaptation=ad.AdaptConfig(enabled=False)), machine)


def _learned_then_unwritable(machine, tmp_path):
    """A gateway that learned from 2 s of motion and came to rest, and a learned file it cannot write."""
    from gateway import learned

    rig = _active(machine)
    bad = tmp_path / "no" / "dir" / "learned.toml"
    saver = learned.Saver(str(bad), clock=lambda: rig.t + 100.0)
    saver.tick(rig.core)
    rig.run(2.0, JoystickCommand(0.0, 0.6, {ENABLE: 1}))
    rig.run(0.3, ENABLED)
    return rig, bad, saver


def test_the_learned_files_journal_lines_name_the_file(machine, tmp_path, caplog):
    """At start: "none yet" or "starts from the valves learned before", naming the file; a bad file: the error and
    "not used"; a write that fails: the file, the OS error, and no more attempts."""
    import logging

    from gateway import learned

    caplog.set_level(logging.INFO, logger="gateway")
    path = tmp_path / "learned.toml"
    learned.load(str(path))
    assert any(str(path) in r.getMessage() and "none yet" in r.getMessage() for r in caplog.records)
    path.write_text("format = 1\n[valves.boom.extend]\ngain = 1.02\n")
    caplog.clear()
    assert learned.load(str(path)) is not None
    assert any(str(path) in r.getMessage() and "learned before" in r.getMessage() for r in caplog.records)
    path.write_text("format = 1\n[valves.boom.extend]\ngain = 9.0\n")
    caplog.clear()
    assert learned.load(str(path)) is None
    msgs = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(msgs) == 1 and str(path) in msgs[0] and "not used" in msgs[0] and "gain" in msgs[0]
    rig, bad, saver = _learned_then_unwritable(machine, tmp_path)
    caplog.clear()
    assert not saver.flush(rig.core)
    msgs = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(msgs) == 1 and str(bad) in msgs[0] and "No such file" in msgs[0] and "No such file" in saver.failed
    rig.run(2.0, JoystickCommand(0.0, -0.6, {ENABLE: 1}))           # more learned: no second attempt, no line
    rig.run(0.3, ENABLED)
    caplog.clear()
    assert not saver.flush(rig.core) and not [r for r in caplog.records if r.levelname == "ERROR"]
    nowhere = learned.Saver(None)                                   # no learned_file: nothing, however much is new
    nowhere.tick(rig.core)
    rig.run(2.0, JoystickCommand(0.0, 0.6, {ENABLE: 1}))
    rig.run(0.3, ENABLED)
    assert not nowhere.flush(rig.core)


def test_rest_a_repeated_cycle_time_and_a_reset_leave_the_learner_clean(machine):
    """At rest (spool 0) no window is an observation; a cycle with the same time as the last (dt 0: a stalled
    clock) changes nothing and raises nothing; a reset puts every running sum back to zero and the estimates to
    the starting model."""
    true, cyl = _true_valve(machine), machine.cylinders[1]
    learner = _learner(machine)
    assert _drive(learner, true, cyl, [(0.0, 1.0)]) == 0 and learner.updates == 0
    cfg, args = ad.AdaptConfig(), (0.060, TWIN.gain_tolerance, TWIN.deadband_tolerance_permille)
    x, t = 0.3, 10.0
    for _ in range(60):
        t, x = t + 0.01, x + 0.0015
        ad.step(learner, cfg, *args, 0.01, 400.0, x, t, True)
    assert not ad.step(learner, cfg, *args, 0.01, 400.0, None, t + 0.01, True, 0.003)   # no reading: nothing
    t += 0.01
    while not ad.step(learner, cfg, *args, 0.01, 400.0, x, t + 0.01, True):          # up to a window's close
        t, x = t + 0.01, x + 0.0015
    t += 0.01
    state = (list(learner.lagged), list(learner.integral), _sides_of(learner), learner.updates)
    for age in (0.0, 0.004):                                    # the same time again, with and without an age
        assert not ad.step(learner, cfg, *args, 0.0, 400.0, x, t, True, age)
    assert (list(learner.lagged), list(learner.integral), _sides_of(learner), learner.updates) == state
    ad.reset(learner)
    assert learner.lagged == learner.integral == learner.after == [0.0] * 4
    assert (learner.clean, learner.clean_since_s, learner.reading_m) == (False, None, None)
    assert [(s.gain, s.deadband_permille) for s in learner.sides] == list(learner.start)


# --- the second mutation run: the learner's edges, its update and its journal lines, pinned with numbers -------

def _run(learner: ad.RodLearner, cfg: ad.AdaptConfig, lag_s: float, cycles: list[tuple[float, float, float | None]],
         gain_tol: float = TWIN.gain_tolerance, deadband_tol: float = TWIN.deadband_tolerance_permille) -> list[int]:
    """Step the learner through (dt, spool, reading) cycles, the clock their running sum from 0 (exact in binary
    when the dts are); the indices (1-based) of the cycles whose reading it learned from."""
    t, out = 0.0, []
    for k, (dt, spool, reading) in enumerate(cycles, start=1):
        t += dt
        if ad.step(learner, cfg, lag_s, gain_tol, deadband_tol, dt, spool, reading, t, True):
            out.append(k)
    return out


def _rod_readings(machine, spool: float, cycles: int, dt: float = DT, lag_s: float = 0.060, start_m: float = 0.7,
                  gain: float = 1.05, deadband: float = 90.0) -> list[float]:
    """The readings of the arm rod driven by a section of this gain and deadband from rest, one a cycle."""
    true, cyl = _true_valve(machine, gain, deadband), machine.cylinders[1]
    target = velocity_for_flow_m_s(cyl, true.flow_l_min(spool))
    decay = math.exp(-dt / lag_s)
    x, v, out = start_m, 0.0, []
    for _ in range(cycles):
        x += target * dt + (v - target) * lag_s * (1.0 - decay)
        v = target + (v - target) * decay
        out.append(x)
    return out


@pytest.mark.parametrize("end", ["near", "far"])
def test_a_reading_exactly_at_the_cushions_edge_is_outside_it(machine, end):
    """A rod that comes to its last reading exactly cushion_m from a stroke end: that reading's window is learned
    from (the cushion is the zone strictly nearer the end); the same motion ending 1 µm nearer is not. cushion_m is
    62.5 mm here, a distance that is exact in binary from either end (1400 mm stroke)."""
    cyl = machine.cylinders[1]
    cfg = ad.AdaptConfig(cushion_m=0.0625)
    edge = cfg.cushion_m if end == "near" else cyl.stroke_m - cfg.cushion_m
    assert (edge if end == "near" else cyl.stroke_m - edge) == cfg.cushion_m
    spool = -300.0 if end == "near" else 300.0                  # moving toward that end
    path = _rod_readings(machine, spool, 51)
    for last, learns in ((edge, True), (edge + (1e-6 if end == "far" else -1e-6), False)):
        readings = [x - path[-1] + last for x in path[:-1]] + [last]
        assert all(cfg.cushion_m < x < cyl.stroke_m - cfg.cushion_m for x in readings[:-1])
        learned = _run(_learner(machine), cfg, 0.060, [(DT, spool, x) for x in readings])
        assert learned == ([41, 51] if learns else [41]), (last, learned)


def test_learning_starts_with_the_first_window_four_lag_times_after_the_uncertain_zone(machine):
    """On a clock exact in binary (1/64 s cycles, a 62.5 ms lag, 0.125 s windows of 8 cycles, a reading every
    cycle): the spool inside the uncertain zone (50 ‰) until 9/64 s, then 400 ‰ from cycle 10. The first window
    learned from is the first whose every cycle comes 4 lag times (16 cycles) or more after that: the one from
    cycle 25 to cycle 33, then every 8 cycles; windows are exactly 8 cycles long."""
    cfg = ad.AdaptConfig(window_s=0.125)
    dt, lag = 1.0 / 64.0, 0.0625
    readings = _rod_readings(machine, 400.0, 60, dt=dt, lag_s=lag)
    cycles = [(dt, 50.0 if k < 10 else 400.0, x) for k, x in enumerate(readings, start=1)]
    learner = _learner(machine)
    assert _run(learner, cfg, lag, cycles) == [33, 41, 49, 57]
    assert learner.window_start_s == 57 * dt


def test_a_stalled_clock_learns_exactly_what_a_steady_one_does(machine):
    """Every cycle followed by a second one at the same time (dt 0: a stalled clock), the reading arriving in the
    second: every window now closes in a dt-0 cycle, on either side of the valve, and the learner ends bit for bit
    where it ends when each reading comes in its own 10 ms cycle."""
    true, cyl = _true_valve(machine), machine.cylinders[1]
    steady, stalled = _learner(machine), _learner(machine)
    cfg = ad.AdaptConfig()
    x, v, t = 0.3, 0.0, 0.0
    decay = math.exp(-DT / 0.060)
    n_steady = n_stalled = 0
    for spool, seconds in LEVELS:
        for _ in range(round(seconds / DT)):
            target = velocity_for_flow_m_s(cyl, true.flow_l_min(spool))
            x += target * DT + (v - target) * 0.060 * (1.0 - decay)
            v = target + (v - target) * decay
            t += DT
            n_steady += ad.step(steady, cfg, 0.060, TWIN.gain_tolerance, TWIN.deadband_tolerance_permille, DT,
                                spool, x, t, True)
            assert not ad.step(stalled, cfg, 0.060, TWIN.gain_tolerance, TWIN.deadband_tolerance_permille, DT,
                               spool, None, t, True)
            n_stalled += ad.step(stalled, cfg, 0.060, TWIN.gain_tolerance, TWIN.deadband_tolerance_permille, 0.0,
                                 spool, x, t, True)
    assert n_steady == n_stalled >= 30
    assert _sides_of(stalled) == _sides_of(steady)
    assert all(abs(s.gain - 1.05) < 0.003 for s in stalled.sides)


def _ekf_reference(g: float, d: float, p: list[list[float]], u1: float, u0: float, moved: float, area: float,
                   sign: float, full: float, cfg: ad.AdaptConfig) -> tuple[float, float, list[list[float]]]:
    """One extended Kalman update of (gain, deadband) from first principles: the window's displacement of a rod
    whose flow is gain x full x (1000 |s| - d) / (1000 - d) L/min through the lag (u1, u0: the lagged |s|/1000 and
    "open" integrated over the window, s), its Jacobian by central differences, the walk added over the open time."""
    def displacement(g_: float, d_: float) -> float:
        return sign * g_ * full * (1000.0 * u1 - d_ * u0) / (1000.0 - d_) / 60000.0 / area     # 1 m³/s = 60000 L/min
    h = [(displacement(g + 1e-4, d) - displacement(g - 1e-4, d)) / 2e-4,
         (displacement(g, d + 1e-3) - displacement(g, d - 1e-3)) / 2e-3]
    p = [[p[0][0] + cfg.gain_walk_per_s ** 2 * u0, p[0][1]],
         [p[1][0], p[1][1] + cfg.deadband_walk_permille_per_s ** 2 * u0]]
    ph = [p[0][0] * h[0] + p[0][1] * h[1], p[1][0] * h[0] + p[1][1] * h[1]]
    s = h[0] * ph[0] + h[1] * ph[1] + cfg.reading_noise_m ** 2
    k = [ph[0] / s, ph[1] / s]
    y = moved - displacement(g, d)
    p_new = [[p[i][j] - k[i] * ph[j] for j in range(2)] for i in range(2)]
    return g + k[0] * y, d + k[1] * y, p_new


@pytest.mark.parametrize("spool", [400.0, -400.0])
def test_each_window_is_one_extended_kalman_update_of_the_stated_model(machine, spool):
    """A section started at gain 1.05 and deadband 85 ‰ (a calibration's), a twin with 6 % and 10 ‰ tolerances
    (so the prior spread is 3 % and 5 ‰), the rod driven at ±400 ‰ by a section at 1.00 / 80 ‰: the first two
    windows learned from move the learned gain and deadband exactly (1e-9 of the step) as an extended Kalman filter
    of the model in the module's docstring does, with the configured reading noise and the random walks of gain and
    deadband accrued over the side's open time."""
    nominal = machine_valves(machine)[1]
    cyl = machine.cylinders[1]
    start = ValveCharacteristic(nominal.flow_at_full_l_min * 1.05, 85.0)
    gain_tol, deadband_tol, lag, cfg = 0.06, 10.0, 0.060, ad.AdaptConfig()
    (learner,) = ad.learners([cyl], [nominal], [start], gain_tol, deadband_tol)
    readings = _rod_readings(machine, spool, 51, gain=1.0, deadband=80.0)
    t_of = [0.0]                                      # the learner's clock: the running sum of 10 ms steps
    for _ in range(51):
        t_of.append(t_of[-1] + DT)
    assert _run(learner, cfg, lag, [(DT, spool, x) for x in readings], gain_tol, deadband_tol) == [41, 51]
    side = learner.sides[0 if spool > 0 else 1]
    area, sign = (cyl.piston_area_m2, 1.0) if spool > 0 else (cyl.annulus_area_m2, -1.0)
    g, d, p = 1.05, 85.0, [[0.03 ** 2, 0.0], [0.0, 5.0 ** 2]]
    for a, b in ((31, 41), (41, 51)):
        ta, tb = t_of[a], t_of[b]                     # the lagged features rise as 1 - e^(-t/lag) from t = 0
        u0 = (tb - ta) - lag * (math.exp(-ta / lag) - math.exp(-tb / lag))
        g_new, d_new, p = _ekf_reference(g, d, p, abs(spool) / 1000.0 * u0, u0, readings[b - 1] - readings[a - 1],
                                         area, sign, nominal.flow_at_full_l_min, cfg)
        if (a, b) == (31, 41):
            first = (g_new, d_new)
        g, d = g_new, d_new
    assert abs(first[0] - 1.05) > 1e-3 and abs(first[1] - 85.0) > 0.1          # the steps are not small
    assert side.gain - 1.05 == pytest.approx(g - 1.05, rel=1e-9)
    assert side.deadband_permille - 85.0 == pytest.approx(d - 85.0, rel=1e-9)
    other = learner.sides[1 if spool > 0 else 0]
    assert (other.gain, other.deadband_permille) == (1.05, 85.0)                # the closed side learns nothing


def test_the_learned_valve_keeps_the_sections_minimum_flow(machine):
    """What the coordinator plans with keeps the section's own minimum flow (here 2 L/min): below it the spool stays
    closed, at it the spool opens past the learned deadband."""
    learner = _learner(machine)
    valve = ad.valve(learner, 2.0)
    assert valve.spool_permille(1.9) == 0.0 and valve.spool_permille(-1.9) == 0.0
    assert valve.spool_permille(2.0) == pytest.approx(80.0 + 920.0 * 2.0 / 250.0)


def test_learned_valves_handed_on_keep_their_name(machine, caplog):
    """The bench hands a session's learned valves to the next as a calibration named for where they came from: when
    the next core refuses them (its twin's gain tolerance, 2 %, is tighter than what was learned), the error line
    begins with that name."""
    from gateway import learned
    from gateway.core import GatewayCore

    rig = _active(machine)
    rig.run(3.0, JoystickCommand(0.0, 0.6, {ENABLE: 1}))
    rig.run(0.5, ENABLED)
    cal = learned.as_calibration(rig.core, "<learned in session one>")
    caplog.clear()
    GatewayCore(GatewayConfig(twin=TwinConfig(gain_tolerance=0.02)), machine, learned=cal)
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and errors[0].startswith("<learned in session one>: valves."), errors
    assert errors[0].endswith(": not used, the coordinator learns from its starting valves again")


def test_the_learned_files_journal_lines_read_in_full(machine, tmp_path, caplog):
    """The learned file's journal lines, word for word: none yet, learned before, a bad file not used, a write
    that fails."""
    import logging

    from gateway import learned

    caplog.set_level(logging.INFO, logger="gateway")
    path = tmp_path / "learned.toml"
    learned.load(str(path))
    assert caplog.records[-1].getMessage() == (f"learned file {path}: none yet, the coordinator learns from its "
                                               "starting valves")
    path.write_text("format = 1\n[valves.boom.extend]\ngain = 1.02\n")
    learned.load(str(path))
    assert caplog.records[-1].getMessage() == (f"learned file {path}: the coordinator starts from the valves "
                                               "learned before")
    path.write_text("format = 1\n[valves.boom.extend]\ngain = 9.0\n")
    learned.load(str(path))
    line = caplog.records[-1].getMessage()
    assert line.startswith(f"{path}: valves.boom.extend.gain: 9 is outside ")
    assert line.endswith(": not used, the coordinator learns from its starting valves again")
    rig, bad, saver = _learned_then_unwritable(machine, tmp_path)
    caplog.clear()
    assert not saver.flush(rig.core)
    assert [r.getMessage() for r in caplog.records if r.levelname == "ERROR"] == [
        f"learned file {bad}: cannot write ({saver.failed}); no more attempts until restart"]


def test_the_pump_counts_as_near_its_limit_only_above_the_margin():
    """near_pump_limit (the learner's and the learned check's rule): two sections of 100 L/min at full spool, no
    deadband, a 100 L/min pump and the 90 % margin: 450 + 450 per mille (exactly 90 L/min, either sign) is not near
    it, one per mille more is; closed valves never are."""
    cfg = ad.AdaptConfig()
    valves = [ValveCharacteristic(100.0, 0.0), ValveCharacteristic(100.0, 0.0)]
    assert not ad.near_pump_limit(valves, [450, -450], 100.0, cfg)
    assert ad.near_pump_limit(valves, [451, -450], 100.0, cfg)
    assert ad.near_pump_limit(valves, [-450, -451], 100.0, cfg)
    assert not ad.near_pump_limit(valves, [0, 0], 0.0, cfg)
