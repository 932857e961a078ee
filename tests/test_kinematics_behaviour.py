"""The kinematic layer's behaviour that its mutants showed untested (issue 18): mixed scalar/array inputs, the
defaults of a steady motion, a measured CGD attitude, the analysis report's sections, the machine file's
fields, defaults and error messages, and the motion laws' argument checks.

Machines are loaded inside the tests (not at import): loading is part of what is checked.
"""

from __future__ import annotations

import copy
import math
import tomllib
from importlib import resources

import numpy as np
import pytest

from gateway.errors import ConfigError, WorkspaceError
from gateway.kinematics import cylinders as cyl
from gateway.kinematics import motion
from gateway.kinematics.evaluate import evaluate_joints, evaluate_path
from gateway.kinematics.geometry import load_machine, parse_machine
from gateway.kinematics.inverse import condition_number, forward, solve_position
from gateway.kinematics.modes import Mode, ModeFlags, sections, spans, velocity_ratio_mismatch
from gateway.kinematics.rates import cgd_velocity, link_rates

T1, T2 = 0.35, -0.45                                                     # a pose in the middle of the approach
T2S = np.array([-0.6, -0.45, -0.3])


def packaged() -> dict:
    return tomllib.loads(resources.files("gateway.kinematics").joinpath("lp19.toml").read_text(encoding="utf-8"))


# --- scalar and array inputs mixed ---------------------------------------------------------------------------------

def per_sample(f, *args_with_array):
    """f evaluated sample by sample (every argument a float) for comparison with one array call."""
    out = []
    for k in range(len(T2S)):
        out.append(f(*[float(a[k]) if isinstance(a, np.ndarray) else a for a in args_with_array]))
    return out


def test_forward_and_inverse_take_a_scalar_with_an_array():
    m = load_machine()
    _, _, x, y = forward(m, T1, T2S)
    for k, ref in enumerate(per_sample(lambda t2: forward(m, T1, t2), T2S)):
        assert (x[k], y[k]) == pytest.approx(ref[2:])
    _, _, x2, _ = forward(m, np.full(3, T1), -0.45)
    assert x2 == pytest.approx(np.full(3, forward(m, T1, -0.45)[2]))
    j = solve_position(m, 6.0, np.array([-0.8, -0.56, 0.2]))
    for k, yk in enumerate((-0.8, -0.56, 0.2)):
        assert j.theta1[k] == pytest.approx(solve_position(m, 6.0, yk).theta1)
    c = condition_number(m, T1, T2S)
    assert c == pytest.approx(per_sample(lambda t2: condition_number(m, T1, t2), T2S))
    c = condition_number(m, np.full(3, T1), -0.45)
    assert c == pytest.approx(np.full(3, condition_number(m, T1, -0.45)))


def test_rates_and_cylinders_take_a_scalar_with_an_array():
    m = load_machine()
    r = link_rates(m, T1, T2S, 0.3, 0.1)
    assert r.omega1 == pytest.approx([x.omega1 for x in per_sample(lambda t2: link_rates(m, T1, t2, 0.3, 0.1), T2S)])
    r = link_rates(m, np.full(3, T1), -0.45, 0.3, 0.1)
    assert r.omega2 == pytest.approx(np.full(3, link_rates(m, T1, -0.45, 0.3, 0.1).omega2))
    v = cgd_velocity(m, T1, T2S, 0.05, -0.02)
    assert v[0] == pytest.approx([a[0] for a in per_sample(lambda t2: cgd_velocity(m, T1, t2, 0.05, -0.02), T2S)])
    v = cgd_velocity(m, np.full(3, T1), -0.45, 0.05, -0.02)
    assert v[1] == pytest.approx(np.full(3, cgd_velocity(m, T1, -0.45, 0.05, -0.02)[1]))
    cgds = np.array([-0.1, 0.0, 0.1])
    for f in (cyl.cylinder_lengths, cyl.lever_arms_m):
        for args in ((np.full(3, T1), -0.45, 0.0), (T1, np.full(3, -0.45), 0.0), (T1, -0.45, cgds)):
            out = f(m, *args)
            for k in range(3):
                ref = f(m, *[float(a[k]) if isinstance(a, np.ndarray) else a for a in args])
                assert [float(np.broadcast_to(o, (3,))[k]) for o in out] == pytest.approx([float(x) for x in ref])
    rates = link_rates(m, T1, -0.45, 0.3, 0.1)
    for args in ((np.full(3, T1), -0.45, 0.0), (T1, np.full(3, -0.45), 0.0), (T1, -0.45, cgds)):
        mo = cyl.cylinder_motion(m, args[0], args[1], rates, (0.3, 0.1, 0, 0, 0, 0), args[2])
        for k in range(3):
            ref = cyl.cylinder_motion(m, *[float(a[k]) if isinstance(a, np.ndarray) else a for a in args[:2]],
                                      rates, (0.3, 0.1, 0, 0, 0, 0),
                                      float(args[2][k]) if isinstance(args[2], np.ndarray) else args[2])
            got = [float(np.broadcast_to(v, (3,))[k]) for v in mo.velocity_m_s]
            assert got == pytest.approx([float(v) for v in ref.velocity_m_s])


