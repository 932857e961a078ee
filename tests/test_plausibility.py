"""The twin as a second channel (gateway/plausibility.py): the issue's reproductions, each a fault that used to
pass unseen, now caught with the numbers that matter — when, how far the true CGD got from the gateway's
belief, and that it never left the reach limits — and recovery that checks instead of assuming."""

from __future__ import annotations

import math

import pytest

from gateway import plausibility as pl
from gateway.safety import Fault, State
from sim.faults import parse_fault
from sim.operators import JoystickCommand

from gateway_helpers import ENABLE, ENABLED, NEUTRAL, Rig, valve_spools

SLOW = JoystickCommand(0.0, 0.3, {ENABLE: 1})
"""30 % forward with enable: rod commands of a few cm/s, where the old rule (>= 0.03 m/s) never looked."""
MAX_REACH_M = 8.0


def _gap_m(rig: Rig) -> float:
    """Distance between the true CGD and where the gateway believes it (m)."""
    r = rig.last.report
    assert r.pose is not None
    p = rig.node.pose
    return math.hypot(p.cgd_x_m - r.pose.x_m, p.cgd_y_m - r.pose.y_m)


def _first_fault(rig: Rig, seconds: float, command: JoystickCommand) -> float | None:
    """Run until the first FAULT cycle (its time) or for `seconds` (None)."""
    for c in rig.steps(seconds, command):
        if c.report.state == State.FAULT:
            return c.t
    return None


def _inject(rig: Rig, machine, text: str) -> None:
    """From now on the sim's injector applies this one fault (sim.faults spec, rig times)."""
    rig.node.injector = rig.node.injector.__class__(rig.db, machine, (parse_fault(text),))
    rig.node.injector_state = rig.node.injector.start()


def _active_at(machine, reach_m: float, faults: tuple = ()) -> Rig:
    rig = Rig(machine, start_reach_m=reach_m, faults=faults)
    rig.to_ready()
    rig.run_until(lambda c: c.report.state == State.ACTIVE, 0.2, ENABLED)
    return rig


def test_a_frozen_sensor_during_slow_motion_is_caught(machine):
    """Issue case 1: 7.3 m, stick 30 %, the arm sensor repeats its last value: 15 s and 1,500 moving cycles without
    a fault, the true CGD at x = 8.094 m (94 mm beyond maximum reach) while the gateway believed 7.350."""
    t0 = 1.0
    rig = _active_at(machine, 7.3, (parse_fault(f"freeze:arm:{t0}:30"),))
    rig.run(t0 - rig.t, SLOW)
    moving = [c for c in rig.history if any(valve_spools(rig.db, c.sent))]
    assert moving, "not moving before the fault"
    t_fault = _first_fault(rig, 15.0, SLOW)
    assert t_fault is not None, "frozen sensor never detected"
    assert Fault.NOT_RESPONDING_ARM in rig.last.report.active_faults
    assert t_fault - t0 < 0.25, t_fault - t0
    gap = _gap_m(rig)
    assert gap < 0.025, gap
    xs = [rig.node.pose.cgd_x_m for _ in rig.steps(15.0, SLOW)]
    assert rig.state == State.FAULT
    assert max(xs) <= MAX_REACH_M + 0.010
    print(f"frozen arm at 30 % stick: FAULT {1e3 * (t_fault - t0):.0f} ms after the freeze, true CGD "
          f"{1e3 * gap:.1f} mm from the gateway's belief then; 15 s later still FAULT, x = {xs[-1]:.3f} m")


