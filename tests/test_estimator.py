"""Numerical tests of the per-cylinder Kalman filter, its NIS gate and its fault latching."""

from __future__ import annotations

import math

import numpy as np
import pytest

from filterpy.kalman import KalmanFilter

from gateway.estimator import (
    CHI2_1DOF_Q9999,
    CylinderEstimator,
    EstimatorConfig,
    column_z,
    predict_2state,
    process_noise,
    transition,
    update_2state,
)

DT_S = 0.010
LSB_M = 1.0e-4


def ramp_measurements(speed_m_s: float, n: int, seed: int, noise_m: float = 5e-5) -> np.ndarray:
    """Noisy, 0.1 mm-quantised samples of p = 0.1 + v t at t = k dt, k = 0..n-1."""
    rng = np.random.default_rng(seed)
    truth = 0.1 + speed_m_s * DT_S * np.arange(n)
    return np.round((truth + rng.normal(0.0, noise_m, n)) / LSB_M) * LSB_M


def run_ramp(seed: int, speed_m_s: float = 0.3, n: int = 101):
    """Filter a ramp from rest; return per-cycle (t, velocity error, position error, raw error)."""
    z = ramp_measurements(speed_m_s, n, seed)
    est = CylinderEstimator()
    est.reset(float(z[0]), 0.0)
    rows = []
    for k in range(1, n):
        est.predict(DT_S)
        assert est.update(float(z[k]), k * DT_S).accepted
        truth = 0.1 + speed_m_s * k * DT_S
        rows.append((k * DT_S, est.velocity_m_s - speed_m_s, est.rod_m - truth, z[k] - truth))
    return np.array(rows)


def tracking(est: CylinderEstimator, speed_m_s: float, cycles: int) -> float:
    """Feed a noiseless ramp for `cycles` cycles; return the time of the last one."""
    est.reset(0.1, 0.0)
    for k in range(1, cycles + 1):
        est.predict(DT_S)
        assert est.update(0.1 + speed_m_s * k * DT_S, k * DT_S).accepted
    return cycles * DT_S


def test_default_config_matches_sensor_and_gate():
    cfg = EstimatorConfig()
    assert cfg.measurement_std_m == pytest.approx(math.hypot(5e-5, 1e-4 / math.sqrt(12)), rel=0.05)
    assert cfg.nis_gate == pytest.approx(15.137, abs=1e-3) == CHI2_1DOF_Q9999
    assert (cfg.dt_s, cfg.max_consecutive_rejections, cfg.timeout_s) == (0.010, 5, 0.050)


@pytest.mark.parametrize("bad", [dict(dt_s=0.0), dict(measurement_std_m=-1.0),
                                 dict(nis_gate=math.nan), dict(max_consecutive_rejections=0)])
def test_config_rejects_invalid_values(bad):
    with pytest.raises(ValueError):
        EstimatorConfig(**bad)


@pytest.mark.parametrize("seed", range(10))
def test_ramp_0p3_m_s_unbiased_velocity_and_sub_0p1_mm_position(seed):
    rows = run_ramp(seed)
    after = rows[rows[:, 0] >= 0.2 - 1e-9]
    v_err, p_err, raw_err = after[:, 1], after[:, 2], after[:, 3]
    assert abs(np.mean(v_err)) < 0.005
    assert np.sqrt(np.mean(v_err**2)) < 0.020
    assert np.sqrt(np.mean(p_err**2)) < 0.1e-3
    assert np.sqrt(np.mean(p_err**2)) < np.sqrt(np.mean(raw_err**2))


def test_ramp_velocity_converges_within_0p2_s_without_noise():
    est = CylinderEstimator()
    t_s = tracking(est, 0.3, 20)
    assert t_s == pytest.approx(0.2)
    assert abs(est.velocity_m_s - 0.3) < 0.005
    assert abs(est.rod_m - (0.1 + 0.3 * t_s)) < 0.1e-3


def test_20_mm_jump_rejected_state_untouched_and_5_in_row_fault():
    est = CylinderEstimator()
    t_s = tracking(est, 0.0, 50)
    for n in range(1, 6):
        before = (est.rod_m, est.velocity_m_s)
        assert not est.innovation_fault
        est.predict(DT_S)
        predicted = (est.rod_m, est.velocity_m_s)
        r = est.update(0.1 + 0.020, t_s + n * DT_S)
        assert not r.accepted and r.nis > CHI2_1DOF_Q9999
        assert (est.rod_m, est.velocity_m_s) == predicted
        assert before[0] == pytest.approx(0.1, abs=1e-6)
        assert est.consecutive_rejections == n
        assert est.innovation_fault == (n == 5)