def test_evaluate_joints_takes_a_scalar_with_an_array():
    m = load_machine()
    for t1, t2 in ((T1, T2S), (np.full(3, T1), -0.45)):
        ev = evaluate_joints(m, t1, t2, 0.39, 0.0)
        for k in range(3):
            ref = evaluate_joints(m, T1, float(T2S[k]) if isinstance(t2, np.ndarray) else -0.45, 0.39, 0.0)
            assert (ev.x_m[k], ev.y_m[k]) == pytest.approx((ref.x_m, ref.y_m))


@pytest.mark.parametrize("which", range(6))
def test_the_velocity_ratio_rule_takes_one_array_among_scalars(which):
    required = [0.1, -0.05, 0.02]
    measured = [0.1, -0.05, 0.02]
    values = required + measured
    values[which] = np.array([values[which], -values[which]])
    out = velocity_ratio_mismatch(tuple(values[:3]), tuple(values[3:]), math.radians(10), 0.01)
    assert list(out) == [False, True]


# --- a steady motion's defaults, a measured attitude -------------------------------------------------------------

def test_without_acceleration_or_jerk_the_motion_is_steady():
    m = load_machine()
    given = link_rates(m, T1, -0.45, 0.3, 0.1, 0.0, 0.0, 0.0, 0.0)
    default = link_rates(m, T1, -0.45, 0.3, 0.1)
    assert (default.eps1, default.eps2, default.zeta1, default.zeta2) == \
        pytest.approx((given.eps1, given.eps2, given.zeta1, given.zeta2))
    ev = evaluate_joints(m, T1, -0.45, 0.3, 0.1)
    ev0 = evaluate_joints(m, T1, -0.45, 0.3, 0.1, 0.0, 0.0, 0.0, 0.0)
    assert ev.cylinders.jerk_m_s3 == pytest.approx(ev0.cylinders.jerk_m_s3)
    assert ev.valid and ev.joints.reachable
    rates = link_rates(m, T1, -0.45, 0.3, 0.1)
    a = cyl.cylinder_motion(m, T1, -0.45, rates, (0.3, 0.1, 0, 0, 0, 0))
    b = cyl.cylinder_motion(m, T1, -0.45, rates, (0.3, 0.1, 0, 0, 0, 0), None, 0.0, 0.0)
    assert a.velocity_m_s == pytest.approx(b.velocity_m_s)


def test_the_evaluation_is_at_the_cgd_the_joints_put_it():
    m = load_machine()
    for t1, t2 in ((T1, -0.45), (0.6, -0.1), (0.1, -0.9)):
        ev = evaluate_joints(m, t1, t2, 0.39, 0.0)
        _, _, x, y = forward(m, t1, t2)
        assert (ev.x_m, ev.y_m) == pytest.approx((x, y))


def test_a_measured_attitude_and_its_rate_drive_the_stand():
    m = load_machine()
    cgd, w = m.cgd_attitude_rad + 0.2, 0.1
    levers = cyl.lever_arms_m(m, T1, -0.45, cgd)
    assert levers[2] != pytest.approx(cyl.lever_arms_m(m, T1, -0.45)[2])
    r = link_rates(m, T1, -0.45, 0.3, 0.1)
    rods = cyl.rod_velocities_m_s(m, T1, -0.45, r.omega1, r.omega2, cgd, w)
    assert rods[2] == pytest.approx(float(levers[2]) * (w - r.omega2))
    ev = evaluate_joints(m, T1, -0.45, 0.3, 0.1, cgd_rad=cgd, cgd_omega=w)
    assert float(ev.cylinders.velocity_m_s[2]) == pytest.approx(rods[2], rel=1e-9)


def test_a_rod_at_rest_is_rated_for_its_push():
    m = load_machine()
    f = cyl.force_n(m, 20e6, (0.0, 0.1, -0.1))
    c = m.cylinders
    assert f[0] == pytest.approx(20e6 * c[0].piston_area_m2)
    assert f[1] == pytest.approx(20e6 * c[1].piston_area_m2)
    assert f[2] == pytest.approx(-20e6 * c[2].annulus_area_m2)


def test_evaluate_path_passes_the_measured_rods_and_names_a_singular_pose():
    m = load_machine()
    ev = evaluate_path(m, 6.0, -0.56, 0.39, 0.0)
    wrong = tuple(-float(v) for v in ev.cylinders.velocity_m_s)
    flagged = evaluate_path(m, 6.0, -0.56, 0.39, 0.0, measured_rod_velocity_m_s=wrong)
    assert bool(flagged.flags.velocity_ratio) and not bool(ev.flags.velocity_ratio)
    out = evaluate_path(m, np.array([6.0, 20.0]), np.array([-0.56, -0.56]), 0.39, 0.0, strict=False)
    assert list(out.valid) == [True, False] and list(out.joints.reachable) == [True, False]
    stretched = m.boom_length_m + m.arm_length_m - 1e-12
    with pytest.raises(WorkspaceError, match=r"^sample 0: the arm is stretched or folded \(singular pose\); "
                                             r"the link rates are undefined there$"):
        evaluate_path(m, stretched, 0.0, 0.1, 0.0)


