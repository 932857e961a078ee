"""Offline engineering analysis of a CGD approach (the paper's first level of use): pure core, small edges.

`analyze(machine, request)` builds the motion law along a straight path, runs the kinematic layer over it
and summarises the result; `write_csv` and `write_plot` are the only functions that touch files. All
quantities are SI inside; the summary reports stroke margins in mm as cylinder data sheets do.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from .errors import WorkspaceError
from .kinematics import CYLINDER_NAMES, Machine, evaluate_path, modes, motion
from .kinematics.evaluate import Evaluation
from .kinematics.modes import MODE_COLUMNS, RECOMMENDATION_OF, Mode, ModeFlags, Section

DEFAULT_SPEED_M_S = 0.39
"""The paper's mode 1, the approach without the diverter."""
DIVERTER_SPEED_M_S = 0.39
"""Above this CGD speed the diverter is on by default (the paper's 0.67 m/s mode is 'with diverter')."""
DEFAULT_SAMPLES = 1001
MAX_SAMPLES = 2_000_000
"""Upper bound on the sample count: the column table takes about 500 bytes per sample."""
EVAL_CHUNK = 16_384
"""Samples per kinematic-layer call: the temporaries then stay in cache (about 1.7x faster than one call of 10^6)."""
CSV_CHUNK_ROWS = 1024
CSV_DECIMALS = 9
"""CSV values are fixed-point with 1e-9 SI resolution (nm, ns, nrad ...), trailing zeros trimmed."""

CYLINDER_COLUMNS: tuple[str, ...] = tuple(f"{n}_cyl" for n in CYLINDER_NAMES)
CYLINDER_SUFFIXES = ("base_x_m", "base_y_m", "rod_x_m", "rod_y_m", "length_m", "extension_m", "velocity_m_s",
                     "acceleration_m_s2", "jerk_m_s3", "flow_l_min")
PATH_COLUMNS = ("time_s", "cgd_displacement_m", "cgd_x_m", "cgd_y_m", "cgd_vx_m_s", "cgd_vy_m_s",
                "cgd_ax_m_s2", "cgd_ay_m_s2", "cgd_jx_m_s3", "cgd_jy_m_s3", "elbow_x_m", "elbow_y_m",
                "boom_angle_rad", "boom_omega_rad_s", "boom_epsilon_rad_s2",
                "arm_angle_rad", "arm_omega_rad_s", "arm_epsilon_rad_s2")
COLUMNS: tuple[str, ...] = (
    PATH_COLUMNS
    + tuple(f"{c}_{s}" for c in CYLINDER_COLUMNS for s in CYLINDER_SUFFIXES)
    + ("pump_flow_l_min", "condition_number", "mode_bits")
    + tuple(MODE_COLUMNS[m] for m in Mode)
)
"""The CSV contract: one row per sample, SI units, these names in this order."""
COLUMN_INDEX: dict[str, int] = {name: i for i, name in enumerate(COLUMNS)}


class RequestError(ValueError):
    """A request the analysis cannot sample (too few or too many samples for its duration)."""


@dataclass(frozen=True)
class Request:
    """What to analyse: a straight CGD path, the motion law along it and how finely to sample it."""

    start_m: tuple[float, float]
    end_m: tuple[float, float]
    speed_m_s: float = DEFAULT_SPEED_M_S
    profile: str = "steady"
    accel_m_s2: float | None = None
    jerk_m_s3: float | None = None
    samples: int | None = None
    dt_s: float | None = None
    diverter: bool | None = None
    """None: on when speed_m_s > DIVERTER_SPEED_M_S."""


def approach_request(machine: Machine, *, from_m: float | None = None, to_m: float | None = None,
                     height_m: float | None = None, **kwargs: Any) -> Request:
    """The horizontal approach of the machine file, with reach limits and height overridable."""
    a = machine.approach
    y = a.height_m if height_m is None else height_m
    x0 = a.min_reach_m if from_m is None else from_m
    x1 = a.max_reach_m if to_m is None else to_m
    return Request(start_m=(x0, y), end_m=(x1, y), **kwargs)


