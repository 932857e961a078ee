"""Simulated machine: hydraulics and end stops, valve-controller contract, sensors, operators, faults, node, CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gateway.codec import (
    ActiveMode,
    Frame,
    GatewayDatabase,
    JoystickFrame,
    RejectReason,
    SensorFrame,
    SpeedMode,
    ValveState,
)
from gateway.kinematics.cylinders import cylinder_lengths, flow_l_min
from gateway.kinematics.inverse import forward
from gateway.safety import State
from gateway.valve import machine_valves, velocity_for_flow_m_s
from sim import machine as mach
from sim import valves
from sim.faults import FaultInjector, InjectionKind, FaultSpec, parse_fault
from sim.node import SimNode, gateway_view
from sim.openloop import run_open_loop
from sim.operators import (
    ApproachOperator,
    GatewayView,
    IdleOperator,
    ManualLeverOperator,
    Scripted,
    cgd_per_rod,
)
from sim.scenarios import build_node
from sim.sensors import SensorConfig, SensorState, readings_m, sample

DB = GatewayDatabase()
REPO = Path(__file__).resolve().parents[1]
HEIGHT_M = -0.56


@pytest.fixture(scope="module")
def nominal(machine):
    return mach.machine_params(machine, nominal=True)


def run_const(state: mach.SimMachine, spools, seconds: float, dt_s: float = 0.001, pump=None) -> mach.SimMachine:
    for _ in range(int(round(seconds / dt_s))):
        state = mach.step(state, dt_s, spools, pump)
    return state


# ---- machine ------------------------------------------------------------------------------------------------

def test_constant_spool_gives_valve_and_eq7_velocity_after_the_lag(machine, nominal):
    spools = (500.0, -600.0, 300.0)
    state = run_const(mach.initial_state_at(machine, 6.0, HEIGHT_M, nominal), spools, 10 * 0.060)
    valve = machine_valves(machine)
    for i, cyl in enumerate(machine.cylinders):
        q = valve[i].flow_l_min(spools[i])
        expected = velocity_for_flow_m_s(cyl, q)
        assert state.velocity_m_s[i] == pytest.approx(expected, rel=0.01)
    assert flow_l_min(machine, state.velocity_m_s) == pytest.approx(
        [valve[i].flow_l_min(s) for i, s in enumerate(spools)], rel=0.01)
    # extend at 500 ‰ = 250*(420/920) L/min over the piston area; retract over the annulus
    assert state.velocity_m_s[0] == pytest.approx(250 * 420 / 920 / 60000 / (math.pi * 0.14**2 / 4), rel=0.01)


def test_velocity_lag_is_first_order_with_its_time_constant(machine, nominal):
    state = mach.initial_state_at(machine, 6.0, HEIGHT_M, nominal)
    target = velocity_for_flow_m_s(machine.cylinders[1], machine_valves(machine)[1].flow_l_min(800.0))
    after_tau = run_const(state, (0.0, 800.0, 0.0), 0.060)
    assert after_tau.velocity_m_s[1] / target == pytest.approx(1 - math.exp(-1), abs=1e-6)
    coarse = mach.step(state, 0.060, (0.0, 800.0, 0.0))
    assert coarse.extension_m[1] == pytest.approx(after_tau.extension_m[1], abs=1e-9)


def test_end_stops_hold(machine, nominal):
    state = mach.initial_state_at(machine, 6.0, HEIGHT_M, nominal)
    strokes = [c.stroke_m for c in machine.cylinders]
    for spools in ((1000.0, 1000.0, 1000.0), (-1000.0, -1000.0, -1000.0)):
        for _ in range(6000):
            state = mach.step(state, 0.001, spools)
            assert all(0.0 <= x <= s for x, s in zip(state.extension_m, strokes))
        expected = strokes if spools[0] > 0 else [0.0, 0.0, 0.0]
        assert list(state.extension_m) == expected
        assert state.velocity_m_s == (0.0, 0.0, 0.0)
    away = mach.step(state, 0.010, (1000.0, 0.0, 0.0))
    assert away.velocity_m_s[0] > 0.0 and away.extension_m[0] > 0.0


def test_pump_limit_scales_all_flows_by_the_same_factor(machine, nominal):
    state = mach.initial_state_at(machine, 6.0, HEIGHT_M, nominal)
    spools = (1000.0, -700.0, 400.0)
    free, scale_free = mach.section_flows_l_min(nominal, spools, None)
    limited, scale = mach.section_flows_l_min(nominal, spools, 300.0)
    demand = sum(abs(q) for q in free)
    assert demand == pytest.approx(250 + 250 * 620 / 920 + 250 * 320 / 920)
    assert scale_free == 1.0 and scale == pytest.approx(300.0 / demand)
    assert [lq / fq for lq, fq in zip(limited, free)] == pytest.approx([300.0 / demand] * 3)
    assert sum(abs(q) for q in limited) == pytest.approx(300.0)
    after = run_const(state, spools, 0.6, pump=300.0)
    assert after.pump_scale == pytest.approx(scale)
    for i, cyl in enumerate(machine.cylinders):
        assert after.velocity_m_s[i] == pytest.approx(velocity_for_flow_m_s(cyl, limited[i]), rel=0.01)


def test_true_valves_differ_from_the_gateway_model(machine):
    true = mach.machine_params(machine)
    assert [v.flow_l_min(1000.0) for v in true.valves] == pytest.approx([250 * 0.94, 250 * 1.05, 250 * 0.97])
    assert [v.flow_l_min(85.0) for v in true.valves] == [0.0, 0.0, 0.0]
    assert machine_valves(machine)[0].flow_l_min(85.0) > 0.0


@pytest.mark.parametrize("x, y", [(3.8, HEIGHT_M), (6.0, HEIGHT_M), (8.0, HEIGHT_M), (5.5, 0.3)])
def test_initial_state_puts_the_cgd_there(machine, x, y):
    p = mach.pose(mach.initial_state_at(machine, x, y))
    assert (p.cgd_x_m, p.cgd_y_m) == (pytest.approx(x, abs=1e-9), pytest.approx(y, abs=1e-9))
    assert p.cgd_attitude_rad == pytest.approx(machine.cgd_attitude_rad, abs=1e-9) and p.valid


def test_initial_state_outside_the_workspace_raises(machine):
    with pytest.raises(ValueError):
        mach.initial_state_at(machine, 12.0, HEIGHT_M)


def test_pose_is_the_forward_kinematics_of_the_rods(machine):
    rng = np.random.default_rng(1)
    base = mach.initial_state_at(machine, 6.0, HEIGHT_M)
    for _ in range(20):
        ext = tuple(np.asarray(base.extension_m) + rng.uniform(-0.1, 0.1, 3))
        p = mach.pose(mach.SimMachine(base.params, ext))
        lengths = cylinder_lengths(machine, p.theta1_rad, p.theta2_rad, p.cgd_attitude_rad)
        assert [float(v) for v in lengths] == pytest.approx(
            [c.retracted_m + e for c, e in zip(machine.cylinders, ext)], abs=1e-9)
        bx, by, ax, ay = forward(machine, p.theta1_rad, p.theta2_rad)
        assert (p.elbow_x_m, p.elbow_y_m, p.cgd_x_m, p.cgd_y_m) == pytest.approx((bx, by, ax, ay), abs=1e-12)


# ---- valve controller -----------------------------------------------------------------------------------------

def valve_frame(section: int, spool: int, counter: int = 0, *, failsafe: bool = False) -> Frame:
    state = ValveState.BLOCK if failsafe or spool == 0 else (ValveState.EXTEND if spool > 0 else ValveState.RETRACT)
    return DB.encode_valve(section, spool, state, failsafe, counter)


ARMED = dict(latched=(False, False, False))
"""A valve controller that has already seen its spool-0 frames (past power-up)."""


def test_valve_setpoint_is_applied_and_times_out():
    ctrl = valves.ValveController(**ARMED)
    ctrl = valves.receive(ctrl, 0.0, DB.decode(*valve_frame(1, -400)))
    ctrl, spools = valves.outputs(ctrl, 0.05)
    assert spools == (0, -400, 0)
    ctrl, spools = valves.outputs(ctrl, 0.0999)
    assert spools == (0, -400, 0) and ctrl.timeouts == (0, 0, 0)
    ctrl, spools = valves.outputs(ctrl, 0.1001)
    assert spools == (0, 0, 0) and ctrl.timeouts == (0, 1, 0)
    ctrl, _ = valves.outputs(ctrl, 0.5)
    assert ctrl.timeouts == (0, 1, 0)
    ctrl = valves.receive(ctrl, 0.6, DB.decode(*valve_frame(1, 300, 1)))
    assert valves.outputs(ctrl, 0.61)[1] == (0, 0, 0)
    ctrl = valves.receive(ctrl, 0.62, DB.decode(*valve_frame(1, 0, 2)))
    ctrl = valves.receive(ctrl, 0.63, DB.decode(*valve_frame(1, 300, 3)))
    assert valves.outputs(ctrl, 0.64)[1] == (0, 300, 0)


def test_bad_valve_frames_are_ignored_and_counted():
    ctrl = valves.receive(valves.ValveController(**ARMED), 0.0, DB.decode(*valve_frame(0, 500)))
    good = valve_frame(0, 900, 1)
    bad_crc = good.data[:7] + bytes([good.data[7] ^ 0x55])
    ctrl = valves.receive(ctrl, 0.01, DB.decode(good.arbitration_id, bad_crc))
    ctrl = valves.receive(ctrl, 0.02, DB.decode(good.arbitration_id, good.data[:6]))
    ctrl = valves.receive(ctrl, 0.03, DB.decode(*DB.encode_joystick(0.5, 0.0)))
    assert valves.outputs(ctrl, 0.04)[1] == (500, 0, 0)
    assert ctrl.rejected == {RejectReason.BAD_CHECKSUM: 1, RejectReason.WRONG_LENGTH: 1}
    assert valves.outputs(ctrl, 0.105)[1] == (0, 0, 0)


def test_failsafe_or_block_frame_means_neutral():
    ctrl = valves.receive(valves.ValveController(), 0.0, DB.decode(*valve_frame(2, 700)))
    ctrl = valves.receive(ctrl, 0.01, DB.decode(*valve_frame(2, 0, 1, failsafe=True)))
    assert valves.outputs(ctrl, 0.02)[1] == (0, 0, 0) and ctrl.failsafe == (0, 0, 1)


def test_counter_check_ignores_repeated_frames():
    ctrl = valves.ValveController(check_counter=True)
    ctrl = valves.receive(ctrl, 0.0, DB.decode(*valve_frame(0, 500, 3)))
    for k in range(1, 20):
        ctrl = valves.receive(ctrl, 0.01 * k, DB.decode(*valve_frame(0, 500, 3)))
    ctrl, spools = valves.outputs(ctrl, 0.19)
    assert spools == (0, 0, 0) and ctrl.counter_errors[0] == 19 and ctrl.timeouts[0] == 1


# ---- sensors --------------------------------------------------------------------------------------------------

def test_sensor_frames_decode_with_wrapping_counters():
    state, rng = SensorState(), np.random.default_rng(0)
    for k in range(40):
        state, frames = sample(DB, SensorConfig(), state, (0.1, 0.7, 1.2), rng)
        decoded = [DB.decode(*f) for f in frames]
        assert all(isinstance(d, SensorFrame) for d in decoded)
        assert [d.counter for d in decoded] == [k % 16] * 3
        assert [d.rod_m for d in decoded] == pytest.approx([0.1, 0.7, 1.2], abs=0.3e-3)


def test_sensor_noise_std_and_seed():
    cfg = SensorConfig(noise_std_m=0.03e-3)
    rng = np.random.default_rng(7)
    readings = np.array([readings_m(cfg, (0.5, 0.5, 0.5), rng) for _ in range(2000)])
    assert readings.std() == pytest.approx(0.03e-3, rel=0.05) and abs(readings.mean() - 0.5) < 3e-6
    state, rng = SensorState(), np.random.default_rng(7)
    decoded = []
    for _ in range(2000):
        state, frames = sample(DB, cfg, state, (0.5, 0.5, 0.5), rng)
        decoded.append(DB.decode(*frames[0]).rod_m)
    quantised = math.sqrt(0.03**2 + 0.05**2 / 12) * 1e-3
    assert np.std(decoded) == pytest.approx(quantised, rel=0.08)

    def frames(seed):
        s, r, out = SensorState(), np.random.default_rng(seed), []
        for _ in range(50):
            s, f = sample(DB, cfg, s, (0.5, 0.6, 0.7), r)
            out.extend(f)
        return out
    assert frames(3) == frames(3) and frames(3) != frames(4)


# ---- operators -----------------------------------------------------------------------------------------------

def pose_at(machine, x: float, y: float = HEIGHT_M) -> mach.MachinePose:
    return mach.pose(mach.initial_state_at(machine, x, y))


def test_approach_operator_phases_and_buttons(machine):
    """A stand-in machine follows Y at 0.4 m/s between 3.8 and 8.0 m; the operator runs its script over it."""
    op = Scripted(ApproachOperator())
    x, t, dt = 3.8, 0.0, 0.02
    log = []
    while t < 40.0 and op.phase != "done":
        cmd = op.command(t, pose_at(machine, x), GatewayView(State.READY, ActiveMode.COORDINATED))
        log.append((t, op.phase, cmd))
        x = min(max(x + cmd.y * 0.4 * dt, 3.8), 8.0)
        t = round(t + dt, 6)
    phases = [p for p, _ in op.state.phase_times]
    assert phases == ["neutral", "enable", "forward", "hold", "back", "release", "done"]
    times = dict(op.state.phase_times)
    for t, phase, cmd in log:
        enable = cmd.pressed(1)
        if t < 0.3:
            assert cmd.neutral and not cmd.buttons
        if phase == "enable":
            assert cmd.neutral and enable
        if phase == "forward":
            assert (cmd.x, cmd.y, enable) == (0.0, 1.0, True)
        if phase == "hold":
            assert cmd.neutral and enable
        if phase == "back":
            assert (cmd.x, cmd.y, enable) == (0.0, -1.0, True)
        if phase == "done":
            assert cmd.neutral and not enable
    assert times["enable"] == pytest.approx(0.3, abs=0.021)
    assert times["forward"] - times["enable"] == pytest.approx(0.2, abs=0.021)
    marks = dict(op.state.marks)
    assert marks["at_max_reach"] - times["forward"] == pytest.approx((8.0 - 0.02 - 3.8) / 0.4, abs=0.05)
    assert times["hold"] - marks["at_max_reach"] == pytest.approx(0.3, abs=0.06)
    assert times["back"] - times["hold"] == pytest.approx(0.5, abs=0.021)
    assert "back_at_start" in marks


def test_approach_operator_waits_for_ready(machine):
    op = Scripted(ApproachOperator())
    p = pose_at(machine, 3.8)
    for k in range(100):
        op.command(k * 0.02, p, GatewayView(State.INIT, ActiveMode.COORDINATED))
    assert op.phase == "neutral"
    op.command(2.0, p, GatewayView(State.READY, ActiveMode.COORDINATED))
    assert op.phase == "enable"


def test_rod_to_cgd_directions_match_the_machine(machine):
    state = mach.initial_state_at(machine, 5.0, HEIGHT_M)
    boom, arm, stand = cgd_per_rod(machine, mach.pose(state))
    d = 1e-6
    for i, expected in enumerate((boom, arm)):
        ext = list(state.extension_m)
        ext[i] += d
        moved = mach.pose(mach.SimMachine(state.params, tuple(ext)))
        p0 = mach.pose(state)
        assert ((moved.cgd_x_m - p0.cgd_x_m) / d, (moved.cgd_y_m - p0.cgd_y_m) / d) == pytest.approx(expected, rel=1e-4)
    ext = list(state.extension_m)
    ext[2] += d
    moved = mach.pose(mach.SimMachine(state.params, tuple(ext)))
    assert (moved.cgd_attitude_rad - mach.pose(state).cgd_attitude_rad) / d == pytest.approx(stand, rel=1e-4)
    assert arm[0] < 0 and boom[1] > 0, "reaching out retracts the arm; extending the boom lifts the CGD"


def test_manual_operator_reaches_out_holding_the_height(machine):
    run = run_open_loop(ManualLeverOperator(machine), mach.initial_state_at(machine, 3.8, HEIGHT_M), 60.0)
    times = dict(run.operator.phase_times)
    assert [p for p, _ in run.operator.phase_times][:5] == ["neutral", "mode", "mode_release", "enable", "work"]
    assert run.cgd_x_m.max() > 7.5
    assert run.t_s[np.argmax(run.cgd_x_m > 7.5)] < 60.0
    working = run.t_s >= times["work"]
    assert np.abs(run.cgd_y_m[working] - HEIGHT_M).max() < 0.5
    assert np.abs(run.spool_permille[run.t_s < times["work"]]).max() == 0.0


def test_manual_operator_toggles_mode_at_neutral_before_enable(machine):
    op = Scripted(ManualLeverOperator(machine))
    p = pose_at(machine, 3.8)
    cmds = [(k * 0.02, op.phase, op.command(k * 0.02, p)) for k in range(60)]
    mode = [c for _, ph, c in cmds if c.pressed(2)]
    assert mode and all(c.neutral and not c.pressed(1) for c in mode)
    first_mode = next(t for t, _, c in cmds if c.pressed(2))
    first_enable = next(t for t, _, c in cmds if c.pressed(1))
    assert 0.3 <= first_mode < first_enable
    released = [c for t, _, c in cmds if first_mode < t < first_enable and not c.pressed(2)]
    assert released and all(not c.buttons for c in released)


def test_manual_operator_presses_mode_again_if_the_gateway_stayed_coordinated(machine):
    op = Scripted(ManualLeverOperator(machine))
    p = pose_at(machine, 3.8)
    coordinated = GatewayView(State.READY, ActiveMode.COORDINATED)
    presses, was = 0, False
    for k in range(250):
        pressed = op.command(k * 0.02, p, coordinated).pressed(2)
        presses += pressed and not was
        was = pressed
    assert presses == 3


# ---- fault injector --------------------------------------------------------------------------------------------

def outgoing(k: int) -> list[Frame]:
    """Frames of period k: three sensor frames (counter k % 16, rods moving) and a joystick frame."""
    rods = (0.2 + 0.001 * k, 0.5 + 0.001 * k, 0.8 - 0.001 * k)
    frames = [DB.encode_sensor(i, r, 0, k % 16) for i, r in enumerate(rods)]
    return frames + [DB.encode_joystick(0.0, 0.5, buttons={1: 1})]


def run_injector(machine, spec: FaultSpec, periods: int = 40, dt: float = 0.01):
    inj = FaultInjector(DB, machine, (spec,))
    st = inj.start()
    rows = []
    for k in range(periods):
        st, out = inj.apply(st, k * dt, outgoing(k))
        rows.append((round(k * dt, 6), outgoing(k), out))
    return rows, st


def inside(spec: FaultSpec, t: float) -> bool:
    return spec.t_start_s <= t < spec.t_end_s


BOOM_ID = DB.ids["CylBoomPosition"]
JOY_ID = DB.ids["BJM1"]


def test_every_fault_leaves_frames_alone_outside_its_window(machine):
    from sim.faults import JOYSTICK_ONLY

    for kind in InjectionKind:
        spec = FaultSpec(kind, "joystick" if kind in JOYSTICK_ONLY else "boom", 0.1, 0.2)
        rows, _ = run_injector(machine, spec)
        for t, sent, out in rows:
            if t < 0.1 or (t >= 0.2 + 0.06):
                assert out == sent, (kind, t)


@pytest.mark.parametrize("text, expect_mm", [
    ("offset:boom:0.1:0.3:offset_m=0.01", lambda t, x0: x0 + 10.0),
    ("drift:boom:0.1:0.3:rate_m_s=0.1", lambda t, x0: x0 + 100.0 * (t - 0.1)),
    ("drift:boom:0.1:0.3:rate_m_s=0.1,cap_m=0.005", lambda t, x0: x0 + min(100.0 * (t - 0.1), 5.0)),
])
def test_offset_and_drift_add_to_the_reading_in_their_window(machine, text, expect_mm):
    rows, _ = run_injector(machine, parse_fault(text))
    db = GatewayDatabase()
    for t, sent, out in rows:
        a = [db.decode(f.arbitration_id, f.data) for f in sent if f.arbitration_id == BOOM_ID][0]
        b = [db.decode(f.arbitration_id, f.data) for f in out if f.arbitration_id == BOOM_ID][0]
        want = expect_mm(t, a.rod_m * 1e3) if 0.1 <= t < 0.3 else a.rod_m * 1e3
        assert b.rod_m * 1e3 == pytest.approx(want, abs=0.05), (text, t)


def test_button_fault_sets_one_button_state_and_leaves_the_axes(machine):
    db = GatewayDatabase()
    inj = FaultInjector(db, machine, (parse_fault("button:joystick:0:1:button=2,state=3"),))
    st, out = inj.apply(inj.start(), 0.5, [db.encode_joystick(0.1, -0.2, buttons={1: 1, 2: 1})])
    d = db.decode(out[0].arbitration_id, out[0].data)
    assert d.buttons[:3] == (1, 3, 0) and (d.x, d.y) == pytest.approx((0.1, -0.2))
    with pytest.raises(ValueError, match="joystick only"):
        parse_fault("button:boom:0:1")


def test_stuck_valve_and_creep_act_on_the_machine_not_the_frames(machine):
    inj = FaultInjector(GatewayDatabase(), machine, (parse_fault("stuck_valve:arm:1:2:spool_permille=300"),
                                                     parse_fault("creep:stand:1:2:rate_m_s=0.004")))
    assert inj.spools(0.5, (100, 200, 300)) == (100, 200, 300)
    assert inj.spools(1.5, (100, 200, 300)) == (100, 300, 300)
    assert inj.creep_m_s(1.5) == (0.0, 0.0, 0.004) and inj.creep_m_s(2.5) == (0.0, 0.0, 0.0)


def test_drop_and_delay(machine):
    rows, st = run_injector(machine, FaultSpec("drop", "joystick", 0.1, 0.2))
    for t, sent, out in rows:
        assert (JOY_ID in [f.arbitration_id for f in out]) != inside(FaultSpec("drop", "joystick", 0.1, 0.2), t)
        assert len(out) == 3 + (not (0.1 <= t < 0.2))
    assert st.affected == (10,)
    spec = FaultSpec("delay", "boom", 0.1, 0.2, {"delay_s": 0.05})
    rows, _ = run_injector(machine, spec)
    boom_out = {t: [f for f in out if f.arbitration_id == BOOM_ID] for t, _, out in rows}
    boom_sent = {t: [f for f in sent if f.arbitration_id == BOOM_ID][0] for t, sent, _ in rows}
    for t in boom_out:
        if inside(spec, t):
            assert boom_sent[t] not in boom_out[t]
            assert boom_sent[t] in boom_out[round(t + 0.05, 6)]
    assert sum(len(v) for v in boom_out.values()) == 40


def test_freeze_noise_and_out_of_range_sensor(machine):
    spec = FaultSpec("freeze", "boom", 0.1, 0.2)
    rows, _ = run_injector(machine, spec)
    frozen = [DB.decode(*o[0]) for t, _, o in rows if inside(spec, t)]
    assert all(isinstance(d, SensorFrame) for d in frozen)
    assert [d.rod_m for d in frozen] == pytest.approx([0.21] * 10)
    assert [d.counter for d in frozen] == [k % 16 for k in range(10, 20)]
    assert DB.decode(*rows[25][2][0]).rod_m == pytest.approx(0.225)

    spec = FaultSpec("noise", "arm", 0.0, 0.4, {"std_m": 0.004, "seed": 2})
    rows, _ = run_injector(machine, spec)
    err = [DB.decode(*o[1]).rod_m - DB.decode(*s[1]).rod_m for _, s, o in rows]
    assert 0.002 < np.std(err) < 0.006
    assert run_injector(machine, spec)[0] == rows

    spec = FaultSpec("out_of_range", "stand", 0.1, 0.2)
    rows, _ = run_injector(machine, spec)
    for t, sent, out in rows:
        d = DB.decode(*out[2])
        assert isinstance(d, SensorFrame)
        assert (d.rod_m > machine.cylinders[2].stroke_m) == inside(spec, t)
    rows, _ = run_injector(machine, FaultSpec("out_of_range", "boom", 0.1, 0.2, {"raw": 0xFFFF}))
    assert DB.decode(*rows[15][2][0]).reason is RejectReason.NOT_AVAILABLE


def test_joystick_out_of_range_bad_crc_and_wrong_length(machine):
    rows, _ = run_injector(machine, FaultSpec("out_of_range", "joystick", 0.1, 0.2, {"raw": 1023, "axis": "y"}))
    d = DB.decode(*rows[15][2][3])
    assert isinstance(d, JoystickFrame) and not d.valid and d.y_raw == 1023 and d.pressed(1)
    assert DB.decode(*rows[25][2][3]).valid
    rows, _ = run_injector(machine, FaultSpec("bad_crc", "sensors", 0.1, 0.2))
    assert [DB.decode(*f).reason for f in rows[15][2][:3]] == [RejectReason.BAD_CHECKSUM] * 3
    assert isinstance(DB.decode(*rows[25][2][0]), SensorFrame)
    rows, _ = run_injector(machine, FaultSpec("wrong_length", "arm", 0.1, 0.2, {"length": 5}))
    assert len(rows[15][2][1].data) == 5 and DB.decode(*rows[15][2][1]).reason is RejectReason.WRONG_LENGTH


def test_counter_repeat_and_skip(machine):
    spec = FaultSpec("counter_repeat", "boom", 0.1, 0.2)
    rows, _ = run_injector(machine, spec)
    counters = [DB.decode(*out[0]).counter for _, _, out in rows]
    assert counters[10:20] == [10] * 10 and counters[20] == 20 % 16 and counters[:10] == list(range(10))
    spec = FaultSpec("counter_skip", "boom", 0.1, 0.2)
    rows, _ = run_injector(machine, spec)
    counters = [DB.decode(*out[0]).counter for _, _, out in rows]
    steps = [(b - a) % 16 for a, b in zip(counters, counters[1:])]
    assert steps[9:19] == [2] * 10 and steps[:9] == [1] * 9 and steps[20:] == [1] * (len(steps) - 20)


def test_parse_fault():
    spec = parse_fault("delay:joystick:1:3.5:delay_s=0.08")
    assert (spec.kind, spec.target, spec.t_start_s, spec.t_end_s, dict(spec.params)) == (
        InjectionKind.DELAY, "joystick", 1.0, 3.5, {"delay_s": 0.08})
    for bad in ("drop:boom:1", "nope:boom:1:2", "drop:wheel:1:2", "drop:boom:2:1", "freeze:joystick:1:2",
                "delay:boom:1:2:speed=3", "drop:boom:a:2"):
        with pytest.raises(ValueError):
            parse_fault(bad)


# ---- node ------------------------------------------------------------------------------------------------------

def test_node_frame_rates_and_valves_move_the_machine(machine):
    node = build_node("idle", nominal_valves=True)
    ids = []
    x0 = node.pose.cgd_x_m
    for k in range(300):
        t = k * 0.001
        rx = [valve_frame(1, -600 if k else 0, (k // 10) % 16)] if k % 10 == 0 and k < 200 else []
        ids += [f.arbitration_id for f in node.step(t, rx)]
    assert ids.count(BOOM_ID) == 30 and ids.count(JOY_ID) == 15
    assert node.pose.cgd_x_m > x0 + 0.1
    assert node.valves.timeouts == (0, 1, 0) and node.spools == (0, 0, 0)
    arrays = node.trace.arrays()
    assert arrays["cgd_x_m"].shape == (300,) and arrays["cgd_x_m"][-1] == pytest.approx(node.pose.cgd_x_m)
    expected_v = velocity_for_flow_m_s(machine.cylinders[1], machine_valves(machine)[1].flow_l_min(-600))
    lag = 1.0 - math.exp(-(arrays["t_s"][199] - 0.010) / 0.060)
    assert arrays["velocity_m_s"][199, 1] == pytest.approx(expected_v * lag, rel=0.01)


def test_node_sees_the_gateway_status_even_without_a_cgd_estimate(machine):
    frame = DB.encode_status(State.READY, ActiveMode.MANUAL, SpeedMode.STANDARD, 1.0, None, None)
    view = gateway_view(DB, *frame)
    assert view == GatewayView(State.READY, ActiveMode.MANUAL, None, None)
    frame = DB.encode_status(State.ACTIVE, ActiveMode.COORDINATED, SpeedMode.STANDARD, 1.0, 4.2, -0.5)
    assert gateway_view(DB, *frame) == GatewayView(State.ACTIVE, ActiveMode.COORDINATED, 4.2, -0.5)
    node = SimNode(mach.initial_state_at(machine, 3.8, HEIGHT_M), IdleOperator())
    node.step(0.0, [frame])
    assert node.gateway.state is State.ACTIVE and node.summary()["gateway_state"] == "ACTIVE"


def test_node_faults_apply_to_its_frames(machine):
    node = build_node("idle", faults=[parse_fault("drop:sensors:0.05:0.1")])
    ids = [(k * 0.001, f.arbitration_id) for k in range(150) for f in node.step(k * 0.001)]
    assert not [t for t, i in ids if i == BOOM_ID and 0.05 <= t < 0.1]
    assert len([t for t, i in ids if i == BOOM_ID]) == 10
    assert node.summary()["faults_affected"] == {"drop:sensors": 15}


def test_node_fault_clock_counts_from_a_phase(machine):
    """drop:boom:0.1:0.2 from the operator's forward phase: nothing dropped before it, 10 frames from 0.1 s after."""
    node = build_node("approach", faults=[parse_fault("drop:boom:0.1:0.2")], fault_clock_phase="forward")
    ids = [(k * 0.001, f.arbitration_id) for k in range(1500) for f in node.step(k * 0.001)]
    forward = node.phase_time("forward")
    assert forward is not None and forward >= 0.5  # neutral 0.3 s + enable 0.2 s
    boom = [t for t, i in ids if i == BOOM_ID]
    missing = [t for t in np.arange(0.0, 1.5, 0.01) if not any(abs(b - t) < 1e-6 for b in boom)]
    assert len(missing) == 10 and all(forward + 0.1 - 1e-6 <= t < forward + 0.2 for t in missing), missing
    assert node.summary()["faults_affected"] == {"drop:boom": 10}
    never = build_node("idle", faults=[parse_fault("drop:boom:0:1")], fault_clock_phase="forward")
    assert all(any(f.arbitration_id == BOOM_ID for f in never.step(k * 0.01)) for k in range(100))