def test_each_cylinder_alone_raises_its_per_cylinder_modes():
    no = (False, False, False)
    for c in range(3):
        one = tuple(i == c for i in range(3))
        for field, mode in (("rod_accel", Mode.ROD_ACCEL), ("rod_jerk", Mode.ROD_JERK),
                            ("stroke_end", Mode.STROKE_END)):
            kw = dict(rod_accel=no, rod_jerk=no, max_reach=False, min_reach=False, stroke_end=no, pump_flow=False,
                      singularity=False, velocity_ratio=False)
            kw[field] = one
            flags = ModeFlags(**kw)
            assert bool(flags.by_mode()[mode]) and flags.bits() == int(mode)
            assert isinstance(flags.bits(), int)


def test_spans_of_a_flag_array():
    assert spans(np.array([0, 2, 2, 0, 1])) == [(1, 2), (4, 4)]
    assert spans([True, True, False]) == [(0, 1)]


# --- the analysis report -----------------------------------------------------------------------------------------

def test_each_flagged_span_becomes_a_section_with_its_peak_limit_and_advice():
    m = load_machine()
    lim = m.limits
    n = 6
    t = np.linspace(0.0, 0.5, n)
    disp = np.linspace(5.0, 5.5, n)
    speed = np.array([0.4, 0.4, 0.4, 0.3, 0.4, 0.4])
    f = np.zeros(n, dtype=bool)
    on = np.array([False, True, True, False, False, False])
    late = np.array([False, False, False, False, True, True])
    after = np.array([False, False, False, True, False, False])   # the sample after a span: larger, not flagged
    acc = (np.zeros(n), np.where(on, 0.12, 0.0), np.zeros(n))
    jerk = (np.where(late, 2.0, 0.0), np.zeros(n), np.zeros(n))
    pump = np.where(on, 400.0, 200.0)
    cond = np.where(late, 12.0, 1.5)
    acc[1][after] = 0.5
    pump[after] = 290.0
    flags = ModeFlags(rod_accel=(f, on, f), rod_jerk=(late, f, f), max_reach=late, min_reach=on,
                      stroke_end=(f, f, on), pump_flow=on, singularity=late, velocity_ratio=on)
    out = sections(m, flags, t, disp, speed, acc, jerk, pump, 300.0, cond, steady=True)
    by = {(s.mode, s.cylinder): s for s in out}
    assert len(out) == 8
    assert [s.start_index for s in out] == sorted(s.start_index for s in out)
    a = by[(Mode.ROD_ACCEL, "arm")]
    assert (a.start_index, a.end_index, a.t_start_s, a.t_end_s, a.from_m, a.to_m) == (1, 2, 0.1, 0.2, 5.1, 5.2)
    assert (a.peak, a.limit, a.unit) == (pytest.approx(0.12), lim.rod_accel_limit_m_s2[1], "m/s^2")
    assert a.safe_speed_m_s == pytest.approx(0.4 * math.sqrt(lim.rod_accel_limit_m_s2[1] / 0.12))
    assert a.advice == f"reduce the CGD speed to {a.safe_speed_m_s:.2f} m/s over this section"
    j = by[(Mode.ROD_JERK, "boom")]
    assert (j.start_index, j.end_index, j.peak, j.limit, j.unit) == (4, 5, 2.0, lim.rod_jerk_limit_m_s3[0], "m/s^3")
    assert j.safe_speed_m_s == pytest.approx(0.4 * (lim.rod_jerk_limit_m_s3[0] / 2.0) ** (1 / 3))
    assert j.advice == f"reduce the CGD speed to {j.safe_speed_m_s:.2f} m/s over this section"
    s = by[(Mode.STROKE_END, "stand")]
    assert (s.peak, s.limit, s.unit, s.safe_speed_m_s) == (0.0, lim.stroke_margin_m, "m", None)
    assert s.advice == "the stand cylinder is within 50 mm of its end stop: slow down"
    r = by[(Mode.MAX_REACH, None)]
    assert (r.peak, r.limit, r.unit, r.safe_speed_m_s) == (5.5, m.approach.max_reach_m, "m", None)
    assert r.advice == "decelerate: within 0.30 m of the maximum reach"
    r = by[(Mode.MIN_REACH, None)]
    assert (r.peak, r.limit, r.unit) == (5.2, m.approach.min_reach_m, "m")
    assert r.advice == "decelerate: within 0.30 m of the minimum reach"
    p = by[(Mode.PUMP_FLOW, None)]
    assert (p.peak, p.limit, p.unit) == (400.0, 300.0, "L/min")
    assert p.safe_speed_m_s == pytest.approx(0.4 * 300.0 / 400.0)
    assert p.advice == "the cylinders need 400 L/min, the pump gives 300: reduce the CGD speed to 0.30 m/s or " \
                       "engage the diverter"
    g = by[(Mode.SINGULARITY, None)]
    assert (g.peak, g.limit, g.unit, g.safe_speed_m_s) == (12.0, lim.singularity_condition, "", None)
    assert g.advice == "the arm is nearly stretched or folded: small CGD motions need large cylinder motions"
    v = by[(Mode.VELOCITY_RATIO, None)]
    assert (v.peak, v.limit, v.unit) == (0.0, pytest.approx(10.0), "deg")
    assert v.advice == "the cylinders are out of step with the coordinated ratio: check valves and loads"
    assert a.as_dict() == {"mode": "ROD_ACCEL", "cylinder": "arm", "t_start_s": 0.1, "t_end_s": 0.2, "from_m": 5.1,
                           "to_m": 5.2, "peak": a.peak, "limit": a.limit, "unit": "m/s^2",
                           "safe_speed_m_s": a.safe_speed_m_s, "advice": a.advice}
    transient = sections(m, flags, t, disp, speed, acc, jerk, pump, 300.0, cond, steady=False)
    tby = {(s.mode, s.cylinder): s for s in transient}
    assert tby[(Mode.ROD_ACCEL, "arm")].safe_speed_m_s is None
    assert tby[(Mode.ROD_ACCEL, "arm")].advice == ("use a gentler motion law here: lower acceleration, or an "
                                                   "S-curve with lower jerk")
    assert tby[(Mode.ROD_JERK, "boom")].advice == "limit the jerk of the motion law (S-curve) over this section"


