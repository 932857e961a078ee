"""Block 1 (geometry.py) and the cylinder geometry of block 4: the machine file, its validation, hinge
geometry, cylinder lengths, the actuators' forward map and the LP-19 data of the paper's Table 1."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from importlib import resources
from typing import Any, Callable

import numpy as np
import pytest

from gateway.errors import ConfigError
from gateway.kinematics import cylinders as cyl
from gateway.kinematics import geometry
from gateway.kinematics.geometry import CYLINDER_NAMES, load_machine, parse_machine
from gateway.kinematics.inverse import solve_position
from gateway.kinematics.rates import link_rates

PACKAGED_TEXT = resources.files("gateway.kinematics").joinpath("lp19.toml").read_text(encoding="utf-8")


def packaged_data() -> dict[str, Any]:
    """A fresh, mutable parse of the packaged lp19.toml."""
    return tomllib.loads(PACKAGED_TEXT)


def approach_joints(machine, n: int = 841):
    """IK over the paper's approach range 3.8-8.0 m on the approach line."""
    x = np.linspace(machine.approach.min_reach_m, machine.approach.max_reach_m, n)
    y = np.full_like(x, machine.approach.height_m)
    return x, solve_position(machine, x, y, strict=True)


def rot(angle, local):
    """World offset of a point given in a frame rotated by `angle`."""
    c, s = np.cos(angle), np.sin(angle)
    return c * local[0] - s * local[1], s * local[0] + c * local[1]


# --------------------------------------------------------------------------------------------- LP-19 data


def test_table1_cylinder_data(machine):
    """Table 1: bore x rod x stroke 140x90x1120 (boom), 140x90x1400 (arm), 140x90x1400 (CGD stand)."""
    expected = {"boom": (0.140, 0.090, 1.120), "arm": (0.140, 0.090, 1.400), "stand": (0.140, 0.090, 1.400)}
    assert tuple(c.name for c in machine.cylinders) == CYLINDER_NAMES == ("boom", "arm", "stand")
    for c in machine.cylinders:
        assert (c.bore_m, c.rod_m, c.stroke_m) == pytest.approx(expected[c.name], abs=1e-12)
        assert c.extended_m == pytest.approx(c.retracted_m + c.stroke_m, abs=1e-12)
        assert c.piston_area_m2 == pytest.approx(math.pi * 0.14**2 / 4, rel=1e-12)
        assert c.annulus_area_m2 == pytest.approx(math.pi * (0.14**2 - 0.09**2) / 4, rel=1e-12)
    np.testing.assert_allclose(machine.stroke_m, [1.12, 1.4, 1.4], atol=1e-12)
    # Table 1: the CGD displacement range is 3.8-8.0 m
    assert (machine.approach.min_reach_m, machine.approach.max_reach_m) == (3.8, 8.0)


def test_packaged_source_and_name(machine):
    assert machine.source == "<package>/lp19.toml"
    assert machine.name.startswith("LP-19")


def test_cylinders_stay_inside_stroke_with_margin(machine):
    """Over the whole 3.8-8.0 m range every cylinder keeps >= 20 mm to each end stop."""
    _, j = approach_joints(machine)
    lengths = cyl.cylinder_lengths(machine, j.theta1, j.theta2)
    ext = cyl.rod_extension_m(machine, lengths)
    for i, c in enumerate(machine.cylinders):
        np.testing.assert_allclose(ext[i], lengths[i] - c.retracted_m, atol=1e-15)
        assert ext[i].min() >= 0.020, f"{c.name}: {ext[i].min() * 1000:.1f} mm to the retracted stop"
        assert c.stroke_m - ext[i].max() >= 0.020, f"{c.name}: {(c.stroke_m - ext[i].max()) * 1000:.1f} mm"


def test_cylinders_use_a_realistic_share_of_their_stroke(machine):
    _, j = approach_joints(machine)
    ext = cyl.rod_extension_m(machine, cyl.cylinder_lengths(machine, j.theta1, j.theta2))
    for i, c in enumerate(machine.cylinders):
        share = (ext[i].max() - ext[i].min()) / c.stroke_m
        assert 0.60 < share <= 1.0, f"{c.name} uses {share:.0%} of its stroke"


# --------------------------------------------------------------------------------------------- hinge geometry


