"""Blocks 2-4 (inverse.py, rates.py, cylinders.py) and their chaining (evaluate.py), against independent
checks: the forward map, central finite differences of positions in time, the paper's eq. 1-8 written out
literally, and the paper's section 3 results for the LP-19 at 0.39 and 0.67 m/s."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gateway.errors import WorkspaceError
from gateway.kinematics import cylinders as cyl
from gateway.kinematics import evaluate_joints, evaluate_path, motion
from gateway.kinematics.inverse import Joints, condition_number, forward, solve_position
from gateway.kinematics.rates import LinkRates, link_rates, point_motion

V_MODE1, V_MODE2 = 0.39, 0.67          # the paper's representative CGD speeds (without / with diverter)
PISTON_M2 = math.pi * 0.14**2 / 4      # 140 mm bore
ANNULUS_M2 = math.pi * (0.14**2 - 0.09**2) / 4   # 140 mm bore, 90 mm rod


def approach_path(machine) -> motion.StraightPath:
    a = machine.approach
    return motion.StraightPath((a.min_reach_m, a.height_m), (a.max_reach_m, a.height_m))


def steady_samples(machine, speed, n=421):
    """The paper's steady phase over 3.8 -> 8.0 m: CGD motion and its evaluation at n samples."""
    path = approach_path(machine)
    prof = motion.steady(path.length_m, speed)
    t = motion.sample_times(prof.duration_s, samples=n)
    s = path.sample(prof, t)
    return t, s, evaluate_path(machine, *s)


# ------------------------------------------------------------------------------------------- finite differences


def d1(f, h):
    """Central first difference of samples f(t-h), f(t), f(t+h) stacked on axis 0 (index 0..2)."""
    return (f[2] - f[0]) / (2 * h)


def d2(f, h):
    return (f[2] - 2 * f[1] + f[0]) / (h * h)


def close(analytic, fd, rtol=1e-4):
    """Relative agreement: every element within rtol of the finite difference (scale: the largest |fd|,
    so that samples where a signal crosses zero are judged against the signal's size, not against 0)."""
    analytic, fd = np.asarray(analytic, float), np.asarray(fd, float)
    scale = np.max(np.abs(fd))
    assert scale > 0
    err = np.max(np.abs(analytic - fd)) / scale
    assert err < rtol, f"max relative error {err:.2e} (scale {scale:.3e})"


# transient cases: (profile, times well inside its constant-jerk segments, path)
def _interior_times(prof: motion.Profile, per_segment: int, margin: float) -> np.ndarray:
    starts = prof.segments[:, 0]
    ends = np.append(starts[1:], prof.duration_s)
    return np.concatenate([np.linspace(a + margin, b - margin, per_segment) for a, b in zip(starts, ends)
                           if b - a > 4 * margin])


PATHS = {
    "approach": ((3.8, -0.56), (8.0, -0.56)),
    "slanted": ((4.0, -1.3), (7.4, 0.4)),       # rising at ~27 deg, not along the approach line
}
PROFILES = {
    "steady": lambda d: motion.steady(d, V_MODE1),
    "trapezoid": lambda d: motion.trapezoid(d, V_MODE2, 0.5),
    "scurve": lambda d: motion.scurve(d, V_MODE2, 0.5, 1.5),
}
H_S = 1e-3      # FD step in time
MARGIN_S = 0.01  # keep every FD stencil (up to t +- 2h) away from the profile's acceleration/jerk steps


@pytest.fixture(params=[(p, k) for p in PATHS for k in PROFILES], ids=lambda pk: f"{pk[0]}-{pk[1]}")
def motion_case(request, machine):
    """An analytic evaluation at interior times t, and IK positions at t + k h, k = -2..2 (rows)."""
    path_name, prof_name = request.param
    path = motion.StraightPath(*PATHS[path_name])
    prof = PROFILES[prof_name](path.length_m)
    t = _interior_times(prof, 9, MARGIN_S)
    ev = evaluate_path(machine, *path.sample(prof, t))
    shifted = [path.sample(prof, t + k * H_S) for k in (-2, -1, 0, 1, 2)]
    joints = [solve_position(machine, s[0], s[1], strict=True) for s in shifted]
    return ev, shifted, joints


