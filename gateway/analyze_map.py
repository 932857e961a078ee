"""`gateway analyze --map`: the paper's broader parametric study, the whole workspace x CGD speeds x directions.

Every point of a grid over the workspace (reach min..max x the machine file's height band), for each CGD speed
and each direction of steady motion, through the kinematic layer (gateway.kinematics.evaluate_joints: one
formula over all N poses at once, gateway/kinematics/xp.py): rod velocities, accelerations and jerks, flows and
the pump demand against the pump, the unfavourable-mode flags, and the highest safe steady CGD speed (steady rod
accelerations scale with V^2, jerks with V^3, flows with V: the same rule as analyze's flagged sections). The
approach line (the machine file's height, min -> max reach) is evaluated as its own row with analyze's own
sampling, so along it the map is `gateway analyze --speed V --samples NX` (tests/test_analyze_map.py). Operation
time: the horizontal approach at every grid height, at min(V, safe speed) point by point.

The coordinator does not use the map: its per-cycle prediction (one evaluation, about 80 us of the 10 ms cycle)
is at the measured pose with the CGD's actual attitude and any stick direction, which a lookup over x, y and 8
directions would only approximate; the map is the engineer's overview.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .analyze import DIVERTER_SPEED_M_S, format_csv_rows
from .kinematics import CYLINDER_NAMES, Machine, modes, motion
from .kinematics.evaluate import evaluate_joints
from .kinematics.inverse import solve_position
from .kinematics.modes import MODE_COLUMNS, Mode, ModeFlags

DEFAULT_GRID = (100, 60)
DEFAULT_SPEEDS = (0.39, 0.67)
DEFAULT_DIRECTIONS = 8
MAX_POINTS = 5_000_000
"""Upper bound on grid points x speeds x directions (about 1 kB of arrays each)."""


@dataclass(frozen=True)
class MapRequest:
    """What to map: grid size, CGD speeds, directions (evenly from 0 = toward the tree), the diverter."""

    nx: int = DEFAULT_GRID[0]
    ny: int = DEFAULT_GRID[1]
    speeds_m_s: tuple[float, ...] = DEFAULT_SPEEDS
    directions: int = DEFAULT_DIRECTIONS
    diverter: bool | None = None
    """None: on above the paper's no-diverter speed, per speed (as analyze)."""

    def diverter_on(self, speed_m_s: float) -> bool:
        """Whether the diverter adds its flow at this speed."""
        return self.diverter if self.diverter is not None else speed_m_s > DIVERTER_SPEED_M_S + 1e-9


@dataclass(frozen=True)
class Field:
    """The kinematic layer's outputs over points: arrays shaped (speeds, directions, points)."""

    velocity_m_s: np.ndarray
    """(3, S, D, P) rod velocities, boom/arm/stand."""
    acceleration_m_s2: np.ndarray
    jerk_m_s3: np.ndarray
    flow_l_min: np.ndarray
    pump_l_min: np.ndarray
    """(S, D, P) total flow demand."""
    bits: np.ndarray
    """(S, D, P) Mode bit field."""
    by_mode: dict[Mode, np.ndarray]
    """Each mode's flag, (S, D, P)."""
    per_cylinder: dict[tuple[Mode, int], np.ndarray]
    """ROD_ACCEL, ROD_JERK, STROKE_END per cylinder."""
    safe_speed_m_s: np.ndarray
    """(S, D, P) the highest steady CGD speed clear of the speed-scaled flags (accel, jerk, pump)."""
    condition: np.ndarray
    """(P,) Jacobian condition number ((S, P) on the approach line, whose samples differ per speed)."""
    valid: np.ndarray
    """(P,) reachable, not singular, every rod inside its stroke."""
    x_m: np.ndarray
    """(P,) the CGD reach as the kinematic layer has it (forward from the IK angles: analyze's cgd_x_m column;
    (S, P) on the approach line)."""