def test_cylinder_length_is_the_hinge_distance(machine):
    """Hinge positions rebuilt here from the link frames; length = |rod hinge - base hinge|."""
    x, j = approach_joints(machine, 41)
    t1, t2 = j.theta1, j.theta2
    cgd = machine.cgd_attitude_rad
    l1, l2 = machine.boom_length_m, machine.arm_length_m
    bx, by = l1 * np.cos(t1), l1 * np.sin(t1)
    ax, ay = bx + l2 * np.cos(t2), by + l2 * np.sin(t2)
    b, a, s = machine.cylinders
    one = np.ones_like(t1)
    expected = [
        ((b.base_local_m[0] * one, b.base_local_m[1] * one), rot(t1, b.rod_local_m)),
        (rot(t1, a.base_local_m), np.add((bx, by), rot(t2, a.rod_local_m))),
        (np.add((bx, by), rot(t2, s.base_local_m)), np.add((ax, ay), rot(cgd * one, s.rod_local_m))),
    ]
    rates = link_rates(machine, t1, t2, 0.39, 0.0)
    motion = cyl.cylinder_motion(machine, t1, t2, rates, (0.39, 0.0, 0.0, 0.0, 0.0, 0.0))
    lengths = cyl.cylinder_lengths(machine, t1, t2)
    for i in range(3):
        (px, py), (qx, qy) = expected[i]
        np.testing.assert_allclose(motion.base_x_m[i], px, atol=1e-12)
        np.testing.assert_allclose(motion.base_y_m[i], py, atol=1e-12)
        np.testing.assert_allclose(motion.rod_x_m[i], qx, atol=1e-12)
        np.testing.assert_allclose(motion.rod_y_m[i], qy, atol=1e-12)
        dist = np.hypot(motion.rod_x_m[i] - motion.base_x_m[i], motion.rod_y_m[i] - motion.base_y_m[i])
        np.testing.assert_allclose(motion.length_m[i], dist, rtol=0, atol=1e-12)
        np.testing.assert_allclose(lengths[i], dist, rtol=0, atol=1e-12)
    assert motion.stack("length_m").shape == (3, 41)


def test_joint_angles_from_lengths_inverts_cylinder_lengths(machine):
    _, j = approach_joints(machine, 201)
    for cgd in (machine.cgd_attitude_rad, 0.15, -0.1):
        lengths = cyl.cylinder_lengths(machine, j.theta1, j.theta2, cgd)
        t1, t2, att, valid = cyl.joint_angles_from_lengths(machine, lengths)
        assert np.all(valid)
        np.testing.assert_allclose(t1, j.theta1, rtol=0, atol=1e-9)
        np.testing.assert_allclose(t2, j.theta2, rtol=0, atol=1e-9)
        np.testing.assert_allclose(att, cgd, rtol=0, atol=1e-9)


def test_joint_angles_from_lengths_flags_lengths_that_cannot_close(machine):
    rp, _, rc, _ = machine.triangles[0]
    too_long = rp + rc + 0.1
    *_, valid = cyl.joint_angles_from_lengths(machine, (np.array([too_long, 2.0]), 2.6, 2.4))
    assert valid.tolist() == [False, True]


def test_lever_arms_are_the_derivative_of_length_wrt_joint_angle(machine):
    """lever = dL/dq, checked by a central finite difference in each joint angle."""
    _, j = approach_joints(machine, 81)
    t1, t2, cgd = j.theta1, j.theta2, machine.cgd_attitude_rad
    h = 1e-6
    lev = cyl.lever_arms_m(machine, t1, t2)
    fd = (
        (cyl.cylinder_lengths(machine, t1 + h, t2 + h, cgd + h)[0]
         - cyl.cylinder_lengths(machine, t1 - h, t2 - h, cgd - h)[0]) / (2 * h),   # q1, q2/q3 held
        (cyl.cylinder_lengths(machine, t1, t2 + h, cgd + h)[1]
         - cyl.cylinder_lengths(machine, t1, t2 - h, cgd - h)[1]) / (2 * h),       # q2, q3 held
        (cyl.cylinder_lengths(machine, t1, t2, cgd + h)[2]
         - cyl.cylinder_lengths(machine, t1, t2, cgd - h)[2]) / (2 * h),           # q3
    )
    for i in range(3):
        np.testing.assert_allclose(lev[i], fd[i], rtol=1e-6, atol=1e-9)
        # every cylinder keeps away from its dead centre over the range, on one triangle branch
        assert np.min(np.abs(lev[i])) >= geometry.MIN_LEVER_M
        assert np.all(np.sign(lev[i]) == machine.branch[i])


# --------------------------------------------------------------------------------------------- machine file


def test_load_from_file_equals_packaged(tmp_path, machine):
    path = tmp_path / "lp19.toml"
    path.write_text(PACKAGED_TEXT, encoding="utf-8")
    m = load_machine(path)
    assert m.source == str(path)
    assert dataclasses.replace(m, source=machine.source) == machine
    assert m.branch == machine.branch and m.triangles == machine.triangles
    np.testing.assert_array_equal(m.base_local, machine.base_local)
    np.testing.assert_array_equal(m.rod_local, machine.rod_local)