# ------------------------------------------------------------------------------------------- block 2: IK / FK


def test_fk_of_ik_is_identity_over_the_approach_band(machine):
    """Grid: the approach range x heights within +-1 m of the approach line."""
    a = machine.approach
    x, y = np.meshgrid(np.linspace(a.min_reach_m, a.max_reach_m, 85),
                       np.linspace(a.height_m - 1.0, a.height_m + 1.0, 41))
    j = solve_position(machine, x, y, strict=True)
    assert j.theta1.shape == x.shape and np.all(j.reachable)
    _, _, ax, ay = forward(machine, j.theta1, j.theta2)
    np.testing.assert_allclose(ax, x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ay, y, rtol=0, atol=1e-9)
    assert np.all((j.q2 > -math.pi) & (j.q2 < 0.0))    # elbow up


def test_fk_of_ik_is_identity_at_random_reachable_points(machine):
    l1, l2 = machine.boom_length_m, machine.arm_length_m
    rng = np.random.default_rng(19)
    r = rng.uniform(abs(l1 - l2) + 1e-3, l1 + l2 - 1e-3, 2000)
    phi = rng.uniform(-math.pi, math.pi, 2000)
    x, y = r * np.cos(phi), r * np.sin(phi)
    j = solve_position(machine, x, y, strict=True)
    bx, by, ax, ay = forward(machine, j.theta1, j.theta2)
    np.testing.assert_allclose(ax, x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ay, y, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.hypot(bx, by), l1, rtol=1e-12)
    np.testing.assert_allclose(np.hypot(ax - bx, ay - by), l2, rtol=1e-12)
    assert np.all((j.q2 > -math.pi) & (j.q2 < 0.0))
    # elbow up: B lies to the left of (above) the directed line O1 -> A
    assert np.all(x * by - y * bx > 0.0)


def test_ik_scalar_in_scalar_out(machine):
    j = solve_position(machine, 6.0, -0.56)
    assert np.ndim(j.theta1) == 0 and bool(j.reachable)
    _, _, ax, ay = forward(machine, j.theta1, j.theta2)
    assert (ax, ay) == (pytest.approx(6.0, abs=1e-12), pytest.approx(-0.56, abs=1e-12))
    assert j.q2 == pytest.approx(j.theta2 - j.theta1)


@pytest.mark.parametrize("x, y", [(9.5, -0.56), (0.2, 0.1), (0.0, 0.0), (-5.0, 9.0)])
def test_out_of_workspace_strict_raises(machine, x, y):
    with pytest.raises(WorkspaceError, match=r"outside the workspace 0\.490\.\.9\.230 m"):
        solve_position(machine, x, y, strict=True)


def test_out_of_workspace_strict_names_the_first_bad_sample(machine):
    x = np.array([5.0, 6.0, 9.4, 9.6])
    with pytest.raises(WorkspaceError, match=r"sample 2: CGD at \(9\.400, -0\.560\) m is 9\.417 m from O1"):
        solve_position(machine, x, -0.56, strict=True)


def test_out_of_workspace_lenient_marks_and_stays_finite(machine):
    x = np.array([6.0, 9.5, 0.2, 0.0, -12.0])
    y = np.array([-0.56, -0.56, 0.1, 0.0, 3.0])
    j = solve_position(machine, x, y, strict=False)
    assert j.reachable.tolist() == [True, False, False, False, False]
    assert np.all(np.isfinite(j.theta1)) and np.all(np.isfinite(j.theta2))
    # beyond reach: the stretched pose pointing at the target; inside: the folded one
    _, _, ax, ay = forward(machine, j.theta1, j.theta2)
    assert np.hypot(ax[1], ay[1]) == pytest.approx(machine.boom_length_m + machine.arm_length_m, abs=1e-9)
    assert math.atan2(ay[1], ax[1]) == pytest.approx(math.atan2(-0.56, 9.5), abs=1e-9)
    assert np.hypot(ax[2], ay[2]) == pytest.approx(machine.boom_length_m - machine.arm_length_m, abs=1e-9)
    # the evaluation stays finite too and marks the samples invalid
    ev = evaluate_path(machine, x, y, 0.39, 0.0, strict=False)
    assert ev.valid.tolist() == [True, False, False, False, False]
    for name in ("length_m", "velocity_m_s", "acceleration_m_s2", "jerk_m_s3"):
        assert np.all(np.isfinite(ev.cylinders.stack(name)))
    # the boundary pose given to an unreachable sample is stretched or folded: its link rates are 0
    for name in ("omega1", "omega2", "eps1", "eps2", "zeta1", "zeta2"):
        v = getattr(ev.rates, name)
        assert v[0] != 0.0 and np.all(v[1:] == 0.0), name


