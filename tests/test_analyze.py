"""Numerical tests of the offline analysis core: CSV contract, summary figures, profiles, plot."""

from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pytest

from gateway import analyze as an
from gateway.errors import WorkspaceError
from gateway.kinematics import load_machine
from gateway.kinematics.modes import MODE_COLUMNS, Mode

REQUIRED_COLUMNS = (
    ["time_s", "cgd_x_m", "cgd_y_m", "cgd_vx_m_s", "cgd_vy_m_s", "cgd_ax_m_s2", "cgd_ay_m_s2", "elbow_x_m",
     "elbow_y_m", "boom_angle_rad", "boom_omega_rad_s", "boom_epsilon_rad_s2", "arm_angle_rad",
     "arm_omega_rad_s", "arm_epsilon_rad_s2"]
    + [f"{c}_{s}" for c in ("boom_cyl", "arm_cyl", "stand_cyl")
       for s in ("base_x_m", "base_y_m", "rod_x_m", "rod_y_m", "length_m", "velocity_m_s", "acceleration_m_s2",
                 "flow_l_min")]
    + list(MODE_COLUMNS.values())
)
LENGTH_M = 8.0 - 3.8


@pytest.fixture(scope="module")
def machine():
    return load_machine(None)


@pytest.fixture(scope="module")
def slow(machine):
    return an.analyze(machine, an.approach_request(machine, speed_m_s=0.39))


@pytest.fixture(scope="module")
def fast(machine):
    return an.analyze(machine, an.approach_request(machine, speed_m_s=0.67))


def read_csv(result: an.Analysis) -> tuple[list[str], np.ndarray]:
    buf = io.BytesIO()
    rows = an.write_csv_stream(result, buf)
    assert rows == result.data.shape[1]
    lines = buf.getvalue().decode().splitlines()
    header = lines[0].split(",")
    return header, np.array([[float(v) for v in line.split(",")] for line in lines[1:]])


def test_csv_has_the_contract_columns_one_row_per_sample(slow):
    header, rows = read_csv(slow)
    assert set(REQUIRED_COLUMNS) <= set(header)
    assert len(header) == len(set(header)) == len(an.COLUMNS)
    assert rows.shape == (1001, len(header))


def test_csv_values_are_si_and_round_trip(machine, slow):
    header, rows = read_csv(slow)
    col = {name: rows[:, i] for i, name in enumerate(header)}
    assert col["time_s"][0] == 0.0
    assert abs(col["time_s"][-1] - LENGTH_M / 0.39) <= 1e-9
    assert np.max(np.abs(rows - slow.data.T)) <= 5.01e-10
    np.testing.assert_allclose(col["cgd_vx_m_s"], 0.39, atol=1e-12)
    np.testing.assert_allclose(col["cgd_y_m"], -0.56, atol=1e-9)
    np.testing.assert_allclose(col["cgd_displacement_m"], col["cgd_x_m"] - 3.8, atol=2e-9)
    np.testing.assert_allclose(col["elbow_x_m"], 4.86 * np.cos(col["boom_angle_rad"]), atol=1e-8)
    np.testing.assert_allclose(col["cgd_x_m"] - col["elbow_x_m"], 4.37 * np.cos(col["arm_angle_rad"]), atol=1e-8)
    arm = machine.cylinders[1]
    length = np.hypot(col["arm_cyl_rod_x_m"] - col["arm_cyl_base_x_m"],
                      col["arm_cyl_rod_y_m"] - col["arm_cyl_base_y_m"])
    np.testing.assert_allclose(col["arm_cyl_length_m"], length, atol=1e-8)
    np.testing.assert_allclose(col["arm_cyl_extension_m"], length - arm.retracted_m, atol=1e-8)
    v = col["arm_cyl_velocity_m_s"]
    area = np.where(v >= 0, math.pi * 0.140**2 / 4, math.pi * (0.140**2 - 0.090**2) / 4)
    np.testing.assert_allclose(col["arm_cyl_flow_l_min"], area * v * 60_000.0, atol=1e-7)
    # rod velocity is the time derivative of the length (checked on the sampled curve)
    dl_dt = np.gradient(col["arm_cyl_length_m"], col["time_s"])
    np.testing.assert_allclose(dl_dt[1:-1], v[1:-1], atol=1e-5)


def test_flag_columns_are_zero_or_one(fast):
    header, rows = read_csv(fast)
    accel = rows[:, header.index("flag_rod_accel")]
    assert set(np.unique(accel)) == {0.0, 1.0}
    bits = rows[:, header.index("mode_bits")]
    assert np.all(bits[accel == 1] % 2 == 1)
    for name in MODE_COLUMNS.values():
        assert set(np.unique(rows[:, header.index(name)])) <= {0.0, 1.0}