def test_four_rejections_then_good_frame_clears_count_no_fault():
    est = CylinderEstimator()
    t_s = tracking(est, 0.0, 50)
    for n in range(1, 5):
        est.predict(DT_S)
        assert not est.update(0.12, t_s + n * DT_S).accepted
    est.predict(DT_S)
    assert est.update(0.1, t_s + 0.05).accepted
    assert est.consecutive_rejections == 0 and not est.innovation_fault


def test_fault_latches_until_reset_and_rejects_even_good_frames():
    est = CylinderEstimator()
    t_s = tracking(est, 0.0, 50)
    for n in range(1, 6):
        est.predict(DT_S)
        est.update(0.2, t_s + n * DT_S)
    assert est.innovation_fault
    est.predict(DT_S)
    assert not est.update(0.1, t_s + 0.06).accepted
    assert est.innovation_fault
    est.reset(0.1, t_s + 0.07)
    assert not est.innovation_fault and est.consecutive_rejections == 0
    est.predict(DT_S)
    assert est.update(0.1, t_s + 0.08).accepted


def test_stuck_sensor_at_0p3_m_s_reads_as_a_stopping_rod():
    """With the 3 ms timing allowance the gate at 0.3 m/s is ~3.5 mm wide, so a reading frozen mid-motion is
    followed as a deceleration rather than rejected: the estimate says the rod stopped. The gateway's response
    check (commanded vs estimated rod velocity, tests/test_gateway_faults.py) is what catches it."""
    est = CylinderEstimator()
    t_s = tracking(est, 0.3, 100)
    frozen_m = 0.1 + 0.3 * t_s
    for n in range(1, 21):
        est.predict(DT_S)
        est.update(frozen_m, t_s + n * DT_S)
    assert abs(est.velocity_m_s) < 0.03
    assert est.rod_m == pytest.approx(frozen_m, abs=1e-3)


def test_a_20_mm_jump_while_moving_is_still_rejected_and_faults():
    est = CylinderEstimator()
    t_s = tracking(est, 0.3, 100)
    for n in range(1, 6):
        est.predict(DT_S)
        assert not est.update(0.1 + 0.3 * (t_s + n * DT_S) + 0.020, t_s + n * DT_S).accepted
    assert est.innovation_fault


def test_nan_measurement_is_a_rejection_and_never_reaches_the_state():
    est = CylinderEstimator()
    t_s = tracking(est, 0.0, 10)
    est.predict(DT_S)
    r = est.update(math.nan, t_s + DT_S)
    assert not r.accepted and r.nis == math.inf
    assert math.isfinite(est.rod_m) and est.consecutive_rejections == 1


@pytest.mark.parametrize("seed", range(3))
def test_1d_column_and_scalar_z_give_identical_state(seed):
    z = ramp_measurements(0.3, 30, seed)
    ests = [CylinderEstimator() for _ in range(3)]
    for est in ests:
        est.reset(float(z[0]), 0.0)
    for k in range(1, z.size):
        for est, zk in zip(ests, (float(z[k]), np.array([z[k]]), np.array([[z[k]]]))):
            est.predict(DT_S)
            est.update(zk, k * DT_S)
        assert ests[0].x.shape == (2, 1)
        for est in ests[1:]:
            np.testing.assert_array_equal(est.x, ests[0].x)
            np.testing.assert_array_equal(est.P, ests[0].P)


def test_column_z_refuses_more_than_one_value():
    assert column_z(np.array([0.5])).shape == (1, 1)
    with pytest.raises(ValueError):
        column_z(np.array([0.5, 0.6]))


def test_predict_through_3_missing_frames_extrapolates_position():
    est = CylinderEstimator()
    t_s = tracking(est, 0.3, 50)
    p0, v0 = est.rod_m, est.velocity_m_s
    std0 = est.position_std_m
    for _ in range(3):
        est.predict(DT_S)
    assert est.rod_m == pytest.approx(p0 + 3 * DT_S * v0, abs=1e-9)
    assert est.rod_m == pytest.approx(0.1 + 0.3 * (t_s + 0.03), abs=0.1e-3)
    assert est.position_std_m > std0
    est.predict(DT_S)
    assert est.update(0.1 + 0.3 * (t_s + 0.04), t_s + 0.04).accepted


