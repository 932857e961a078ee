"""`gateway analyze --map`: the parametric study over the workspace, and its agreement with `gateway analyze`."""

from __future__ import annotations

import csv
import json
import time

import numpy as np
import pytest

from gateway import analyze as an
from gateway import analyze_map as am
from gateway import cli
from gateway.kinematics import evaluate_path, load_machine

MACHINE = load_machine()


@pytest.fixture(scope="module")
def result() -> am.MapResult:
    return am.analyze_map(MACHINE)


@pytest.mark.parametrize("k", [0, 1])
def test_along_the_approach_line_the_map_is_gateway_analyze(result, k):
    """The map's approach row at direction 0: the same safe speed and the same flagged sections (mode, cylinder,
    span, peak, safe speed) as `gateway analyze --speed V --samples 100`."""
    v = float(result.speeds_m_s[k])
    analysis = an.analyze(MACHINE, an.approach_request(MACHINE, speed_m_s=v, samples=result.x_m.size))
    assert am.line_safe_speed(result, k) == analysis.summary.speed_limit_m_s
    mine = [(s.mode, s.cylinder, s.start_index, s.end_index, s.from_m, s.to_m, s.peak, s.safe_speed_m_s)
            for s in am.line_sections(result, k)]
    theirs = [(s.mode, s.cylinder, s.start_index, s.end_index, s.from_m, s.to_m, s.peak, s.safe_speed_m_s)
              for s in analysis.sections]
    assert mine == theirs
    assert result.pump_capacity_l_min[k] == analysis.summary.pump_capacity_l_min


def test_the_diverter_speed_is_capped_on_the_approach_and_the_standard_is_not(result):
    assert am.line_safe_speed(result, 0) is None                       # 0.39 m/s: only MAX_REACH (not speed-scaled)
    assert am.line_safe_speed(result, 1) == pytest.approx(0.5437, abs=1e-4)   # README's analyze figure


def test_a_grid_point_is_the_kinematic_layer_at_that_point(result):
    """Any valid grid point, speed and direction: the values are evaluate_path's for that one steady motion."""
    ny, nx = result.y_m.size, result.x_m.size
    iy, ix, k, d = 30, 40, 1, 3
    p = iy * nx + ix
    assert result.grid.valid[p]
    v, a = result.speeds_m_s[k], np.radians(result.directions_deg[d])
    ev = evaluate_path(MACHINE, np.array([result.x_m[ix]]), np.array([result.y_m[iy]]), np.array([v * np.cos(a)]),
                       np.array([v * np.sin(a)]), pump_capacity_l_min=float(result.pump_capacity_l_min[k]))
    for i in range(3):
        assert result.grid.acceleration_m_s2[i, k, d, p] == pytest.approx(float(ev.cylinders.acceleration_m_s2[i][0]))
        assert result.grid.flow_l_min[i, k, d, p] == pytest.approx(float(ev.flow_l_min[i][0]))
    assert result.grid.bits[k, d, p] == int(ev.flags.bits()[0])
    lim = MACHINE.limits
    expect = min([v * np.sqrt(lim.rod_accel_limit_m_s2[i] / abs(float(ev.cylinders.acceleration_m_s2[i][0])))
                  for i in range(3)] + [v * result.pump_capacity_l_min[k] / float(ev.pump_flow_l_min[0])]
                 + [v * np.cbrt(lim.rod_jerk_limit_m_s3[i] / abs(float(ev.cylinders.jerk_m_s3[i][0]))) for i in range(3)])
    assert result.grid.safe_speed_m_s[k, d, p] == pytest.approx(expect)
    assert result.grid_array(result.grid.valid).shape == (ny, nx)


def test_the_full_study_runs_in_under_ten_seconds():
    """The issue's goal: a 100 x 60 grid x 2 speeds x 8 directions (96,000 evaluations) in under 10 s."""
    started = time.perf_counter()
    r = am.analyze_map(MACHINE, am.MapRequest(100, 60, (0.39, 0.67), 8))
    elapsed = time.perf_counter() - started
    assert r.grid.pump_l_min.size == 100 * 60 * 2 * 8
    assert elapsed < 10.0


def test_operation_time_of_the_approach_by_height(result):
    """At the approach height the map's approach time is the steady 4.2 m / V where nothing caps the speed, longer
    with the diverter's 0.67 m/s where the arm's acceleration caps it near the maximum reach."""
    k_height = int(np.argmin(np.abs(result.y_m - MACHINE.approach.height_m)))
    t_std, t_div = result.approach_time_s[:, k_height]
    assert t_std == pytest.approx(4.2 / 0.39, rel=1e-6)
    assert 4.2 / 0.67 < t_div < 4.2 / 0.54


def test_cli_map_csv_plots_and_json(tmp_path, capsys):
    out = tmp_path / "map.csv"
    plot = tmp_path / "map.png"
    assert cli.main(["analyze", "--map", "--grid", "20x12", "--directions", "4", "--csv", str(out),
                     "--plot", str(plot), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["grid"] == [20, 12] and doc["directions_deg"] == [0.0, 90.0, 180.0, 270.0]
    assert len(doc["outputs"]["plots"]) == 6
    with open(out) as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == am.CSV_COLUMNS
    assert len(rows) - 1 == doc["outputs"]["csv_rows"]
    line = [r for r in rows[1:] if r[5] == "1"]
    assert len(line) == 20 * 2 * 4


@pytest.mark.parametrize("args, words", [
    (["--map", "--from", "4"], "--from"),
    (["--map", "--profile", "scurve", "--accel", "1", "--jerk", "2"], "--accel"),
    (["--grid", "10x10"], "need --map"),
    (["--map", "--directions", "0"], "--directions 0"),
])
def test_cli_map_refuses_path_options(args, words, capsys):
    assert cli.main(["analyze", *args]) == 2
    assert words in capsys.readouterr().err
