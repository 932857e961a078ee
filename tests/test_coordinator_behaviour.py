"""What the coordinator sends for a given stick, pose and mode (issue 18: the tests that kill its mutants).

Each test states a behaviour an operator or the cab would notice: the CGD velocity vector for a stick in each
speed mode, the neutral and half-neutral stick, each cap's effect on each axis and what it reports, the pump
and valve limits, the attitude hold, manual mode's levers. Poses come from the inverse kinematics, so the
numbers are the machine file's; a few tests close the loop by moving the pose with the commanded velocity.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from gateway import coordinator as co
from gateway.kinematics import load_machine
from gateway.kinematics.cylinders import cgd_velocity_from_rods, cylinder_lengths, flow_l_min, lever_arms_m
from gateway.kinematics.inverse import solve_position
from gateway.kinematics.modes import Mode, Recommendation
from gateway.valve import machine_valves, velocity_for_flow_m_s

M = load_machine()
Y = M.approach.height_m
DT = 0.01
CFG = co.CoordinatorConfig()
MARGIN = CFG.reach_stop_margin_m


def pose_at(x: float, y: float = Y, rod_velocity=(0.0, 0.0, 0.0), stand_m: float = 0.0, machine=M) -> co.Pose:
    """The pose with the CGD at (x, y); stand_m moves the stand rod from the default attitude's extension."""
    j = solve_position(machine, x, y, strict=True)
    lengths = cylinder_lengths(machine, j.theta1, j.theta2)
    ext = [float(L - c.retracted_m) for L, c in zip(lengths, machine.cylinders)]
    ext[2] += stand_m
    return co.pose_from_rods(machine, tuple(ext), rod_velocity)


def with_extension(pose: co.Pose, index: int, ext_m: float) -> co.Pose:
    ext = list(pose.extension_m)
    ext[index] = ext_m
    return dataclasses.replace(pose, extension_m=tuple(ext))


def run(coord, pose, command, cycles, diverter=False, state=None):
    state = co.CoordinatorState() if state is None else state
    outs = []
    for _ in range(cycles):
        state, out = coord.coordinated(state, pose, command, DT, diverter)
        outs.append(out)
    return state, outs


def drive(coord, x, y, command, cycles, diverter=False, state=None):
    """Closed loop: each cycle the CGD moves by the commanded velocity (a perfect machine)."""
    state = co.CoordinatorState() if state is None else state
    outs = []
    for _ in range(cycles):
        state, out = coord.coordinated(state, pose_at(x, y), command, DT, diverter)
        x, y = x + out.cgd_velocity_m_s[0] * DT, y + out.cgd_velocity_m_s[1] * DT
        outs.append(out)
    return state, outs, (x, y)


def cgd_rate(pose, rods):
    """The CGD's angular rate that rod velocities give (boom, arm and stand lever arms in turn)."""
    levers = lever_arms_m(M, pose.theta1, pose.theta2, pose.cgd_rad)
    w1 = rods[0] / float(levers[0])
    w2 = w1 + rods[1] / float(levers[1])
    return w2 + rods[2] / float(levers[2])


def small_pump_machine(pump_l_min=100.0):
    return dataclasses.replace(M, hydraulics=dataclasses.replace(M.hydraulics, pump_flow_l_min=pump_l_min))


# --- the stick -> the CGD velocity vector, in each speed mode -------------------------------------------------

@pytest.mark.parametrize("diverter, speed", [(False, CFG.speed_standard_m_s), (True, CFG.speed_diverter_m_s)])
@pytest.mark.parametrize("stick, unit", [((0.0, 1.0), (1.0, 0.0)), ((0.0, -1.0), (-1.0, 0.0)),
                                         ((1.0, 0.0), (0.0, 1.0)), ((-1.0, 0.0), (0.0, -1.0)),
                                         ((0.6, 0.8), (0.8, 0.6))])
def test_a_full_stick_gives_the_mode_speed_in_the_sticks_direction(diverter, speed, stick, unit):
    coord = co.Coordinator(M)
    _, outs = run(coord, pose_at(5.5, -0.3), co.Command(*stick), 250, diverter)
    out = outs[-1]
    assert out.cgd_velocity_m_s == pytest.approx((speed * unit[0], speed * unit[1]), abs=1e-6)
    assert out.speed_cap == 1.0 and out.pump_scale == 1.0
    assert out.flags == 0 and out.recommendation == Recommendation.NONE
    assert "stroke" not in out.caps and "reach" not in out.caps and "height" not in out.caps
    assert out.caps["accel"] == 1.0 and out.caps["singularity"] == 1.0
    assert cgd_rate(pose_at(5.5, -0.3), out.rod_velocity_m_s) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("stick", [(0.0, 1.0), (1.0, 0.0), (-0.6, 0.8), (0.7, -0.7), (0.7, 0.7), (-1.0, -1.0)])