def test_format_csv_rows_fixed_point_trimmed():
    block = np.array([[0.0, -0.0, 1.0, -2.5, 123.456, 1e-9, -4e-10, 0.9999999999996, 10.76923076923077]])
    assert an.format_csv_rows(block) == b"0,0,1,-2.5,123.456,0.000000001,0,1,10.769230769\n"
    assert an.format_csv_rows(np.array([[1.5, 2.0], [-3.0, 4.25]])) == b"1.5,2\n-3,4.25\n"
    assert an.format_csv_rows(np.array([[3e9, -1.0]])) == b"3000000000,-1\n"


@pytest.mark.parametrize("speed", [0.39, 0.67])
def test_summary_steady_paper_findings(machine, speed):
    s = an.analyze(machine, an.approach_request(machine, speed_m_s=speed)).summary
    assert abs(s.operation_time_s - LENGTH_M / speed) < 1e-12
    assert s.velocity_linearity_r2["boom"] >= 0.95
    assert s.velocity_linearity_r2["arm"] >= 0.95
    p = s.arm_accel_peak
    assert p.displacement_m >= 0.85 * LENGTH_M
    assert p.ratio_to_mid >= 2.0
    assert abs(p.reach_m - (3.8 + p.displacement_m)) < 1e-9


def test_peaks_scale_with_speed(slow, fast):
    k = 0.67 / 0.39
    for a, b in zip(slow.summary.cylinders, fast.summary.cylinders):
        assert b.peak_velocity_m_s == pytest.approx(k * a.peak_velocity_m_s, rel=1e-9)
        assert b.peak_acceleration_m_s2 == pytest.approx(k * k * a.peak_acceleration_m_s2, rel=1e-9)
        assert b.min_extension_mm == pytest.approx(a.min_extension_mm, abs=1e-9)
    assert fast.summary.peak_pump_flow_l_min == pytest.approx(k * slow.summary.peak_pump_flow_l_min, rel=1e-9)


def test_rod_accel_flagged_at_067_with_safe_speed(fast):
    arm = [d for d in fast.summary.sections if d["mode"] == "ROD_ACCEL" and d["cylinder"] == "arm"]
    assert len(arm) == 1
    d = arm[0]
    a_peak = float(np.max(np.abs(fast.column("arm_cyl_acceleration_m_s2"))))
    assert d["peak"] == pytest.approx(a_peak, rel=1e-12)
    assert d["limit"] == 0.06
    assert d["safe_speed_m_s"] == pytest.approx(0.67 * math.sqrt(0.06 / a_peak), rel=1e-12)
    assert 0.5 < d["safe_speed_m_s"] < 0.67
    assert d["reach_to_m"] == pytest.approx(8.0) and d["reach_from_m"] > 7.0
    assert d["recommendation"] == "REDUCE_SPEED"
    assert fast.summary.speed_limit_m_s == pytest.approx(d["safe_speed_m_s"])
    # at the safe speed the arm cylinder is just at its limit
    assert d["peak"] * (d["safe_speed_m_s"] / 0.67) ** 2 == pytest.approx(0.06, rel=1e-9)


def test_no_rod_accel_at_039(slow):
    assert not any(d["mode"] == "ROD_ACCEL" for d in slow.summary.sections)
    assert not slow.flags.by_mode()[Mode.ROD_ACCEL].any()
    assert slow.summary.speed_limit_m_s is None


def test_diverter_default_and_override(machine, slow, fast):
    assert (slow.summary.diverter, slow.summary.pump_capacity_l_min) == (False, 300.0)
    assert (fast.summary.diverter, fast.summary.pump_capacity_l_min) == (True, 520.0)
    off = an.analyze(machine, an.approach_request(machine, speed_m_s=0.67, diverter=False)).summary
    assert off.pump_capacity_l_min == 300.0
    pump = [d for d in off.sections if d["mode"] == "PUMP_FLOW"]
    assert pump and pump[0]["safe_speed_m_s"] == pytest.approx(0.67 * 300.0 / pump[0]["peak"])