# --- the machine file ---------------------------------------------------------------------------------------------

def test_the_packaged_machine_has_the_files_values():
    m = load_machine()
    d = packaged()
    assert m.name == d["machine"]["name"] and m.source == "<package>/lp19.toml"
    assert m.boom_length_m == d["links"]["boom_length_m"] and m.arm_length_m == d["links"]["arm_length_m"]
    for key in ("height_m", "min_reach_m", "max_reach_m", "min_height_m", "max_height_m"):
        assert getattr(m.approach, key) == d["approach"][key]
    for key in ("pump_flow_l_min", "diverter_flow_l_min", "pressure_mpa", "valve_flow_l_min", "valve_deadband_permille"):
        assert getattr(m.hydraulics, key) == d["hydraulics"][key]
    assert m.hydraulics.pump_capacity_l_min(False) == 300.0 and m.hydraulics.pump_capacity_l_min(True) == 520.0
    for c, name in zip(m.cylinders, ("boom", "arm", "stand")):
        t = d["cylinders"][name]
        assert (c.bore_m, c.rod_m, c.stroke_m, c.retracted_m) == pytest.approx(
            (t["bore_mm"] / 1000, t["rod_mm"] / 1000, t["stroke_mm"] / 1000, t["retracted_mm"] / 1000))
        assert c.base_local_m == (t["base_x_m"], t["base_y_m"]) and c.rod_local_m == (t["rod_x_m"], t["rod_y_m"])
    assert m.areas_m2 == tuple((c.piston_area_m2, c.annulus_area_m2) for c in m.cylinders)
    assert cyl.flow_l_min(m, (0.1, -0.1, 0.0))[0] == pytest.approx(0.1 * m.cylinders[0].piston_area_m2 * 60000)


def test_every_field_of_a_machine_file_is_read():
    d = packaged()
    d["machine"]["name"] = "test rig"
    d["links"]["cgd_attitude_deg"] = -5.0
    d["approach"].update(min_height_m=-1.2, max_height_m=-0.2)
    d["hydraulics"].update(pump_flow_l_min=310.0, diverter_flow_l_min=0.0, pressure_mpa=22.0, valve_flow_l_min=240.0,
                           valve_deadband_permille=0.0)
    d["modes"].update(rod_accel_limit_m_s2=0.07, rod_jerk_limit_m_s3={"boom": 0.4, "arm": 0.5, "stand": 0.6},
                      reach_margin_m=0.25, stroke_margin_mm=40.0, singularity_condition=12.0,
                      velocity_ratio_tolerance_deg=12.0, velocity_ratio_min_speed_m_s=0.02)
    m = parse_machine(d, "rig.toml")
    assert m.name == "test rig" and m.source == "rig.toml"
    assert m.cgd_attitude_rad == pytest.approx(math.radians(-5.0))
    assert (m.approach.min_height_m, m.approach.max_height_m) == (-1.2, -0.2)
    h = m.hydraulics
    assert (h.pump_flow_l_min, h.diverter_flow_l_min, h.pressure_mpa, h.valve_flow_l_min,
            h.valve_deadband_permille) == (310.0, 0.0, 22.0, 240.0, 0.0)
    lim = m.limits
    assert lim.rod_accel_limit_m_s2 == (0.07, 0.07, 0.07) and lim.rod_jerk_limit_m_s3 == (0.4, 0.5, 0.6)
    assert (lim.reach_margin_m, lim.stroke_margin_m, lim.singularity_condition) == (0.25, pytest.approx(0.04), 12.0)
    assert lim.velocity_ratio_tolerance_rad == pytest.approx(math.radians(12.0))
    assert lim.velocity_ratio_min_speed_m_s == 0.02