def diverter_on(request: Request) -> bool:
    """Whether the diverter adds its flow: as requested, else on above the paper's no-diverter speed."""
    if request.diverter is not None:
        return request.diverter
    return request.speed_m_s > DIVERTER_SPEED_M_S + 1e-9


@dataclass(frozen=True)
class CylinderSummary:
    """Peaks and stroke use of one cylinder over the path."""

    name: str
    peak_velocity_m_s: float
    peak_acceleration_m_s2: float
    peak_jerk_m_s3: float
    peak_flow_l_min: float
    accel_limit_m_s2: float
    min_extension_mm: float
    max_extension_mm: float
    stroke_mm: float
    margin_retracted_mm: float
    margin_extended_mm: float


@dataclass(frozen=True)
class ArmAccelPeak:
    """Where the arm cylinder's |rod acceleration| peaks, compared with its value mid-way along the path."""

    value_m_s2: float
    displacement_m: float
    reach_m: float
    height_m: float
    fraction_of_path: float
    mid_value_m_s2: float
    ratio_to_mid: float | None


@dataclass(frozen=True)
class Summary:
    """The analysis in numbers; as_dict() is the JSON form.

    Sections carry the kinematic layer's Section fields: from_m/to_m and peak/limit of the reach modes are
    CGD reach x (the paper's 'displacement', 3.8-8.0 m); displacement_from_m/_to_m run along the path.
    """

    machine_name: str
    machine_file: str
    profile: str
    speed_m_s: float
    accel_m_s2: float | None
    jerk_m_s3: float | None
    start_m: tuple[float, float]
    end_m: tuple[float, float]
    path_length_m: float
    samples: int
    dt_s: float
    diverter: bool
    pump_capacity_l_min: float
    operation_time_s: float
    peak_cgd_speed_m_s: float
    peak_cgd_accel_m_s2: float
    cylinders: tuple[CylinderSummary, ...]
    peak_pump_flow_l_min: float
    arm_accel_peak: ArmAccelPeak
    velocity_linearity_r2: dict[str, float] | None
    sections: tuple[dict[str, Any], ...]
    recommendations: tuple[str, ...]
    speed_limit_m_s: float | None
    """Steady profile: the highest CGD speed that clears every speed-scaled flag, if any was raised."""

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly form (tuples become lists, nested dataclasses dicts)."""
        return asdict(self)


@dataclass(frozen=True)
class Analysis:
    """The sampled path as a column table (len(COLUMNS), N), its flags and flagged sections, and the summary."""

    request: Request
    machine: Machine
    profile: motion.Profile
    data: np.ndarray
    flags: ModeFlags
    sections: tuple[Section, ...]
    summary: Summary

    def column(self, name: str) -> np.ndarray:
        """One CSV column by name (a view into the table)."""
        return self.data[COLUMN_INDEX[name]]


def analyze(machine: Machine, request: Request) -> Analysis:
    """Sample the motion law along the path, evaluate the kinematic layer and summarise it."""
    path = motion.StraightPath(request.start_m, request.end_m)
    profile = motion.make_profile(request.profile, path.length_m, request.speed_m_s, request.accel_m_s2,
                                  request.jerk_m_s3)
    if request.dt_s is not None and not 1.0 <= profile.duration_s / request.dt_s < MAX_SAMPLES:
        raise RequestError(f"a time step of {request.dt_s:g} s over the {profile.duration_s:.3f} s operation gives "
                           f"{math.floor(profile.duration_s / request.dt_s) + 1} samples; 2 to {MAX_SAMPLES} "
                           "are supported")
    t = motion.sample_times(profile.duration_s, request.samples, request.dt_s)
    if not 2 <= t.size <= MAX_SAMPLES:
        raise RequestError(f"{t.size} samples requested; 2 to {MAX_SAMPLES} are supported")
    diverter = diverter_on(request)
    cap = machine.hydraulics.pump_capacity_l_min(diverter)
    data, flags = _evaluate(machine, path, profile, t, cap)
    _check_strokes(machine, data)
    speed = np.hypot(_col(data, "cgd_vx_m_s"), _col(data, "cgd_vy_m_s"))
    accel, jerk = (tuple(_col(data, f"{c}_{s}") for c in CYLINDER_COLUMNS) for s in ("acceleration_m_s2", "jerk_m_s3"))
    secs = tuple(modes.sections(machine, flags, t, _col(data, "cgd_x_m"), speed, accel, jerk,
                                _col(data, "pump_flow_l_min"), cap, _col(data, "condition_number"),
                                steady=(profile.name == "steady")))
    summary = summarise(machine, request, profile, data, secs, diverter, cap)
    return Analysis(request, machine, profile, data, flags, secs, summary)


def _col(data: np.ndarray, name: str) -> np.ndarray:
    return data[COLUMN_INDEX[name]]


def _evaluate(machine: Machine, path: motion.StraightPath, profile: motion.Profile, t: np.ndarray,
              cap: float) -> tuple[np.ndarray, ModeFlags]:
    """Run the kinematic layer chunk by chunk, filling the column table; returns it and the joined flags."""
    n = t.size
    data = np.empty((len(COLUMNS), n))
    parts: list[ModeFlags] = []
    ux, uy = path.direction
    for i0 in range(0, n, EVAL_CHUNK):
        i1 = min(i0 + EVAL_CHUNK, n)
        tc = t[i0:i1]
        x, y, vx, vy, ax, ay, jx, jy = path.sample(profile, tc)
        ev = evaluate_path(machine, x, y, vx, vy, ax, ay, jx, jy, strict=False, pump_capacity_l_min=cap)
        if not np.all(ev.valid):
            _refuse(machine, path, ev, tc, x, y, i0)
        disp = (x - path.start[0]) * ux + (y - path.start[1]) * uy
        for k, value in enumerate(_row_values(ev, tc, disp)):
            data[k, i0:i1] = value
        parts.append(ev.flags)
    return data, _join_flags(parts)


def _row_values(ev: Evaluation, t: np.ndarray, disp: np.ndarray) -> list[Any]:
    """One chunk's values in COLUMNS order."""
    cm = ev.cylinders
    out: list[Any] = [t, disp, ev.x_m, ev.y_m, ev.vx_m_s, ev.vy_m_s, ev.ax_m_s2, ev.ay_m_s2, ev.jx_m_s3,
                      ev.jy_m_s3, ev.elbow_x_m, ev.elbow_y_m, ev.joints.theta1, ev.rates.omega1, ev.rates.eps1,
                      ev.joints.theta2, ev.rates.omega2, ev.rates.eps2]
    for i in range(3):
        out += [cm.base_x_m[i], cm.base_y_m[i], cm.rod_x_m[i], cm.rod_y_m[i], cm.length_m[i], ev.extension_m[i],
                cm.velocity_m_s[i], cm.acceleration_m_s2[i], cm.jerk_m_s3[i], ev.flow_l_min[i]]
    by_mode = ev.flags.by_mode()
    out += [ev.pump_flow_l_min, ev.condition, ev.flags.bits()]
    out += [by_mode[m] for m in Mode]
    return out