def test_node_fault_clock_starts_on_the_tick_grid_when_the_phase_step_was_late(machine):
    """A real-time loop runs the step that enters the phase late: the fault window still starts on the frames'
    grid, so drop:boom:0.1:0.2 takes exactly the 10 sensor frames from the push's tick + 0.1 s on."""
    def boom_times(late_at_s: float | None) -> tuple[list[float], float | None]:
        node = build_node("approach", faults=[parse_fault("drop:boom:0.1:0.2")], fault_clock_phase="forward")
        sent = []
        for k in range(1500):
            t = k * 0.001
            if late_at_s is not None and abs(t - late_at_s) < 1e-9:
                t += 0.0008  # this step ran 0.8 ms late
            sent += [(k * 0.001, f.arbitration_id) for f in node.step(t)]
        return [t for t, i in sent if i == BOOM_ID], node.fault_anchor_s

    _, anchor = boom_times(None)
    assert anchor is not None
    boom, late_anchor = boom_times(anchor)
    assert late_anchor == anchor
    missing = [t for t in np.arange(0.0, 1.5, 0.01) if not any(abs(b - t) < 1e-6 for b in boom)]
    assert len(missing) == 10 and abs(missing[0] - (anchor + 0.1)) < 1e-6, missing


def test_node_step_is_cheap(machine):
    """A regression guard, not a benchmark: the node's mean step (1 kHz, sensor and joystick frames included) in
    thread CPU time, so that other processes' load is taken out (as wall time it failed once at 0.53 ms against
    0.5 ms on a host loaded by a mutation run and the HIL guest; it takes about 15 us of CPU)."""
    import time
    node = build_node("approach")
    t0 = time.thread_time()
    for k in range(2000):
        node.step(k * 0.001)
    per_step_s = (time.thread_time() - t0) / 2000
    print(f"sim node step: {per_step_s * 1e6:.0f} us thread CPU")
    assert per_step_s < 0.25e-3


