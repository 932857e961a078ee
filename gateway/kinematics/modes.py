"""Block 5, unfavourable modes: per-sample flags from the kinematic outputs, flagged sections, recommendations.

Each rule is a threshold from the machine file's [modes] section (ModeLimits). Limits that only matter when
moving toward them (reach, stroke ends) are direction-aware: moving away from a limit is never flagged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any

import numpy as np

from .geometry import CYLINDER_NAMES, Machine
from .xp import namespace


class Mode(IntFlag):
    """Unfavourable-mode flags; the bit values are the ones the gateway puts on the bus."""

    ROD_ACCEL = 1
    ROD_JERK = 2
    MAX_REACH = 4
    MIN_REACH = 8
    STROKE_END = 16
    PUMP_FLOW = 32
    SINGULARITY = 64
    VELOCITY_RATIO = 128


MODE_COLUMNS: dict[Mode, str] = {m: f"flag_{m.name.lower()}" for m in Mode}


class Recommendation(IntEnum):
    """What the cab display shows; the values are the bus codes of the gateway status message."""

    NONE = 0
    REDUCE_SPEED = 1
    APPROACHING_MAX_REACH = 2
    APPROACHING_MIN_REACH = 3
    STROKE_END = 4
    PUMP_FLOW_LIMIT = 5
    NEAR_SINGULARITY = 6
    CYLINDERS_OUT_OF_STEP = 7
    RELEASE_TO_NEUTRAL = 8
    PRESS_ENABLE = 9
    FAULT = 10


RECOMMENDATION_OF: dict[Mode, Recommendation] = {
    Mode.ROD_ACCEL: Recommendation.REDUCE_SPEED,
    Mode.ROD_JERK: Recommendation.REDUCE_SPEED,
    Mode.MAX_REACH: Recommendation.APPROACHING_MAX_REACH,
    Mode.MIN_REACH: Recommendation.APPROACHING_MIN_REACH,
    Mode.STROKE_END: Recommendation.STROKE_END,
    Mode.PUMP_FLOW: Recommendation.PUMP_FLOW_LIMIT,
    Mode.SINGULARITY: Recommendation.NEAR_SINGULARITY,
    Mode.VELOCITY_RATIO: Recommendation.CYLINDERS_OUT_OF_STEP,
}

PRIORITY: tuple[Mode, ...] = (Mode.SINGULARITY, Mode.STROKE_END, Mode.MAX_REACH, Mode.MIN_REACH,
                              Mode.PUMP_FLOW, Mode.ROD_ACCEL, Mode.ROD_JERK, Mode.VELOCITY_RATIO)
"""Which recommendation wins when several modes are active at once (most urgent first)."""


@dataclass(frozen=True)
class ModeFlags:
    """Per-sample flags; per-cylinder rules are tuples (boom, arm, stand), the others one value or array."""

    rod_accel: tuple
    rod_jerk: tuple
    max_reach: Any
    min_reach: Any
    stroke_end: tuple
    pump_flow: Any
    singularity: Any
    velocity_ratio: Any

    def by_mode(self) -> dict[Mode, Any]:
        """One boolean (array) per mode over the samples (per-cylinder rules: any cylinder)."""
        a, j, s = self.rod_accel, self.rod_jerk, self.stroke_end
        return {
            Mode.ROD_ACCEL: a[0] | a[1] | a[2],
            Mode.ROD_JERK: j[0] | j[1] | j[2],
            Mode.MAX_REACH: self.max_reach,
            Mode.MIN_REACH: self.min_reach,
            Mode.STROKE_END: s[0] | s[1] | s[2],
            Mode.PUMP_FLOW: self.pump_flow,
            Mode.SINGULARITY: self.singularity,
            Mode.VELOCITY_RATIO: self.velocity_ratio,
        }

    def bits(self) -> Any:
        """The flags as the integer bit field of Mode, per sample."""
        a, j, s = self.rod_accel, self.rod_jerk, self.stroke_end
        return ((a[0] | a[1] | a[2]) * 1 + (j[0] | j[1] | j[2]) * 2 + self.max_reach * 4 + self.min_reach * 8
                + (s[0] | s[1] | s[2]) * 16 + self.pump_flow * 32 + self.singularity * 64
                + self.velocity_ratio * 128)


_PRIORITY_BITS: tuple[tuple[int, Recommendation], ...] = tuple((int(m), RECOMMENDATION_OF[m]) for m in PRIORITY)


def recommendation(bits: int) -> Recommendation:
    """The single most urgent recommendation for a set of active mode bits."""
    bits = int(bits)
    for bit, rec in _PRIORITY_BITS:
        if bits & bit:
            return rec
    return Recommendation.NONE


def detect(machine: Machine, reach_x_m: Any, reach_vx_m_s: Any, extension_m: tuple, rod_velocity_m_s: tuple,
           rod_accel_m_s2: tuple, rod_jerk_m_s3: tuple, pump_flow_l_min: Any, condition: Any,
           pump_capacity_l_min: float, measured_rod_velocity_m_s: tuple | None = None) -> ModeFlags:
    """Evaluate every rule of ModeLimits on one pose or N samples (per-cylinder inputs are 3-tuples)."""
    lim = machine.limits
    appr = machine.approach
    margin = lim.stroke_margin_m
    rod_accel = tuple(abs(a) > a_lim for a, a_lim in zip(rod_accel_m_s2, lim.rod_accel_limit_m_s2))
    rod_jerk = tuple(abs(j) > j_lim for j, j_lim in zip(rod_jerk_m_s3, lim.rod_jerk_limit_m_s3))
    stroke_end = tuple(((ext > c.stroke_m - margin) & (v > 0.0)) | ((ext < margin) & (v < 0.0))
                       for ext, v, c in zip(extension_m, rod_velocity_m_s, machine.cylinders))
    max_reach = (reach_x_m > appr.max_reach_m - lim.reach_margin_m) & (reach_vx_m_s > 0.0)
    min_reach = (reach_x_m < appr.min_reach_m + lim.reach_margin_m) & (reach_vx_m_s < 0.0)
    pump = pump_flow_l_min > pump_capacity_l_min
    singular = condition > lim.singularity_condition
    if measured_rod_velocity_m_s is None:
        ratio = max_reach & False
    else:
        ratio = velocity_ratio_mismatch(rod_velocity_m_s, measured_rod_velocity_m_s,
                                        lim.velocity_ratio_tolerance_rad, lim.velocity_ratio_min_speed_m_s)
    return ModeFlags(rod_accel, rod_jerk, max_reach, min_reach, stroke_end, pump, singular, ratio)


def velocity_ratio_mismatch(required_m_s: tuple, measured_m_s: tuple, tolerance_rad: float,
                            min_speed_m_s: float) -> Any:
    """True where the measured rod velocities are out of step with the required ratio.

    The ratio of the three rod velocities is a direction in rod-velocity space; the mismatch is the angle
    between the required and measured directions, judged only while both are moving (above min_speed_m_s).
    """
    r0, r1, r2 = required_m_s
    m0, m1, m2 = measured_m_s
    xp = namespace(r0, r1, r2, m0, m1, m2)
    nr = xp.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    nm = xp.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
    moving = (nr > min_speed_m_s) & (nm > min_speed_m_s)
    dot = r0 * m0 + r1 * m1 + r2 * m2
    return moving & (dot < math.cos(tolerance_rad) * nr * nm)


@dataclass(frozen=True)
class Section:
    """One contiguous flagged span of a path, with what to do about it."""

    mode: Mode
    cylinder: str | None
    start_index: int
    end_index: int
    t_start_s: float
    t_end_s: float
    from_m: float
    to_m: float
    peak: float
    limit: float
    unit: str
    safe_speed_m_s: float | None
    advice: str

    def as_dict(self) -> dict[str, object]:
        """JSON-friendly form."""
        return {
            "mode": self.mode.name, "cylinder": self.cylinder, "t_start_s": self.t_start_s,
            "t_end_s": self.t_end_s, "from_m": self.from_m, "to_m": self.to_m, "peak": self.peak,
            "limit": self.limit, "unit": self.unit, "safe_speed_m_s": self.safe_speed_m_s, "advice": self.advice,
        }


def spans(flag: np.ndarray) -> list[tuple[int, int]]:
    """Index spans [start, end] (inclusive) of the runs of True in a 1-D boolean array."""
    f = np.asarray(flag, dtype=bool).astype(np.int8)
    if f.size == 0:
        return []
    edges = np.diff(np.concatenate(([0], f, [0])))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return list(zip(starts.tolist(), ends.tolist()))


def sections(machine: Machine, flags: ModeFlags, t_s: np.ndarray, displacement_m: np.ndarray,
             speed_m_s: np.ndarray, rod_accel_m_s2: tuple, rod_jerk_m_s3: tuple,
             pump_flow_l_min: np.ndarray, pump_capacity_l_min: float, condition: np.ndarray,
             steady: bool) -> list[Section]:
    """Turn per-sample flags into sections with a peak, the limit it broke and a recommendation.

    In the steady phase the rod accelerations scale with V^2 and rod jerks with V^3 at a given position, so
    the safe CGD speed over a section is V*sqrt(a_lim/a_peak) (resp. V*cbrt(j_lim/j_peak)); pump flow scales
    with V. In a transient phase the advice is a gentler motion law instead.
    """
    lim = machine.limits
    out: list[Section] = []
    vmax = float(np.max(np.abs(speed_m_s))) if np.size(speed_m_s) else 0.0

    def add(mode, cyl, i0, i1, peak, limit, unit, safe, advice):
        out.append(Section(mode, cyl, i0, i1, float(t_s[i0]), float(t_s[i1]), float(displacement_m[i0]),
                           float(displacement_m[i1]), float(peak), float(limit), unit, safe, advice))

    for c, name in enumerate(CYLINDER_NAMES):
        for i0, i1 in spans(flags.rod_accel[c]):
            peak = float(np.max(np.abs(rod_accel_m_s2[c][i0:i1 + 1])))
            a_lim = lim.rod_accel_limit_m_s2[c]
            v = float(np.max(np.abs(speed_m_s[i0:i1 + 1])))
            safe = v * math.sqrt(a_lim / peak) if steady and peak > 0 else None
            advice = (f"reduce the CGD speed to {safe:.2f} m/s over this section" if safe is not None else
                      "use a gentler motion law here: lower acceleration, or an S-curve with lower jerk")
            add(Mode.ROD_ACCEL, name, i0, i1, peak, a_lim, "m/s^2", safe, advice)
        for i0, i1 in spans(flags.rod_jerk[c]):
            peak = float(np.max(np.abs(rod_jerk_m_s3[c][i0:i1 + 1])))
            j_lim = lim.rod_jerk_limit_m_s3[c]
            v = float(np.max(np.abs(speed_m_s[i0:i1 + 1])))
            safe = v * (j_lim / peak) ** (1.0 / 3.0) if steady and peak > 0 else None
            advice = (f"reduce the CGD speed to {safe:.2f} m/s over this section" if safe is not None else
                      "limit the jerk of the motion law (S-curve) over this section")
            add(Mode.ROD_JERK, name, i0, i1, peak, j_lim, "m/s^3", safe, advice)
        for i0, i1 in spans(flags.stroke_end[c]):
            add(Mode.STROKE_END, name, i0, i1, 0.0, lim.stroke_margin_m, "m", None,
                f"the {name} cylinder is within {lim.stroke_margin_m * 1000:.0f} mm of its end stop: slow down")
    for i0, i1 in spans(flags.max_reach):
        add(Mode.MAX_REACH, None, i0, i1, float(displacement_m[i1]), machine.approach.max_reach_m, "m", None,
            f"decelerate: within {lim.reach_margin_m:.2f} m of the maximum reach")
    for i0, i1 in spans(flags.min_reach):
        add(Mode.MIN_REACH, None, i0, i1, float(displacement_m[i1]), machine.approach.min_reach_m, "m", None,
            f"decelerate: within {lim.reach_margin_m:.2f} m of the minimum reach")
    for i0, i1 in spans(flags.pump_flow):
        peak = float(np.max(pump_flow_l_min[i0:i1 + 1]))
        safe = vmax * pump_capacity_l_min / peak if peak > 0 else None
        add(Mode.PUMP_FLOW, None, i0, i1, peak, pump_capacity_l_min, "L/min", safe,
            f"the cylinders need {peak:.0f} L/min, the pump gives {pump_capacity_l_min:.0f}: "
            f"reduce the CGD speed to {safe:.2f} m/s or engage the diverter")
    for i0, i1 in spans(flags.singularity):
        add(Mode.SINGULARITY, None, i0, i1, float(np.max(condition[i0:i1 + 1])), lim.singularity_condition, "",
            None, "the arm is nearly stretched or folded: small CGD motions need large cylinder motions")
    for i0, i1 in spans(flags.velocity_ratio):
        add(Mode.VELOCITY_RATIO, None, i0, i1, 0.0, math.degrees(lim.velocity_ratio_tolerance_rad), "deg",
            None, "the cylinders are out of step with the coordinated ratio: check valves and loads")
    out.sort(key=lambda s: (s.start_index, s.mode))
    return out