def test_from_rest_the_speed_grows_within_the_jerk_and_acceleration_limits_in_every_direction(stick):
    coord = co.Coordinator(M)
    _, outs = run(coord, pose_at(5.5, -0.3), co.Command(*stick), 120)
    v = [(0.0, 0.0)] + [o.cgd_velocity_m_s for o in outs]
    dv = [math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(v, v[1:])]
    assert dv[0] <= 0.5 * CFG.max_jerk_m_s3 * DT * DT + 1e-12          # no step: the first cycle barely moves
    assert max(dv) <= CFG.max_accel_m_s2 * DT + 1e-12
    acc = [d / DT for d in dv]
    jerk = [abs(b - a) / DT for a, b in zip(acc, acc[1:])]
    assert sum(1 for j in jerk if j > CFG.max_jerk_m_s3 * 1.05) <= 2  # eases in and out: no step in acceleration,
    assert max(jerk) <= CFG.max_jerk_m_s3 * 4.0                        # but for the cycles that snap onto the target
    share = co.shape_axis(min(1.0, math.hypot(*stick)), CFG.deadband, CFG.expo)
    assert math.hypot(*v[-1]) == pytest.approx(CFG.speed_standard_m_s * share, abs=1e-6)


def test_the_half_neutral_stick_moves_along_one_axis_only():
    coord = co.Coordinator(M)
    for stick, axis in (((0.0, 0.5), 0), ((0.5, 0.0), 1), ((0.0, -0.5), 0), ((-0.5, 0.0), 1)):
        _, outs = run(coord, pose_at(5.5, -0.3), co.Command(*stick), 200)
        v = outs[-1].cgd_velocity_m_s
        assert v[1 - axis] == 0.0
        assert abs(v[axis]) == pytest.approx(CFG.speed_standard_m_s * co.shape_axis(0.5, CFG.deadband, CFG.expo))


def test_the_neutral_stick_at_rest_sends_neutral_and_keeps_the_attitude_reference():
    coord = co.Coordinator(M)
    for state in (co.CoordinatorState(), co.CoordinatorState(attitude_ref_rad=0.3)):
        new, out = coord.coordinated(state, pose_at(5.5), co.Command(0.0, 0.0), DT, False)
        assert out.spool_permille == co.NEUTRAL and out.rod_velocity_m_s == co.NEUTRAL
        assert out.cgd_velocity_m_s == (0.0, 0.0) and out.speed_cap == 1.0
        assert new == co.CoordinatorState(attitude_ref_rad=state.attitude_ref_rad)
    inside = co.Command(0.03, -0.03)                                       # within the deadband: neutral too
    assert coord.coordinated(co.CoordinatorState(), pose_at(5.5), inside, DT, True)[1].spool_permille == co.NEUTRAL


def test_letting_go_of_a_vertical_motion_stops_it_gradually():
    coord = co.Coordinator(M)
    for up in (1.0, -1.0):
        state, outs = run(coord, pose_at(5.5, -0.3), co.Command(up, 0.0), 200)
        prev = outs[-1].cgd_velocity_m_s[1]
        speeds = []
        for _ in range(100):
            state, out = coord.coordinated(state, pose_at(5.5, -0.3), co.Command(0.0, 0.0), DT, False)
            vx, vy = out.cgd_velocity_m_s
            assert vx == 0.0 and abs(vy - prev) <= CFG.stop_accel_m_s2 * DT + 1e-9
            assert out.speed_cap == 1.0 and out.flags == 0
            prev = vy
            speeds.append(abs(vy))
        assert speeds[0] > 0.3 and speeds[-1] == 0.0
        assert sum(1 for s in speeds if s > 0.0) >= 30                   # ~0.4 s, not one cycle


def test_letting_go_of_a_motion_without_a_held_line_stops_along_the_motion():
    """A velocity carried in without a line (e.g. the first cycle after a restart): the stop keeps its direction."""
    coord = co.Coordinator(M)
    state = co.CoordinatorState(vx_m_s=0.2, vy_m_s=0.1)
    x, y = 5.5, -0.3
    for k in range(40):
        state, out = coord.coordinated(state, pose_at(x, y), co.Command(0.0, 0.0), DT, False)
        vx, vy = out.cgd_velocity_m_s
        assert vx * 0.1 - vy * 0.2 == pytest.approx(0.0, abs=1e-9) and vx >= 0.0
        if state.line is None:
            break
        assert (state.line.ux, state.line.uy) == pytest.approx((2 / math.sqrt(5), 1 / math.sqrt(5)))
        assert (state.line.x0_m, state.line.y0_m) == pytest.approx((5.5, -0.3))
        x, y = x + vx * DT, y + vy * DT


def test_a_stop_pulls_the_cgd_back_onto_its_line():
    coord = co.Coordinator(M)
    state = co.CoordinatorState(vx_m_s=0.39, line=co.Line(5.0, Y, 1.0, 0.0))
    _, out = coord.coordinated(state, pose_at(5.5, Y - 0.004), co.Command(0.0, 0.0), DT, False)
    assert out.cgd_velocity_m_s[1] == pytest.approx((CFG.path_hold_gain_1_s + CFG.path_hold_integral_1_s2 * DT)
                                                    * 0.004, rel=1e-6)


def test_a_new_line_starts_its_path_hold_integral_from_zero():
    coord = co.Coordinator(M)
    state = co.CoordinatorState(vx_m_s=0.39, line=co.Line(5.0, Y, 1.0, 0.0))
    for _ in range(100):                                                   # a steady 10 mm offset winds it up
        state, _ = coord.coordinated(state, pose_at(6.0, Y - 0.01), co.Command(0.0, 1.0), DT, False)
    assert state.line_integral_m_s > 0.05
    turned, out = coord.coordinated(state, pose_at(6.0, Y - 0.01), co.Command(1.0, 0.3), DT, False)
    fresh = dataclasses.replace(state, line_integral_m_s=0.0)
    _, same = coord.coordinated(fresh, pose_at(6.0, Y - 0.01), co.Command(1.0, 0.3), DT, False)
    assert turned.line is not state.line and turned.line_integral_m_s == 0.0   # the CGD is on its new line
    assert out.cgd_velocity_m_s == same.cgd_velocity_m_s