# ---- CLI -------------------------------------------------------------------------------------------------------

def sim_cli(*args: str, timeout: float = 20.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sim", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def test_cli_help_and_bad_arguments():
    assert sim_cli("--help").returncode == 0
    for bad, word in ((("--duration", "-1"), "--duration"), (("--fault", "drop:wheel:1:2"), "wheel"),
                      (("--scenario", "dance"), "scenario"), (("--interface", "nope", "--duration", "0.1"), "nope")):
        r = sim_cli(*bad)
        assert r.returncode == 2 and word in r.stderr, (bad, r.stderr)


def test_cli_runs_on_the_virtual_bus():
    r = sim_cli("--interface", "virtual", "--channel", "simtest", "--duration", "0.5", "--fault", "drop:boom:0.1:0.2")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["operator_phase"] in ("neutral", "enable", "forward")
    assert summary["stats"]["sensor_ticks"] >= 40 and summary["faults_affected"] == {"drop:boom": 10}


def test_valve_controller_stays_neutral_after_timeout_until_a_zero_frame():
    from gateway.codec import GatewayDatabase, ValveState
    from sim import valves

    db = GatewayDatabase()

    def frame(spool, counter):
        state = ValveState.EXTEND if spool > 0 else ValveState.BLOCK
        f = db.encode_valve(0, spool, state, False, counter)
        return db.decode(f.arbitration_id, f.data)

    def rearmed_by_zero_frame(ctrl, t, counter, held, run, why):
        """A moving command (held) at t is not run; after a spool-0 frame the next moving one (run) is."""
        ctrl = valves.receive(ctrl, t, frame(held, counter))
        ctrl, spools = valves.outputs(ctrl, t)
        assert spools[0] == 0, why
        ctrl = valves.receive(ctrl, t + 0.01, frame(0, counter + 1))
        ctrl = valves.receive(ctrl, t + 0.02, frame(run, counter + 2))
        ctrl, spools = valves.outputs(ctrl, t + 0.02)
        assert spools[0] == run
        return ctrl

    ctrl = rearmed_by_zero_frame(valves.ValveController(), 0.0, 0, 500, 500,
                                 "power-up: a moving command before any spool-0 frame is not run")
    ctrl, spools = valves.outputs(ctrl, 0.2)
    assert spools[0] == 0 and ctrl.timeouts[0] == 1
    rearmed_by_zero_frame(ctrl, 0.21, 3, 500, 400, "after a timeout the section waits for a spool-0 frame")
