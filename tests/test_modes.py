"""Block 5 (modes.py): each unfavourable-mode rule at its threshold, the bus bit values, the recommendation
priority, flagged spans and sections with their safe speeds, on the LP-19 default machine."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gateway.kinematics import evaluate_joints, evaluate_path, motion
from gateway.kinematics.modes import (
    MODE_COLUMNS,
    PRIORITY,
    Mode,
    ModeFlags,
    Recommendation,
    detect,
    recommendation,
    sections,
    spans,
    velocity_ratio_mismatch,
)

EPS = 1e-6   # "just": this far past / short of a threshold


def quiet(machine, **over):
    """A pose far from every limit (no flag); keyword arguments override single inputs of detect()."""
    args = dict(reach_x_m=6.0, reach_vx_m_s=0.39, extension_m=(0.5, 0.6, 0.7), rod_velocity_m_s=(-0.1, -0.1, 0.1),
                rod_accel_m_s2=(0.01, -0.01, 0.01), rod_jerk_m_s3=(0.1, -0.1, 0.1), pump_flow_l_min=200.0,
                condition=2.0, pump_capacity_l_min=300.0, measured_rod_velocity_m_s=None)
    args.update(over)
    return detect(machine, **args)


def only(flags: ModeFlags) -> int:
    return int(flags.bits())


def test_quiet_pose_has_no_flags(machine):
    f = quiet(machine)
    assert only(f) == 0
    assert recommendation(only(f)) is Recommendation.NONE


# --------------------------------------------------------------------------------------------- each rule


@pytest.mark.parametrize("cyl", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_rod_accel_rule(machine, cyl, sign):
    lim = machine.limits.rod_accel_limit_m_s2[cyl]
    assert lim == 0.06
    acc = [0.0, 0.0, 0.0]
    acc[cyl] = sign * lim * (1 + EPS)
    f = quiet(machine, rod_accel_m_s2=tuple(acc))
    assert [bool(v) for v in f.rod_accel] == [i == cyl for i in range(3)]
    assert only(f) == Mode.ROD_ACCEL == 1
    acc[cyl] = sign * lim * (1 - EPS)
    assert only(quiet(machine, rod_accel_m_s2=tuple(acc))) == 0


@pytest.mark.parametrize("cyl", [0, 1, 2])
def test_rod_jerk_rule(machine, cyl):
    lim = machine.limits.rod_jerk_limit_m_s3[cyl]
    assert lim == 0.5
    jerk = [0.0, 0.0, 0.0]
    jerk[cyl] = -lim * (1 + EPS)
    f = quiet(machine, rod_jerk_m_s3=tuple(jerk))
    assert [bool(v) for v in f.rod_jerk] == [i == cyl for i in range(3)]
    assert only(f) == Mode.ROD_JERK == 2
    jerk[cyl] = lim * (1 - EPS)
    assert only(quiet(machine, rod_jerk_m_s3=tuple(jerk))) == 0


def test_max_reach_rule_only_moving_toward_it(machine):
    edge = machine.approach.max_reach_m - machine.limits.reach_margin_m      # 7.70 m
    assert edge == pytest.approx(7.7)
    assert only(quiet(machine, reach_x_m=edge + EPS, reach_vx_m_s=0.39)) == Mode.MAX_REACH == 4
    assert only(quiet(machine, reach_x_m=edge - EPS, reach_vx_m_s=0.39)) == 0
    assert only(quiet(machine, reach_x_m=8.0, reach_vx_m_s=-0.39)) == 0      # moving away
    assert only(quiet(machine, reach_x_m=8.0, reach_vx_m_s=0.0)) == 0        # stopped


def test_min_reach_rule_only_moving_toward_it(machine):
    edge = machine.approach.min_reach_m + machine.limits.reach_margin_m      # 4.10 m
    assert edge == pytest.approx(4.1)
    assert only(quiet(machine, reach_x_m=edge - EPS, reach_vx_m_s=-0.39)) == Mode.MIN_REACH == 8
    assert only(quiet(machine, reach_x_m=edge + EPS, reach_vx_m_s=-0.39)) == 0
    assert only(quiet(machine, reach_x_m=3.8, reach_vx_m_s=0.39)) == 0       # moving away
    assert only(quiet(machine, reach_x_m=3.8, reach_vx_m_s=0.0)) == 0


@pytest.mark.parametrize("cyl", [0, 1, 2])
def test_stroke_end_rule_both_ends_direction_aware(machine, cyl):
    margin = machine.limits.stroke_margin_m
    assert margin == pytest.approx(0.050)
    stroke = machine.cylinders[cyl].stroke_m

    def flags(ext_i, vel_i):
        ext, vel = [0.5, 0.6, 0.7], [0.1, 0.1, 0.1]
        ext[cyl], vel[cyl] = ext_i, vel_i
        f = quiet(machine, extension_m=tuple(ext), rod_velocity_m_s=tuple(vel))
        return [bool(v) for v in f.stroke_end], only(f)

    hit = [i == cyl for i in range(3)]
    # the extended end stop, approached while extending
    assert flags(stroke - margin + EPS, 0.1) == (hit, Mode.STROKE_END)
    assert flags(stroke - margin - EPS, 0.1) == ([False] * 3, 0)
    assert flags(stroke - margin + EPS, -0.1) == ([False] * 3, 0)     # retracting away from it
    # the retracted end stop, approached while retracting
    assert flags(margin - EPS, -0.1) == (hit, Mode.STROKE_END)
    assert flags(margin + EPS, -0.1) == ([False] * 3, 0)
    assert flags(margin - EPS, 0.1) == ([False] * 3, 0)               # extending away from it
    assert flags(0.0, 0.0) == ([False] * 3, 0)                        # at rest on the stop
    assert Mode.STROKE_END == 16


def test_pump_flow_rule(machine):
    assert only(quiet(machine, pump_flow_l_min=300.0 + EPS)) == Mode.PUMP_FLOW == 32
    assert only(quiet(machine, pump_flow_l_min=300.0 - EPS)) == 0
    assert only(quiet(machine, pump_flow_l_min=400.0, pump_capacity_l_min=520.0)) == 0


def test_singularity_rule(machine):
    lim = machine.limits.singularity_condition
    assert lim == 10.0
    assert only(quiet(machine, condition=lim + EPS)) == Mode.SINGULARITY == 64
    assert only(quiet(machine, condition=lim - EPS)) == 0


def _rotated(v, angle):
    """The 3-vector v turned by `angle` (rad) toward a direction orthogonal to it, same length."""
    v = np.asarray(v, float)
    u = np.cross(v, [0.0, 0.0, 1.0])
    u = u / np.linalg.norm(u) * np.linalg.norm(v)
    return tuple(math.cos(angle) * v + math.sin(angle) * u)


def test_velocity_ratio_rule(machine):
    tol = machine.limits.velocity_ratio_tolerance_rad
    assert tol == pytest.approx(math.radians(10.0))
    req = (-0.12, -0.15, 0.10)
    assert only(quiet(machine, rod_velocity_m_s=req, measured_rod_velocity_m_s=_rotated(req, tol + EPS))) == 128
    assert only(quiet(machine, rod_velocity_m_s=req, measured_rod_velocity_m_s=_rotated(req, tol - EPS))) == 0
    # the same direction at another speed is in step: only the ratio matters
    half = tuple(0.5 * v for v in req)
    assert only(quiet(machine, rod_velocity_m_s=req, measured_rod_velocity_m_s=half)) == 0
    # without a measurement the rule is off
    assert only(quiet(machine, rod_velocity_m_s=req, measured_rod_velocity_m_s=None)) == 0


def test_velocity_ratio_not_judged_while_stopped(machine):
    lim = machine.limits
    req = (-0.12, -0.15, 0.10)
    slow = lambda k: tuple(k * v / np.linalg.norm(req) for v in _rotated(req, math.radians(90)))  # noqa: E731
    stopped = slow(lim.velocity_ratio_min_speed_m_s * (1 - EPS))
    moving = slow(lim.velocity_ratio_min_speed_m_s * (1 + EPS))
    tol, vmin = lim.velocity_ratio_tolerance_rad, lim.velocity_ratio_min_speed_m_s
    assert not velocity_ratio_mismatch(req, stopped, tol, vmin)
    assert velocity_ratio_mismatch(req, moving, tol, vmin)
    assert not velocity_ratio_mismatch((0.0, 0.0, 0.0), req, tol, vmin)     # commanded to stop
    # opposite direction at full speed: out of step
    assert velocity_ratio_mismatch(req, tuple(-v for v in req), tol, vmin)


def test_velocity_ratio_through_evaluate_joints(machine):
    ev = evaluate_path(machine, 6.0, -0.56, 0.39, 0.0)
    req = ev.cylinders.velocity_m_s
    inst = evaluate_joints(machine, ev.joints.theta1, ev.joints.theta2, 0.39, 0.0,
                           measured_rod_velocity_m_s=req)
    assert int(inst.flags.bits()) == 0
    def judged(measured):
        ev_m = evaluate_joints(machine, ev.joints.theta1, ev.joints.theta2, 0.39, 0.0,
                               measured_rod_velocity_m_s=measured)
        angle = math.degrees(math.acos(np.dot(req, measured) / np.linalg.norm(req) / np.linalg.norm(measured)))
        return round(angle, 1), bool(ev_m.flags.velocity_ratio), int(ev_m.flags.bits())

    # boom and arm valves crossed: 8.0 deg off the required ratio, inside the 10 deg tolerance
    assert judged((req[1], req[0], req[2])) == (8.0, False, 0)
    # the stand cylinder stalled while boom and arm move: 39.6 deg off, out of step
    assert judged((req[0], req[1], 0.0)) == (39.6, True, 128)


# --------------------------------------------------------------------------------------------- bits, priority


def test_mode_bits_and_columns():
    assert {m.name: int(m) for m in Mode} == {
        "ROD_ACCEL": 1, "ROD_JERK": 2, "MAX_REACH": 4, "MIN_REACH": 8, "STROKE_END": 16, "PUMP_FLOW": 32,
        "SINGULARITY": 64, "VELOCITY_RATIO": 128}
    assert MODE_COLUMNS[Mode.PUMP_FLOW] == "flag_pump_flow"
    assert {int(r) for r in Recommendation} == set(range(11))
    assert Recommendation.REDUCE_SPEED == 1 and Recommendation.CYLINDERS_OUT_OF_STEP == 7


def test_bits_of_arrays_combine_per_sample(machine):
    n = 4
    f = detect(machine, np.array([6.0, 7.9, 7.9, 4.0]), np.array([0.39, 0.39, -0.39, -0.39]),
               (np.full(n, 0.5),) * 3, (np.full(n, 0.1),) * 3,
               (np.array([0.0, 0.07, 0.0, 0.0]), np.zeros(n), np.array([0.0, 0.0, 0.0, -0.1])),
               (np.zeros(n), np.array([0.0, 0.0, 0.6, 0.0]), np.zeros(n)),
               np.array([100.0, 310.0, 100.0, 100.0]), np.array([2.0, 2.0, 2.0, 11.0]), 300.0)
    assert f.bits().tolist() == [0, 1 | 4 | 32, 2, 1 | 8 | 64]
    assert f.velocity_ratio.tolist() == [False] * 4
    by = f.by_mode()
    assert by[Mode.ROD_ACCEL].tolist() == [False, True, False, True]


def test_recommendation_of_each_mode_alone():
    expected = {Mode.ROD_ACCEL: 1, Mode.ROD_JERK: 1, Mode.MAX_REACH: 2, Mode.MIN_REACH: 3, Mode.STROKE_END: 4,
                Mode.PUMP_FLOW: 5, Mode.SINGULARITY: 6, Mode.VELOCITY_RATIO: 7}
    for mode, code in expected.items():
        assert recommendation(int(mode)) == code
    assert recommendation(0) is Recommendation.NONE


def test_recommendation_priority():
    assert PRIORITY == (Mode.SINGULARITY, Mode.STROKE_END, Mode.MAX_REACH, Mode.MIN_REACH, Mode.PUMP_FLOW,
                        Mode.ROD_ACCEL, Mode.ROD_JERK, Mode.VELOCITY_RATIO)
    for i, high in enumerate(PRIORITY):
        lower = 0
        for low in PRIORITY[i + 1:]:
            lower |= int(low)
        assert recommendation(int(high) | lower) == recommendation(int(high))
    assert recommendation(0xFF) is Recommendation.NEAR_SINGULARITY
    assert recommendation(Mode.ROD_ACCEL | Mode.PUMP_FLOW) is Recommendation.PUMP_FLOW_LIMIT
    assert recommendation(Mode.MAX_REACH | Mode.STROKE_END) is Recommendation.STROKE_END
    assert recommendation(np.int64(1 | 128)) is Recommendation.REDUCE_SPEED    # bits() gives numpy ints


# --------------------------------------------------------------------------------------------- spans


@pytest.mark.parametrize("flag, expected", [
    ([], []),
    ([False, False], []),
    ([True], [(0, 0)]),
    ([True, True, True], [(0, 2)]),
    ([False, True, True, False, True], [(1, 2), (4, 4)]),
    ([True, False, False, True, True], [(0, 0), (3, 4)]),
])
def test_spans(flag, expected):
    assert spans(np.array(flag, dtype=bool)) == expected


# --------------------------------------------------------------------------------------------- on the LP-19


def steady_run(machine, speed, n=841, cap=None):
    a = machine.approach
    path = motion.StraightPath((a.min_reach_m, a.height_m), (a.max_reach_m, a.height_m))
    prof = motion.steady(path.length_m, speed)
    t = motion.sample_times(prof.duration_s, samples=n)
    s = path.sample(prof, t)
    ev = evaluate_path(machine, *s, pump_capacity_l_min=cap)
    secs = sections(machine, ev.flags, t, s[0], np.hypot(s[2], s[3]), ev.cylinders.acceleration_m_s2,
                    ev.cylinders.jerk_m_s3, ev.pump_flow_l_min,
                    machine.hydraulics.pump_flow_l_min if cap is None else cap, ev.condition, steady=True)
    return t, s, ev, secs


def test_lp19_mode1_is_quiet_but_for_the_max_reach(machine):
    """0.39 m/s without the diverter: within every limit, only the last 0.3 m toward max reach is flagged."""
    _, s, ev, secs = steady_run(machine, 0.39)
    assert np.max(np.abs(ev.cylinders.stack("acceleration_m_s2"))) < 0.06
    assert [(x.mode, x.cylinder) for x in secs] == [(Mode.MAX_REACH, None)]
    assert secs[0].from_m == pytest.approx(7.7, abs=0.01) and secs[0].to_m == 8.0
    assert "maximum reach" in secs[0].advice


def test_lp19_mode2_arm_section_safe_speed(machine):
    """0.67 m/s: the arm's rod acceleration breaks 0.06 m/s^2 near max reach; V_safe = V sqrt(a_lim/a_peak)."""
    v = 0.67
    _, s, ev, secs = steady_run(machine, v)
    arm = [x for x in secs if x.mode == Mode.ROD_ACCEL and x.cylinder == "arm"]
    assert len(arm) == 1
    sec = arm[0]
    acc = np.abs(ev.cylinders.acceleration_m_s2[1])
    assert sec.peak == pytest.approx(acc.max(), rel=1e-12)
    assert sec.peak == pytest.approx(0.0911, abs=5e-4)
    assert sec.limit == 0.06 and sec.unit == "m/s^2"
    assert sec.to_m == 8.0 and 7.0 < sec.from_m < 7.8                  # a section near the maximum reach
    assert np.all(acc[sec.start_index:sec.end_index + 1] > 0.06)
    assert acc[sec.start_index - 1] <= 0.06
    assert sec.safe_speed_m_s == pytest.approx(v * math.sqrt(0.06 / sec.peak), rel=1e-12)
    assert sec.safe_speed_m_s == pytest.approx(0.544, abs=2e-3)
    assert "0.54 m/s" in sec.advice
    # at the safe speed the same section just meets the limit
    _, _, ev_safe, _ = steady_run(machine, sec.safe_speed_m_s)
    assert np.max(np.abs(ev_safe.cylinders.acceleration_m_s2[1])) == pytest.approx(0.06, rel=1e-9)
    # and the pump: 491 L/min needed, 300 without the diverter -> speed scaled linearly
    pump = [x for x in secs if x.mode == Mode.PUMP_FLOW]
    assert len(pump) == 1
    assert pump[0].safe_speed_m_s == pytest.approx(v * 300.0 / pump[0].peak, rel=1e-12)
    assert pump[0].peak == pytest.approx(490.6, abs=0.1)
    # with the diverter's flow added the pump section disappears
    *_, secs_div = steady_run(machine, v, cap=machine.hydraulics.pump_flow_l_min
                              + machine.hydraulics.diverter_flow_l_min)
    assert not [x for x in secs_div if x.mode == Mode.PUMP_FLOW]
    # sections are ordered by where they start
    assert [x.start_index for x in secs] == sorted(x.start_index for x in secs)