# ------------------------------------------------------------------------------------------- singularities


def test_link_rates_at_stretched_arm_are_flagged_and_zero(machine):
    t = np.array([0.1, 0.1, -0.3])
    t2 = np.array([0.1, 0.1 + math.pi, -0.3 - 0.5])     # stretched, folded, regular
    r = link_rates(machine, t, t2, 0.39, 0.1, 0.2, 0.0, 1.0, 0.0)
    assert r.singular.tolist() == [True, True, False]
    for f in ("omega1", "omega2", "eps1", "eps2", "zeta1", "zeta2"):
        v = getattr(r, f)
        assert np.all(np.isfinite(v)), f
        assert v[0] == 0.0 and v[1] == 0.0, f
        assert v[2] != 0.0, f
    s = link_rates(machine, 0.2, 0.2, 0.39, 0.0)       # scalar stretched pose
    assert bool(s.singular) and s.omega1 == 0.0 and s.omega2 == 0.0


def test_link_rates_just_off_the_singular_threshold_are_not_flagged(machine):
    r = link_rates(machine, 0.2, 0.2 - 2e-6, 0.0, 0.39)
    assert not bool(r.singular) and abs(r.omega1) > 1e3   # huge but defined


def test_condition_number_grows_toward_the_stretched_pose(machine):
    q2 = -np.logspace(0, -5, 26)            # from a bent arm to nearly stretched
    c = condition_number(machine, 0.2, 0.2 + q2)
    assert np.all(np.diff(c) > 0)
    assert c[-1] > 1e5
    l1, l2 = machine.boom_length_m, machine.arm_length_m
    for qq, cc in zip(q2[::5], c[::5]):
        jac = np.array([[-l1 * math.sin(0.2), -l2 * math.sin(0.2 + qq)],
                        [l1 * math.cos(0.2), l2 * math.cos(0.2 + qq)]])
        assert cc == pytest.approx(np.linalg.cond(jac), rel=1e-6)
    stretched = condition_number(machine, 0.2, 0.2)
    assert 1e11 < stretched < 1e13
    assert 1e11 < condition_number(machine, 0.2, 0.2 - math.pi) < 1e13   # folded
    # over the LP-19 approach range the arm is well conditioned
    _, _, ev = steady_samples(machine, V_MODE1, 101)
    assert np.max(ev.condition) < 3.0


def test_condition_number_accurate_close_to_singular(machine):
    l1, l2 = machine.boom_length_m, machine.arm_length_m
    for qq in (-1e-6, -1e-7, -1e-8, -1e-9):
        jac = np.array([[-l1 * math.sin(0.2), -l2 * math.sin(0.2 + qq)],
                        [l1 * math.cos(0.2), l2 * math.cos(0.2 + qq)]])
        assert condition_number(machine, 0.2, 0.2 + qq) == pytest.approx(np.linalg.cond(jac), rel=1e-6)


def test_evaluate_path_strict_refuses_out_of_reach_and_singular_samples(machine):
    reach = machine.boom_length_m + machine.arm_length_m
    with pytest.raises(WorkspaceError, match=r"sample 1: .* outside the workspace"):
        evaluate_path(machine, np.array([6.0, 9.5]), np.array([-0.56, -0.56]), 0.39, 0.0)
    # reachable (|cos q2| < 1) but within 1e-6 of stretched in sin q2: the rates are undefined
    x = np.array([6.0, reach - 1e-13])
    j = solve_position(machine, x, 0.0)
    assert j.reachable.all()
    with pytest.raises(WorkspaceError, match=r"sample 1: the arm is stretched or folded"):
        evaluate_path(machine, x, np.zeros(2), 0.39, 0.0)
    ev = evaluate_path(machine, x, np.zeros(2), 0.39, 0.0, strict=False)
    assert ev.valid.tolist() == [True, False]
    assert ev.flags.singularity.tolist() == [False, True]