# --- the workspace limits: each limit, each axis ---------------------------------------------------------------

A = M.approach
LIMITS = [  # (name, pose, outward normal)
    ("reach", (A.max_reach_m - MARGIN, -0.3), (1.0, 0.0)),
    ("reach", (A.min_reach_m + MARGIN, -0.3), (-1.0, 0.0)),
    ("height", (5.5, A.max_height_m - MARGIN), (0.0, 1.0)),
    ("height", (5.5, A.min_height_m + MARGIN), (0.0, -1.0)),
]


@pytest.mark.parametrize("name, at, normal", LIMITS)
@pytest.mark.parametrize("room", [0.0, 0.02, 0.2])
def test_each_workspace_limit_cuts_only_the_speed_toward_it(name, at, normal, room):
    coord = co.Coordinator(M)
    nx, ny = normal
    pose = pose_at(at[0] - nx * room, at[1] - ny * room)
    toward, along = 0.39, 0.25
    vx, vy, caps = coord.workspace_slide(pose, toward * nx - along * ny, toward * ny + along * nx)
    allowed = co.stop_speed(room, CFG.brake_accel_m_s2, CFG.approach_time_constant_s)
    assert vx * nx + vy * ny == pytest.approx(allowed, abs=1e-9)
    assert -vx * ny + vy * nx == pytest.approx(along, abs=1e-12)            # the sliding part is kept
    assert caps == {name: pytest.approx(allowed / toward)}
    assert coord.workspace_slide(pose, -toward * nx, -toward * ny) == (-toward * nx, -toward * ny, {})
    vx, vy, caps = coord.workspace_slide(pose, along * ny, -along * nx)
    assert (vx, vy) == pytest.approx((along * ny, -along * nx), abs=1e-12) and caps == {}


@pytest.mark.parametrize("name, at, normal", LIMITS)
def test_a_cgd_found_beyond_a_limits_margin_is_pushed_back_inside(name, at, normal):
    coord = co.Coordinator(M)
    nx, ny = normal
    pose = pose_at(at[0] + nx * 0.006, at[1] + ny * 0.006)
    vx, vy, caps = coord.workspace_slide(pose, 0.0, 0.0)
    assert vx * nx + vy * ny == pytest.approx(-0.006 / CFG.approach_time_constant_s, rel=1e-6)
    assert caps == {}


@pytest.mark.parametrize("name, at, normal", LIMITS)
def test_pulling_away_from_a_limit_after_pressing_into_it_responds_as_from_rest(name, at, normal):
    coord = co.Coordinator(M)
    nx, ny = normal
    pose = pose_at(*at)
    into, away = co.Command(ny, nx), co.Command(-ny, -nx)
    state, outs = run(coord, pose, into, 60)
    assert outs[-1].caps[name] == pytest.approx(0.0, abs=1e-9)
    assert math.hypot(*outs[-1].cgd_velocity_m_s) == pytest.approx(0.0, abs=1e-9)
    _, pulled = run(coord, pose, away, 30, state=state)
    _, fresh = run(coord, pose, away, 30)
    for a, b in zip(pulled, fresh):
        assert a.cgd_velocity_m_s == pytest.approx(b.cgd_velocity_m_s, abs=1e-12)


def test_pressing_diagonally_into_a_limit_slides_along_it_and_pulls_away_as_from_rest():
    coord = co.Coordinator(M)
    pose = pose_at(A.max_reach_m - MARGIN, -0.3)
    state, outs = run(coord, pose, co.Command(0.6, 0.8), 80)               # forward into max reach, and up
    vx, vy = outs[-1].cgd_velocity_m_s
    assert vx == pytest.approx(0.0, abs=1e-9) and vy > 0.1
    assert outs[-1].caps["reach"] == pytest.approx(0.0, abs=1e-9)
    _, pulled = run(coord, pose, co.Command(0.0, -1.0), 20, state=state)
    assert pulled[0].cgd_velocity_m_s[0] < 0.0


def test_pressing_into_a_corner_of_the_workspace_and_pulling_away_responds_as_from_rest():
    coord = co.Coordinator(M)
    pose = pose_at(A.min_reach_m + MARGIN, A.min_height_m + MARGIN, stand_m=0.3)   # every rod inside its stroke
    state, outs = run(coord, pose, co.Command(-0.6, -0.8), 60)             # back and down, into both limits
    assert math.hypot(*outs[-1].cgd_velocity_m_s) == pytest.approx(0.0, abs=1e-9)
    assert outs[-1].caps["reach"] == pytest.approx(0.0, abs=1e-9)
    assert outs[-1].caps["height"] == pytest.approx(0.0, abs=1e-9)
    _, pulled = run(coord, pose, co.Command(0.6, 0.8), 30, state=state)
    _, fresh = run(coord, pose, co.Command(0.6, 0.8), 30)
    assert math.hypot(*fresh[-1].cgd_velocity_m_s) > 0.05
    for a, b in zip(pulled, fresh):
        assert a.cgd_velocity_m_s == pytest.approx(b.cgd_velocity_m_s, abs=1e-12)