def _refuse(machine: Machine, path: motion.StraightPath, ev: Evaluation, t: np.ndarray, x: np.ndarray,
            y: np.ndarray, offset: int) -> None:
    """Raise WorkspaceError for the first sample of a chunk the mechanism cannot realise."""
    k = int(np.flatnonzero(~np.asarray(ev.valid))[0])
    l1, l2 = machine.boom_length_m, machine.arm_length_m
    if not np.ravel(ev.joints.reachable)[k]:
        what = f"outside the workspace {abs(l1 - l2):.3f}..{l1 + l2:.3f} m from O1"
    else:
        what = "at a singular pose (arm stretched or folded)"
    raise WorkspaceError(f"the path {_xy(path.start)} -> {_xy(path.end)} m leaves the workspace: at sample "
                         f"{offset + k} (t = {t[k]:.3f} s) the CGD at ({x[k]:.3f}, {y[k]:.3f}) m is {what}")


def _join_flags(parts: list[ModeFlags]) -> ModeFlags:
    """Concatenate per-chunk ModeFlags (per-cylinder fields are 3-tuples) into one over all samples."""
    def join(values: list[Any]) -> Any:
        if isinstance(values[0], tuple):
            return tuple(join([v[i] for v in values]) for i in range(len(values[0])))
        return np.concatenate([np.atleast_1d(v) for v in values])
    return ModeFlags(*(join([getattr(p, f.name) for p in parts]) for f in fields(ModeFlags)))