# ------------------------------------------------------------------------------------------- block 3: link rates


def test_link_rates_match_finite_differences_of_ik_angles(machine, motion_case):
    ev, shifted, joints = motion_case
    t1 = np.stack([j.theta1 for j in joints[1:4]])
    t2 = np.stack([j.theta2 for j in joints[1:4]])
    r = ev.rates
    close(r.omega1, d1(t1, H_S))
    close(r.omega2, d1(t2, H_S))
    close(r.eps1, d2(t1, H_S))
    close(r.eps2, d2(t2, H_S))
    # jerk: a central difference of the analytic angular acceleration at t +- h
    eps = [link_rates(machine, j.theta1, j.theta2, *s[2:]) for j, s in zip(joints[1:4], shifted[1:4])]
    close(r.zeta1, d1(np.stack([e.eps1 for e in eps]), H_S))
    close(r.zeta2, d1(np.stack([e.eps2 for e in eps]), H_S))


def test_elbow_motion_matches_finite_differences(machine, motion_case):
    ev, _, joints = motion_case
    b = np.stack([np.stack(forward(machine, j.theta1, j.theta2)[:2]) for j in joints[1:4]])  # (3, 2, N)
    vbx, vby, abx, aby = point_motion(machine, ev.joints.theta1, ev.joints.theta2, ev.rates)
    close(vbx, d1(b[:, 0], H_S))
    close(vby, d1(b[:, 1], H_S))
    close(abx, d2(b[:, 0], H_S))
    close(aby, d2(b[:, 1], H_S))
    np.testing.assert_allclose(ev.elbow_x_m, b[1, 0], atol=1e-12)
    np.testing.assert_allclose(ev.elbow_y_m, b[1, 1], atol=1e-12)


def test_eq1_velocity_addition(machine, motion_case):
    """V_B = V_A + V_BA with V_BA perpendicular to BA, and V_B = V_BO1 perpendicular to O1B; eq. 2: w = V/l."""
    ev, _, _ = motion_case
    bx, by, ax, ay = forward(machine, ev.joints.theta1, ev.joints.theta2)
    vbx, vby, _, _ = point_motion(machine, ev.joints.theta1, ev.joints.theta2, ev.rates)
    vbax, vbay = vbx - ev.vx_m_s, vby - ev.vy_m_s                  # V_BA = V_B - V_A
    speed = np.max(np.hypot(ev.vx_m_s, ev.vy_m_s))
    l1, l2 = machine.boom_length_m, machine.arm_length_m
    np.testing.assert_allclose((vbax * (bx - ax) + vbay * (by - ay)) / l2, 0.0, atol=1e-12 * speed)
    np.testing.assert_allclose((vbx * bx + vby * by) / l1, 0.0, atol=1e-12 * speed)
    np.testing.assert_allclose(np.hypot(vbx, vby), np.abs(ev.rates.omega1) * l1, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.hypot(vbax, vbay), np.abs(ev.rates.omega2) * l2, rtol=1e-12, atol=1e-15)