def test_sliding_along_the_height_limit_is_not_held_back_by_the_old_line():
    """A diagonal up-forward reaches the maximum height: the CGD slides on forward at the stick's forward speed."""
    coord = co.Coordinator(M)
    state, outs, (x, y) = drive(coord, 5.0, A.max_height_m - MARGIN - 0.02, co.Command(0.6, 0.8), 200)
    vx, vy = outs[-1].cgd_velocity_m_s
    assert y <= A.max_height_m - MARGIN + 1e-9
    assert vy == pytest.approx(0.0, abs=1e-6)
    assert vx == pytest.approx(0.8 * CFG.speed_standard_m_s, rel=0.01)
    assert (state.line.ux, state.line.uy) == pytest.approx((0.8, 0.6))
    assert state.line.y0_m == pytest.approx(y, abs=0.01)


def test_a_path_hold_that_pushes_into_a_limit_is_cut_and_reported():
    coord = co.Coordinator(M)
    top = A.max_height_m - MARGIN
    state = co.CoordinatorState(vx_m_s=0.39, line=co.Line(5.0, top, 1.0, 0.0))
    _, out = coord.coordinated(state, pose_at(5.5, top - 0.004), co.Command(0.0, 1.0), DT, False)
    allowed = co.stop_speed(0.004, CFG.brake_accel_m_s2, CFG.approach_time_constant_s)
    wanted = (CFG.path_hold_gain_1_s + CFG.path_hold_integral_1_s2 * DT) * 0.004
    assert out.cgd_velocity_m_s[1] == pytest.approx(allowed, rel=1e-6)
    assert out.caps["height"] == pytest.approx(allowed / wanted, rel=1e-6)
    assert out.speed_cap == pytest.approx(allowed / wanted, rel=1e-6)


# --- the stroke ends ---------------------------------------------------------------------------------------------

def test_a_rod_retracting_into_its_end_stop_is_slowed_like_one_extending():
    coord = co.Coordinator(M)
    near_start = with_extension(pose_at(5.0), 1, CFG.stroke_stop_margin_m + 0.005)
    assert coord.stroke_cap(near_start, (0.0, -0.2, 0.0)) == pytest.approx(0.005 * CFG.cushion_rate_1_s / 0.2)
    assert coord.stroke_cap(near_start, (0.0, 0.2, 0.0)) == 1.0
    assert coord.stroke_cap(with_extension(near_start, 1, CFG.stroke_stop_margin_m), (0.0, -0.2, 0.0)) == 0.0


def test_coordinated_motion_into_a_stroke_end_is_scaled_and_reported():
    coord = co.Coordinator(M)
    base = pose_at(5.0)
    boom_end = M.cylinders[0].stroke_m - CFG.stroke_stop_margin_m - 0.01
    pose = with_extension(base, 0, boom_end)
    free = coord.coordinated(co.CoordinatorState(vy_m_s=0.39), base, co.Command(1.0, 0.0), DT, False)[1]
    _, out = coord.coordinated(co.CoordinatorState(vy_m_s=0.39), pose, co.Command(1.0, 0.0), DT, False)
    assert out.rod_velocity_m_s[0] > 0.0                                    # up: the boom extends
    stroke = coord.stroke_cap(pose, free.rod_velocity_m_s)
    assert 0.0 < stroke < 1.0
    assert out.caps["stroke"] == pytest.approx(stroke)
    assert out.speed_cap == pytest.approx(stroke)
    assert out.rod_velocity_m_s == pytest.approx(tuple(v * stroke for v in free.rod_velocity_m_s), rel=1e-9)
    assert out.cgd_velocity_m_s == pytest.approx(tuple(v * stroke for v in free.cgd_velocity_m_s), rel=1e-9)
    assert "stroke" not in free.caps


def test_the_stand_near_its_end_stop_is_flagged():
    coord = co.Coordinator(M)
    pose = pose_at(5.5, -0.3, stand_m=0.0)
    end = M.cylinders[2].stroke_m - 0.02
    near = co.pose_from_rods(M, (*pose.extension_m[:2], end), (0.0, 0.0, 0.0))
    _, out = coord.coordinated(co.CoordinatorState(vx_m_s=0.39), near, co.Command(0.0, 1.0), DT, False)
    assert out.flags & Mode.STROKE_END
    _, out = coord.coordinated(co.CoordinatorState(vx_m_s=0.39), pose, co.Command(0.0, 1.0), DT, False)
    assert not out.flags & Mode.STROKE_END


# --- the attitude hold -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("stand_m", [0.0, 0.15, -0.15])
def test_the_stand_keeps_the_cgd_attitude_at_any_attitude(stand_m):
    coord = co.Coordinator(M)
    pose = pose_at(5.5, -0.3, stand_m=stand_m)
    _, out = coord.coordinated(co.CoordinatorState(vx_m_s=0.39), pose, co.Command(0.0, 1.0), DT, False)
    assert cgd_rate(pose, out.rod_velocity_m_s) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("error_rad", [0.05, -0.05, 0.5])
def test_the_stand_turns_the_cgd_back_to_its_reference_attitude(error_rad):
    coord = co.Coordinator(M)
    pose = pose_at(5.5, -0.3)
    state = co.CoordinatorState(vx_m_s=0.39, line=co.Line(5.0, -0.3, 1.0, 0.0),
                                attitude_ref_rad=pose.cgd_rad + error_rad)
    _, out = coord.coordinated(state, pose, co.Command(0.0, 1.0), DT, False)
    want = CFG.attitude_gain_1_s * math.copysign(abs(error_rad) - CFG.attitude_deadband_rad, error_rad)
    want = max(-CFG.attitude_max_rad_s, min(CFG.attitude_max_rad_s, want))
    assert cgd_rate(pose, out.rod_velocity_m_s) == pytest.approx(want * out.pump_scale, rel=1e-6)