def _check_strokes(machine: Machine, data: np.ndarray) -> None:
    """Refuse a path that needs a cylinder beyond its end stops: the mechanism cannot follow it."""
    x = data[COLUMN_INDEX["cgd_x_m"]]
    y = data[COLUMN_INDEX["cgd_y_m"]]
    for c, cyl in zip(CYLINDER_COLUMNS, machine.cylinders):
        ext = data[COLUMN_INDEX[f"{c}_extension_m"]]
        i = int(np.argmin(ext)) if ext.min() < 0.0 else int(np.argmax(ext))
        if ext[i] < 0.0 or ext[i] > cyl.stroke_m:
            raise WorkspaceError(
                f"the {cyl.name} cylinder would need an extension of {ext[i] * 1000:.0f} mm at CGD "
                f"({x[i]:.3f}, {y[i]:.3f}) m, outside its 0-{cyl.stroke_m * 1000:.0f} mm stroke")


def _xy(p: tuple[float, float]) -> str:
    return f"({p[0]:g}, {p[1]:g})"


def r_squared(x: np.ndarray, y: np.ndarray) -> float:
    """Coefficient of determination of the least-squares straight line y ~ a x + b (1.0 for a constant y)."""
    xc = x - x.mean()
    yc = y - y.mean()
    sxx = float(xc @ xc)
    syy = float(yc @ yc)
    if syy <= 1e-30 * max(1.0, float(y @ y)) or sxx == 0.0:
        return 1.0
    sxy = float(xc @ yc)
    return sxy * sxy / (sxx * syy)


