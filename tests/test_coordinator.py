"""The coordination pipeline: joystick shaping, each speed cap, rate limits, pump scaling, manual mode."""

from __future__ import annotations

import math

import pytest

from gateway import coordinator as co
from gateway.kinematics import load_machine
from gateway.kinematics.cylinders import cylinder_lengths, lever_arms_m
from gateway.kinematics.inverse import solve_position
from gateway.kinematics.modes import Mode
from gateway.kinematics.cylinders import flow_l_min

M = load_machine()
Y = M.approach.height_m


def pose_at(x: float, y: float = Y, rod_velocity=(0.0, 0.0, 0.0)) -> co.Pose:
    j = solve_position(M, x, y, strict=True)
    lengths = cylinder_lengths(M, j.theta1, j.theta2)
    ext = tuple(float(L - c.retracted_m) for L, c in zip(lengths, M.cylinders))
    return co.pose_from_rods(M, ext, rod_velocity)


def run(coord: co.Coordinator, pose: co.Pose, command: co.Command, cycles: int, diverter=False):
    state = co.CoordinatorState()
    outs = []
    for _ in range(cycles):
        state, out = coord.coordinated(state, pose, command, 0.01, diverter)
        outs.append(out)
    return state, outs


def test_pose_from_rods_recovers_the_cgd_position():
    p = pose_at(5.5)
    assert p.valid
    assert p.x_m == pytest.approx(5.5, abs=1e-9)
    assert p.y_m == pytest.approx(Y, abs=1e-9)
    assert p.cgd_rad == pytest.approx(M.cgd_attitude_rad, abs=1e-9)


@pytest.mark.parametrize("value, expected", [(0.0, 0.0), (0.05, 0.0), (-0.049, 0.0), (1.0, 1.0), (-1.0, -1.0)])
def test_shape_axis_deadband_and_full_scale(value, expected):
    assert co.shape_axis(value, 0.05, 0.3) == pytest.approx(expected)


def test_shape_axis_expo_is_below_linear_in_the_middle_and_monotonic():
    mid = co.shape_axis(0.525, 0.05, 0.3)
    assert mid == pytest.approx(0.7 * 0.5 + 0.3 * 0.125)
    values = [co.shape_axis(v / 100, 0.05, 0.3) for v in range(0, 101)]
    assert all(b >= a for a, b in zip(values, values[1:]))


def test_stop_speed_is_braking_curve_with_exponential_tail():
    assert co.stop_speed(0.0, 0.35, 0.12) == 0.0
    assert co.stop_speed(-0.1, 0.35, 0.12) == 0.0
    assert co.stop_speed(1.0, 0.35, 0.12) == pytest.approx(math.sqrt(0.7))
    assert co.stop_speed(0.01, 0.35, 0.12) == pytest.approx(0.01 / 0.12)


def test_full_forward_accelerates_without_a_step_and_reaches_the_mode_speed():
    coord = co.Coordinator(M)
    cfg = coord.config
    _, outs = run(coord, pose_at(5.0), co.Command(0.0, 1.0), 200)
    v = [o.cgd_velocity_m_s[0] for o in outs]
    dv = [b - a for a, b in zip([0.0] + v, v)]
    assert max(dv) <= cfg.max_accel_m_s2 * 0.01 + 1e-12
    assert dv[0] <= cfg.max_jerk_m_s3 * 0.01 * 0.01 + 1e-12
    assert v[-1] == pytest.approx(0.39, abs=1e-6)
    assert all(x <= 0.39 + 1e-9 for x in v)


def test_diverter_mode_speed_is_067():
    coord = co.Coordinator(M)
    _, outs = run(coord, pose_at(5.0), co.Command(0.0, 1.0), 300, diverter=True)
    assert outs[-1].cgd_velocity_m_s[0] == pytest.approx(0.67, abs=1e-6)


def test_workspace_limits_cut_only_the_component_toward_them():
    coord = co.Coordinator(M)
    near_max = pose_at(7.95)
    margin = coord.config.reach_stop_margin_m
    vx, vy, caps = coord.workspace_slide(near_max, 0.39, 0.0)
    assert vx == pytest.approx(math.sqrt(2 * 0.35 * (0.05 - margin))) and vy == 0.0 and "reach" in caps
    assert coord.workspace_slide(pose_at(7.995 - margin), 0.39, 0.0)[0] == pytest.approx(0.005 / 0.12, rel=1e-6)
    assert coord.workspace_slide(near_max, -0.39, 0.0) == (-0.39, 0.0, {})      # away: never cut
    at_max = pose_at(8.0 - margin)
    assert coord.workspace_slide(at_max, 0.39, 0.0)[0] == pytest.approx(0.0, abs=1e-9)
    vx, vy, _ = coord.workspace_slide(at_max, 0.2, 0.3)                          # sliding along the limit
    assert vx == pytest.approx(0.0, abs=1e-9) and vy == pytest.approx(0.3)
    low = pose_at(5.0, M.approach.min_height_m + margin + 0.01)
    vx, vy, caps = coord.workspace_slide(low, 0.1, -0.39)
    assert vx == pytest.approx(0.1) and -0.39 < vy < 0.0 and "height" in caps