@pytest.mark.parametrize("rate_mm_s", [5, 20, 100])
def test_uncommanded_motion_of_a_reading_is_caught(machine, rate_mm_s):
    """Issue case 3: ACTIVE at neutral, valves closed, the boom reading drifts (capped at 150 mm): nothing
    compared measured motion with a zero command, and the gateway's CGD ended 0.5 m below the true one."""
    rig = _active_at(machine, 6.0)
    t0 = rig.t + 0.5
    _inject(rig, machine, f"drift:boom:{t0}:60:rate_m_s={rate_mm_s / 1e3},cap_m=0.15")
    t_fault = _first_fault(rig, 10.0, ENABLED)
    assert t_fault is not None, f"a {rate_mm_s} mm/s drift was never detected"
    assert Fault.NOT_RESPONDING_BOOM in rig.last.report.active_faults
    floor = pl.TwinConfig().floor_m
    # the drift reaches the floor after floor / rate; detection comes within a few cycles of that
    assert t_fault - t0 <= floor / (rate_mm_s / 1e3) + 0.05, t_fault - t0
    print(f"boom reading drifting {rate_mm_s} mm/s at neutral: FAULT {1e3 * (t_fault - t0):.0f} ms after it began")


def test_a_creeping_cylinder_is_caught(machine):
    """A leaking cylinder or load-holding valve: the rod really moves, 5 mm/s, with every valve closed."""
    rig = _active_at(machine, 6.0)
    t0 = rig.t + 0.5
    _inject(rig, machine, f"creep:arm:{t0}:60:rate_m_s=-0.005")
    t_fault = _first_fault(rig, 5.0, ENABLED)
    assert t_fault is not None and Fault.NOT_RESPONDING_ARM in rig.last.report.active_faults
    assert t_fault - t0 < 0.6


def test_a_stuck_valve_is_caught(machine):
    """The arm section stays closed whatever its setpoint says: the rod does not follow the coordinated motion."""
    rig = _active_at(machine, 5.0)
    rig.run(1.0, JoystickCommand(0.0, 1.0, {ENABLE: 1}))
    t0 = rig.t
    _inject(rig, machine, f"stuck_valve:arm:{t0}:60")
    t_fault = _first_fault(rig, 2.0, JoystickCommand(0.0, 1.0, {ENABLE: 1}))
    assert t_fault is not None and Fault.NOT_RESPONDING_ARM in rig.last.report.active_faults
    assert t_fault - t0 < 0.3
    assert _gap_m(rig) < 0.005                          # the sensor is right: the gateway knows where it is


def _acknowledge(rig: Rig) -> None:
    """What the cab display asks: neutral with the enable released, press, release, press."""
    rig.run(0.3, NEUTRAL)
    rig.run(0.1, ENABLED)
    rig.run(0.1, NEUTRAL)
    rig.run(0.1, ENABLED)


def test_recovery_does_not_rebase_on_a_sensor_that_stays_offset(machine):
    """Issue case 2a: a permanent +100 mm arm offset; neutral -> enable -> release -> enable returned to ACTIVE on
    the offset reading (the filters re-initialised at it), and 25 s forward put the true CGD at x = 8.234 m."""
    rig = _active_at(machine, 7.0)
    rig.run(0.5, SLOW)
    t0 = rig.t
    _inject(rig, machine, f"offset:arm:{t0}:600:offset_m=0.1")
    assert _first_fault(rig, 0.5, SLOW) is not None
    for _ in range(3):
        _acknowledge(rig)
        assert rig.state == State.FAULT, rig.state
    before = rig.node.pose.cgd_x_m
    for c in rig.run(25.0, JoystickCommand(0.0, 1.0, {ENABLE: 1})):
        assert c.report.state == State.FAULT and valve_spools(rig.db, c.sent) == (0, 0, 0)
    assert rig.node.pose.cgd_x_m == pytest.approx(before, abs=1e-3)


def test_a_frozen_sensor_keeps_its_fault_when_motion_stops(machine):
    """Issue case 2b: a frozen arm caught as NOT_RESPONDING cleared the moment motion stopped (commanded rods are 0
    in FAULT); after the two presses 12 s at 30 % moved the true CGD from 7.141 to 7.740 m (believed 7.095)."""
    rig = _active_at(machine, 7.1)
    rig.run(0.5, SLOW)
    t0 = rig.t
    _inject(rig, machine, f"freeze:arm:{t0}:600")
    assert _first_fault(rig, 1.0, SLOW) is not None
    _acknowledge(rig)
    assert rig.state == State.FAULT
    before = rig.node.pose.cgd_x_m
    rig.run(12.0, SLOW)
    assert rig.state == State.FAULT
    assert rig.node.pose.cgd_x_m == pytest.approx(before, abs=1e-3)