def test_the_attitude_held_survives_a_stop_and_the_next_motion_returns_to_it():
    coord = co.Coordinator(M)
    start = pose_at(5.5, -0.3)
    state, _ = run(coord, start, co.Command(0.0, 1.0), 20)
    state, outs = run(coord, start, co.Command(0.0, 0.0), 100, state=state)
    assert outs[-1].spool_permille == co.NEUTRAL
    tilted = pose_at(5.5, -0.3, stand_m=0.03)                               # the head drooped while at rest
    _, out = coord.coordinated(state, tilted, co.Command(0.0, 1.0), DT, False)
    err = start.cgd_rad - tilted.cgd_rad
    want = CFG.attitude_gain_1_s * math.copysign(abs(err) - CFG.attitude_deadband_rad, err)
    assert cgd_rate(tilted, out.rod_velocity_m_s) == pytest.approx(want, rel=1e-6)


def test_reset_forgets_every_motion():
    moving = co.CoordinatorState(0.3, -0.2, 0.1, -0.1, co.Line(5.0, Y, 1.0, 0.0), 0.05, 0.2, (0.1, 0.2, 0.3))
    assert co.reset(moving) == co.CoordinatorState()


def test_a_pose_carries_the_measured_rod_velocities():
    pose = pose_at(5.5, rod_velocity=(0.01, -0.02, 0.03))
    assert pose.rod_velocity_m_s == (0.01, -0.02, 0.03)


def test_cylinders_out_of_step_with_the_command_are_flagged_to_the_cab():
    coord = co.Coordinator(M)
    still = pose_at(5.5, -0.3)
    rods = coord.coordinated(co.CoordinatorState(vx_m_s=0.39), still, co.Command(0.0, 1.0), DT, False)[1]
    wrong = pose_at(5.5, -0.3, rod_velocity=(-rods.rod_velocity_m_s[0], rods.rod_velocity_m_s[1], 0.0))
    _, out = coord.coordinated(co.CoordinatorState(vx_m_s=0.39), wrong, co.Command(0.0, 1.0), DT, False)
    assert out.flags & Mode.VELOCITY_RATIO
    assert out.recommendation == Recommendation.CYLINDERS_OUT_OF_STEP
    assert not rods.flags & Mode.VELOCITY_RATIO


# --- the speed caps from the kinematic layer ---------------------------------------------------------------------

def test_the_singularity_cap_ramps_linearly_from_its_slow_condition_to_the_machines_limit():
    coord = co.Coordinator(M)
    lo, hi = CFG.singularity_slow_condition, M.limits.singularity_condition
    assert coord.singularity_cap(lo - 1.0) == 1.0 and coord.singularity_cap(lo) == 1.0
    assert coord.singularity_cap(0.75 * lo + 0.25 * hi) == pytest.approx(0.75)
    assert coord.singularity_cap(hi) == 0.0 and coord.singularity_cap(hi + 5.0) == 0.0


def test_the_singularity_cap_slows_the_cgd_in_every_direction():
    coord = co.Coordinator(M, co.CoordinatorConfig(singularity_slow_condition=1.0))
    pose = pose_at(5.5, -0.3)
    for stick in ((0.0, 1.0), (1.0, 0.0)):
        _, outs = run(coord, pose, co.Command(*stick), 250)
        cap = outs[-1].caps["singularity"]
        assert 0.0 < cap < 1.0
        v = outs[-1].cgd_velocity_m_s
        assert math.hypot(*v) == pytest.approx(CFG.speed_standard_m_s * cap, rel=1e-6)
        assert outs[-1].speed_cap == pytest.approx(cap)


def test_the_acceleration_cap_slows_the_cgd_near_max_reach_at_the_diverter_speed():
    coord = co.Coordinator(M)
    pose = pose_at(7.5, -1.2)
    for stick in ((0.0, 1.0), (0.0, -1.0)):
        _, outs = run(coord, pose, co.Command(*stick), 250, diverter=True)
        cap = outs[-1].caps["accel"]
        assert 0.9 < cap < 1.0 and outs[-1].flags & Mode.ROD_ACCEL
        assert abs(outs[-1].cgd_velocity_m_s[0]) <= CFG.speed_diverter_m_s * cap + 1e-9


def test_the_acceleration_cap_acts_on_a_vertical_motion_too():
    limits = dataclasses.replace(M.limits, rod_accel_limit_m_s2=(0.005, 0.005, 0.005))
    slow = co.Coordinator(dataclasses.replace(M, limits=limits))
    pose = pose_at(5.5, -0.3)
    for stick in ((1.0, 0.0), (-1.0, 0.0)):
        _, outs = run(slow, pose, co.Command(*stick), 300)
        cap = outs[-1].caps["accel"]
        assert 0.0 < cap < 1.0
        assert outs[-1].cgd_velocity_m_s[0] == 0.0
        assert abs(outs[-1].cgd_velocity_m_s[1]) == pytest.approx(CFG.speed_standard_m_s * cap, rel=1e-6)


# --- the pump and the valves ---------------------------------------------------------------------------------------