def test_eq3_eq4_normal_and_tangential_accelerations(machine, motion_case):
    """The acceleration of B (finite differences of its position) split along and across O1B, and that of A
    relative to B split along and across BA, give a^n = w^2 l (eq. 3) and a^t = eps l (eq. 4)."""
    ev, _, joints = motion_case
    b = np.stack([np.stack(forward(machine, j.theta1, j.theta2)[:2]) for j in joints[1:4]])
    abx, aby = d2(b[:, 0], H_S), d2(b[:, 1], H_S)
    bx, by, ax, ay = forward(machine, ev.joints.theta1, ev.joints.theta2)
    l1, l2 = machine.boom_length_m, machine.arm_length_m
    an, at = ev.rates.normal_accel_m_s2(machine), ev.rates.tangential_accel_m_s2(machine)
    # B about O1: normal component points from B to O1, tangential along the link normal n1
    u1x, u1y = bx / l1, by / l1
    close(an[0], -(abx * u1x + aby * u1y))
    close(at[0], -abx * u1y + aby * u1x)
    # A about B: the relative acceleration a_A - a_B
    rax, ray = ev.ax_m_s2 - abx, ev.ay_m_s2 - aby
    u2x, u2y = (ax - bx) / l2, (ay - by) / l2
    close(an[1], -(rax * u2x + ray * u2y))
    close(at[1], -rax * u2y + ray * u2x)
    np.testing.assert_allclose(an[0], ev.rates.omega1**2 * l1, rtol=1e-14)
    np.testing.assert_allclose(at[1], ev.rates.eps2 * l2, rtol=1e-14)


# ------------------------------------------------------------------------------------------- block 4: cylinders


def test_rod_motion_matches_finite_differences_of_lengths(machine, motion_case):
    ev, shifted, joints = motion_case
    lengths = np.stack([np.stack(cyl.cylinder_lengths(machine, j.theta1, j.theta2)) for j in joints])  # (5,3,N)
    np.testing.assert_allclose(ev.cylinders.stack("length_m"), lengths[2], atol=1e-12)
    vel, acc = ev.cylinders.stack("velocity_m_s"), ev.cylinders.stack("acceleration_m_s2")
    jerk = ev.cylinders.stack("jerk_m_s3")
    accs = np.stack([evaluate_path(machine, *s).cylinders.stack("acceleration_m_s2") for s in shifted[1:4]])
    for i in range(3):
        close(vel[i], d1(lengths[1:4, i], H_S))
        close(acc[i], d2(lengths[1:4, i], H_S))
        close(jerk[i], d1(accs[:, i], H_S))       # jerk vs FD of the analytic acceleration


def test_rod_jerk_matches_third_differences_of_lengths(machine):
    """The jerk straight from positions (5-point third difference) on the approach and a slanted path."""
    h = 2e-3
    for start, end in PATHS.values():
        path = motion.StraightPath(start, end)
        for prof in (motion.steady(path.length_m, V_MODE2), motion.scurve(path.length_m, V_MODE2, 0.5, 1.5)):
            t = _interior_times(prof, 7, 0.02)
            ev = evaluate_path(machine, *path.sample(prof, t))
            L = []
            for k in (-2, -1, 1, 2):
                s = path.sample(prof, t + k * h)
                j = solve_position(machine, s[0], s[1], strict=True)
                L.append(np.stack(cyl.cylinder_lengths(machine, j.theta1, j.theta2)))
            fd3 = (L[3] - 2 * L[2] + 2 * L[1] - L[0]) / (2 * h**3)
            for i in range(3):
                close(ev.cylinders.jerk_m_s3[i], fd3[i], rtol=1e-4)


def test_rotation_accel_is_length_times_cylinder_angular_velocity_squared(machine, motion_case):
    ev, shifted, _ = motion_case
    hinge = [evaluate_path(machine, *s).cylinders for s in shifted[1:4]]
    m = ev.cylinders
    for i in range(3):
        ang = np.unwrap(np.stack([np.arctan2(h.rod_y_m[i] - h.base_y_m[i], h.rod_x_m[i] - h.base_x_m[i])
                                  for h in hinge]), axis=0)
        close(m.omega_rad_s[i], d1(ang, H_S))
        np.testing.assert_allclose(m.rotation_accel_m_s2[i], m.length_m[i] * m.omega_rad_s[i] ** 2,
                                   rtol=1e-9, atol=1e-15)
        # and the rest of L'' is the projection of the relative hinge acceleration: L'' = d.d''/L + L w_c^2
        vx = d1(np.stack([h.rod_x_m[i] - h.base_x_m[i] for h in hinge]), H_S)
        vy = d1(np.stack([h.rod_y_m[i] - h.base_y_m[i] for h in hinge]), H_S)
        close(m.rotation_accel_m_s2[i], (vx**2 + vy**2 - m.velocity_m_s[i] ** 2) / m.length_m[i], rtol=1e-4)