def summarise(machine: Machine, request: Request, profile: motion.Profile, data: np.ndarray,
              secs: tuple[Section, ...], diverter: bool, cap: float) -> Summary:
    """Reduce the column table and the sections to the numbers an engineer reads first."""
    def col(name: str) -> np.ndarray:
        return _col(data, name)

    t, disp, x, y = col("time_s"), col("cgd_displacement_m"), col("cgd_x_m"), col("cgd_y_m")
    length = math.hypot(request.end_m[0] - request.start_m[0], request.end_m[1] - request.start_m[1])
    cyls = []
    for i, (c, cyl) in enumerate(zip(CYLINDER_COLUMNS, machine.cylinders)):
        ext = col(f"{c}_extension_m")
        lo, hi = float(ext.min()), float(ext.max())
        cyls.append(CylinderSummary(
            name=cyl.name,
            peak_velocity_m_s=_peak(col(f"{c}_velocity_m_s")),
            peak_acceleration_m_s2=_peak(col(f"{c}_acceleration_m_s2")),
            peak_jerk_m_s3=_peak(col(f"{c}_jerk_m_s3")),
            peak_flow_l_min=_peak(col(f"{c}_flow_l_min")),
            accel_limit_m_s2=machine.limits.rod_accel_limit_m_s2[i],
            min_extension_mm=lo * 1000.0, max_extension_mm=hi * 1000.0, stroke_mm=cyl.stroke_m * 1000.0,
            margin_retracted_mm=lo * 1000.0, margin_extended_mm=(cyl.stroke_m - hi) * 1000.0))
    arm_acc = np.abs(col("arm_cyl_acceleration_m_s2"))
    k = int(np.argmax(arm_acc))
    mid = float(arm_acc[int(np.argmin(np.abs(disp - 0.5 * length)))])
    arm_peak = ArmAccelPeak(
        value_m_s2=float(arm_acc[k]), displacement_m=float(disp[k]), reach_m=float(x[k]), height_m=float(y[k]),
        fraction_of_path=float(disp[k] / length), mid_value_m_s2=mid,
        ratio_to_mid=float(arm_acc[k] / mid) if mid > 0.0 else None)
    steady = profile.name == "steady"
    linearity = ({n: r_squared(disp, col(f"{n}_cyl_velocity_m_s")) for n in ("boom", "arm")} if steady else None)
    sec_dicts = tuple(_section_dict(s, x, disp) for s in secs)
    safe = [s.safe_speed_m_s for s in secs if s.safe_speed_m_s is not None]
    return Summary(
        machine_name=machine.name, machine_file=machine.source, profile=profile.name,
        speed_m_s=request.speed_m_s,
        accel_m_s2=request.accel_m_s2 if profile.name != "steady" else None,
        jerk_m_s3=request.jerk_m_s3 if profile.name == "scurve" else None,
        start_m=tuple(request.start_m), end_m=tuple(request.end_m), path_length_m=length,  # type: ignore[arg-type]
        samples=int(t.size), dt_s=float(t[1] - t[0]), diverter=diverter, pump_capacity_l_min=cap,
        operation_time_s=profile.duration_s,
        peak_cgd_speed_m_s=_peak(np.hypot(col("cgd_vx_m_s"), col("cgd_vy_m_s"))),
        peak_cgd_accel_m_s2=_peak(np.hypot(col("cgd_ax_m_s2"), col("cgd_ay_m_s2"))),
        cylinders=tuple(cyls), peak_pump_flow_l_min=_peak(col("pump_flow_l_min")), arm_accel_peak=arm_peak,
        velocity_linearity_r2=linearity, sections=sec_dicts, recommendations=_recommendations(secs, x),
        speed_limit_m_s=min(safe) if safe and steady else None)


def _peak(values: np.ndarray) -> float:
    return float(np.max(np.abs(values)))


def _section_dict(s: Section, x: np.ndarray, disp: np.ndarray) -> dict[str, Any]:
    """Section.as_dict() plus the span along the path and the cab recommendation code's name."""
    d = s.as_dict()
    d.update(displacement_from_m=float(disp[s.start_index]), displacement_to_m=float(disp[s.end_index]),
             reach_from_m=float(x[s.start_index]), reach_to_m=float(x[s.end_index]),
             recommendation=RECOMMENDATION_OF[s.mode].name)
    return d


def _recommendations(secs: tuple[Section, ...], x: np.ndarray) -> tuple[str, ...]:
    """One line per flagged section, most urgent mode first, duplicates dropped."""
    order = {m: i for i, m in enumerate(modes.PRIORITY)}
    lines: list[str] = []
    for s in sorted(secs, key=lambda s: (order[s.mode], s.start_index)):
        who = f"{s.cylinder} cylinder, " if s.cylinder else ""
        line = f"{s.mode.name} ({who}reach {x[s.start_index]:.2f}-{x[s.end_index]:.2f} m): {s.advice}"
        if line not in lines:
            lines.append(line)
    return tuple(lines)


