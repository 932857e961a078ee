"""The scalar (math) path of the kinematic layer against its array (numpy) path, pose by pose.

The gateway evaluates one pose per cycle on plain floats (gateway/kinematics/xp.py picks math for them), the
offline tools N samples on arrays; both run the same formula text. These tests check, at random poses
including near-singular, unreachable and non-finite ones, that the two agree to 1e-12 relative, that the
scalar path really stays on Python floats, and that it never raises where the array path gives NaN.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gateway import coordinator as co
from gateway.kinematics import cylinders as cyl
from gateway.kinematics import evaluate_joints
from gateway.kinematics.inverse import condition_number, forward, solve_position
from gateway.kinematics.modes import velocity_ratio_mismatch
from gateway.kinematics.rates import SINGULAR_SIN, cgd_velocity, link_rates, point_motion
from gateway.kinematics.xp import ARRAY, SCALAR, namespace

N = 400
RTOL, ATOL = 1e-12, 1e-15


def _flat(obj, prefix: str = "") -> dict:
    """{dotted name: value} over nested dataclasses and tuples."""
    if dataclasses.is_dataclass(obj):
        out = {}
        for f in dataclasses.fields(obj):
            out.update(_flat(getattr(obj, f.name), f"{prefix}{f.name}."))
        return out
    if isinstance(obj, tuple):
        out = {}
        for i, v in enumerate(obj):
            out.update(_flat(v, f"{prefix}{i}."))
        return out
    return {prefix.rstrip("."): obj}


def _same(scalars: list, array, what: str) -> None:
    """Each scalar result equals its array element to RTOL (NaN where the array has NaN), and is not numpy."""
    a = np.broadcast_to(np.asarray(array), (len(scalars),))
    for k, s in enumerate(scalars):
        assert type(s) in (float, int, bool), f"{what}[{k}] is {type(s).__name__}, not a plain number"
        if isinstance(s, bool) or a.dtype == bool:
            assert bool(s) == bool(a[k]), f"{what}[{k}]"
        elif math.isnan(a[k]):
            assert math.isnan(s), f"{what}[{k}]: {s} vs NaN"
        else:
            assert s == pytest.approx(float(a[k]), rel=RTOL, abs=ATOL), f"{what}[{k}]"


def _compare(scalar_results: list, array_result, what: str) -> None:
    """Compare a list of per-pose scalar results (dataclasses/tuples/numbers) with one array result."""
    fa = _flat(array_result)
    fs = [_flat(r) for r in scalar_results]
    for key in fa:
        _same([f[key] for f in fs], fa[key], f"{what}.{key}" if key else what)


def _angles(rng: np.random.Generator, machine) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random link angles: general poses, poses within 1e-5 rad of stretched or folded, exactly singular ones."""
    t1 = rng.uniform(-1.0, 1.5, N)
    q2 = rng.uniform(-3.0, -0.05, N)
    near = rng.random(N) < 0.3
    q2[near] = rng.choice([0.0, -math.pi], near.sum()) + rng.uniform(-1e-5, 1e-5, near.sum())
    q2[:4] = (0.0, -math.pi, SINGULAR_SIN * 0.999, -SINGULAR_SIN * 1.001)
    cgd = rng.uniform(-1.0, 1.0, N)
    return t1, t1 + q2, cgd


def test_namespace_picks_math_for_plain_numbers_only():
    assert namespace(1.0, 2, True, np.float64(3.0)) is SCALAR
    assert namespace(1.0, np.array([1.0])) is ARRAY
    assert namespace(np.array(1.0)) is ARRAY and namespace(np.float32(1.0)) is ARRAY


@pytest.mark.parametrize("op", ["clip", "maximum"])
def test_scalar_clip_and_maximum_pass_nan_through_like_numpy(op):
    values = [-2.0, -1.0, 0.0, 0.5, 1.0, 3.0, math.nan, math.inf, -math.inf]
    for a in values:
        for b in values:
            args = (a, -1.0, 1.0) if op == "clip" else (a, b)
            s, n = getattr(SCALAR, op)(*args), float(getattr(np, op)(*args))
            assert (math.isnan(s) and math.isnan(n)) or s == n, (op, args)