def test_rod_motion_with_a_rotating_cgd(machine):
    """The stand cylinder when the CGD attitude is not held: cgd(t) = 0.1 + 0.05 t + 0.01 t^2."""
    path = motion.StraightPath(*PATHS["slanted"])
    prof = motion.scurve(path.length_m, V_MODE2, 0.5, 1.5)
    t = np.linspace(1.0, 5.0, 9)

    def at(tt):
        s = path.sample(prof, tt)
        j = solve_position(machine, s[0], s[1], strict=True)
        r = link_rates(machine, j.theta1, j.theta2, *s[2:])
        return cyl.cylinder_motion(machine, j.theta1, j.theta2, r, s[2:], 0.1 + 0.05 * tt + 0.01 * tt**2,
                                   0.05 + 0.02 * tt, 0.02)

    m = [at(t + k * H_S) for k in (-1, 0, 1)]
    lengths = np.stack([x.length_m[2] for x in m])
    close(m[1].velocity_m_s[2], d1(lengths, H_S))
    close(m[1].acceleration_m_s2[2], d2(lengths, H_S))
    close(m[1].jerk_m_s3[2], d1(np.stack([x.acceleration_m_s2[2] for x in m]), H_S))
    # the attitude changes the stand cylinder only
    held = evaluate_path(machine, *path.sample(prof, t)).cylinders
    for i in (0, 1):
        np.testing.assert_allclose(m[1].velocity_m_s[i], held.velocity_m_s[i], rtol=1e-12)
    assert np.max(np.abs(m[1].velocity_m_s[2] - held.velocity_m_s[2])) > 0.01


def test_steady_zero_speed_gives_zero_rates(machine):
    ev = evaluate_path(machine, np.linspace(4, 8, 5), -0.56, 0.0, 0.0)
    for f in ("velocity_m_s", "acceleration_m_s2", "jerk_m_s3", "rotation_accel_m_s2", "omega_rad_s"):
        np.testing.assert_array_equal(ev.cylinders.stack(f), 0.0)
    assert np.all(ev.pump_flow_l_min == 0.0) and ev.flags.bits().tolist() == [0] * 5


def test_flow_eq7_piston_extending_annulus_retracting(machine):
    v = (np.array([0.1, -0.1, 0.0]), np.array([-0.2, 0.2, 0.0]), np.array([0.05, -0.05, 0.0]))
    q = cyl.flow_l_min(machine, v)
    for i in range(3):
        area = np.where(v[i][:2] > 0, PISTON_M2, ANNULUS_M2)
        np.testing.assert_allclose(q[i][:2], area * v[i][:2] * 60_000, rtol=1e-12)
        assert np.sign(q[i][:2]).tolist() == np.sign(v[i][:2]).tolist()
        assert q[i][2] == 0.0
    # 0.1 m/s extending a 140 mm bore needs 92.4 L/min; retracting on the 90 mm rod side 54.2 L/min
    assert q[0][0] == pytest.approx(92.36, abs=0.01) and q[0][1] == pytest.approx(-54.19, abs=0.01)


def test_force_eq8(machine):
    f = cyl.force_n(machine, 20e6, (0.1, -0.1, 0.0))
    assert f[0] == pytest.approx(20e6 * PISTON_M2, rel=1e-12)        # 307.9 kN pushing
    assert f[1] == pytest.approx(-20e6 * ANNULUS_M2, rel=1e-12)      # 180.6 kN pulling
    assert f[0] == pytest.approx(307_876, abs=1) and f[1] == pytest.approx(-180_641, abs=1)
    arr = cyl.force_n(machine, np.array([10e6, 20e6]), (np.array([0.1, -0.1]),) * 3)
    np.testing.assert_allclose(arr[2], [10e6 * PISTON_M2, -20e6 * ANNULUS_M2], rtol=1e-12)


# ------------------------------------------------------------------------------------------- paper, section 3