@dataclass(frozen=True)
class MapResult:
    """The map: the grid, the approach line and the timing."""

    machine: Machine
    request: MapRequest
    x_m: np.ndarray
    """(NX,) grid reach."""
    y_m: np.ndarray
    """(NY,) grid heights."""
    directions_deg: np.ndarray
    speeds_m_s: np.ndarray
    pump_capacity_l_min: np.ndarray
    """(S,) the pump per speed (diverter or not)."""
    grid: Field
    """Points are the grid row-major: index iy * NX + ix."""
    line_x_m: np.ndarray
    """(S, NX) the approach line's reach samples per speed (analyze's sampling of the steady approach)."""
    line: Field
    """Over the line's samples: points are speed-specific, so (S, D, NX) with the speed's own x."""
    approach_time_s: np.ndarray
    """(S, NY) the horizontal approach min -> max reach at each grid height at min(V, safe speed); NaN where
    the row leaves the mechanism's strokes."""
    elapsed_s: float
    """Time of the evaluation (without files)."""
    timing: dict[str, float] = field(default_factory=dict)

    def grid_array(self, a: np.ndarray) -> np.ndarray:
        """(..., P) -> (..., NY, NX)."""
        return a.reshape(*a.shape[:-1], self.y_m.size, self.x_m.size)