def format_summary(s: Summary) -> str:
    """The summary as an aligned, readable text table."""
    if s.start_m[1] == s.end_m[1]:
        path = (f"horizontal, y = {s.start_m[1]:.3f} m, reach {s.start_m[0]:.3f} -> {s.end_m[0]:.3f} m "
                f"({s.path_length_m:.3f} m)")
    else:
        path = (f"straight, ({s.start_m[0]:.3f}, {s.start_m[1]:.3f}) -> ({s.end_m[0]:.3f}, {s.end_m[1]:.3f}) m "
                f"({s.path_length_m:.3f} m)")
    law = f"{s.profile}, V = {s.speed_m_s:.3f} m/s"
    if s.accel_m_s2 is not None:
        law += f", a = {s.accel_m_s2:g} m/s^2"
    if s.jerk_m_s3 is not None:
        law += f", j = {s.jerk_m_s3:g} m/s^3"
    usage = 100.0 * s.peak_pump_flow_l_min / s.pump_capacity_l_min
    lines = [
        f"machine         {s.machine_name}  [{s.machine_file}]",
        f"path            {path}",
        f"profile         {law}",
        f"samples         {s.samples} (dt = {s.dt_s * 1000:.3f} ms)",
        f"pump            {s.pump_capacity_l_min:.0f} L/min (diverter {'on' if s.diverter else 'off'})",
        f"operation time  {s.operation_time_s:.3f} s",
        f"peak CGD        {s.peak_cgd_speed_m_s:.3f} m/s, {s.peak_cgd_accel_m_s2:.3f} m/s^2",
        "",
        f"{'cylinder':<9}{'|v| m/s':>9}{'|a| m/s^2':>11}{'a limit':>9}{'|j| m/s^3':>11}{'|Q| L/min':>11}"
        f"{'ext min mm':>12}{'ext max mm':>12}{'stroke mm':>11}{'margin in':>11}{'margin out':>12}",
    ]
    for c in s.cylinders:
        lines.append(f"{c.name:<9}{c.peak_velocity_m_s:>9.4f}{c.peak_acceleration_m_s2:>11.4f}"
                     f"{c.accel_limit_m_s2:>9.3f}{c.peak_jerk_m_s3:>11.4f}{c.peak_flow_l_min:>11.1f}"
                     f"{c.min_extension_mm:>12.0f}{c.max_extension_mm:>12.0f}{c.stroke_mm:>11.0f}"
                     f"{c.margin_retracted_mm:>11.0f}{c.margin_extended_mm:>12.0f}")
    lines.append(f"{'pump':<9}{'':>40}{s.peak_pump_flow_l_min:>11.1f}   ({usage:.0f} % of {s.pump_capacity_l_min:.0f})")
    p = s.arm_accel_peak
    ratio = f"{p.ratio_to_mid:.2f}x" if p.ratio_to_mid is not None else "n/a"
    lines += ["", f"arm cylinder |a| peaks at {p.value_m_s2:.4f} m/s^2 at displacement {p.displacement_m:.3f} m "
              f"(reach {p.reach_m:.3f} m, {100 * p.fraction_of_path:.0f} % of the path): {ratio} the mid-range "
              f"{p.mid_value_m_s2:.4f} m/s^2"]
    if s.velocity_linearity_r2 is not None:
        r2 = ", ".join(f"{k} {v:.4f}" for k, v in s.velocity_linearity_r2.items())
        lines.append(f"rod velocity vs displacement, straight-line fit R^2: {r2}")
    lines.append("")
    if not s.sections:
        lines.append("flagged sections: none")
    else:
        lines.append("flagged sections")
        lines.append(f"  {'mode':<15}{'cylinder':<9}{'reach m':>15}{'time s':>15}{'peak':>10}{'limit':>9}  "
                     f"{'unit':<6}{'safe V':>7}")
        for d in s.sections:
            safe = f"{d['safe_speed_m_s']:.3f}" if d["safe_speed_m_s"] is not None else "-"
            lines.append(f"  {d['mode']:<15}{d['cylinder'] or '-':<9}"
                         f"{d['reach_from_m']:>7.3f}-{d['reach_to_m']:<7.3f}"
                         f"{d['t_start_s']:>7.2f}-{d['t_end_s']:<7.2f}{d['peak']:>10.4g}{d['limit']:>9.4g}  "
                         f"{d['unit']:<6}{safe:>7}")
    if s.recommendations:
        lines += ["", "recommendations"] + [f"  - {r}" for r in s.recommendations]
    if s.speed_limit_m_s is not None:
        lines.append(f"  - highest steady CGD speed clear of the speed-scaled flags: {s.speed_limit_m_s:.3f} m/s")
    return "\n".join(lines)