@pytest.mark.parametrize("speed, seconds", [(V_MODE1, 4.2 / 0.39), (V_MODE2, 4.2 / 0.67)])
def test_operation_time_is_distance_over_speed(machine, speed, seconds):
    path = approach_path(machine)
    assert path.length_m == pytest.approx(4.2, abs=1e-12)
    prof = motion.steady(path.length_m, speed)
    assert prof.duration_s == pytest.approx(seconds, rel=1e-12)      # 10.77 s and 6.27 s
    s, v, a, _ = prof.sample(np.array([0.0, prof.duration_s / 2, prof.duration_s]))
    np.testing.assert_allclose(s, [0.0, 2.1, 4.2], atol=1e-12)
    np.testing.assert_allclose(v, speed, rtol=1e-15)
    np.testing.assert_array_equal(a, 0.0)


@pytest.mark.parametrize("speed", [V_MODE1, V_MODE2])
def test_boom_and_arm_rod_velocities_are_nearly_linear(machine, speed):
    _, s, ev = steady_samples(machine, speed)
    x = s[0]
    for i in (0, 1):
        v = ev.cylinders.velocity_m_s[i]
        fit = np.polyval(np.polyfit(x, v, 1), x)
        r2 = 1.0 - np.sum((v - fit) ** 2) / np.sum((v - v.mean()) ** 2)
        assert r2 >= 0.95, f"{('boom', 'arm')[i]}: R^2 = {r2:.3f}"
        # both retract as the CGD reaches out, and faster toward the maximum reach
        assert np.all(v < 0) and abs(v[-1]) > 2 * abs(v[0])


@pytest.mark.parametrize("speed", [V_MODE1, V_MODE2])
def test_arm_rod_acceleration_peaks_near_maximum_reach(machine, speed):
    _, s, ev = steady_samples(machine, speed)
    x = s[0]
    a = np.abs(ev.cylinders.acceleration_m_s2[1])
    x_peak = x[np.argmax(a)]
    assert x_peak >= 8.0 - 0.15 * 4.2
    mid = a[np.argmin(np.abs(x - 5.9))]
    assert a.max() >= 2.0 * mid
    # the arm cylinder shows the largest rod acceleration of the three there
    assert a.max() > np.max(np.abs(ev.cylinders.acceleration_m_s2[0]))
    assert a.max() > np.max(np.abs(ev.cylinders.acceleration_m_s2[2]))


def test_rod_accelerations_scale_with_speed_squared(machine):
    """At the same CGD positions, 0.67 m/s gives (0.67/0.39)^2 = 2.95 times the rod accelerations."""
    _, s1, ev1 = steady_samples(machine, V_MODE1)
    _, s2, ev2 = steady_samples(machine, V_MODE2)
    np.testing.assert_allclose(s1[0], s2[0], atol=1e-12)          # equal positions
    ratio = (V_MODE2 / V_MODE1) ** 2
    a1, a2 = ev1.cylinders.stack("acceleration_m_s2"), ev2.cylinders.stack("acceleration_m_s2")
    np.testing.assert_allclose(a2, ratio * a1, rtol=5e-3, atol=1e-9)
    np.testing.assert_allclose(ev2.cylinders.stack("velocity_m_s"),
                               V_MODE2 / V_MODE1 * ev1.cylinders.stack("velocity_m_s"), rtol=5e-3)
    np.testing.assert_allclose(ev2.cylinders.stack("jerk_m_s3"),
                               (V_MODE2 / V_MODE1) ** 3 * ev1.cylinders.stack("jerk_m_s3"), rtol=5e-3, atol=1e-9)


@pytest.mark.parametrize("speed, peak_l_min", [(V_MODE1, 285.6), (V_MODE2, 490.6)])
def test_pump_flow_eq7_on_the_approach(machine, speed, peak_l_min):
    _, _, ev = steady_samples(machine, speed)
    v = ev.cylinders.stack("velocity_m_s")
    area = np.where(v >= 0, PISTON_M2, ANNULUS_M2)
    expected = area * v * 60_000
    np.testing.assert_allclose(np.stack(ev.flow_l_min), expected, rtol=1e-12)
    np.testing.assert_allclose(ev.pump_flow_l_min, np.abs(expected).sum(axis=0), rtol=1e-12)
    # boom and arm retract (annulus), the stand extends (piston)
    assert np.all(v[:2] < 0) and np.all(v[2] > 0)
    assert ev.pump_flow_l_min.max() == pytest.approx(peak_l_min, abs=0.1)
    # the standard pump covers mode 1, mode 2 needs the diverter's extra flow
    hyd = machine.hydraulics
    assert (ev.pump_flow_l_min.max() <= hyd.pump_flow_l_min) == (speed == V_MODE1)
    assert ev.pump_flow_l_min.max() <= hyd.pump_flow_l_min + hyd.diverter_flow_l_min