def test_a_minimal_machine_file_gets_the_documented_defaults():
    d = packaged()
    for section in ("machine", "hydraulics", "modes"):
        del d[section]
    for key in ("min_height_m", "max_height_m"):
        del d["approach"][key]
    m = parse_machine(d, "/some/where/minimal.toml")
    assert m.name == "minimal"
    assert (m.approach.min_height_m, m.approach.max_height_m) == (-math.inf, math.inf)
    h = m.hydraulics
    assert (h.pump_flow_l_min, h.diverter_flow_l_min, h.pressure_mpa, h.valve_flow_l_min,
            h.valve_deadband_permille) == (260.0, 0.0, 20.0, 200.0, 80.0)
    lim = m.limits
    assert lim.rod_accel_limit_m_s2 == (0.05, 0.05, 0.05) and lim.rod_jerk_limit_m_s3 == (0.5, 0.5, 0.5)
    assert (lim.reach_margin_m, lim.stroke_margin_m, lim.singularity_condition) == (0.3, 0.05, 10.0)
    assert lim.velocity_ratio_tolerance_rad == pytest.approx(math.radians(10.0))
    assert lim.velocity_ratio_min_speed_m_s == 0.01


REQUIRED = [("links", "boom_length_m"), ("links", "arm_length_m"), ("links", "cgd_attitude_deg"),
            ("approach", "height_m"), ("approach", "min_reach_m"), ("approach", "max_reach_m")]
OPTIONAL = [("approach", "min_height_m"), ("approach", "max_height_m"), ("hydraulics", "pump_flow_l_min"),
            ("hydraulics", "diverter_flow_l_min"), ("hydraulics", "pressure_mpa"), ("hydraulics", "valve_flow_l_min"),
            ("hydraulics", "valve_deadband_permille"), ("modes", "reach_margin_m"), ("modes", "stroke_margin_mm"),
            ("modes", "singularity_condition"), ("modes", "velocity_ratio_tolerance_deg"),
            ("modes", "velocity_ratio_min_speed_m_s"), ("modes", "rod_accel_limit_m_s2")]


def config_error(d, source="bad.toml") -> ConfigError:
    with pytest.raises(ConfigError) as info:
        parse_machine(d, source)
    assert info.value.source == source
    return info.value


@pytest.mark.parametrize("section, key", REQUIRED)
def test_a_missing_required_field_is_named(section, key):
    d = packaged()
    del d[section][key]
    e = config_error(d)
    assert (e.field, e.problem) == (f"{section}.{key}", "missing field")


@pytest.mark.parametrize("section, key", REQUIRED + OPTIONAL)
def test_a_field_that_is_not_a_number_is_named(section, key):
    d = packaged()
    d[section][key] = "fast"
    e = config_error(d)
    assert (e.field, e.problem) == (f"{section}.{key}", "must be a number, got 'fast'")


@pytest.mark.parametrize("section", ["links", "approach", "cylinders", "machine", "hydraulics", "modes"])
def test_a_section_that_is_not_a_table_is_named(section):
    d = packaged()
    d[section] = 3
    e = config_error(d)
    assert (e.field, e.problem) == (section, "must be a table (a [section])")
    if section in ("links", "approach", "cylinders"):
        del d[section]
        assert (config_error(d).field, config_error(d).problem) == (section, "missing section")


def test_cylinder_fields_are_named_with_their_cylinder():
    d = packaged()
    del d["cylinders"]["arm"]["stroke_mm"]
    e = config_error(d)
    assert (e.field, e.problem) == ("cylinders.arm.stroke_mm", "missing field")
    d = packaged()
    d["cylinders"]["stand"]["rod_mm"] = 150
    e = config_error(d)
    assert e.field == "cylinders.stand.rod_mm"
    assert e.problem == "rod diameter 150 mm must be smaller than the bore 140 mm"
    d = packaged()
    d["cylinders"]["boom"]["retracted_mm"] = 1100
    e = config_error(d)
    assert e.field == "cylinders.boom.retracted_mm"
    assert e.problem == ("retracted length 1100 mm is shorter than possible: a cylinder's closed pin-to-pin length "
                         "must exceed its stroke (1120 mm)")
    d = packaged()
    d["cylinders"]["boom"]["bore_mm"] = 141
    assert parse_machine(d, "x.toml").cylinders[0].bore_m == pytest.approx(0.141)
    d = packaged()
    del d["cylinders"]["stand"]
    assert config_error(d).field == "cylinders.stand"