def test_forward_and_inverse_scalar_equal_array(machine):
    rng = np.random.default_rng(1)
    r = rng.uniform(0.0, 10.0, N)                     # 0.49..9.23 m is the workspace: both sides of it
    phi = rng.uniform(-1.0, 1.5, N)
    x, y = r * np.cos(phi), r * np.sin(phi)
    x[:3], y[:3] = (machine.boom_length_m + machine.arm_length_m, 0.0, math.nan), (0.0, 0.0, 0.0)
    arr = solve_position(machine, x, y)
    sca = [solve_position(machine, float(a), float(b)) for a, b in zip(x, y)]
    _compare(sca, arr, "solve_position")
    assert not all(j.reachable for j in sca) and any(j.reachable for j in sca)
    t1, t2, _ = _angles(rng, machine)
    _compare([forward(machine, float(a), float(b)) for a, b in zip(t1, t2)], forward(machine, t1, t2), "forward")
    _compare([condition_number(machine, float(a), float(b)) for a, b in zip(t1, t2)],
             condition_number(machine, t1, t2), "condition_number")


def test_rates_and_cylinders_scalar_equal_array(machine):
    rng = np.random.default_rng(2)
    t1, t2, cgd = _angles(rng, machine)
    m = rng.uniform(-1.0, 1.0, (6, N))
    rates = link_rates(machine, t1, t2, *m)
    srates = [link_rates(machine, *(float(v) for v in (t1[k], t2[k], *m[:, k]))) for k in range(N)]
    _compare(srates, rates, "link_rates")
    assert any(r.singular for r in srates) and not all(r.singular for r in srates)
    _compare([point_motion(machine, float(t1[k]), float(t2[k]), srates[k]) for k in range(N)],
             point_motion(machine, t1, t2, rates), "point_motion")
    _compare([cyl.cylinder_motion(machine, float(t1[k]), float(t2[k]), srates[k], tuple(float(v) for v in m[:, k]),
                                  float(cgd[k]), 0.1) for k in range(N)],
             cyl.cylinder_motion(machine, t1, t2, rates, tuple(m), cgd, 0.1), "cylinder_motion")
    _compare([cyl.cylinder_lengths(machine, float(t1[k]), float(t2[k]), float(cgd[k])) for k in range(N)],
             cyl.cylinder_lengths(machine, t1, t2, cgd), "cylinder_lengths")
    _compare([cyl.lever_arms_m(machine, float(t1[k]), float(t2[k]), float(cgd[k])) for k in range(N)],
             cyl.lever_arms_m(machine, t1, t2, cgd), "lever_arms_m")
    _compare([cyl.rod_velocities_m_s(machine, float(t1[k]), float(t2[k]), srates[k].omega1, srates[k].omega2,
                                     float(cgd[k]), 0.2) for k in range(N)],
             cyl.rod_velocities_m_s(machine, t1, t2, rates.omega1, rates.omega2, cgd, 0.2), "rod_velocities")
    _compare([cgd_velocity(machine, float(t1[k]), float(t2[k]), float(m[0, k]), float(m[1, k])) for k in range(N)],
             cgd_velocity(machine, t1, t2, m[0], m[1]), "cgd_velocity")
    _compare([velocity_ratio_mismatch(tuple(float(v) for v in m[:3, k]), tuple(float(v) for v in m[3:, k]),
                                      0.17, 0.01) for k in range(N)],
             velocity_ratio_mismatch(tuple(m[:3]), tuple(m[3:]), 0.17, 0.01), "velocity_ratio_mismatch")