def test_a_vertical_stick_at_minimum_reach_never_crosses_it():
    """The issue's case: straight down from 3.81 m; the measured pose is held inside min reach."""
    coord = co.Coordinator(M)
    margin = coord.config.reach_stop_margin_m
    for x in (3.81, M.approach.min_reach_m + margin, M.approach.min_reach_m + margin - 0.002):
        _, outs = run(coord, pose_at(x, -0.7), co.Command(-1.0, 0.0), 120)
        vx, vy = outs[-1].cgd_velocity_m_s
        assert vy < -0.3
        assert vx >= -coord._stop_speed(x - M.approach.min_reach_m - margin) - 1e-9


@pytest.mark.parametrize("stick", [(1.0, 0.5), (0.3, 1.0), (-1.0, 0.2), (0.7, -0.7), (-1.0, 0.0)])
def test_the_commanded_direction_is_the_sticks_from_the_first_cycle(stick):
    coord = co.Coordinator(M)
    x_axis, y_axis = stick
    want = math.atan2(x_axis, y_axis)
    _, outs = run(coord, pose_at(6.0, -0.4), co.Command(x_axis, y_axis), 150)
    for o in outs:
        vx, vy = o.cgd_velocity_m_s
        assert math.atan2(vy, vx) == pytest.approx(want, abs=1e-9)
    speed = math.hypot(*outs[-1].cgd_velocity_m_s)
    assert speed == pytest.approx(0.39 * min(1.0, math.hypot(*stick)) if math.hypot(*stick) >= 1 else speed)


def test_radial_shaping_keeps_the_direction_and_shapes_the_magnitude():
    fwd, up = co.shape_stick(0.5, 1.0, 0.05, 0.3)
    assert math.atan2(up, fwd) == pytest.approx(math.atan2(0.5, 1.0))
    assert math.hypot(fwd, up) == pytest.approx(1.0)                # a corner is full deflection, not more
    fwd, up = co.shape_stick(0.3, 0.4, 0.05, 0.3)
    assert math.hypot(fwd, up) == pytest.approx(co.shape_axis(0.5, 0.05, 0.3))
    assert co.shape_stick(0.03, 0.03, 0.05, 0.3) == (0.0, 0.0)


@pytest.mark.parametrize("diverter", [False, True])
def test_letting_go_is_a_controlled_stop_along_the_line(diverter):
    coord = co.Coordinator(M)
    cfg = coord.config
    state, outs = run(coord, pose_at(5.0), co.Command(0.4, 1.0), 300, diverter)
    v_full = outs[-1].cgd_velocity_m_s
    u = (v_full[0] / math.hypot(*v_full), v_full[1] / math.hypot(*v_full))
    travelled, speeds, prev = 0.0, [math.hypot(*v_full)], v_full
    for k in range(300):
        state, out = coord.coordinated(state, pose_at(5.0), co.Command(0.0, 0.0), 0.01, diverter)
        vx, vy = out.cgd_velocity_m_s
        assert vx * u[1] - vy * u[0] == pytest.approx(0.0, abs=1e-9)      # along the line, no sideways kick
        assert vx * u[0] + vy * u[1] >= -1e-12                               # no reversal
        assert math.hypot(vx - prev[0], vy - prev[1]) <= cfg.stop_accel_m_s2 * 0.01 + 1e-9
        travelled += math.hypot(vx, vy) * 0.01
        speeds.append(math.hypot(vx, vy))
        prev = (vx, vy)
        if out.spool_permille == co.NEUTRAL and (vx, vy) == (0.0, 0.0):
            break
    v0 = speeds[0]
    stop_s = k * 0.01
    bound_s = v0 / cfg.stop_accel_m_s2 + cfg.stop_accel_m_s2 / cfg.stop_jerk_m_s3 + 0.02
    assert stop_s <= bound_s
    assert travelled <= v0 * bound_s / 2 + v0 * 0.02
    assert all(b <= a + 1e-12 for a, b in zip(speeds, speeds[1:]))
    assert state.line is None and state.vx_m_s == 0.0