def test_a_transient_sensor_fault_recovers_once_the_readings_agree(machine):
    """The other side of checking: a sensor that froze for 0.3 s and is right again agrees with the twin, so
    the usual acknowledgement brings ACTIVE back (after agree_s of agreeing readings)."""
    rig = _active_at(machine, 6.0)
    rig.run(0.5, JoystickCommand(0.0, 1.0, {ENABLE: 1}))
    t0 = rig.t
    _inject(rig, machine, f"freeze:arm:{t0}:{t0 + 0.3}")
    assert _first_fault(rig, 0.3, JoystickCommand(0.0, 1.0, {ENABLE: 1})) is not None
    rig.run(0.3 + pl.TwinConfig().agree_s, NEUTRAL)
    _acknowledge(rig)
    assert rig.state == State.ACTIVE, (rig.state, rig.last.report.active_faults)


def test_the_twin_rests_quiet_on_a_healthy_machine_with_its_model_mismatch(machine):
    """The simulated machine is not the model (gains 0.94 / 1.05 / 0.97, deadband 90 vs 80 permille, 60 ms lag):
    a full approach and return raise no fault, and the largest residual stays well inside its allowance."""
    rig = _active_at(machine, 3.9)
    worst = 0.0
    for command, seconds in ((JoystickCommand(0.0, 1.0, {ENABLE: 1}), 14.0), (SLOW, 3.0),
                             (JoystickCommand(0.0, -1.0, {ENABLE: 1}), 14.0), (NEUTRAL, 1.0)):
        for c in rig.steps(seconds, command):
            assert c.report.state != State.FAULT, c.report.active_faults
            worst = max(worst, max(v.ratio for v in rig.core.twin_verdicts))
    assert worst < 0.8, worst
    print(f"healthy approach and return: largest residual / allowance {worst:.2f}")


def _late_cycles_run(use_age: bool) -> float:
    """A rod at 0.15 m/s (exactly as modelled), its sensor sampled and sent every 10 ms on its own clock; the
    gateway's cycles come late now and then (28, 43, 3 ms apart, as in a loaded HIL guest) and take the newest
    reading received by then. The largest twin ratio of the run."""
    cfg = pl.TwinConfig()
    windows = pl.window_cycles(cfg, 0.01)
    twin = pl.RodTwin(v_model_m_s=0.15)
    v = 0.15
    gaps = [0.010] * 20 + [0.028, 0.043, 0.003, 0.010, 0.021, 0.006] * 20
    t, worst = 0.0, 0.0
    for dt in gaps:
        t_next = t + dt
        sample_t = math.floor((t_next - 0.0037) / 0.010) * 0.010 + 0.0037       # the sensor's own 10 ms phase
        reading, age = (v * sample_t, t_next - sample_t) if sample_t > t else (None, 0.0)
        verdict = pl.step(twin, cfg, dt, v, 0.0, reading, t_next, False, windows, age if use_age else 0.0)
        worst = max(worst, verdict.ratio)
        t = t_next
    return worst


def test_a_reading_is_matched_at_its_receive_time_so_late_cycles_raise_nothing():
    """No false alarm from real-time jitter. A HIL approach failed first time with NOT_RESPONDING_BOOM at 7.91 m: the
    guest's late cycles took readings up to 19 ms old as if sampled at the cycle, on top of the model mismatch's
    0.65 of the threshold. Matched at their receive time the residual here is zero; matched at the cycle's time
    the same run shows v x the reading's age, a fifth of the way to an alarm from timing alone."""
    with_age, without = _late_cycles_run(True), _late_cycles_run(False)
    print(f"largest twin ratio with receive times {with_age:.3f}, with cycle times {without:.3f}")
    assert with_age < 0.01
    assert without > 0.2
