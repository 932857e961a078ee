"""`gateway analyze` through its shell: the entry point, JSON/CSV/plot outputs and every error path."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest

from gateway import cli

LP19 = resources.files("gateway.kinematics").joinpath("lp19.toml").read_text(encoding="utf-8")


def run_module(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gateway", "analyze", *args], capture_output=True, text=True,
                          timeout=120, check=False)


def run_main(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """cli.main in-process; argparse's own errors arrive as SystemExit."""
    try:
        code = cli.main(["analyze", *args])
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def geometry(tmp_path: Path, old: str, new: str) -> str:
    assert old in LP19
    path = tmp_path / "machine.toml"
    path.write_text(LP19.replace(old, new, 1), encoding="utf-8")
    return str(path)


def test_entry_point_prints_the_summary():
    p = run_module("--speed", "0.39")
    assert p.returncode == 0, p.stderr
    assert "operation time  10.769 s" in p.stdout
    assert "diverter off" in p.stdout
    assert p.stderr == ""


def test_json_is_all_of_stdout_and_files_are_written(tmp_path):
    csv_path, png_path = tmp_path / "a.csv", tmp_path / "a.png"
    p = run_module("--speed", "0.67", "--json", "--csv", str(csv_path), "--plot", str(png_path))
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    for key in ("machine_name", "machine_file", "profile", "speed_m_s", "operation_time_s", "cylinders",
                "peak_pump_flow_l_min", "arm_accel_peak", "velocity_linearity_r2", "sections", "recommendations",
                "diverter", "pump_capacity_l_min", "samples"):
        assert key in doc
    assert doc["operation_time_s"] == pytest.approx(4.2 / 0.67)
    assert doc["diverter"] is True
    assert doc["outputs"] == {"csv": str(csv_path), "csv_rows": 1001, "plot": str(png_path)}
    assert len(csv_path.read_text().splitlines()) == 1002
    assert png_path.read_bytes()[:4] == b"\x89PNG"


def test_options_reach_the_analysis(capsys, tmp_path):
    code, out, _ = run_main(capsys, "--json", "--from", "4.5", "--to", "7.5", "--height", "-0.3",
                            "--profile", "scurve", "--accel", "0.3", "--jerk", "1.0", "--samples", "201",
                            "--no-diverter", "--speed", "0.67")
    assert code == 0
    doc = json.loads(out)
    assert (doc["start_m"], doc["end_m"]) == ([4.5, -0.3], [7.5, -0.3])
    assert (doc["profile"], doc["accel_m_s2"], doc["jerk_m_s3"], doc["samples"]) == ("scurve", 0.3, 1.0, 201)
    assert (doc["diverter"], doc["pump_capacity_l_min"]) == (False, 300.0)
    code, out, _ = run_main(capsys, "--json", "--from-xy", "5,-1", "--to-xy", "6,0.5", "--dt", "0.05")
    doc = json.loads(out)
    assert (doc["start_m"], doc["end_m"]) == ([5.0, -1.0], [6.0, 0.5])
    assert doc["dt_s"] == pytest.approx(0.05)


def test_text_mode_reports_written_files(capsys, tmp_path):
    csv_path = tmp_path / "b.csv"
    code, out, _ = run_main(capsys, "--csv", str(csv_path), "--samples", "11")
    assert code == 0
    assert f"wrote {csv_path}: 11 rows" in out


ARGPARSE_ERRORS = [
    (["--speed", "-1"], "--speed"),
    (["--speed", "0"], "--speed"),
    (["--speed", "nan"], "--speed"),
    (["--speed", "fast"], "--speed"),
    (["--accel", "-0.1", "--profile", "trapezoid"], "--accel"),
    (["--samples", "1"], "--samples"),
    (["--samples", "many"], "--samples"),
    (["--dt", "0"], "--dt"),
    (["--samples", "10", "--dt", "0.1"], "--dt"),
    (["--profile", "sine"], "--profile"),
    (["--from-xy", "5"], "--from-xy"),
    (["--bogus"], "--bogus"),
]