def test_the_diverter_mode_has_the_diverters_pump_flow():
    coord = co.Coordinator(M)
    pose = pose_at(6.0)                                                     # full forward at 0.67 m/s: > 300 L/min
    _, outs = run(coord, pose, co.Command(0.0, 1.0), 300, diverter=True)
    out = outs[-1]
    assert sum(abs(q) for q in flow_l_min(M, out.rod_velocity_m_s)) > M.hydraulics.pump_flow_l_min
    assert out.pump_scale == 1.0 and not out.flags & Mode.PUMP_FLOW
    assert out.cgd_velocity_m_s[0] == pytest.approx(CFG.speed_diverter_m_s, abs=1e-6)


@pytest.mark.parametrize("stick", [(0.0, -1.0), (1.0, 0.0), (-0.6, 0.8)])
def test_when_the_pump_cannot_supply_the_stick_the_cgd_slows_along_its_direction(stick):
    machine = small_pump_machine()
    coord = co.Coordinator(machine)
    pose = pose_at(5.5, -0.3, machine=machine)
    state, outs = run(coord, pose, co.Command(*stick), 300)
    out = outs[-1]
    assert out.pump_scale < 1.0
    assert sum(abs(q) for q in flow_l_min(machine, out.rod_velocity_m_s)) == pytest.approx(100.0, rel=1e-9)
    assert out.speed_cap == pytest.approx(out.pump_scale)
    assert out.flags & Mode.PUMP_FLOW and out.recommendation == Recommendation.PUMP_FLOW_LIMIT
    direction = math.atan2(stick[0], stick[1])
    assert math.atan2(out.cgd_velocity_m_s[1], out.cgd_velocity_m_s[0]) == pytest.approx(direction, abs=1e-9)
    assert math.hypot(*out.cgd_velocity_m_s) < 0.9 * CFG.speed_standard_m_s
    vx, vy = cgd_velocity_from_rods(machine, pose.theta1, pose.theta2, out.rod_velocity_m_s, pose.cgd_rad)
    assert (vx, vy) == pytest.approx(out.cgd_velocity_m_s, abs=1e-9)
    assert (state.vx_m_s, state.vy_m_s) == pytest.approx(out.cgd_velocity_m_s, abs=1e-9)


def test_one_section_beyond_its_full_flow_scales_every_section():
    coord = co.Coordinator(M)
    valves = machine_valves(M)
    rods = (0.5, 0.05, -0.02)                                              # the boom asks for ~460 L/min
    spools, scaled, scale = coord._to_spools(rods, True)
    flows = flow_l_min(M, rods)
    assert scale == pytest.approx(M.hydraulics.valve_flow_l_min / flows[0])
    assert scaled == pytest.approx(tuple(r * scale for r in rods))
    assert spools[0] == pytest.approx(1000.0)
    for i in (1, 2):
        assert spools[i] == pytest.approx(valves[i].spool_permille(flows[i] * scale))
    spools, scaled, scale = coord._to_spools((0.1, 0.05, 0.0), False)      # within every limit: unchanged
    assert scale == 1.0 and scaled == (0.1, 0.05, 0.0)


def test_a_coordinator_with_other_valves_plans_the_same_motion_through_them():
    """with_valves (the online learner's hand-over): the same pipeline, the same rod velocities, each spool now the
    given section's inverse (sections 10 % stronger and with a 90 per mille deadband); the original keeps its own."""
    from gateway.valve import ValveCharacteristic

    coord = co.Coordinator(M)
    stronger = tuple(ValveCharacteristic(v.flow_at_full_l_min * 1.1, 90.0, v.min_flow_l_min) for v in machine_valves(M))
    other = coord.with_valves(stronger)
    assert other.valves == stronger and coord.valves == tuple(machine_valves(M))
    assert other.machine is coord.machine and other.config == coord.config
    rods = (0.08, -0.04, 0.02)
    spools, _, _ = other._to_spools(rods, False)
    mine, _, _ = coord._to_spools(rods, False)
    flows = flow_l_min(M, rods)
    assert spools == pytest.approx(tuple(v.spool_permille(f) for v, f in zip(stronger, flows)))
    assert spools != pytest.approx(mine)
    _, outs = run(other, pose_at(6.0), co.Command(0.0, 0.6), 30)
    _, base = run(coord, pose_at(6.0), co.Command(0.0, 0.6), 30)
    assert outs[-1].rod_velocity_m_s == pytest.approx(base[-1].rod_velocity_m_s, abs=1e-12)


# --- manual mode ----------------------------------------------------------------------------------------------------

def manual(coord, pose, command, cycles=100, diverter=False, state=None):
    state = co.CoordinatorState() if state is None else state
    for _ in range(cycles):
        state, out = coord.manual(state, pose, command, DT, diverter)
    return state, out


def test_a_half_lever_settles_at_half_the_sections_flow():
    coord = co.Coordinator(M)
    _, out = manual(coord, pose_at(5.5, -0.3), co.Command(0.0, 0.5))
    share = co.shape_axis(0.5, CFG.deadband, CFG.manual_expo)
    flow = share * M.hydraulics.valve_flow_l_min
    assert out.rod_velocity_m_s[0] == pytest.approx(flow / 60000 / M.cylinders[0].piston_area_m2, rel=1e-9)
    assert out.spool_permille[0] == pytest.approx(machine_valves(M)[0].spool_permille(flow))
    assert out.flags == 0 and out.caps == {} and out.speed_cap == 1.0 and out.pump_scale == 1.0
    assert out.recommendation == Recommendation.NONE