def test_one_long_predict_equals_several_short_ones():
    a, b = CylinderEstimator(), CylinderEstimator()
    tracking(a, 0.3, 30)
    tracking(b, 0.3, 30)
    a.predict(0.03)
    for _ in range(3):
        b.predict(DT_S)
    assert a.rod_m == pytest.approx(b.rod_m, abs=1e-12)
    assert a.position_std_m == pytest.approx(b.position_std_m, rel=1e-9)


def test_age_and_timeout_use_last_accepted_measurement():
    est = CylinderEstimator()
    assert est.age_s(1.0) is None and est.timed_out(1.0)
    est.update(0.1, 1.0)
    assert est.initialised and est.rod_m == 0.1
    assert est.age_s(1.03) == pytest.approx(0.03)
    assert not est.timed_out(1.049) and est.timed_out(1.051)
    est.predict(DT_S)
    est.update(0.5, 1.06)
    assert est.age_s(1.06) == pytest.approx(0.06)


def test_predict_rejects_negative_or_nan_dt():
    est = CylinderEstimator()
    est.reset(0.1, 0.0)
    for bad in (-0.01, math.nan, math.inf):
        with pytest.raises(ValueError):
            est.predict(bad)


def _close(a: np.ndarray, b: np.ndarray) -> None:
    """Equal to 1e-12 relative to the matrix's own scale (one rounding of a few products)."""
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * float(np.max(np.abs(b))))


@pytest.mark.parametrize("seed", range(4))
def test_closed_form_predict_update_match_filterpy(seed):
    """The scalar predict/update equal filterpy's own KalmanFilter.predict/update over random steps."""
    rng = np.random.default_rng(seed)
    ref = KalmanFilter(dim_x=2, dim_z=1)
    ref.H = np.array([[1.0, 0.0]])
    ref.x = np.array([[rng.uniform(0.0, 1.4)], [rng.uniform(-0.5, 0.5)]])
    ref.P = np.diag([rng.uniform(1e-9, 1e-6), rng.uniform(1e-3, 0.3)])
    x, P = ref.x.copy(), ref.P.copy()
    for _ in range(400):
        dt = float(rng.choice([0.010, rng.uniform(1e-4, 0.05)]))
        F, Q = transition(dt), process_noise(dt, float(rng.uniform(0.01, 2.0)))
        ref.predict(F=F, Q=Q)
        (q00, q01), (q10, q11) = Q.tolist()
        predict_2state(x, P, dt, (q00, q01, q10, q11))
        _close(x, ref.x)
        _close(P, ref.P)
        if rng.random() < 0.9:
            r = float(rng.uniform(1e-10, 1e-6))
            z = float(ref.x[0, 0] + rng.normal(0.0, 3.0 * math.sqrt(ref.P[0, 0] + r)))
            ref.update(column_z(z), R=np.array([[r]]))
            update_2state(x, P, z, r)
            _close(x, ref.x)
            _close(P, ref.P)


def test_estimator_state_matches_a_plain_filterpy_filter():
    """CylinderEstimator's state and covariance equal filterpy's KalmanFilter run with F = transition(dt),
    Q = process_noise(dt), H = [1, 0] and R = the gated variance, step by step (the reference implementation)."""
    cfg = EstimatorConfig()
    est = CylinderEstimator(cfg)
    z = ramp_measurements(0.3, 300, 7)
    est.reset(float(z[0]), 0.0)
    ref = KalmanFilter(dim_x=2, dim_z=1)
    ref.H = np.array([[1.0, 0.0]])
    ref.x, ref.P = est.x.copy(), est.P.copy()
    rng = np.random.default_rng(3)
    t = 0.0
    for k in range(1, z.size):
        dt = DT_S if k % 7 else float(rng.uniform(0.005, 0.015))
        t += dt
        est.predict(dt)
        ref.predict(F=transition(dt), Q=process_noise(dt, cfg.accel_psd_m2_s3))
        r = cfg.measurement_std_m**2 + (ref.x[1, 0] * cfg.timing_jitter_s) ** 2
        assert est.update(float(z[k]), t).accepted
        ref.update(column_z(float(z[k])), R=np.array([[r]]))
        assert est.last_r_m2 == pytest.approx(r, rel=1e-12)
        _close(est.x, ref.x)
        _close(est.P, ref.P)
