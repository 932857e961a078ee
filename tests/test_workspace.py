"""Whatever the stick does, the true CGD stays in the workspace (issue 12): a property over random stick
sequences and start poses on the lock-step rig (gateway + simulated machine with its model mismatch)."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gateway.config import GatewayConfig
from gateway.kinematics import load_machine
from gateway.safety import State
from sim.operators import JoystickCommand

from gateway_helpers import ENABLE, ENABLED, NEUTRAL, Rig

M = load_machine()
A = M.approach
TOL_M = 0.005
"""The issue's allowance: no leg takes the CGD beyond a reach limit or a stroke end by more than 5 mm."""
STARTS = [(3.85, -0.56), (3.85, -0.4), (4.5, -0.9), (6.0, -0.56), (6.0, 0.3), (7.5, -0.9), (7.95, -0.56),
          (7.95, 0.1)]
axis = st.sampled_from([-1.0, -0.7, -0.3, 0.0, 0.3, 0.7, 1.0])
moves = st.lists(st.tuples(axis, axis, st.sampled_from([0.3, 1.0, 4.0])), min_size=1, max_size=4)


def _inside(rig: Rig) -> None:
    p = rig.node.pose
    ext = rig.node.machine.extension_m
    where = f"t={rig.lockstep.t:.2f} s, CGD ({p.cgd_x_m:.4f}, {p.cgd_y_m:.4f}) m, rods {ext}"
    assert A.min_reach_m - TOL_M <= p.cgd_x_m <= A.max_reach_m + TOL_M, where
    assert A.min_height_m - TOL_M <= p.cgd_y_m <= A.max_height_m + TOL_M, where
    for e, c in zip(ext, M.cylinders):
        assert -TOL_M <= e <= c.stroke_m + TOL_M, where


@settings(max_examples=25, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(start=st.sampled_from(STARTS), diverter=st.booleans(), manual=st.booleans(), sticks=moves)
def test_no_stick_sequence_takes_the_cgd_out_of_the_workspace(start, diverter, manual, sticks):
    cfg = dataclasses.replace(GatewayConfig(), speed_mode="diverter" if diverter else "standard")
    rig = Rig(M, config=cfg, start_reach_m=start[0], start_height_m=start[1])
    rig.run(0.5, NEUTRAL)
    if manual:
        rig.run(0.2, JoystickCommand(0.0, 0.0, {cfg.buttons.mode_toggle: 1}))
        rig.run(0.3, NEUTRAL)
    rig.run(0.3, ENABLED)
    assert rig.state == State.ACTIVE
    for x, y, seconds in sticks:
        for _ in rig.steps(seconds, JoystickCommand(x, y, {ENABLE: 1})):
            _inside(rig)
    for _ in rig.steps(1.5, ENABLED):
        _inside(rig)
    assert rig.state == State.ACTIVE, rig.last.report.active_faults


@pytest.mark.parametrize("start, stick", [((3.81, -0.56), (-1.0, 0.0)), ((3.81, -0.56), (-1.0, -1.0)),
                                          ((7.99, -0.56), (1.0, 1.0)), ((7.99, -0.56), (-1.0, 1.0))])
def test_the_issues_cases_at_the_reach_limits(start, stick):
    """Straight down at 3.81 m went 44 mm inside the minimum reach before; diagonals into a limit slide on it."""
    rig = Rig(M, start_reach_m=start[0], start_height_m=start[1])
    rig.run(0.5, NEUTRAL)
    rig.run(0.3, ENABLED)
    for _ in rig.steps(6.0, JoystickCommand(stick[0], stick[1], {ENABLE: 1})):
        _inside(rig)


@pytest.mark.parametrize("button, end", [("stand_extend", "out"), ("stand_retract", "in")])
def test_a_rod_driven_into_its_end_stop_slows_over_the_last_50_mm(button, end):
    """End-stop damping on the simulated machine (60 ms lag, gain mismatch): a held stand button runs the rod into
    its end; over the last 50 mm the true rod speed falls with the distance left, it never exceeds the cushion's
    line by more than the valve lag allows, and the rod stops at the stop margin, not on the end stop."""
    cfg = GatewayConfig()
    c = cfg.coordination
    rig = Rig(M, config=cfg, start_reach_m=6.0, start_height_m=-0.56)
    rig.run(0.5, NEUTRAL)
    rig.run(0.2, JoystickCommand(0.0, 0.0, {cfg.buttons.mode_toggle: 1}))
    rig.run(0.3, NEUTRAL)
    rig.run(0.3, ENABLED)
    stroke = M.cylinders[2].stroke_m
    seen = []
    for _ in rig.steps(12.0, JoystickCommand(0.0, 0.0, {ENABLE: 1, getattr(cfg.buttons, button): 1})):
        e, v = rig.node.machine.extension_m[2], rig.node.machine.velocity_m_s[2]
        seen.append((stroke - e if end == "out" else e, abs(v)))
    cushion = [(d, v) for d, v in seen if d <= c.stroke_cushion_m]
    assert len(cushion) > 50
    # a first-order lag (60 ms) behind a command falling at cushion_rate x v trails it by cushion_rate x v x lag;
    # v is the speed the rod enters with (the stand's full speed, above stroke_cushion_speed_m_s)
    lag_allowance = c.cushion_rate_1_s * max(c.stroke_cushion_speed_m_s, cushion[0][1]) * 0.06 + 0.005
    for d, v in cushion:
        assert v <= c.cushion_rate_1_s * max(d - c.stroke_stop_margin_m, 0.0) + lag_allowance, (d, v)
    speeds = [v for _, v in cushion]
    assert all(b <= a + 1e-4 for a, b in zip(speeds, speeds[1:]))
    assert speeds[0] >= 3 * speeds[-1] or speeds[-1] < 1e-3
    assert c.stroke_stop_margin_m - TOL_M <= seen[-1][0] <= c.stroke_stop_margin_m + TOL_M
    assert rig.state == State.ACTIVE