def test_a_lever_let_go_stops_its_section_at_once():
    coord = co.Coordinator(M)
    state, out = manual(coord, pose_at(5.5, -0.3), co.Command(0.5, 0.5, 0.5))
    assert all(abs(v) > 0.05 for v in out.rod_velocity_m_s)
    _, out = coord.manual(state, pose_at(5.5, -0.3), co.Command(0.0, 0.0, 0.0), DT, False)
    assert out.rod_velocity_m_s == (0.0, 0.0, 0.0) and out.spool_permille == co.NEUTRAL


@pytest.mark.parametrize("diverter", [False, True])
def test_all_three_levers_full_share_the_pump(diverter):
    coord = co.Coordinator(M)
    pose = pose_at(5.5, -0.3)
    _, out = manual(coord, pose, co.Command(1.0, 1.0, 1.0), 100, diverter)
    cap = M.hydraulics.pump_capacity_l_min(diverter)
    assert sum(abs(q) for q in flow_l_min(M, out.rod_velocity_m_s)) == pytest.approx(cap, rel=1e-9)
    assert out.pump_scale < 1.0
    assert out.speed_cap == pytest.approx(out.pump_scale)
    assert out.flags == int(Mode.PUMP_FLOW) and out.recommendation == Recommendation.PUMP_FLOW_LIMIT
    vx, vy = cgd_velocity_from_rods(M, pose.theta1, pose.theta2, out.rod_velocity_m_s, pose.cgd_rad)
    assert (vx, vy) == pytest.approx(out.cgd_velocity_m_s, abs=1e-9)


def test_manual_motion_toward_min_reach_is_capped_and_flagged():
    coord = co.Coordinator(M)
    pose = pose_at(A.min_reach_m + MARGIN + 0.02, -0.3)
    levers = lever_arms_m(M, pose.theta1, pose.theta2)
    inward = 1.0 if float(levers[1]) < 0 else -1.0
    _, out = manual(coord, pose, co.Command(inward, 0.0))
    rods = [0.0, out.rod_velocity_m_s[1] / out.speed_cap, 0.0]
    vx_free, _ = cgd_velocity_from_rods(M, pose.theta1, pose.theta2, rods, pose.cgd_rad)
    allowed = co.stop_speed(0.02, CFG.brake_accel_m_s2, CFG.approach_time_constant_s)
    assert vx_free < -allowed
    assert out.caps == {"reach": pytest.approx(allowed / -vx_free)}
    assert out.speed_cap == pytest.approx(allowed / -vx_free)
    assert out.cgd_velocity_m_s[0] == pytest.approx(-allowed, rel=1e-6)
    assert out.flags == int(Mode.MIN_REACH) and out.recommendation == Recommendation.APPROACHING_MIN_REACH


def test_manual_motion_toward_a_limit_well_before_its_braking_distance_is_not_capped():
    coord = co.Coordinator(M)
    pose = pose_at(7.6, -0.3)
    levers = lever_arms_m(M, pose.theta1, pose.theta2)
    outward = -1.0 if float(levers[1]) < 0 else 1.0
    _, out = manual(coord, pose, co.Command(outward * 0.3, 0.0))
    vx = out.cgd_velocity_m_s[0]
    room = A.max_reach_m - MARGIN - 7.6
    assert 0.0 < vx < co.stop_speed(room, CFG.brake_accel_m_s2, CFG.approach_time_constant_s) < 2 * vx
    assert out.caps == {} and out.flags == 0 and out.speed_cap == 1.0


def test_manual_motion_toward_the_height_limit_is_capped_only_toward_it():
    coord = co.Coordinator(M)
    pose = pose_at(5.5, A.min_height_m + MARGIN + 0.02)
    _, down = manual(coord, pose, co.Command(0.0, -1.0))
    _, up = manual(coord, pose, co.Command(0.0, 1.0))
    allowed = co.stop_speed(0.02, CFG.brake_accel_m_s2, CFG.approach_time_constant_s)
    assert set(down.caps) == {"height"} and down.speed_cap < 1.0
    assert down.cgd_velocity_m_s[1] == pytest.approx(-allowed, rel=1e-6)
    assert up.caps == {} and up.speed_cap == 1.0 and up.cgd_velocity_m_s[1] > allowed


def test_manual_motion_into_a_stroke_end_is_capped_and_flagged():
    coord = co.Coordinator(M)
    base = pose_at(5.5, -0.3)
    pose = with_extension(base, 2, M.cylinders[2].stroke_m - CFG.stroke_stop_margin_m - 0.01)
    _, out = manual(coord, pose, co.Command(0.0, 0.0, 1.0))
    stroke = out.caps["stroke"]
    assert 0.0 < stroke < 1.0 and out.speed_cap == pytest.approx(stroke)
    assert out.rod_velocity_m_s[2] == pytest.approx(0.01 * CFG.cushion_rate_1_s, rel=1e-6)
    assert out.flags == int(Mode.STROKE_END) and out.recommendation == Recommendation.STROKE_END
    # the pump shares its flow (~0.108 m/s a rod) and the stand's cushion allows 0.113 m/s: both limits act
    pose = with_extension(base, 2, M.cylinders[2].stroke_m - CFG.stroke_stop_margin_m - 0.113 / CFG.cushion_rate_1_s)
    _, out = manual(coord, pose, co.Command(1.0, 1.0, 1.0))
    assert out.flags == int(Mode.STROKE_END | Mode.PUMP_FLOW) and out.pump_scale < 1.0