def _flags_from(machine, n, **over):
    z = np.zeros(n)
    args = dict(reach_x_m=np.full(n, 6.0), reach_vx_m_s=np.full(n, 0.5), extension_m=(np.full(n, 0.5),) * 3,
                rod_velocity_m_s=(z,) * 3, rod_accel_m_s2=(z,) * 3, rod_jerk_m_s3=(z,) * 3,
                pump_flow_l_min=z, condition=np.full(n, 2.0), pump_capacity_l_min=300.0)
    args.update(over)
    return args, detect(machine, **args)


def test_section_safe_speed_for_jerk_is_a_cube_root(machine):
    n, v = 11, 0.5
    jerk = np.zeros(n)
    jerk[3:6] = [0.6, 4.0, 0.7]         # peak 8x the 0.5 m/s^3 limit -> half the speed
    args, f = _flags_from(machine, n, rod_jerk_m_s3=(np.zeros(n), np.zeros(n), jerk))
    t = np.linspace(0.0, 1.0, n)
    x = 5.0 + v * t
    secs = sections(machine, f, t, x, np.full(n, v), args["rod_accel_m_s2"], args["rod_jerk_m_s3"],
                    args["pump_flow_l_min"], 300.0, args["condition"], steady=True)
    assert len(secs) == 1
    sec = secs[0]
    assert (sec.mode, sec.cylinder, sec.start_index, sec.end_index) == (Mode.ROD_JERK, "stand", 3, 5)
    assert (sec.t_start_s, sec.t_end_s) == (pytest.approx(0.3), pytest.approx(0.5))
    assert (sec.from_m, sec.to_m) == (pytest.approx(5.15), pytest.approx(5.25))
    assert sec.peak == 4.0 and sec.limit == 0.5
    assert sec.safe_speed_m_s == pytest.approx(v * (0.5 / 4.0) ** (1 / 3), rel=1e-12)   # 0.25 m/s
    assert sec.safe_speed_m_s == pytest.approx(0.25, rel=1e-12)
    d = sec.as_dict()
    assert d["mode"] == "ROD_JERK" and d["cylinder"] == "stand" and d["safe_speed_m_s"] == sec.safe_speed_m_s