def test_a_small_turn_stays_on_the_line_a_large_one_starts_a_new_line():
    coord = co.Coordinator(M)
    state, _ = run(coord, pose_at(5.0), co.Command(0.0, 1.0), 5)
    line = state.line
    assert (line.ux, line.uy) == (1.0, 0.0)
    state, out = coord.coordinated(state, pose_at(5.01), co.Command(0.02, 1.0), 0.01, False)
    assert state.line is line and out.cgd_velocity_m_s[1] == pytest.approx(0.0, abs=1e-12)
    state, _ = coord.coordinated(state, pose_at(5.02, Y + 0.01), co.Command(0.5, 1.0), 0.01, False)
    assert state.line is not line
    assert (state.line.x0_m, state.line.y0_m) == pytest.approx((5.02, Y + 0.01))


def test_coordinated_command_never_moves_beyond_max_reach():
    coord = co.Coordinator(M)
    state = co.CoordinatorState(vx_m_s=0.39)
    state, out = coord.coordinated(state, pose_at(8.0 - coord.config.reach_stop_margin_m), co.Command(0.0, 1.0),
                                   0.01, False)
    assert out.cgd_velocity_m_s[0] <= 1e-12
    assert out.caps["reach"] == pytest.approx(0.0, abs=1e-9)
    assert all(abs(s) <= 1e-9 for s in out.spool_permille[:2])


def test_accel_cap_is_sqrt_of_limit_ratio_near_max_reach_at_067():
    coord = co.Coordinator(M)
    pose = pose_at(7.99)
    steady = co._steady_eval(M, pose, 0.67, 0.0)
    arm_a = abs(float(steady.cylinders.acceleration_m_s2[1]))
    assert arm_a > M.limits.rod_accel_limit_m_s2[1]
    assert coord.accel_cap(steady) == pytest.approx(math.sqrt(M.limits.rod_accel_limit_m_s2[1] / arm_a), rel=1e-6)
    _, out = coord.coordinated(co.CoordinatorState(), pose, co.Command(0.0, 1.0), 0.01, True)
    assert out.flags & Mode.ROD_ACCEL


def test_accel_cap_inactive_mid_range_at_039():
    coord = co.Coordinator(M)
    assert coord.accel_cap(co._steady_eval(M, pose_at(5.0), 0.39, 0.0)) == 1.0


def test_stroke_cap_slows_a_rod_moving_into_its_end_stop_only():
    coord = co.Coordinator(M)
    pose = pose_at(5.0)
    ext = list(pose.extension_m)
    ext[1] = M.cylinders[1].stroke_m - coord.config.stroke_stop_margin_m - 0.005
    near_end = co.Pose(tuple(ext), pose.rod_velocity_m_s, pose.theta1, pose.theta2, pose.cgd_rad, pose.x_m,
                       pose.y_m, True)
    assert coord.stroke_cap(near_end, (0.0, 0.2, 0.0)) == pytest.approx(0.005 * 0.1 / 0.025 / 0.2)
    assert coord.stroke_cap(near_end, (0.0, -0.2, 0.0)) == 1.0


def test_the_last_50_mm_of_a_stroke_are_approached_at_a_falling_speed():
    coord = co.Coordinator(M)
    cfg = coord.config
    pose = pose_at(5.0)
    stroke = M.cylinders[0].stroke_m
    allowed = []
    for to_end_mm in range(60, 0, -1):
        ext = (stroke - to_end_mm / 1000, *pose.extension_m[1:])
        p = co.Pose(ext, pose.rod_velocity_m_s, pose.theta1, pose.theta2, pose.cgd_rad, pose.x_m, pose.y_m, True)
        allowed.append(0.2 * coord.stroke_cap(p, (0.2, 0.0, 0.0)))
    last_50 = allowed[10:]
    assert last_50[0] == pytest.approx(cfg.stroke_cushion_speed_m_s)       # 0.1 m/s where the cushion starts
    assert all(b < a for a, b in zip(last_50[:25], last_50[1:26]))          # strictly falling to the margin
    assert all(v == 0.0 for v in allowed[-25:])                               # nothing inside the stop margin
    assert max(allowed[:10]) <= 0.2 and allowed[0] > allowed[10]             # the braking curve before it


def test_pump_scaling_keeps_the_rod_velocity_ratio():
    coord = co.Coordinator(M)
    rods = (0.24, -0.30, 0.20)
    spools, scaled, scale = coord._to_spools(rods, False)
    total = sum(abs(q) for q in flow_l_min(M, scaled))
    assert scale < 1.0
    assert total == pytest.approx(M.hydraulics.pump_flow_l_min, rel=1e-9)
    for a, b in zip(rods, scaled):
        assert b / a == pytest.approx(scale)
    assert spools[0] > 0 and spools[1] < 0 and spools[2] > 0