def test_manual_mode_clears_the_coordinated_state():
    coord = co.Coordinator(M)
    state, _ = run(coord, pose_at(5.5, -0.3), co.Command(0.0, 1.0), 20)
    state, out = coord.manual(state, pose_at(5.5, -0.3), co.Command(0.0, 0.5), DT, False)
    assert state == co.CoordinatorState(rods_m_s=out.rod_velocity_m_s)


def test_levers_beyond_full_travel_ask_for_no_more_than_full():
    assert co.shape_axis(1.3, CFG.deadband, CFG.expo) == 1.0
    assert co.shape_axis(-1.3, CFG.deadband, CFG.expo) == -1.0


# --- second run's survivors --------------------------------------------------------------------------------------

def test_a_stop_near_max_reach_keeps_showing_the_reach_mode():
    coord = co.Coordinator(M)
    pose = pose_at(7.8, -0.3)
    state = co.CoordinatorState(vx_m_s=0.3, line=co.Line(7.5, -0.3, 1.0, 0.0))
    _, out = coord.coordinated(state, pose, co.Command(0.0, 0.0), DT, False)
    assert out.cgd_velocity_m_s[0] > 0.0
    assert out.flags & Mode.MAX_REACH and out.recommendation == Recommendation.APPROACHING_MAX_REACH


def test_a_stop_in_the_diverter_mode_is_judged_against_the_diverters_pump_flow():
    coord = co.Coordinator(M)
    state, _ = run(coord, pose_at(6.0), co.Command(0.0, 1.0), 300, diverter=True)
    _, out = coord.coordinated(state, pose_at(6.0), co.Command(0.0, 0.0), DT, True)
    assert out.cgd_velocity_m_s[0] > 0.6
    assert out.flags == 0 and out.recommendation == Recommendation.NONE


def test_sliding_along_max_reach_is_not_held_back_by_the_old_line():
    """Forward and up into the maximum reach: the CGD slides on up at the stick's vertical speed."""
    coord = co.Coordinator(M)
    state, outs, (x, y) = drive(coord, A.max_reach_m - MARGIN - 0.02, -0.6, co.Command(0.6, 0.8), 200)
    vx, vy = outs[-1].cgd_velocity_m_s
    assert x <= A.max_reach_m - MARGIN + 1e-9
    assert vx == pytest.approx(0.0, abs=1e-6)
    assert vy == pytest.approx(0.6 * CFG.speed_standard_m_s, rel=0.01)
    assert state.line.x0_m == pytest.approx(x, abs=0.01)


def test_a_limit_that_only_trims_the_speed_keeps_the_cgd_held_on_its_line():
    """Up and forward toward the maximum height, slowed a little by it: the path hold still pulls the CGD
    back onto the line it is off (a trim of the speed is not a turn that starts a new line)."""
    coord = co.Coordinator(M)
    ux, uy = 0.6, 0.8
    top = A.max_height_m - MARGIN
    px, py = 6.5, top - 0.13
    off = 0.004                                                             # the CGD 4 mm right of its line
    line = co.Line(px - off * uy - 0.3 * ux, py + off * ux - 0.3 * uy, ux, uy)
    state = co.CoordinatorState(vx_m_s=0.39 * ux, vy_m_s=0.39 * uy, line=line)
    new, out = coord.coordinated(state, pose_at(px, py), co.Command(uy, ux), DT, False)
    assert "height" in out.caps and out.caps["height"] > 0.9
    assert new.line is line
    vx, vy = out.cgd_velocity_m_s
    assert -vx * uy + vy * ux > 0.01                                        # left, back toward the line


def test_manual_motion_into_max_reach_and_a_stroke_end_at_once_shows_both():
    coord = co.Coordinator(M)
    pose = pose_at(7.8, -0.3)
    levers = lever_arms_m(M, pose.theta1, pose.theta2)
    outward = -1.0 if float(levers[1]) < 0 else 1.0
    end = CFG.stroke_stop_margin_m + 0.02 if outward < 0 else M.cylinders[1].stroke_m - CFG.stroke_stop_margin_m - 0.02
    pose = with_extension(pose, 1, end)
    full = velocity_for_flow_m_s(M.cylinders[1], outward * M.hydraulics.valve_flow_l_min)
    moving = co.CoordinatorState(rods_m_s=(0.0, full, 0.0))                 # the arm already at full speed
    _, out = coord.manual(moving, pose, co.Command(outward, 0.0), DT, False)
    assert set(out.caps) == {"reach", "stroke"}
    assert out.flags == int(Mode.MAX_REACH | Mode.STROKE_END)


def test_the_reported_cap_is_the_tighter_of_the_motions_and_the_path_holds():
    coord = co.Coordinator(M)
    ux, uy = 0.6, 0.8
    top = A.max_height_m - MARGIN
    px, py = 6.5, top - 0.13
    caps = []
    for off in (0.0, 0.001):                                                # on the line, 1 mm right of it
        line = co.Line(px - off * uy - 0.3 * ux, py + off * ux - 0.3 * uy, ux, uy)
        state = co.CoordinatorState(vx_m_s=0.39 * ux, vy_m_s=0.39 * uy, line=line)
        _, out = coord.coordinated(state, pose_at(px, py), co.Command(uy, ux), DT, False)
        caps.append(out.caps["height"])
    assert caps[0] < 1.0
    assert caps[1] == pytest.approx(caps[0], rel=1e-12)                    # the hold's own, milder cut is not it