def test_a_per_cylinder_limit_given_as_one_number_is_checked_as_modes_field():
    d = packaged()
    d["modes"]["rod_jerk_limit_m_s3"] = -1.0
    e = config_error(d)
    assert (e.field, e.problem) == ("modes.rod_jerk_limit_m_s3", "must be positive, got -1")
    d["modes"]["rod_jerk_limit_m_s3"] = {"boom": 0.5, "arm": 0.5}
    assert config_error(d).field == "modes.rod_jerk_limit_m_s3.stand"


def test_a_non_finite_or_non_positive_number_is_refused():
    d = packaged()
    d["links"]["boom_length_m"] = math.inf
    assert config_error(d).problem == "must be finite, got inf"
    d = packaged()
    d["modes"]["reach_margin_m"] = 0.0
    assert config_error(d).problem == "must be positive, got 0"


@pytest.mark.parametrize("low, high, ok", [(-0.56, 0.8, False), (-0.561, 0.8, True), (-1.5, -0.559, True),
                                           (-1.5, -0.56, False)])
def test_the_approach_line_must_lie_strictly_inside_the_height_band(low, high, ok):
    d = packaged()
    d["approach"].update(min_height_m=low, max_height_m=high)
    if ok:
        assert (parse_machine(d, "x.toml").approach.min_height_m, parse_machine(d, "x.toml").approach.max_height_m) \
            == (low, high)
    else:
        e = config_error(d)
        assert e.field == "approach.height_m"
        assert e.problem == f"the approach line (-0.56 m) must lie inside the height band {low:g}..{high:g} m"


@pytest.mark.parametrize("deadband, ok", [(0.0, True), (999.0, True), (1000.0, False), (-1.0, False)])
def test_the_valve_deadband_must_be_in_0_to_1000(deadband, ok):
    d = packaged()
    d["hydraulics"]["valve_deadband_permille"] = deadband
    if ok:
        assert parse_machine(d, "x.toml").hydraulics.valve_deadband_permille == deadband
    else:
        e = config_error(d)
        assert (e.field, e.problem) == ("hydraulics.valve_deadband_permille", f"must be in 0..1000, got {deadband:g}")


def test_a_negative_diverter_flow_is_refused_by_name():
    d = packaged()
    d["hydraulics"]["diverter_flow_l_min"] = -5.0
    e = config_error(d)
    assert (e.field, e.problem) == ("hydraulics.diverter_flow_l_min", "must be zero or positive, got -5")


@pytest.mark.parametrize("condition, ok", [(1.0, False), (1.5, True)])
def test_the_singularity_limit_must_exceed_1(condition, ok):
    d = packaged()
    d["modes"]["singularity_condition"] = condition
    if ok:
        assert parse_machine(d, "x.toml").limits.singularity_condition == condition
    else:
        e = config_error(d)
        assert (e.field, e.problem) == ("modes.singularity_condition",
                                        f"a condition number is at least 1, got {condition:g}")


def test_a_reach_range_the_machine_cannot_cover_is_named():
    d = packaged()
    d["approach"]["max_reach_m"] = 9.3
    e = config_error(d)
    assert e.field == "approach.max_reach_m"
    assert e.problem == ("reach 9.3 m at height -0.56 m is 9.317 m from O1, beyond the fully stretched boom + arm "
                         "(9.230 m)")
    d = packaged()
    d["links"]["arm_length_m"] = 4.2
    d["approach"]["min_reach_m"] = 0.3
    e = config_error(d)
    assert e.field == "approach.min_reach_m"
    assert e.problem == ("reach 0.3 m at height -0.56 m is 0.635 m from O1, inside the fully folded boom - arm "
                         "(0.660 m)")
    d = packaged()
    d["approach"]["max_reach_m"] = 3.7
    d["approach"]["min_reach_m"] = 3.8
    assert config_error(d).field == "approach.max_reach_m"


def test_a_cylinder_too_short_or_too_long_for_the_approach_is_named_with_its_worst_reach():
    d = packaged()
    d["cylinders"]["arm"]["stroke_mm"] = 900
    e = config_error(copy.deepcopy(d))
    assert e.field == "cylinders.arm"
    assert e.problem == ("over the approach 3.8-8 m the hinges are 1991-3004 mm apart, outside the cylinder's "
                         "1800-2700 mm (worst at reach 3.80 m)")
    d = packaged()
    d["cylinders"]["arm"]["retracted_mm"] = 2000
    e = config_error(d)
    assert e.problem == ("over the approach 3.8-8 m the hinges are 1991-3004 mm apart, outside the cylinder's "
                         "2000-3400 mm (worst at reach 8.00 m)")


