"""Time the `gateway analyze` pipeline on 10^6 samples and one single-pose kinematic evaluation.

Run: .venv/bin/python benchmarks/bench_kinematics.py [--samples N] [--repeats R] [--calls C]
Prints figures, asserts nothing: targets are < 2 s for the analysis of 10^6 samples and < 100 us median
for one pose (IK, rates, three cylinders, flags).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time

import numpy as np

from gateway import analyze as an
from gateway.kinematics import evaluate_path, load_machine

ANALYSIS_TARGET_S = 2.0
POSE_TARGET_US = 100.0


def time_analysis(samples: int, repeats: int) -> tuple[list[float], an.Analysis]:
    """Wall times of profile + evaluation + summary for `samples` samples of the 0.39 m/s approach."""
    machine = load_machine(None)
    request = an.approach_request(machine, speed_m_s=0.39, samples=samples)
    times = []
    result = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = an.analyze(machine, request)
        times.append(time.perf_counter() - t0)
    assert result is not None
    return times, result


def time_csv(result: an.Analysis, repeats: int) -> tuple[list[float], int]:
    """Wall times of writing the CSV to a temporary file, and its size in bytes."""
    times = []
    size = 0
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "bench.csv")
        for _ in range(repeats):
            t0 = time.perf_counter()
            an.write_csv(result, path)
            times.append(time.perf_counter() - t0)
            size = os.path.getsize(path)
    return times, size


def time_savetxt(result: an.Analysis, rows: int) -> float:
    """Rows/s of np.savetxt with '%.9g' on the same table, the baseline the vectorised writer replaces."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        np.savetxt(os.path.join(tmp, "baseline.csv"), result.data[:, :rows].T, fmt="%.9g", delimiter=",")
        return rows / (time.perf_counter() - t0)


def time_pose(calls: int) -> np.ndarray:
    """Per-call wall time (us) of evaluate_path at one pose with Python floats."""
    machine = load_machine(None)
    for _ in range(200):
        evaluate_path(machine, 6.0, -0.56, 0.39, 0.0)
    out = np.empty(calls)
    clock = time.perf_counter
    for i in range(calls):
        t0 = clock()
        evaluate_path(machine, 6.0, -0.56, 0.39, 0.0)
        out[i] = clock() - t0
    return out * 1e6


def main() -> None:
    """Run both benchmarks and print the figures with the environment they were taken in."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=1_000_000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--calls", type=int, default=20_000)
    args = p.parse_args()
    print(f"command: {sys.executable} {' '.join(sys.argv)}")
    print(f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}, numpy {np.__version__}")

    times, result = time_analysis(args.samples, args.repeats)
    best, med = min(times), statistics.median(times)
    per_million = med * 1e6 / args.samples
    verdict = "meets" if per_million < ANALYSIS_TARGET_S else "MISSES"
    print(f"\nanalysis of {args.samples} samples (profile + evaluate + summary), {args.repeats} repeats: "
          f"median {med:.3f} s, best {best:.3f} s ({args.samples / med / 1e6:.2f} M samples/s) -> {verdict} "
          f"the target of {ANALYSIS_TARGET_S:g} s per 10^6 samples")
    csv_times, size = time_csv(result, args.repeats)
    cmed = statistics.median(csv_times)
    print(f"CSV write of {args.samples} rows x {len(an.COLUMNS)} columns: median {cmed:.3f} s, "
          f"best {min(csv_times):.3f} s ({args.samples / cmed / 1e3:.0f} k rows/s, "
          f"{size / 1e6:.0f} MB, {size / cmed / 1e6:.0f} MB/s)")
    baseline = min(100_000, args.samples)
    print(f"  baseline np.savetxt(fmt='%.9g') on {baseline} rows: {time_savetxt(result, baseline) / 1e3:.0f} k rows/s")

    us = time_pose(args.calls)
    med_us, p99 = float(np.median(us)), float(np.percentile(us, 99))
    verdict = "meets" if med_us < POSE_TARGET_US else "MISSES"
    print(f"\nsingle pose evaluate_path(machine, 6.0, -0.56, 0.39, 0.0), {args.calls} calls: median "
          f"{med_us:.1f} us, p99 {p99:.1f} us, min {us.min():.1f} us -> {verdict} the {POSE_TARGET_US:g} us target")


if __name__ == "__main__":
    main()