def format_csv_rows(block: np.ndarray) -> bytes:
    """Rows (r, k) as CSV text: fixed-point, CSV_DECIMALS decimals, trailing zeros trimmed ('1', '-0.25').

    Vectorised: the digits of every value are computed as uint8 planes and the unused ones masked out,
    about 5x faster than np.savetxt. Values at or beyond 2e9 (or non-finite) fall back to '%.17g'.
    """
    r, k = block.shape
    v = block.ravel()
    a = np.abs(v)
    if v.size == 0:
        return b""
    if not np.isfinite(a).all() or a.max() >= 2e9:
        row = ",".join(["%.17g"] * k) + "\n"
        return ((row * r) % tuple(v.tolist())).encode()
    ip = np.floor(a)
    scale = 10**CSV_DECIMALS
    fp = np.rint((a - ip) * scale).astype(np.int32)
    carry = fp >= scale
    ipi = ip.astype(np.int32) + carry
    fp[carry] = 0
    neg = (v < 0.0) & ((ipi > 0) | (fp > 0))
    ni = len(str(int(ipi.max())))
    width = 1 + ni + 1 + CSV_DECIMALS + 1
    buf = np.empty((v.size, width), dtype=np.uint8)
    keep = np.empty((v.size, width), dtype=bool)
    digits, tail = fp, np.zeros(v.size, dtype=bool)
    for j in range(width - 2, ni + 1, -1):
        q = digits // 10
        d = digits - q * 10
        buf[:, j] = d + 48
        tail |= d != 0
        keep[:, j] = tail
        digits = q
    buf[:, ni + 1] = ord(".")
    keep[:, ni + 1] = tail
    digits = ipi
    for j in range(ni, 0, -1):
        q = digits // 10
        buf[:, j] = digits - q * 10 + 48
        keep[:, j] = digits != 0
        digits = q
    keep[:, ni] = True
    buf[:, 0] = ord("-")
    keep[:, 0] = neg
    buf[:, -1] = ord(",")
    buf.reshape(r, k, width)[:, -1, -1] = ord("\n")
    keep[:, -1] = True
    return buf[keep].tobytes()


def write_csv_stream(analysis: Analysis, out: BinaryIO) -> int:
    """Header and one row per sample to a binary stream; returns the number of rows."""
    out.write((",".join(COLUMNS) + "\n").encode())
    data = analysis.data
    n = data.shape[1]
    for i0 in range(0, n, CSV_CHUNK_ROWS):
        out.write(format_csv_rows(data[:, i0:i0 + CSV_CHUNK_ROWS].T))
    return n


def write_csv(analysis: Analysis, path: str | Path) -> int:
    """Write the CSV contract (COLUMNS) to a file; returns the number of rows."""
    with open(path, "wb") as f:
        return write_csv_stream(analysis, f)


PLOT_POINTS = 4000
"""Samples drawn per curve: enough for smooth curves, cheap for 10^6-sample analyses."""
COLOURS = {"boom": "tab:green", "arm": "tab:blue", "stand": "tab:gray"}
"""The paper's figures: green the boom cylinder rod, blue the arm cylinder rod."""


