"""Motion laws (motion.py): steady, trapezoid and S-curve profiles, straight paths and time bases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gateway.errors import WorkspaceError
from gateway.kinematics import motion

TOL = 1e-12


def dense(prof: motion.Profile, n: int = 20001):
    t = np.linspace(0.0, prof.duration_s, n)
    return (t, *prof.sample(t))


def check_chain(prof: motion.Profile) -> None:
    """Position and speed are continuous across every segment join; the final sample is at the duration."""
    for t0 in prof.segments[1:, 0]:
        before = prof.sample(np.array([t0 - 1e-9]))
        after = prof.sample(np.array([t0 + 1e-9]))
        assert after[0][0] - before[0][0] == pytest.approx(0.0, abs=1e-8)
        assert after[1][0] - before[1][0] == pytest.approx(0.0, abs=1e-8)
    assert np.all(np.diff(prof.segments[:, 0]) > 0)


def check_rest_to_rest(prof, distance, speed, accel, jerk=None):
    t, s, v, a, j = dense(prof)
    assert s[0] == 0.0 and v[0] == 0.0
    assert s[-1] == pytest.approx(distance, abs=TOL)                       # the distance, exactly at duration
    assert v[-1] == pytest.approx(0.0, abs=TOL)                            # stops at rest
    assert np.all(np.diff(s) >= -TOL)                                      # never backs up
    assert np.max(v) <= speed + TOL and np.min(v) >= -TOL
    assert np.max(np.abs(a)) <= accel + TOL
    if jerk is not None:
        assert np.max(np.abs(j)) <= jerk + TOL
    check_chain(prof)
    return t, s, v, a, j


# --------------------------------------------------------------------------------------------- steady


def test_steady_profile():
    prof = motion.steady(4.2, 0.39)
    assert prof.name == "steady"
    assert prof.duration_s == pytest.approx(4.2 / 0.39, rel=1e-15)
    t, s, v, a, j = dense(prof, 101)
    np.testing.assert_allclose(s, 0.39 * t, atol=TOL)
    np.testing.assert_array_equal(v, 0.39)
    np.testing.assert_array_equal(a, 0.0)
    np.testing.assert_array_equal(j, 0.0)
    assert s[-1] == pytest.approx(4.2, abs=TOL)
    # times outside [0, duration] are clamped
    s2, v2, _, _ = prof.sample(np.array([-1.0, prof.duration_s + 5.0]))
    np.testing.assert_allclose(s2, [0.0, 4.2], atol=TOL)


# --------------------------------------------------------------------------------------------- trapezoid


def test_trapezoid_reaches_speed():
    d, vmax, amax = 4.2, 0.67, 0.5
    prof = motion.trapezoid(d, vmax, amax)
    assert prof.name == "trapezoid"
    assert prof.duration_s == pytest.approx(d / vmax + vmax / amax, rel=1e-12)     # 9.609 s
    t, s, v, a, j = check_rest_to_rest(prof, d, vmax, amax)
    assert np.max(v) == pytest.approx(vmax, abs=TOL)
    np.testing.assert_array_equal(j, 0.0)
    ta = vmax / amax
    # accelerating at +A, cruising at V, decelerating at -A
    np.testing.assert_allclose(a[t < ta - 1e-6], amax)
    np.testing.assert_allclose(v[(t > ta + 1e-6) & (t < prof.duration_s - ta - 1e-6)], vmax, atol=TOL)
    np.testing.assert_allclose(a[t > prof.duration_s - ta + 1e-6], -amax)
    assert len(prof.segments) == 3


def test_trapezoid_triangle_on_a_short_path():
    d, vmax, amax = 0.2, 0.67, 0.5
    prof = motion.trapezoid(d, vmax, amax)
    vpeak = math.sqrt(amax * d)                 # 0.316 m/s < V: no cruise
    assert len(prof.segments) == 2
    assert prof.duration_s == pytest.approx(2 * vpeak / amax, rel=1e-12)
    _, s, v, a, _ = check_rest_to_rest(prof, d, vmax, amax)
    assert np.max(v) == pytest.approx(vpeak, rel=1e-6)
    assert np.max(v) < vmax
    assert prof.sample(np.array([prof.duration_s / 2]))[0][0] == pytest.approx(d / 2, abs=TOL)


# --------------------------------------------------------------------------------------------- S-curve


def test_scurve_reaching_accel_and_speed():
    d, vmax, amax, jmax = 4.2, 0.67, 0.5, 1.5
    prof = motion.scurve(d, vmax, amax, jmax)
    assert prof.name == "scurve" and len(prof.segments) == 7
    ramp = vmax / amax + amax / jmax
    assert prof.duration_s == pytest.approx(d / vmax + ramp, rel=1e-12)            # 7.94 s
    t, s, v, a, j = check_rest_to_rest(prof, d, vmax, amax, jmax)
    assert np.max(v) == pytest.approx(vmax, abs=TOL)
    assert np.max(a) == pytest.approx(amax, abs=1e-12)
    assert np.min(a) == pytest.approx(-amax, abs=1e-12)
    assert np.max(np.abs(j)) == jmax
    assert a[0] == 0.0 and a[-1] == pytest.approx(0.0, abs=TOL)   # starts and stops without an accel step
    # the acceleration is continuous (no step anywhere): its largest change per sample is J dt
    dt = t[1] - t[0]
    assert np.max(np.abs(np.diff(a))) <= jmax * dt * (1 + 1e-6)


def test_scurve_that_never_reaches_accel():
    d, vmax, amax, jmax = 4.2, 0.67, 2.0, 1.5
    prof = motion.scurve(d, vmax, amax, jmax)
    _, _, v, a, _ = check_rest_to_rest(prof, d, vmax, amax, jmax)
    assert np.max(v) == pytest.approx(vmax, abs=TOL)
    peak = np.max(prof.sample(prof.segments[:, 0])[2])      # a triangle: its peak is at a segment join
    assert peak == pytest.approx(math.sqrt(vmax * jmax), rel=1e-12)   # 1.00 < A = 2
    assert np.max(a) <= peak
    assert prof.duration_s == pytest.approx(d / vmax + 2 * math.sqrt(vmax / jmax), rel=1e-12)


@pytest.mark.parametrize("d, reaches_accel", [(0.1, False), (1.0, True)])
def test_scurve_too_short_to_reach_speed(d, reaches_accel):
    vmax, amax, jmax = 0.67, 0.5, 1.5
    prof = motion.scurve(d, vmax, amax, jmax)
    _, s, v, a, _ = check_rest_to_rest(prof, d, vmax, amax, jmax)
    vpeak = np.max(v)
    assert vpeak < 0.95 * vmax
    peak = np.max(prof.sample(prof.segments[:, 0])[2])
    assert (peak == pytest.approx(amax, rel=1e-12)) == reaches_accel
    durations = np.diff(np.append(prof.segments[:, 0], prof.duration_s))
    # no cruise (and, short of A, no constant-acceleration part): only rounding-sized leftovers
    assert np.sum(durations > 1e-9) == (6 if reaches_accel else 4)
    # the cruise speed is the one whose up and down ramps exactly cover the distance
    peak_a = min(amax, math.sqrt(vpeak * jmax))
    ramp = vpeak / peak_a + peak_a / jmax if vpeak * jmax >= amax**2 else 2 * math.sqrt(vpeak / jmax)
    assert vpeak * ramp == pytest.approx(d, rel=1e-6)
    assert prof.duration_s == pytest.approx(2 * ramp, rel=1e-6)


# --------------------------------------------------------------------------------------------- by name, errors


def test_make_profile_by_name():
    assert motion.make_profile("steady", 4.2, 0.39).duration_s == pytest.approx(4.2 / 0.39)
    tr = motion.make_profile("trapezoid", 4.2, 0.67, 0.5)
    np.testing.assert_array_equal(tr.segments, motion.trapezoid(4.2, 0.67, 0.5).segments)
    sc = motion.make_profile("scurve", 4.2, 0.67, 0.5, 1.5)
    np.testing.assert_array_equal(sc.segments, motion.scurve(4.2, 0.67, 0.5, 1.5).segments)
    assert motion.PROFILES == ("steady", "trapezoid", "scurve")


@pytest.mark.parametrize("call, message", [
    (lambda: motion.make_profile("trapezoid", 4.2, 0.67), "needs an acceleration"),
    (lambda: motion.make_profile("scurve", 4.2, 0.67, 0.5), "needs an acceleration and a jerk"),
    (lambda: motion.make_profile("sine", 4.2, 0.67), "unknown profile 'sine'; choose one of steady, trapezoid"),
    (lambda: motion.steady(0.0, 0.39), "distance must be a positive number, got 0.0"),
    (lambda: motion.steady(-4.2, 0.39), "distance must be a positive number"),
    (lambda: motion.steady(math.nan, 0.39), "distance must be a positive number, got nan"),
    (lambda: motion.steady(math.inf, 0.39), "distance must be a positive number, got inf"),
    (lambda: motion.steady(4.2, 0.0), "speed must be a positive number"),
    (lambda: motion.trapezoid(4.2, 0.67, 0.0), "acceleration must be a positive number"),
    (lambda: motion.trapezoid(4.2, -0.67, 0.5), "speed must be a positive number"),
    (lambda: motion.scurve(4.2, 0.67, 0.5, -1.0), "jerk must be a positive number"),
    (lambda: motion.scurve(4.2, 0.67, math.nan, 1.0), "acceleration must be a positive number"),
    (lambda: motion.sample_times(1.0, samples=10, dt_s=0.1), "not both"),
    (lambda: motion.sample_times(1.0, samples=1), "need at least 2 samples, got 1"),
    (lambda: motion.sample_times(1.0, dt_s=0.0), "time step must be a positive number"),
    (lambda: motion.sample_times(1.0, dt_s=-0.01), "time step must be a positive number"),
])
def test_bad_parameters_raise_value_error_with_message(call, message):
    with pytest.raises(ValueError) as info:
        call()
    assert message in str(info.value)


# --------------------------------------------------------------------------------------------- time bases


def test_sample_times_by_count():
    np.testing.assert_allclose(motion.sample_times(2.0, samples=5), [0.0, 0.5, 1.0, 1.5, 2.0])
    t = motion.sample_times(10.77)
    assert len(t) == 1001 and t[0] == 0.0 and t[-1] == 10.77


def test_sample_times_by_step():
    t = motion.sample_times(1.0, dt_s=0.1)
    assert len(t) == 11
    np.testing.assert_allclose(t, np.arange(11) * 0.1, atol=1e-15)
    assert t[-1] == pytest.approx(1.0)
    t = motion.sample_times(1.05, dt_s=0.1)       # a step that does not divide the duration: never past it
    assert len(t) == 11 and t[-1] <= 1.05
    t = motion.sample_times(4.2 / 0.39, dt_s=0.01)   # the gateway's 10 ms cycle over mode 1
    assert len(t) == 1077 and np.allclose(np.diff(t), 0.01)


@pytest.mark.parametrize("duration", [-1.0, math.nan])
def test_sample_times_rejects_a_bad_duration(duration):
    with pytest.raises(ValueError, match="duration"):
        motion.sample_times(duration, samples=5)
    with pytest.raises(ValueError, match="duration"):
        motion.sample_times(duration, dt_s=0.1)


# --------------------------------------------------------------------------------------------- straight path


def test_straight_path_sample():
    path = motion.StraightPath((4.0, -1.3), (7.0, 2.7))       # 3-4-5 triangle: 5 m long
    assert path.length_m == pytest.approx(5.0)
    assert path.direction == pytest.approx((0.6, 0.8))
    prof = motion.scurve(path.length_m, 0.67, 0.5, 1.5)
    t = np.linspace(0.0, prof.duration_s, 51)
    x, y, vx, vy, ax, ay, jx, jy = path.sample(prof, t)
    s, v, a, j = prof.sample(t)
    np.testing.assert_allclose(x, 4.0 + 0.6 * s, atol=TOL)
    np.testing.assert_allclose(y, -1.3 + 0.8 * s, atol=TOL)
    np.testing.assert_allclose((vx, vy, ax, ay, jx, jy), (0.6 * v, 0.8 * v, 0.6 * a, 0.8 * a, 0.6 * j, 0.8 * j),
                               atol=TOL)
    assert (x[-1], y[-1]) == (pytest.approx(7.0, abs=1e-12), pytest.approx(2.7, abs=1e-12))
    assert jx.shape == t.shape


def test_straight_path_steady_jerk_is_broadcast():
    path = motion.StraightPath((3.8, -0.56), (8.0, -0.56))
    out = path.sample(motion.steady(4.2, 0.39), np.linspace(0, 1, 7))
    assert all(np.shape(c) == (7,) for c in out)
    np.testing.assert_array_equal(out[3], 0.0)          # vy = 0 on the horizontal approach line


def test_degenerate_path_raises():
    path = motion.StraightPath((5.0, -0.56), (5.0, -0.56))
    assert path.length_m == 0.0
    with pytest.raises(WorkspaceError, match="coincide"):
        path.sample(motion.steady(1.0, 0.39), np.array([0.0]))


@pytest.mark.parametrize("fraction", [0.0, 0.001, 0.3, 0.5, 0.9, 0.9976, 1.0])
def test_time_at_is_when_the_profile_first_reaches_a_distance(fraction):
    p = motion.scurve(4.2, 0.39, 0.6, 4.0, 0.35)
    t = p.time_at(4.2 * fraction)
    assert float(p.sample(t)[0]) == pytest.approx(4.2 * fraction, abs=1e-9)
    assert t == 0.0 or float(p.sample(t - 1e-6)[0]) < 4.2 * fraction
    assert p.time_at(5.0) == p.duration_s


def test_stop_from_is_the_jerk_limited_stop():
    t, d = motion.stop_from(0.39, 1.0, 8.0)
    assert t == pytest.approx(0.39 / 1.0 + 1.0 / 8.0)
    assert d == pytest.approx(0.39 * t / 2)
    t, d = motion.stop_from(0.05, 1.0, 8.0)                 # too slow to reach the full deceleration
    assert t == pytest.approx(2 * (0.05 * 8.0) ** 0.5 / 8.0) and d == pytest.approx(0.05 * t / 2)