@pytest.mark.parametrize("name,accel,jerk", [("trapezoid", 0.2, None), ("scurve", 0.2, 0.5)])
def test_transient_profiles(machine, slow, name, accel, jerk):
    r = an.analyze(machine, an.approach_request(machine, speed_m_s=0.39, profile=name, accel_m_s2=accel,
                                                  jerk_m_s3=jerk))
    s = r.summary
    assert s.profile == name
    assert s.operation_time_s > slow.summary.operation_time_s
    assert s.peak_cgd_accel_m_s2 <= accel + 1e-12
    assert s.peak_cgd_speed_m_s <= 0.39 + 1e-12
    assert r.column("cgd_vx_m_s")[0] == 0.0 and abs(r.column("cgd_vx_m_s")[-1]) < 1e-9
    assert r.column("cgd_x_m")[-1] == pytest.approx(8.0, abs=1e-9)
    assert s.velocity_linearity_r2 is None
    if name == "trapezoid":
        assert s.peak_cgd_accel_m_s2 == pytest.approx(accel)
        assert s.operation_time_s == pytest.approx(LENGTH_M / 0.39 + 0.39 / accel)


def test_path_in_any_direction(machine):
    r = an.analyze(machine, an.Request(start_m=(5.0, -1.0), end_m=(6.0, 0.5), speed_m_s=0.3))
    length = math.hypot(1.0, 1.5)
    assert r.summary.path_length_m == pytest.approx(length)
    assert r.summary.operation_time_s == pytest.approx(length / 0.3)
    np.testing.assert_allclose(r.column("cgd_vx_m_s"), 0.3 / length, atol=1e-12)
    np.testing.assert_allclose(r.column("cgd_vy_m_s"), 0.3 * 1.5 / length, atol=1e-12)
    assert r.column("cgd_displacement_m")[-1] == pytest.approx(length)
    assert (r.column("cgd_x_m")[-1], r.column("cgd_y_m")[-1]) == pytest.approx((6.0, 0.5), abs=1e-9)


def test_samples_and_dt(machine):
    r = an.analyze(machine, an.approach_request(machine, samples=11))
    assert r.data.shape[1] == 11
    r = an.analyze(machine, an.approach_request(machine, dt_s=0.5))
    assert r.data.shape[1] == math.floor(LENGTH_M / 0.39 / 0.5) + 1
    assert r.summary.dt_s == pytest.approx(0.5)
    with pytest.raises(an.RequestError, match="samples"):
        an.analyze(machine, an.approach_request(machine, dt_s=20.0))


def test_chunked_evaluation_matches_one_chunk(machine, monkeypatch):
    whole = an.analyze(machine, an.approach_request(machine, samples=3001))
    monkeypatch.setattr(an, "EVAL_CHUNK", 1000)
    chunked = an.analyze(machine, an.approach_request(machine, samples=3001))
    np.testing.assert_array_equal(whole.data, chunked.data)
    assert whole.summary == chunked.summary


def test_paths_the_mechanism_cannot_follow(machine, monkeypatch):
    with pytest.raises(WorkspaceError, match="boom cylinder would need an extension of -58 mm"):
        an.analyze(machine, an.approach_request(machine, to_m=8.5))
    monkeypatch.setattr(an, "EVAL_CHUNK", 100)
    x = np.linspace(3.8, 9.5, 1001)
    first = int(np.flatnonzero(np.hypot(x, 0.56) >= 4.86 + 4.37)[0])
    with pytest.raises(WorkspaceError, match=rf"at sample {first} .* is outside the workspace 0.490..9.230 m"):
        an.analyze(machine, an.approach_request(machine, to_m=9.5))


def test_r_squared():
    x = np.linspace(0.0, 1.0, 101)
    assert an.r_squared(x, 3.0 * x - 1.0) == pytest.approx(1.0)
    assert an.r_squared(x, np.full_like(x, 2.0)) == 1.0
    assert an.r_squared(x, (x - 0.5) ** 2) == pytest.approx(0.0, abs=1e-12)


def test_summary_json_and_text(fast):
    d = json.loads(json.dumps(fast.summary.as_dict(), allow_nan=False))
    assert d["operation_time_s"] == pytest.approx(LENGTH_M / 0.67)
    assert [c["name"] for c in d["cylinders"]] == ["boom", "arm", "stand"]
    text = an.format_summary(fast.summary)
    assert "operation time  6.269 s" in text
    assert "diverter on" in text
    assert "ROD_ACCEL" in text and "0.544" in text


def test_plot_is_a_png(fast, tmp_path):
    out = tmp_path / "fig.png"
    an.write_plot(fast, out)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 20_000


def test_csv_file_reads_with_csv_module(slow, tmp_path):
    out = tmp_path / "a.csv"
    assert an.write_csv(slow, out) == 1001
    with out.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1001
    assert float(rows[-1]["cgd_x_m"]) == pytest.approx(8.0, abs=1e-9)