def _evaluate(machine: Machine, x: np.ndarray, y: np.ndarray, speeds: np.ndarray, dirs_rad: np.ndarray,
              capacity: np.ndarray) -> Field:
    """The kinematic layer at points (P,) for every speed and direction (steady motion: no acceleration)."""
    joints = solve_position(machine, x, y, strict=False)
    p = x.size
    d = dirs_rad.size
    t1 = np.broadcast_to(joints.theta1, (d, p)).ravel()
    t2 = np.broadcast_to(joints.theta2, (d, p)).ravel()
    outs = []
    for v, cap in zip(speeds, capacity):
        vx = np.repeat(v * np.cos(dirs_rad), p)
        vy = np.repeat(v * np.sin(dirs_rad), p)
        with np.errstate(invalid="ignore", divide="ignore"):
            outs.append(evaluate_joints(machine, t1, t2, vx, vy, pump_capacity_l_min=float(cap),
                                        reachable=np.broadcast_to(joints.reachable, (d, p)).ravel()))
    shape = (speeds.size, d, p)

    def stack(get: Any) -> np.ndarray:
        return np.stack([np.asarray(get(ev), dtype=float) for ev in outs]).reshape(shape)

    vel = np.stack([stack(lambda ev, i=i: ev.cylinders.velocity_m_s[i]) for i in range(3)])
    acc = np.stack([stack(lambda ev, i=i: ev.cylinders.acceleration_m_s2[i]) for i in range(3)])
    jerk = np.stack([stack(lambda ev, i=i: ev.cylinders.jerk_m_s3[i]) for i in range(3)])
    flow = np.stack([stack(lambda ev, i=i: ev.flow_l_min[i]) for i in range(3)])
    pump = stack(lambda ev: ev.pump_flow_l_min)
    flags: list[ModeFlags] = [ev.flags for ev in outs]
    by_mode = {m: np.stack([np.asarray(f.by_mode()[m], dtype=bool) for f in flags]).reshape(shape) for m in Mode}
    per_cyl = {}
    for mode, attr in ((Mode.ROD_ACCEL, "rod_accel"), (Mode.ROD_JERK, "rod_jerk"), (Mode.STROKE_END, "stroke_end")):
        for i in range(3):
            per_cyl[(mode, i)] = np.stack([np.asarray(getattr(f, attr)[i], dtype=bool) for f in flags]).reshape(shape)
    bits = np.stack([np.asarray(f.bits(), dtype=np.int64) for f in flags]).reshape(shape)
    lim = machine.limits
    v = speeds[:, None, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        cand = [v * np.sqrt(lim.rod_accel_limit_m_s2[i] / np.abs(acc[i])) for i in range(3)]
        cand += [v * np.cbrt(lim.rod_jerk_limit_m_s3[i] / np.abs(jerk[i])) for i in range(3)]
        cand.append(v * capacity[:, None, None] / pump)
    safe = np.min(np.stack(cand), axis=0)
    ext = outs[0].extension_m
    inside = np.ones(p, dtype=bool)
    for i, c in enumerate(machine.cylinders):
        e = np.asarray(ext[i], dtype=float).reshape(d, p)[0]
        inside &= (e >= 0.0) & (e <= c.stroke_m)
    singular = np.asarray(outs[0].rates.singular, dtype=bool).reshape(d, p).any(axis=0)
    valid = np.asarray(joints.reachable, dtype=bool) & ~singular & inside
    cond = np.asarray(outs[0].condition, dtype=float).reshape(d, p)[0]
    x_eval = np.asarray(outs[0].x_m, dtype=float).reshape(d, p)[0]
    return Field(vel, acc, jerk, flow, pump, bits, by_mode, per_cyl, safe, cond, valid, x_eval)


def analyze_map(machine: Machine, request: MapRequest = MapRequest()) -> MapResult:
    """Evaluate the workspace grid and the approach line for every speed and direction."""
    if request.nx < 2 or request.ny < 2 or request.directions < 1 or not request.speeds_m_s:
        raise ValueError("the map needs a grid of at least 2 x 2, one direction and one speed")
    a = machine.approach
    lo_y, hi_y = a.min_height_m, a.max_height_m
    if not (math.isfinite(lo_y) and math.isfinite(hi_y)):
        lo_y, hi_y = a.height_m - 1.0, a.height_m + 1.0
    started = time.perf_counter()
    x = np.linspace(a.min_reach_m, a.max_reach_m, request.nx)
    y = np.linspace(lo_y, hi_y, request.ny)
    gx, gy = np.meshgrid(x, y)
    speeds = np.asarray(request.speeds_m_s, dtype=float)
    dirs = np.arange(request.directions) * (2.0 * math.pi / request.directions)
    capacity = np.array([machine.hydraulics.pump_capacity_l_min(request.diverter_on(v)) for v in speeds])
    grid = _evaluate(machine, gx.ravel(), gy.ravel(), speeds, dirs, capacity)
    t_grid = time.perf_counter()
    line_x = np.stack([_line_x(machine, v, request.nx) for v in speeds])
    parts = [_evaluate(machine, line_x[k], np.full(request.nx, a.height_m), speeds[k:k + 1], dirs, capacity[k:k + 1])
             for k in range(speeds.size)]
    line = _concat_speeds(parts)
    elapsed = time.perf_counter() - started
    result = MapResult(machine, request, x, y, np.degrees(dirs), speeds, capacity, grid, line_x, line,
                       _approach_times(grid, x, y, speeds), elapsed,
                       {"grid_s": t_grid - started, "line_s": elapsed - (t_grid - started)})
    return result


def _line_x(machine: Machine, speed_m_s: float, samples: int) -> np.ndarray:
    """The approach line's reach samples exactly as `gateway analyze --speed V --samples N` takes them."""
    a = machine.approach
    path = motion.StraightPath((a.min_reach_m, a.height_m), (a.max_reach_m, a.height_m))
    profile = motion.steady(path.length_m, speed_m_s)
    x, _, *_ = path.sample(profile, motion.sample_times(profile.duration_s, samples))
    return np.asarray(x, dtype=float)


def _concat_speeds(parts: list[Field]) -> Field:
    """One Field from per-speed Fields over the same number of points (speed axis joined)."""
    def cat(get: Any, axis: int) -> np.ndarray:
        return np.concatenate([get(f) for f in parts], axis=axis)

    return Field(cat(lambda f: f.velocity_m_s, 1), cat(lambda f: f.acceleration_m_s2, 1), cat(lambda f: f.jerk_m_s3, 1),
                 cat(lambda f: f.flow_l_min, 1), cat(lambda f: f.pump_l_min, 0), cat(lambda f: f.bits, 0),
                 {m: cat(lambda f, m=m: f.by_mode[m], 0) for m in Mode},
                 {k: cat(lambda f, k=k: f.per_cylinder[k], 0) for k in parts[0].per_cylinder},
                 cat(lambda f: f.safe_speed_m_s, 0), np.stack([f.condition for f in parts]),
                 np.logical_and.reduce([f.valid for f in parts]), np.stack([f.x_m for f in parts]))


def _approach_times(grid: Field, x: np.ndarray, y: np.ndarray, speeds: np.ndarray) -> np.ndarray:
    """(S, NY) time of the horizontal approach at each grid height, moving at min(V, safe speed) (direction 0)."""
    nx, ny = x.size, y.size
    valid = grid.valid.reshape(ny, nx)
    out = np.full((speeds.size, ny), np.nan)
    for k, v in enumerate(speeds):
        speed = np.minimum(v, grid.safe_speed_m_s[k, 0].reshape(ny, nx))
        pace = 1.0 / speed
        seg = 0.5 * (pace[:, 1:] + pace[:, :-1]) * np.diff(x)[None, :]
        t = seg.sum(axis=1)
        out[k] = np.where(valid.all(axis=1), t, np.nan)
    return out


def line_sections(result: MapResult, speed_index: int, direction_index: int = 0) -> list[modes.Section]:
    """Flagged sections along the approach line for one speed and direction, built as analyze builds them."""
    line = result.line
    k, d = speed_index, direction_index
    v = float(result.speeds_m_s[k])
    x = line.x_m[k]
    t = motion.sample_times(float(np.ptp(result.line_x_m[k])) / v, x.size)
    flags = ModeFlags(tuple(line.per_cylinder[(Mode.ROD_ACCEL, i)][k, d] for i in range(3)),
                      tuple(line.per_cylinder[(Mode.ROD_JERK, i)][k, d] for i in range(3)),
                      line.by_mode[Mode.MAX_REACH][k, d], line.by_mode[Mode.MIN_REACH][k, d],
                      tuple(line.per_cylinder[(Mode.STROKE_END, i)][k, d] for i in range(3)),
                      line.by_mode[Mode.PUMP_FLOW][k, d], line.by_mode[Mode.SINGULARITY][k, d],
                      line.by_mode[Mode.VELOCITY_RATIO][k, d])
    return modes.sections(result.machine, flags, t, x, np.full(x.size, v),
                          tuple(line.acceleration_m_s2[i, k, d] for i in range(3)),
                          tuple(line.jerk_m_s3[i, k, d] for i in range(3)), line.pump_l_min[k, d],
                          float(result.pump_capacity_l_min[k]), line.condition[k], steady=True)


def line_safe_speed(result: MapResult, speed_index: int, direction_index: int = 0) -> float | None:
    """The highest safe steady speed along the approach line (analyze's speed_limit_m_s): None if nothing flags."""
    s = float(np.min(result.line.safe_speed_m_s[speed_index, direction_index]))
    return s if s < result.speeds_m_s[speed_index] else None


CSV_COLUMNS: tuple[str, ...] = (
    ("speed_m_s", "diverter", "direction_deg", "x_m", "y_m", "on_approach_line")
    + tuple(f"{n}_{q}" for n in CYLINDER_NAMES for q in ("velocity_m_s", "acceleration_m_s2", "jerk_m_s3",
                                                         "flow_l_min"))
    + ("pump_demand_l_min", "pump_capacity_l_min", "condition_number", "mode_bits")
    + tuple(MODE_COLUMNS[m] for m in Mode) + ("safe_speed_m_s", "pace_s_per_m"))
"""The map CSV's contract: one row per grid point (inside the strokes) x speed x direction, then the approach
line's samples (on_approach_line 1); SI units."""


def _rows(result: MapResult, f: Field, xs: np.ndarray, ys: np.ndarray, on_line: int) -> np.ndarray:
    """(rows, columns) of one Field: xs, ys per point (P,) or per speed (S, P)."""
    s_n, d_n, p = f.pump_l_min.shape
    keep = f.valid
    cols: list[np.ndarray] = []
    sh = (s_n, d_n, p)
    xs_b = np.broadcast_to(xs[:, None, :] if xs.ndim == 2 else xs, sh)
    ys_b = np.broadcast_to(ys[:, None, :] if ys.ndim == 2 else ys, sh)
    cols += [np.broadcast_to(result.speeds_m_s[:, None, None], sh),
             np.broadcast_to(np.array([result.request.diverter_on(v) for v in result.speeds_m_s],
                                      dtype=float)[:, None, None], sh),
             np.broadcast_to(result.directions_deg[None, :, None], sh), xs_b, ys_b, np.full(sh, float(on_line))]
    for i in range(3):
        cols += [f.velocity_m_s[i], f.acceleration_m_s2[i], f.jerk_m_s3[i], f.flow_l_min[i]]
    cols += [f.pump_l_min, np.broadcast_to(result.pump_capacity_l_min[:, None, None], sh),
             np.broadcast_to(f.condition[:, None, :] if f.condition.ndim == 2 else f.condition, sh),
             f.bits.astype(float)]
    cols += [f.by_mode[m].astype(float) for m in Mode]
    speed = np.minimum(result.speeds_m_s[:, None, None], f.safe_speed_m_s)
    cols += [f.safe_speed_m_s, 1.0 / speed]
    table = np.stack([np.asarray(c, dtype=float) for c in cols], axis=-1)
    return table[:, :, keep].reshape(-1, len(CSV_COLUMNS))


def write_csv(result: MapResult, path: str | Path) -> int:
    """Write the CSV_COLUMNS table (grid rows, then the approach line); returns the number of rows."""
    gx, gy = np.meshgrid(result.x_m, result.y_m)
    grid = _rows(result, result.grid, gx.ravel(), gy.ravel(), 0)
    line = _rows(result, result.line, result.line_x_m,
                 np.full_like(result.line_x_m, result.machine.approach.height_m), 1)
    table = np.concatenate([grid, line])
    with open(path, "wb") as out:
        out.write((",".join(CSV_COLUMNS) + "\n").encode())
        for i0 in range(0, table.shape[0], 4096):
            out.write(format_csv_rows(table[i0:i0 + 4096]))
    return int(table.shape[0])


def summary(result: MapResult) -> dict[str, Any]:
    """The map in numbers: grid, timing, the approach line's safe speed and sections, approach times by height."""
    a = result.machine.approach
    valid = result.grid.valid
    out: dict[str, Any] = {
        "machine": result.machine.name, "grid": [int(result.x_m.size), int(result.y_m.size)],
        "reach_m": [float(result.x_m[0]), float(result.x_m[-1])], "height_m": [float(result.y_m[0]), float(result.y_m[-1])],
        "speeds_m_s": result.speeds_m_s.tolist(), "directions_deg": result.directions_deg.tolist(),
        "pump_capacity_l_min": result.pump_capacity_l_min.tolist(),
        "evaluations": int(result.grid.pump_l_min.size + result.line.pump_l_min.size),
        "points_inside_strokes": int(valid.sum()), "elapsed_s": result.elapsed_s, "speeds": {}}
    for k, v in enumerate(result.speeds_m_s):
        safe = result.grid.safe_speed_m_s[k][:, valid]
        secs = line_sections(result, k)
        out["speeds"][f"{v:g}"] = {
            "diverter": result.request.diverter_on(float(v)),
            "approach_line_safe_speed_m_s": line_safe_speed(result, k),
            "approach_line_sections": [s.as_dict() for s in secs],
            "safe_speed_min_m_s_by_direction": dict(zip((f"{d:g}" for d in result.directions_deg),
                                                        np.min(safe, axis=1).tolist())),
            "share_of_workspace_flagged_by_direction": dict(zip((f"{d:g}" for d in result.directions_deg),
                                                               (result.grid.bits[k][:, valid] != 0).mean(axis=1).tolist())),
            "approach_time_s_by_height": {f"{h:.3f}": (None if math.isnan(t) else float(t))
                                          for h, t in zip(result.y_m, result.approach_time_s[k])},
        }
    out["approach_height_m"] = a.height_m
    return out


def format_summary(result: MapResult) -> str:
    """The map's headline figures as text."""
    s = summary(result)
    lines = [f"machine         {s['machine']}",
             f"grid            {s['grid'][0]} x {s['grid'][1]} (reach {s['reach_m'][0]:.2f}-{s['reach_m'][1]:.2f} m, "
             f"height {s['height_m'][0]:.2f}..{s['height_m'][1]:.2f} m), {s['points_inside_strokes']} points inside "
             f"the strokes",
             f"speeds          {', '.join(f'{v:g}' for v in s['speeds_m_s'])} m/s; directions "
             f"{', '.join(f'{d:g}' for d in s['directions_deg'])} deg (0 toward the tree, 90 up)",
             f"evaluations     {s['evaluations']} (grid x speeds x directions, plus the approach line) in "
             f"{s['elapsed_s']:.2f} s", ""]
    for v, d in s["speeds"].items():
        safe = d["approach_line_safe_speed_m_s"]
        lines.append(f"V = {v} m/s (diverter {'on' if d['diverter'] else 'off'}): approach line safe speed "
                     f"{'-' if safe is None else f'{safe:.3f} m/s'}; flagged there: "
                     + (", ".join(f"{x['mode']}{'/' + x['cylinder'] if x['cylinder'] else ''} "
                                  f"{x['from_m']:.2f}-{x['to_m']:.2f} m" for x in d["approach_line_sections"]) or "none"))
        lines.append("  lowest safe speed over the workspace by direction: "
                     + ", ".join(f"{k} deg {val:.3f}" for k, val in d["safe_speed_min_m_s_by_direction"].items()))
        heights = list(d["approach_time_s_by_height"].items())
        shown = heights[:: max(1, len(heights) // 6)]
        lines.append("  approach time min -> max reach at min(V, safe speed), by height: "
                     + ", ".join(f"{h} m {'-' if t is None else f'{t:.2f} s'}" for h, t in shown))
    return "\n".join(lines)


def _panels(fig: Any, n: int) -> tuple[list[Any], Any]:
    """Axes for n directions and one summary panel: a compass for 8 (0 deg right, 90 deg up), else a row."""
    if n == 8:
        gs = fig.add_gridspec(3, 3)
        where = [(1, 2), (0, 2), (0, 1), (0, 0), (1, 0), (2, 0), (2, 1), (2, 2)]
        return [fig.add_subplot(gs[r, c]) for r, c in where], fig.add_subplot(gs[1, 1])
    gs = fig.add_gridspec(1, n + 1)
    return [fig.add_subplot(gs[0, i]) for i in range(n)], fig.add_subplot(gs[0, n])


MAPS = {
    "safe_speed": ("highest safe steady CGD speed, m/s", "min over directions", "viridis"),
    "arm_accel": ("arm-cylinder |rod acceleration|, m/s^2", "max over directions", "magma"),
    "pump": ("flow demand / pump capacity", "max over directions", "cividis"),
}
"""The heat maps: (colour-bar label, the centre panel's reduction, colour map)."""


def _map_values(result: MapResult, kind: str, k: int) -> np.ndarray:
    """(D, NY, NX) the quantity of one heat map for speed k, NaN outside the strokes."""
    g = result.grid
    if kind == "safe_speed":
        z = g.safe_speed_m_s[k]
    elif kind == "arm_accel":
        z = np.abs(g.acceleration_m_s2[1, k])
    else:
        z = g.pump_l_min[k] / result.pump_capacity_l_min[k]
    z = np.where(g.valid[None, :], z, np.nan)
    return result.grid_array(z)


def write_plots(result: MapResult, path: str | Path) -> list[Path]:
    """Heat-map PNGs per map kind and speed (PATH's stem + _<kind>_<speed>.png), the approach line drawn on each."""
    from .errors import require_plotting

    require_plotting("gateway analyze --map --plot")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    base = Path(path)
    a = result.machine.approach
    written = []
    for kind, (label, reduction, cmap) in MAPS.items():
        for k, v in enumerate(result.speeds_m_s):
            z = _map_values(result, kind, k)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)   # points outside the strokes in every direction
                centre = np.nanmin(z, axis=0) if kind == "safe_speed" else np.nanmax(z, axis=0)
            fig = Figure(figsize=(13.0, 10.0), layout="constrained")
            FigureCanvasAgg(fig)
            axes, mid = _panels(fig, z.shape[0])
            vmin, vmax = float(np.nanmin(z)), float(np.nanmax(z))
            if kind == "safe_speed":
                vmax = min(vmax, 2.0 * float(v))
            mesh = None
            for ax, zz, title in [*zip(axes, z, (f"direction {d:g} deg" for d in result.directions_deg)),
                                  (mid, centre, reduction)]:
                mesh = ax.pcolormesh(result.x_m, result.y_m, zz, shading="nearest", cmap=cmap, vmin=vmin, vmax=vmax)
                if kind == "safe_speed":
                    ax.contour(result.x_m, result.y_m, zz, levels=[float(v)], colors="w", linewidths=0.8)
                elif kind == "pump":
                    ax.contour(result.x_m, result.y_m, zz, levels=[1.0], colors="w", linewidths=0.8)
                else:
                    lim = result.machine.limits.rod_accel_limit_m_s2[1]
                    ax.contour(result.x_m, result.y_m, zz, levels=[lim], colors="c", linewidths=0.8)
                ax.plot([a.min_reach_m, a.max_reach_m], [a.height_m, a.height_m], "--", color="r", linewidth=1.2)
                ax.set_title(title, fontsize=9)
                ax.tick_params(labelsize=7)
            mid.set_xlabel("CGD reach x, m", fontsize=8)
            mid.set_ylabel("CGD height y, m", fontsize=8)
            fig.colorbar(mesh, ax=[*axes, mid], shrink=0.6, label=label)
            limit = {"safe_speed": f"white: V = {v:g} m/s", "pump": "white: demand = pump",
                     "arm_accel": "cyan: the arm's acceleration limit"}[kind]
            fig.suptitle(f"{result.machine.name}: {label} at V = {v:g} m/s "
                         f"(diverter {'on' if result.request.diverter_on(float(v)) else 'off'}, pump "
                         f"{result.pump_capacity_l_min[k]:.0f} L/min)\nred dashed: the approach line; {limit}; "
                         "blank: outside the strokes; each panel one direction of steady motion", fontsize=10)
            out = base.with_name(f"{base.stem}_{kind}_{v:g}.png")
            fig.savefig(out, format="png", dpi=90)
            written.append(out)
    return written