OWN_ERRORS = [
    (["--from", "8", "--to", "3.8"], "--from"),
    (["--from", "5", "--to", "5"], "--from"),
    (["--profile", "trapezoid"], "--accel"),
    (["--profile", "scurve", "--accel", "0.2"], "--jerk"),
    (["--accel", "0.2"], "--accel"),
    (["--profile", "trapezoid", "--accel", "0.2", "--jerk", "1"], "--jerk"),
    (["--from-xy", "5,0"], "--to-xy"),
    (["--from-xy", "5,0", "--to-xy", "5,0"], "--from-xy"),
    (["--from-xy", "5,0", "--to-xy", "6,0", "--height", "0"], "--height"),
    (["--to", "9.5"], "outside the workspace"),
    (["--to", "8.5"], "boom cylinder would need an extension"),
    (["--dt", "30"], "time step"),
    (["--dt", "1e-7"], "time step"),
    (["--csv", "/nonexistent-dir/a.csv"], "--csv"),
    (["--plot", "curves.pdf"], "--plot"),
    (["--geometry", "/nonexistent/lp19.toml"], "no such file"),
]


@pytest.mark.parametrize("args,named", ARGPARSE_ERRORS)
def test_argparse_errors_exit_2_naming_the_option(capsys, args, named):
    code, out, err = run_main(capsys, *args)
    assert code == 2
    assert out == ""
    assert named in err.splitlines()[-1]
    assert err.splitlines()[-1].startswith("gateway analyze: error: ")
    assert "Traceback" not in err


@pytest.mark.parametrize("args,named", OWN_ERRORS)
def test_own_errors_are_one_line_exit_2(capsys, args, named):
    code, out, err = run_main(capsys, *args)
    assert code == 2
    assert out == ""
    assert err.count("\n") == 1 and err.startswith("gateway analyze: error: ")
    assert named in err
    assert "Traceback" not in err


@pytest.mark.parametrize("old,new,named", [
    ("boom_length_m = 4.86", "", "links.boom_length_m: missing field"),
    ("bore_mm = 140", "bore_mm = -140", "cylinders.boom.bore_mm: must be positive"),
    ("stroke_mm = 1120", "stroke_mm = nan", "cylinders.boom.stroke_mm: must be finite"),
    ("retracted_mm = 1475", "retracted_mm = 1000", "cylinders.boom.retracted_mm"),
    ("max_reach_m = 8.0", "max_reach_m = 8.6", "cylinders.boom: over the approach 3.8-8.6 m"),
    ("max_reach_m = 8.0", "max_reach_m = 9.5", "approach.max_reach_m"),
    ("[links]", "[links", "not valid TOML"),
])
def test_bad_geometry_file(capsys, tmp_path, old, new, named):
    path = geometry(tmp_path, old, new)
    code, out, err = run_main(capsys, "--geometry", path)
    assert code == 2
    assert out == ""
    assert err == f"gateway analyze: error: {path}: {err.split(f'{path}: ', 1)[1]}"
    assert named in err
    assert "Traceback" not in err


def test_bad_geometry_through_the_entry_point(tmp_path):
    path = geometry(tmp_path, "stroke_mm = 1400", "stroke_mm = nan")
    p = run_module("--geometry", path, "--json")
    assert p.returncode == 2
    assert p.stdout == ""
    assert p.stderr.strip() == f"gateway analyze: error: {path}: cylinders.arm.stroke_mm: must be finite, got nan"


def test_a_geometry_file_is_used(capsys, tmp_path):
    path = geometry(tmp_path, "pump_flow_l_min = 300.0", "pump_flow_l_min = 250.0")
    code, out, _ = run_main(capsys, "--geometry", path, "--json")
    doc = json.loads(out)
    assert code == 0
    assert doc["machine_file"] == path
    assert doc["pump_capacity_l_min"] == 250.0
    assert any(d["mode"] == "PUMP_FLOW" for d in doc["sections"])


def test_subcommand_is_required(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([])
    assert exc.value.code == 2
    assert "COMMAND" in capsys.readouterr().err