def test_a_reach_exactly_at_the_stretched_or_folded_arm_is_refused():
    d = packaged()
    d["approach"].update(height_m=0.0, max_reach_m=4.86 + 4.37)
    e = config_error(d)
    assert e.field == "approach.max_reach_m"
    assert e.problem == "reach 9.23 m at height 0 m is 9.230 m from O1, beyond the fully stretched boom + arm (9.230 m)"
    d = packaged()
    d["approach"].update(height_m=0.0, min_reach_m=abs(4.86 - 4.37))
    e = config_error(d)
    assert e.field == "approach.min_reach_m"
    assert e.problem == "reach 0.49 m at height 0 m is 0.490 m from O1, inside the fully folded boom - arm (0.490 m)"


# --- the motion laws' arguments -------------------------------------------------------------------------------------

@pytest.mark.parametrize("call, what", [
    (lambda: motion.trapezoid(-1.0, 0.4, 0.5), "distance"),
    (lambda: motion.scurve(0.0, 0.4, 0.5, 2.0), "distance"),
    (lambda: motion.scurve(1.0, -0.4, 0.5, 2.0), "speed"),
    (lambda: motion.scurve(1.0, 0.4, 0.5, 2.0, decel_m_s2=0.0), "deceleration"),
    (lambda: motion.stop_from(0.0, 1.0, 8.0), "speed"),
    (lambda: motion.stop_from(0.4, -1.0, 8.0), "deceleration"),
    (lambda: motion.stop_from(0.4, 1.0, math.nan), "jerk"),
    (lambda: motion.sample_times(0.0), "duration"),
])
def test_a_motion_law_names_the_argument_that_is_not_positive(call, what):
    with pytest.raises(ValueError, match=f"^{what} must be a positive number, got "):
        call()


def test_a_profile_by_name_says_what_it_is_missing():
    with pytest.raises(ValueError, match="^the trapezoid profile needs an acceleration$"):
        motion.make_profile("trapezoid", 1.0, 0.4)
    with pytest.raises(ValueError, match="^the scurve profile needs an acceleration and a jerk$"):
        motion.make_profile("scurve", 1.0, 0.4, 0.5)
    with pytest.raises(ValueError, match="^give a number of samples or a time step, not both$"):
        motion.sample_times(1.0, samples=3, dt_s=0.1)


def test_two_samples_are_the_start_and_the_end():
    assert list(motion.sample_times(2.0, samples=2)) == [0.0, 2.0]


def test_a_profile_sampled_at_whole_seconds_is_the_same_as_at_floats():
    p = motion.trapezoid(3.0, 0.5, 0.5)
    for a, b in zip(p.sample(np.array([0, 1, 2, 3])), p.sample(np.array([0.0, 1.0, 2.0, 3.0]))):
        assert np.allclose(a, b)
    for a, b in zip(p.sample(2), p.sample(2.0)):
        assert np.allclose(a, b)


def test_a_section_looks_at_its_own_samples_only():
    """The sample after a flagged span holds larger values: the peak and speed are the span's own."""
    m = load_machine()
    n = 5
    t = np.linspace(0.0, 0.4, n)
    disp = np.linspace(5.0, 5.4, n)
    speed = np.array([0.3, 0.3, 0.3, 0.6, 0.3])
    f = np.zeros(n, dtype=bool)
    on = np.array([False, True, True, False, False])
    acc = (np.where(on, 0.09, 0.0) + np.where(~on, 0.5, 0.0) * np.array([0, 0, 0, 1, 0]), np.zeros(n), np.zeros(n))
    jerk = (np.where(on, 0.8, 0.0) + np.array([0, 0, 0, 5.0, 0]), np.zeros(n), np.zeros(n))
    pump = np.where(on, 0.8, 0.0) + np.array([0, 0, 0, 3.0, 0])
    cond = np.where(on, 11.0, 1.5) + np.array([0, 0, 0, 20.0, 0])
    flags = ModeFlags(rod_accel=(on, f, f), rod_jerk=(on, f, f), max_reach=f, min_reach=f, stroke_end=(f, f, f),
                      pump_flow=on, singularity=on, velocity_ratio=f)
    out = {s.mode: s for s in sections(m, flags, t, disp, speed, acc, jerk, pump, 0.5, cond, steady=True)}
    lim = m.limits
    assert out[Mode.ROD_ACCEL].peak == pytest.approx(0.09)
    assert out[Mode.ROD_ACCEL].safe_speed_m_s == pytest.approx(0.3 * math.sqrt(lim.rod_accel_limit_m_s2[0] / 0.09))
    assert out[Mode.ROD_JERK].peak == pytest.approx(0.8)
    assert out[Mode.ROD_JERK].safe_speed_m_s == pytest.approx(0.3 * (lim.rod_jerk_limit_m_s3[0] / 0.8) ** (1 / 3))
    assert out[Mode.PUMP_FLOW].peak == pytest.approx(0.8)
    assert out[Mode.PUMP_FLOW].safe_speed_m_s == pytest.approx(0.6 * 0.5 / 0.8)
    assert out[Mode.SINGULARITY].peak == pytest.approx(11.0)