def test_optional_sections_take_their_defaults():
    data = packaged_data()
    for key in ("machine", "hydraulics", "modes"):
        del data[key]
    m = parse_machine(data, "test.toml")
    assert m.name == "test"
    assert m.hydraulics.pump_flow_l_min == 260.0
    assert m.hydraulics.diverter_flow_l_min == 0.0
    assert m.limits.rod_accel_limit_m_s2 == (0.05, 0.05, 0.05)
    assert m.limits.stroke_margin_m == pytest.approx(0.050)
    assert m.limits.velocity_ratio_tolerance_rad == pytest.approx(math.radians(10.0))


def test_per_cylinder_limit_as_one_number():
    data = packaged_data()
    data["modes"]["rod_accel_limit_m_s2"] = 0.08
    assert parse_machine(data, "test.toml").limits.rod_accel_limit_m_s2 == (0.08, 0.08, 0.08)


def _set(path: str, value: Any) -> Callable[[dict], None]:
    def mutate(data: dict) -> None:
        *head, last = path.split(".")
        node = data
        for k in head:
            node = node[k]
        node[last] = value
    return mutate


def _del(path: str) -> Callable[[dict], None]:
    def mutate(data: dict) -> None:
        *head, last = path.split(".")
        node = data
        for k in head:
            node = node[k]
        del node[last]
    return mutate


def _many(*mutations: Callable[[dict], None]) -> Callable[[dict], None]:
    def mutate(data: dict) -> None:
        for m in mutations:
            m(data)
    return mutate


BAD_MACHINES = [
    # (id, mutation, dotted field, fragment of the message)
    ("no-links", _del("links"), "links", "missing section"),
    ("no-approach", _del("approach"), "approach", "missing section"),
    ("no-cylinders", _del("cylinders"), "cylinders", "missing section"),
    ("no-stand", _del("cylinders.stand"), "cylinders.stand", "missing section"),
    ("links-not-table", _set("links", 5), "links", "must be a table"),
    ("no-boom-length", _del("links.boom_length_m"), "links.boom_length_m", "missing field"),
    ("no-attitude", _del("links.cgd_attitude_deg"), "links.cgd_attitude_deg", "missing field"),
    ("no-height", _del("approach.height_m"), "approach.height_m", "missing field"),
    ("no-bore", _del("cylinders.arm.bore_mm"), "cylinders.arm.bore_mm", "missing field"),
    ("no-rod-y", _del("cylinders.stand.rod_y_m"), "cylinders.stand.rod_y_m", "missing field"),
    ("string", _set("links.arm_length_m", "4.37"), "links.arm_length_m", "must be a number"),
    ("bool", _set("cylinders.boom.stroke_mm", True), "cylinders.boom.stroke_mm", "must be a number"),
    ("list", _set("approach.min_reach_m", [3.8]), "approach.min_reach_m", "must be a number"),
    ("nan", _set("links.boom_length_m", math.nan), "links.boom_length_m", "must be finite"),
    ("inf", _set("cylinders.boom.stroke_mm", math.inf), "cylinders.boom.stroke_mm", "must be finite"),
    ("inf-hinge", _set("cylinders.arm.base_x_m", -math.inf), "cylinders.arm.base_x_m", "must be finite"),
    ("nan-pump", _set("hydraulics.pump_flow_l_min", math.nan), "hydraulics.pump_flow_l_min", "must be finite"),
    ("zero-bore", _set("cylinders.boom.bore_mm", 0), "cylinders.boom.bore_mm", "must be positive"),
    ("neg-stroke", _set("cylinders.arm.stroke_mm", -1400), "cylinders.arm.stroke_mm", "must be positive"),
    ("zero-boom", _set("links.boom_length_m", 0.0), "links.boom_length_m", "must be positive"),
    ("neg-arm", _set("links.arm_length_m", -4.37), "links.arm_length_m", "must be positive"),
    ("zero-rod", _set("cylinders.stand.rod_mm", 0), "cylinders.stand.rod_mm", "must be positive"),
    ("zero-retracted", _set("cylinders.stand.retracted_mm", 0), "cylinders.stand.retracted_mm",
     "must be positive"),
    ("neg-margin", _set("modes.reach_margin_m", -0.3), "modes.reach_margin_m", "must be positive"),
    ("rod-eq-bore", _set("cylinders.boom.rod_mm", 140), "cylinders.boom.rod_mm", "smaller than the bore"),
    ("rod-gt-bore", _set("cylinders.arm.rod_mm", 150), "cylinders.arm.rod_mm", "smaller than the bore"),
    ("retracted-eq-stroke", _set("cylinders.boom.retracted_mm", 1120), "cylinders.boom.retracted_mm",
     "shorter than possible"),
    ("retracted-lt-stroke", _set("cylinders.arm.retracted_mm", 900), "cylinders.arm.retracted_mm",
     "shorter than possible"),
    ("max-eq-min", _set("approach.max_reach_m", 3.8), "approach.max_reach_m", "must exceed approach.min_reach_m"),
    ("max-lt-min", _set("approach.max_reach_m", 3.0), "approach.max_reach_m", "must exceed approach.min_reach_m"),
    ("beyond-reach", _set("approach.max_reach_m", 9.3), "approach.max_reach_m", "beyond the fully stretched"),
    ("inside-fold", _many(_set("approach.height_m", 0.0), _set("approach.min_reach_m", 0.4)),
     "approach.min_reach_m", "inside the fully folded"),
    ("boom-stroke-short", _set("cylinders.boom.stroke_mm", 700), "cylinders.boom", "outside the cylinder's"),
    ("arm-retracted-long", _set("cylinders.arm.retracted_mm", 2100), "cylinders.arm", "outside the cylinder's"),
    ("stand-dead-centre", _many(_set("cylinders.stand.rod_x_m", 0.04), _set("cylinders.stand.rod_y_m", 0.0)),
     "cylinders.stand", "dead centre"),
    ("singularity-le-1", _set("modes.singularity_condition", 1.0), "modes.singularity_condition",
     "at least 1"),
    ("limit-missing-cyl", _set("modes.rod_accel_limit_m_s2", {"boom": 0.06, "arm": 0.06}),
     "modes.rod_accel_limit_m_s2.stand", "missing field"),
    ("limit-zero", _set("modes.rod_jerk_limit_m_s3", {"boom": 0.5, "arm": 0.0, "stand": 0.5}),
     "modes.rod_jerk_limit_m_s3.arm", "must be positive"),
]