# ------------------------------------------------------------------------------------------- scalars vs arrays


def _fields(obj, prefix=""):
    """Flatten an Evaluation into {name: value} over its nested dataclasses and tuples."""
    out = {}
    if dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            out.update(_fields(getattr(obj, f.name), f"{prefix}{f.name}."))
    elif isinstance(obj, tuple):
        for i, v in enumerate(obj):
            out.update(_fields(v, f"{prefix}{i}."))
    else:
        out[prefix.rstrip(".")] = obj
    return out


@pytest.mark.parametrize("pose", [(6.0, -0.56, 0.39, 0.0), (7.9, -0.56, 0.67, 0.0), (3.9, -0.3, -0.67, 0.2)])
def test_scalar_evaluation_equals_array_element(machine, pose):
    x, y, vx, vy = pose
    xs = np.array([5.0, x, 7.0])
    ys = np.array([-0.56, y, -0.5])
    arr = evaluate_path(machine, xs, ys, np.array([0.39, vx, 0.1]), np.array([0.0, vy, 0.0]))
    sca = evaluate_path(machine, x, y, vx, vy)
    fa, fs = _fields(arr), _fields(sca)
    fa["bits"], fs["bits"] = arr.flags.bits(), sca.flags.bits()
    fa["valid"], fs["valid"] = arr.valid, sca.valid
    assert fa.keys() == fs.keys()
    assert len(fs) > 60
    for key in fs:
        s = fs[key]
        a = np.broadcast_to(fa[key], (3,))[1]
        assert np.ndim(s) == 0, key
        assert np.isfinite(s) if not isinstance(s, (bool, np.bool_)) else True, key
        assert s == pytest.approx(a, rel=1e-12, abs=1e-15), key
    # the flags are not trivially zero: 7.9 m at 0.67 m/s is near max reach with a high rod accel and
    # pump flow; 3.9 m moving back is near min reach with a cylinder near its end stop
    assert int(sca.flags.bits()) == {6.0: 0, 7.9: 1 | 4 | 32, 3.9: 8 | 16}[x]


def test_evaluate_joints_matches_evaluate_path(machine):
    x = np.linspace(4.0, 7.5, 9)
    ev = evaluate_path(machine, x, -0.56, 0.39, 0.0)
    ej = evaluate_joints(machine, ev.joints.theta1, ev.joints.theta2, 0.39, 0.0)
    np.testing.assert_allclose(ej.x_m, x, atol=1e-9)
    np.testing.assert_allclose(ej.cylinders.stack("acceleration_m_s2"), ev.cylinders.stack("acceleration_m_s2"))
    assert isinstance(ej.joints, Joints) and isinstance(ej.rates, LinkRates)


def test_rod_velocities_through_lever_arms_equal_cylinder_motion(machine):
    from gateway.kinematics.cylinders import rod_velocities_m_s
    from gateway.kinematics.rates import link_rates

    x = np.linspace(3.9, 7.9, 9)
    y = np.full_like(x, machine.approach.height_m) + 0.1 * np.sin(x)
    ev = evaluate_path(machine, x, y, 0.3 + 0 * x, -0.1 + 0 * x)
    r = link_rates(machine, ev.joints.theta1, ev.joints.theta2, 0.3, -0.1)
    lever = rod_velocities_m_s(machine, ev.joints.theta1, ev.joints.theta2, r.omega1, r.omega2)
    for i in range(3):
        np.testing.assert_allclose(lever[i], ev.cylinders.velocity_m_s[i], rtol=1e-12, atol=1e-12)