def write_plot(analysis: Analysis, path: str | Path) -> None:
    """PNG of rod velocities, rod accelerations and pump flow against CGD displacement (the paper's Fig. 3-5),
    flagged sections shaded and labelled. Uses the Agg canvas directly, leaving pyplot's state alone."""
    from .errors import require_plotting

    require_plotting("gateway analyze --plot")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    s = analysis.summary
    step = max(1, analysis.data.shape[1] // PLOT_POINTS)
    sl = slice(None, None, step)
    disp = analysis.column("cgd_displacement_m")
    xs = np.append(disp[sl], disp[-1])

    def curve(name: str) -> np.ndarray:
        c = analysis.column(name)
        return np.append(c[sl], c[-1])

    fig = Figure(figsize=(9.0, 9.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax_v, ax_a, ax_q = fig.subplots(3, 1, sharex=True)
    for n in CYLINDER_NAMES:
        style = "--" if n == "stand" else "-"
        ax_v.plot(xs, curve(f"{n}_cyl_velocity_m_s"), style, color=COLOURS[n], label=f"{n} cylinder rod")
        ax_a.plot(xs, curve(f"{n}_cyl_acceleration_m_s2"), style, color=COLOURS[n], label=f"{n} cylinder rod")
    lim = analysis.machine.limits.rod_accel_limit_m_s2
    for i, n in enumerate(("boom", "arm")):
        for sign in (1.0, -1.0):
            ax_a.axhline(sign * lim[i], color=COLOURS[n], linewidth=0.8, linestyle=":",
                         label=f"{n} rod acceleration limit" if sign > 0 else None)
    ax_q.plot(xs, curve("pump_flow_l_min"), color="tab:red", label="total cylinder flow")
    ax_q.axhline(s.pump_capacity_l_min, color="k", linewidth=0.8, linestyle=":",
                 label=f"pump capacity ({'with' if s.diverter else 'without'} diverter)")
    ax_v.set_ylabel("rod velocity, m/s")
    ax_a.set_ylabel("rod acceleration, m/s$^2$")
    ax_q.set_ylabel("flow, L/min")
    ax_q.set_xlabel(f"CGD displacement from ({s.start_m[0]:g}, {s.start_m[1]:g}) m, m")
    for ax in (ax_v, ax_a, ax_q):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    _shade_sections(analysis, (ax_v, ax_a, ax_q))
    fig.suptitle(f"{s.machine_name}: {s.profile} approach, V = {s.speed_m_s:g} m/s, "
                 f"operation time {s.operation_time_s:.2f} s", fontsize=10)
    fig.savefig(path, format="png", dpi=110)


def _shade_sections(analysis: Analysis, axes: tuple[Any, ...]) -> None:
    """Shade every flagged section on each panel, number it on the top panel, and list it in a figure legend."""
    from matplotlib.patches import Patch

    palette = ("tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")
    colour_of: dict[str, str] = {}
    handles = []
    for k, d in enumerate(analysis.summary.sections, start=1):
        colour = colour_of.setdefault(d["mode"], palette[len(colour_of) % len(palette)])
        x0, x1 = d["displacement_from_m"], d["displacement_to_m"]
        for ax in axes:
            ax.axvspan(x0, x1, color=colour, alpha=0.15, linewidth=0)
        axes[0].annotate(str(k), xy=(x0, 0.97 - 0.07 * ((k - 1) % 5)), xycoords=("data", "axes fraction"),
                         xytext=(2, 0), textcoords="offset points", ha="left", va="top", fontsize=8,
                         color=colour, fontweight="bold")
        who = f" ({d['cylinder']})" if d["cylinder"] else ""
        safe = f", safe V {d['safe_speed_m_s']:.2f} m/s" if d["safe_speed_m_s"] is not None else ""
        handles.append(Patch(color=colour, alpha=0.3,
                             label=f"{k}: {d['mode']}{who}, displacement {x0:.2f}-{x1:.2f} m{safe}"))
    if handles:
        axes[0].figure.legend(handles=handles, loc="outside lower center", ncols=2, fontsize=8,
                              title="flagged sections", title_fontsize=8)