@pytest.mark.parametrize("mutate, field, fragment", [c[1:] for c in BAD_MACHINES], ids=[c[0] for c in BAD_MACHINES])
def test_bad_machine_data_raises_config_error_naming_file_and_field(mutate, field, fragment):
    data = packaged_data()
    mutate(data)
    with pytest.raises(ConfigError) as info:
        parse_machine(data, "test.toml")
    err = info.value
    assert err.source == "test.toml"
    assert err.field == field
    assert str(err).startswith(f"test.toml: {field}: ")
    assert fragment in str(err)


def test_untouched_packaged_data_parses():
    """The control case of the table above: the mutations, not the fixture, cause the errors."""
    m = parse_machine(packaged_data(), "test.toml")
    assert m.source == "test.toml" and m.branch == (1.0, -1.0, -1.0)


def test_stroke_error_message_gives_the_hinge_range_and_worst_reach():
    data = packaged_data()
    data["cylinders"]["boom"]["stroke_mm"] = 700
    with pytest.raises(ConfigError, match=r"1475-2175 mm \(worst at reach [0-9.]+ m\)"):
        parse_machine(data, "test.toml")


def test_cylinder_entry_not_a_table_names_dotted_field():
    data = packaged_data()
    data["cylinders"]["boom"] = 5
    with pytest.raises(ConfigError) as info:
        parse_machine(data, "test.toml")
    assert info.value.field == "cylinders.boom"


@pytest.mark.parametrize("field", ["diverter_flow_l_min", "valve_deadband_permille"])
def test_negative_hydraulics_values_are_refused(field):
    data = packaged_data()
    data["hydraulics"][field] = -220.0
    with pytest.raises(ConfigError) as info:
        parse_machine(data, "test.toml")
    assert info.value.field == f"hydraulics.{field}"


@pytest.mark.parametrize("line, new, field", [
    ("boom_length_m = 4.86", "boom_length_m = nan", "links.boom_length_m"),
    ("stroke_mm = 1120", "stroke_mm = inf", "cylinders.boom.stroke_mm"),
    ("height_m = -0.56", "height_m = -inf", "approach.height_m"),
])
def test_toml_nan_and_inf_literals_are_refused(tmp_path, line, new, field):
    assert line in PACKAGED_TEXT
    path = tmp_path / "bad.toml"
    path.write_text(PACKAGED_TEXT.replace(line, new, 1), encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_machine(path)
    assert info.value.field == field
    assert str(info.value).startswith(f"{path}: {field}: must be finite")


def test_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as info:
        load_machine(path)
    assert info.value.source == str(path) and info.value.field is None
    assert str(info.value) == f"{path}: no such file"


def test_invalid_toml(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text(PACKAGED_TEXT.replace("[links]", "[links", 1), encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_machine(path)
    assert info.value.source == str(path) and info.value.field is None
    assert str(info.value).startswith(f"{path}: not valid TOML")


def test_unreadable_bytes(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(b"[machine]\nname = \"\xe9\"\n")
    with pytest.raises(ConfigError, match=r"cannot read"):
        load_machine(path)


def test_config_error_is_an_input_error_with_exit_code_2():
    with pytest.raises(ConfigError) as info:
        parse_machine({}, "x.toml")
    assert info.value.exit_code == 2
    assert str(info.value) == "x.toml: links: missing section"