def test_cgd_velocity_from_rods_inverts_rod_velocities(machine):
    rng = np.random.default_rng(3)
    x = rng.uniform(4.0, 7.9, N)
    y = rng.uniform(-1.0, 0.5, N)
    j = solve_position(machine, x, y, strict=True)
    vx, vy = rng.uniform(-0.7, 0.7, (2, N))
    r = link_rates(machine, j.theta1, j.theta2, vx, vy)
    rods = cyl.rod_velocities_m_s(machine, j.theta1, j.theta2, r.omega1, r.omega2)
    back = cyl.cgd_velocity_from_rods(machine, j.theta1, j.theta2, rods)
    np.testing.assert_allclose(back, (vx, vy), rtol=1e-9, atol=1e-12)
    _compare([cyl.cgd_velocity_from_rods(machine, float(j.theta1[k]), float(j.theta2[k]),
                                         tuple(float(v[k]) for v in rods)) for k in range(N)],
             back, "cgd_velocity_from_rods")


def test_evaluate_joints_scalar_equals_array(machine):
    rng = np.random.default_rng(4)
    t1, t2, cgd = _angles(rng, machine)
    vx, vy = rng.uniform(-0.7, 0.7, (2, N))
    meas = rng.uniform(-0.3, 0.3, (3, N))
    arr = evaluate_joints(machine, t1, t2, vx, vy, cgd_rad=cgd, pump_capacity_l_min=300.0,
                          measured_rod_velocity_m_s=tuple(meas))
    sca = [evaluate_joints(machine, float(t1[k]), float(t2[k]), float(vx[k]), float(vy[k]), cgd_rad=float(cgd[k]),
                           pump_capacity_l_min=300.0, measured_rod_velocity_m_s=tuple(float(v) for v in meas[:, k]))
           for k in range(N)]
    _compare(sca, arr, "evaluate_joints")
    _same([int(e.flags.bits()) for e in sca], arr.flags.bits(), "bits")
    _same([bool(e.valid) for e in sca], arr.valid, "valid")


def test_joint_angles_and_pose_scalar_equal_array_also_outside_the_triangles(machine):
    rng = np.random.default_rng(5)
    lo = np.array([c.retracted_m for c in machine.cylinders])
    hi = np.array([c.extended_m for c in machine.cylinders])
    lengths = rng.uniform(lo - 1.5, hi + 1.5, (N, 3)).T            # many cannot close their triangle
    special = [(math.nan, 1.0, 1.0), (math.inf, 1.0, 1.0), (-math.inf, 1.0, 1.0), (0.0, 0.0, 0.0),
               (1e300, 1.0, 1.0), (1.0, math.nan, math.nan)]
    lengths[:, :len(special)] = np.array(special).T
    with np.errstate(over="ignore", invalid="ignore"):              # 1e300 squared, inf - inf
        arr = cyl.joint_angles_from_lengths(machine, tuple(lengths))
    sca = [cyl.joint_angles_from_lengths(machine, tuple(float(v) for v in lengths[:, k])) for k in range(N)]
    _compare(sca, arr, "joint_angles_from_lengths")
    assert any(s[3] for s in sca) and not all(s[3] for s in sca)
    for k in range(N):
        ext = tuple(float(lengths[i, k] - machine.cylinders[i].retracted_m) for i in range(3))
        pose = co.pose_from_rods(machine, ext, (0.0, 0.0, 0.0))      # never raises, whatever the lengths
        assert pose.valid == bool(arr[3][k])
        if not all(math.isfinite(v) for v in ext):
            assert not pose.valid


def test_scalar_path_stays_finite_where_numpy_would_warn(machine):
    with np.errstate(all="raise"):
        r = link_rates(machine, 0.2, 0.2, 0.39, 0.0, 0.1, 0.1, 1.0, 1.0)
        assert r.singular and r.omega1 == r.omega2 == r.eps1 == r.zeta2 == 0.0
        assert 1e12 <= condition_number(machine, 0.2, 0.2) < math.inf
        j = solve_position(machine, 20.0, 0.0)
        assert not j.reachable and math.isfinite(j.theta1) and math.isfinite(j.theta2)
        t1, t2, c, valid = cyl.joint_angles_from_lengths(machine, (0.0, 9.0, 0.5))
        assert not valid and all(math.isfinite(v) for v in (t1, t2, c))
