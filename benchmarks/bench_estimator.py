"""Time CylinderEstimator predict+update and check the default tuning against manoeuvres.

Run: .venv/bin/python benchmarks/bench_estimator.py
"""

from __future__ import annotations

import time

import numpy as np

from gateway.estimator import CylinderEstimator, EstimatorConfig

DT_S = 0.010
LSB_M = 1.0e-4


def time_step_us(n: int = 20000) -> float:
    """Mean wall time of one predict(dt) + update(z) pair in µs."""
    est = CylinderEstimator()
    est.reset(0.1, 0.0)
    rng = np.random.default_rng(0)
    zs = 0.1 + 0.3 * DT_S * np.arange(1, n + 1) + rng.normal(0.0, 5e-5, n)
    t0 = time.perf_counter()
    for k in range(n):
        est.predict(DT_S)
        est.update(float(zs[k]), (k + 1) * DT_S)
    return (time.perf_counter() - t0) / n * 1e6


def manoeuvre(accel_m_s2: float, jerk_m_s3: float, v_max_m_s: float = 0.5, t_end_s: float = 2.0):
    """Rod position samples (every DT_S) of a start at 0.3 s to v_max with bounded accel/jerk."""
    h = 1e-4
    a = v = 0.0
    p = 0.1
    out = []
    for i in range(int(t_end_s / h) + 1):
        t = i * h
        if t > 0.3:
            if v < v_max_m_s - a * a / (2.0 * jerk_m_s3):
                a = min(accel_m_s2, a + jerk_m_s3 * h)
            else:
                a = max(0.0, a - jerk_m_s3 * h)
        v += a * h
        p += v * h
        if i % round(DT_S / h) == 0:
            out.append(p)
    return np.array(out)


def rejections(truth: np.ndarray, seeds: int = 20, config: EstimatorConfig = EstimatorConfig()):
    """(total rejections, longest rejection run, innovation faults) over noisy quantised runs."""
    total = longest = faults = 0
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        z = np.round((truth + rng.normal(0.0, 5e-5, truth.size)) / LSB_M) * LSB_M
        est = CylinderEstimator(config)
        est.reset(float(z[0]), 0.0)
        for k in range(1, z.size):
            est.predict(DT_S)
            r = est.update(float(z[k]), k * DT_S)
            total += not r.accepted
            longest = max(longest, est.consecutive_rejections)
        faults += est.innovation_fault
    return total, longest, faults


def stuck_detection_cycles(speed_m_s: float, max_cycles: int = 200) -> int | None:
    """Cycles from a sensor freezing (rod moving at speed_m_s) to the innovation fault."""
    est = CylinderEstimator()
    est.reset(0.1, 0.0)
    k = 0
    for k in range(1, 101):
        est.predict(DT_S)
        est.update(0.1 + speed_m_s * k * DT_S, k * DT_S)
    frozen = 0.1 + speed_m_s * k * DT_S
    for n in range(1, max_cycles + 1):
        est.predict(DT_S)
        est.update(frozen, (k + n) * DT_S)
        if est.innovation_fault:
            return n
    return None


def main() -> None:
    """Print timing, manoeuvre tolerance and stuck-sensor detection latency."""
    print(f"predict+update: {time_step_us():.1f} us per call")
    for a, j in ((3.0, 100.0), (5.0, 1000.0), (10.0, 1000.0), (20.0, 2000.0)):
        total, longest, faults = rejections(manoeuvre(a, j))
        print(f"manoeuvre a={a:4.1f} m/s2 jerk={j:6.0f} m/s3: rejections={total:4d} "
              f"longest run={longest} innovation faults={faults}/20")
    for v in (0.05, 0.1, 0.2, 0.25, 0.3, 0.5):
        print(f"stuck sensor at {v:4.2f} m/s: innovation fault after {stuck_detection_cycles(v)} cycles")


if __name__ == "__main__":
    main()