def test_section_in_a_transient_phase_advises_a_gentler_law(machine):
    n = 6
    acc = np.array([0.0, 0.1, 0.2, 0.0, 0.0, 0.0])
    jerk = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    args, f = _flags_from(machine, n, rod_accel_m_s2=(acc, np.zeros(n), np.zeros(n)),
                          rod_jerk_m_s3=(jerk, np.zeros(n), np.zeros(n)))
    t = np.linspace(0, 1, n)
    secs = sections(machine, f, t, 5 + t, np.linspace(0, 0.5, n), args["rod_accel_m_s2"],
                    args["rod_jerk_m_s3"], args["pump_flow_l_min"], 300.0, args["condition"], steady=False)
    assert [(s.mode, s.start_index, s.end_index) for s in secs] == [(Mode.ROD_ACCEL, 1, 2), (Mode.ROD_JERK, 4, 4)]
    assert all(s.safe_speed_m_s is None for s in secs)
    assert "gentler motion law" in secs[0].advice and "S-curve" in secs[1].advice
    assert secs[0].peak == 0.2


def test_section_pump_flow_is_linear_and_other_sections(machine):
    n, v = 8, 0.6
    pump = np.array([100, 350, 400, 100, 100, 100, 100, 100], dtype=float)
    cond = np.array([2, 2, 2, 2, 2, 12, 15, 2], dtype=float)
    ext = np.array([0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 1.38])
    vel = np.full(n, 0.1)
    args, f = _flags_from(machine, n, pump_flow_l_min=pump, condition=cond,
                          extension_m=(np.full(n, 0.5), ext, np.full(n, 0.5)), rod_velocity_m_s=(vel,) * 3,
                          reach_x_m=np.linspace(7.0, 7.9, n))
    t = np.linspace(0, 1, n)
    secs = sections(machine, f, t, args["reach_x_m"], np.full(n, v), args["rod_accel_m_s2"],
                    args["rod_jerk_m_s3"], pump, 300.0, cond, steady=True)
    by = {(s.mode, s.cylinder): s for s in secs}
    p = by[(Mode.PUMP_FLOW, None)]
    assert (p.start_index, p.end_index, p.peak) == (1, 2, 400.0)
    assert p.safe_speed_m_s == pytest.approx(v * 300.0 / 400.0, rel=1e-12)     # 0.45 m/s
    s = by[(Mode.SINGULARITY, None)]
    assert (s.start_index, s.end_index, s.peak, s.limit) == (5, 6, 15.0, 10.0)
    st = by[(Mode.STROKE_END, "arm")]
    assert (st.start_index, st.end_index) == (7, 7)
    mr = by[(Mode.MAX_REACH, None)]
    assert mr.from_m > 7.7 and mr.end_index == n - 1
    assert set(by) == {(Mode.PUMP_FLOW, None), (Mode.SINGULARITY, None), (Mode.STROKE_END, "arm"),
                       (Mode.MAX_REACH, None)}


def test_singular_pose_through_evaluate_joints(machine):
    ev = evaluate_joints(machine, 0.1, 0.1 - 1e-3, 0.0, 0.1)      # arm 0.06 deg from stretched
    assert bool(ev.flags.singularity)
    assert recommendation(int(ev.flags.bits())) is Recommendation.NEAR_SINGULARITY