def test_path_hold_pushes_back_toward_the_latched_line():
    coord = co.Coordinator(M)
    state = co.CoordinatorState(vx_m_s=0.39, line=co.Line(5.0, Y, 1.0, 0.0))
    low = pose_at(6.0, Y - 0.004)
    _, out = coord.coordinated(state, low, co.Command(0.0, 1.0), 0.01, False)
    cfg = coord.config
    assert out.cgd_velocity_m_s[1] == pytest.approx((cfg.path_hold_gain_1_s + cfg.path_hold_integral_1_s2 * 0.01)
                                                    * 0.004, rel=1e-6)


def test_path_hold_integral_removes_a_steady_offset_and_is_clamped():
    coord = co.Coordinator(M)
    cfg = coord.config
    state = co.CoordinatorState(vx_m_s=0.39, line=co.Line(5.0, Y, 1.0, 0.0))
    low = pose_at(6.0, Y - 0.01)
    for _ in range(1000):
        state, out = coord.coordinated(state, low, co.Command(0.0, 1.0), 0.01, False)
    assert state.line_integral_m_s == pytest.approx(cfg.path_hold_max_m_s)
    assert out.cgd_velocity_m_s[1] == pytest.approx(cfg.path_hold_max_m_s, rel=1e-6)


def test_path_hold_works_on_a_line_in_any_direction():
    coord = co.Coordinator(M)
    u = (math.cos(math.radians(30)), math.sin(math.radians(30)))
    state = co.CoordinatorState(vx_m_s=0.39 * u[0], vy_m_s=0.39 * u[1], line=co.Line(5.0, Y, *u))
    off = pose_at(5.5 + 0.004 * u[1], Y + 0.5 * u[1] / u[0] - 0.004 * u[0])      # 4 mm right of the line
    _, out = coord.coordinated(state, off, co.Command(u[1], u[0]), 0.01, False)
    vx, vy = out.cgd_velocity_m_s
    perp = -vx * u[1] + vy * u[0]
    cfg = coord.config
    assert perp == pytest.approx((cfg.path_hold_gain_1_s + cfg.path_hold_integral_1_s2 * 0.01) * 0.004, rel=1e-3)


def test_stand_holds_the_cgd_attitude_in_coordinated_motion():
    coord = co.Coordinator(M)
    pose = pose_at(6.0)
    _, out = coord.coordinated(co.CoordinatorState(vx_m_s=0.39), pose, co.Command(0.0, 1.0), 0.01, False)
    levers = lever_arms_m(M, pose.theta1, pose.theta2, pose.cgd_rad)
    w1 = out.rod_velocity_m_s[0] / float(levers[0])
    w2 = w1 + out.rod_velocity_m_s[1] / float(levers[1])
    w_cgd = w2 + out.rod_velocity_m_s[2] / float(levers[2])
    assert abs(w_cgd) < 1e-9
    assert abs(w2) > 0.01


def manual_run(coord, pose, command, cycles=100):
    state = co.CoordinatorState()
    for _ in range(cycles):
        state, out = coord.manual(state, pose, command, 0.01, False)
    return out


def test_manual_mode_maps_one_axis_per_section_full_lever_full_flow():
    coord = co.Coordinator(M)
    out = manual_run(coord, pose_at(5.0), co.Command(0.0, 1.0))
    full = M.hydraulics.valve_flow_l_min
    assert out.rod_velocity_m_s[0] == pytest.approx(full / 60000 / M.cylinders[0].piston_area_m2, rel=1e-9)
    assert out.rod_velocity_m_s[1:] == (0.0, 0.0)
    assert out.spool_permille[0] == pytest.approx(1000.0)
    out = manual_run(coord, pose_at(5.0), co.Command(0.0, 0.0, stand=-1.0))
    assert out.rod_velocity_m_s[2] == pytest.approx(-full / 60000 / M.cylinders[2].annulus_area_m2, rel=1e-9)


def test_manual_lever_step_is_rate_limited():
    coord = co.Coordinator(M)
    state, out = coord.manual(co.CoordinatorState(), pose_at(5.0), co.Command(0.0, 1.0), 0.01, False)
    assert out.rod_velocity_m_s[0] == pytest.approx(coord.config.manual_rod_accel_m_s2 * 0.01)


def test_manual_mode_is_capped_at_max_reach():
    coord = co.Coordinator(M)
    pose = pose_at(8.0 - coord.config.reach_stop_margin_m)
    levers = lever_arms_m(M, pose.theta1, pose.theta2)
    outward_arm = -1.0 if float(levers[1]) < 0 else 1.0
    out = manual_run(coord, pose, co.Command(outward_arm, 0.0))
    assert out.cgd_velocity_m_s[0] <= 1e-9
    assert out.flags & Mode.MAX_REACH