def test_the_cylinder_lengths_are_the_hinge_distances():
    m = load_machine()
    for t1, t2 in ((T1, -0.45), (0.6, -0.1), (0.1, -0.9)):
        rates = link_rates(m, t1, t2, 0.0, 0.0)
        hinges = cyl.cylinder_motion(m, t1, t2, rates, (0, 0, 0, 0, 0, 0))
        assert [float(v) for v in cyl.cylinder_lengths(m, t1, t2)] == pytest.approx(
            [float(v) for v in hinges.length_m], rel=1e-12)


def test_a_trapezoid_cruises_from_the_instant_its_acceleration_ends():
    p = motion.trapezoid(3.0, 0.5, 0.5)                                    # 1 s ramps, cruise from t = 1 s
    s, v, a, j = p.sample(np.array([1.0]))
    assert float(v[0]) == pytest.approx(0.5) and float(a[0]) == 0.0


def test_a_rod_at_rest_near_its_end_stop_is_not_flagged():
    from gateway.kinematics.modes import detect
    m = load_machine()
    near_end = tuple(c.stroke_m - 0.01 for c in m.cylinders)
    zero = (0.0, 0.0, 0.0)
    flags = detect(m, 6.0, 0.0, near_end, zero, zero, zero, 0.0, 1.0, 300.0)
    assert flags.stroke_end == (False, False, False)
    moving = detect(m, 6.0, 0.0, near_end, (0.01, 0.0, 0.0), zero, zero, 0.0, 1.0, 300.0)
    assert moving.stroke_end == (True, False, False)


def test_the_lever_arms_are_the_rate_of_change_of_the_cylinder_lengths():
    """dL/dq per joint (q: boom angle, arm relative to boom, CGD relative to arm), by central differences."""
    m = load_machine()
    h = 1e-6
    t1, t2, cgd = T1, -0.45, m.cgd_attitude_rad
    levers = cyl.lever_arms_m(m, t1, t2, cgd)
    for i, (d1, d2, dc) in enumerate(((h, 0.0, 0.0), (0.0, h, 0.0), (0.0, 0.0, h))):
        up = cyl.cylinder_lengths(m, t1 + d1, t2 + d1 + d2, cgd + d1 + d2 + dc)[i]
        down = cyl.cylinder_lengths(m, t1 - d1, t2 - d1 - d2, cgd - d1 - d2 - dc)[i]
        assert float(levers[i]) == pytest.approx(float(up - down) / (2 * h), rel=1e-6)


# --- the coverage check's worst reach and the dead centre; the condition number of equal links --------------------

def test_a_cylinder_too_short_at_the_far_end_is_named_with_the_far_reach():
    d = packaged()
    d["cylinders"]["stand"]["stroke_mm"] = 1000                    # the stand's hinges are furthest apart at 8 m
    e = config_error(d)
    assert e.field == "cylinders.stand"
    assert e.problem == ("over the approach 3.8-8 m the hinges are 1859-2942 mm apart, outside the cylinder's "
                         "1700-2700 mm (worst at reach 8.00 m)")


@pytest.mark.parametrize("rod_y_m, retracted_mm, stroke_mm, problem", [
    # the arm cylinder's line swings through its joint B early in the approach: its lever arm changes sign
    (1.64, 3300, 800, "the cylinder's lever arm about its joint falls to 3 mm at reach 4.03 m (dead centre below "
                      "50 mm): move its hinges"),
    # nearly there at the near end: 40.48 mm, printed to the mm
    (1.3207, 3000, 800, "the cylinder's lever arm about its joint falls to 40 mm at reach 3.80 m (dead centre below "
                        "50 mm): move its hinges"),
])
def test_a_cylinder_at_or_near_its_dead_centre_over_the_approach_is_named(rod_y_m, retracted_mm, stroke_mm, problem):
    d = packaged()
    d["cylinders"]["arm"].update(rod_y_m=rod_y_m, retracted_mm=retracted_mm, stroke_mm=stroke_mm)
    e = config_error(d)
    assert (e.field, e.problem) == ("cylinders.arm", problem)


def test_equal_links_at_a_right_angle_are_perfectly_conditioned():
    import dataclasses
    m = dataclasses.replace(load_machine(), arm_length_m=4.86)           # boom = arm
    assert float(condition_number(m, 0.3, 0.3 + math.pi / 2)) == pytest.approx(1.0, abs=1e-9)
    for l2 in (4.86, 4.7):
        m = dataclasses.replace(load_machine(), arm_length_m=l2)
        for q2 in (-math.pi / 2, -1.5, -1.2, -0.6):
            jac = np.array([[-4.86 * math.sin(0.3), -l2 * math.sin(0.3 + q2)],
                            [4.86 * math.cos(0.3), l2 * math.cos(0.3 + q2)]])
            assert float(condition_number(m, 0.3, 0.3 + q2)) == pytest.approx(np.linalg.cond(jac), rel=1e-9)
