"""Block 1, the geometric model: links, hinge points and cylinders of the planar manipulator.

Base frame: x forward toward the tree, y up, origin at the boom pivot O1. The boom runs O1->B, the arm B->A,
A is the CGD reference point. Each cylinder spans one revolute joint: its base hinge sits on the parent link
and its rod hinge on the child link, both given in that link's own frame (x along the link).

    joint   parent -> child     frame of the parent       frame of the child
    O1      base   -> boom      base (origin O1)          boom (origin O1, x along O1->B)
    B       boom   -> arm       boom (origin O1)          arm  (origin B,  x along B->A)
    A       arm    -> cgd       arm  (origin B)           cgd  (origin A,  x at the CGD attitude)

The machine file (TOML) uses mm for cylinder sizes as data sheets do, and metres and degrees elsewhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .. import actuators
from ..errors import ConfigError, parse_toml, read_toml

CYLINDER_NAMES: tuple[str, ...] = actuators.NAMES
"""The cylinders in the order every array in the kinematic layer uses (gateway.actuators)."""

LINK_BASE, LINK_BOOM, LINK_ARM, LINK_CGD = 0, 1, 2, 3
PARENT_LINK: tuple[int, int, int] = (LINK_BASE, LINK_BOOM, LINK_ARM)
"""The link carrying each cylinder's base hinge (boom, arm, stand order)."""
CHILD_LINK: tuple[int, int, int] = (LINK_BOOM, LINK_ARM, LINK_CGD)
"""The link carrying each cylinder's rod hinge."""

DEFAULT_MACHINE_FILE = "lp19.toml"
MIN_LEVER_M = 0.05
"""A cylinder whose lever arm about its joint drops below this is near its dead centre: refused."""


@dataclass(frozen=True)
class Cylinder:
    """A double-acting cylinder between two hinges; sizes in metres."""

    name: str
    bore_m: float
    rod_m: float
    stroke_m: float
    retracted_m: float
    base_local_m: tuple[float, float]
    rod_local_m: tuple[float, float]

    @property
    def piston_area_m2(self) -> float:
        """Area the oil pushes on when extending."""
        return math.pi * self.bore_m**2 / 4.0

    @property
    def annulus_area_m2(self) -> float:
        """Area the oil pushes on when retracting (piston minus rod)."""
        return math.pi * (self.bore_m**2 - self.rod_m**2) / 4.0

    @property
    def extended_m(self) -> float:
        """Pin-to-pin length at full stroke."""
        return self.retracted_m + self.stroke_m


@dataclass(frozen=True)
class Approach:
    """The CGD's workspace: the approach line toward the tree (horizontal at height_m), the reach limits along x
    and the height band along y that the coordinator holds the CGD inside whatever the direction of motion."""

    height_m: float
    min_reach_m: float
    max_reach_m: float
    min_height_m: float = -math.inf
    max_height_m: float = math.inf


@dataclass(frozen=True)
class Hydraulics:
    """Pump and valve data for the flow checks and the valve characteristic."""

    pump_flow_l_min: float
    """The standard pump's flow: what the three sections may draw together in the standard speed mode."""
    diverter_flow_l_min: float
    """Flow the diverter adds in the diverter speed mode."""
    pressure_mpa: float
    """Working pressure, for the ideal force F = p A; read from the machine file, not used by a check yet."""
    valve_flow_l_min: float
    """One valve section's flow at full spool (all three sections alike, gateway.valve.machine_valves)."""
    valve_deadband_permille: float
    """Spool travel (per mille, 0..1000) before a section passes any flow."""

    def pump_capacity_l_min(self, diverter: bool) -> float:
        """Pump flow available to the cylinders, with the diverter's flow added when it is on."""
        return self.pump_flow_l_min + (self.diverter_flow_l_min if diverter else 0.0)


@dataclass(frozen=True)
class ModeLimits:
    """Thresholds of block 5 (unfavourable modes); each one is a rule with its own flag."""

    rod_accel_limit_m_s2: tuple[float, float, float]
    """Per cylinder (boom, arm, stand): a rod acceleration above this is ROD_ACCEL; the coordinator's cap keeps
    the velocity-induced part below it."""
    rod_jerk_limit_m_s3: tuple[float, float, float]
    """Per cylinder: a rod jerk above this is ROD_JERK."""
    reach_margin_m: float
    """Within this of a reach limit and moving toward it: MAX_REACH / MIN_REACH."""
    stroke_margin_m: float
    """Within this of an end stop and moving toward it: STROKE_END (the machine file gives stroke_margin_mm)."""
    singularity_condition: float
    """Jacobian condition number above which SINGULARITY is flagged; the coordinator's slow-down reaches 0 here."""
    velocity_ratio_tolerance_rad: float
    """Largest angle between the required and the measured rod-velocity directions (file: _deg): VELOCITY_RATIO."""
    velocity_ratio_min_speed_m_s: float
    """That angle is judged only while both the required and the measured rod speeds are above this."""


@dataclass(frozen=True)
class Machine:
    """Everything the kinematic layer knows about one machine, loaded from one TOML file."""

    name: str
    source: str
    boom_length_m: float
    arm_length_m: float
    cgd_attitude_rad: float
    cylinders: tuple[Cylinder, Cylinder, Cylinder]
    approach: Approach
    hydraulics: Hydraulics
    limits: ModeLimits
    base_local: np.ndarray = field(repr=False, compare=False, default=None)  # type: ignore[assignment]
    rod_local: np.ndarray = field(repr=False, compare=False, default=None)  # type: ignore[assignment]
    branch: tuple[float, float, float] = field(repr=False, compare=False, default=(1.0, 1.0, 1.0))
    triangles: tuple = field(repr=False, compare=False, default=())
    areas_m2: tuple = field(repr=False, compare=False, default=())

    def __post_init__(self) -> None:
        base = np.array([c.base_local_m for c in self.cylinders], dtype=float)
        rod = np.array([c.rod_local_m for c in self.cylinders], dtype=float)
        object.__setattr__(self, "base_local", base)
        object.__setattr__(self, "rod_local", rod)
        object.__setattr__(self, "areas_m2", tuple((c.piston_area_m2, c.annulus_area_m2) for c in self.cylinders))
        p, c = self.joint_offsets()
        object.__setattr__(self, "triangles", tuple(
            (math.hypot(*p[i]), math.atan2(p[i, 1], p[i, 0]), math.hypot(*c[i]), math.atan2(c[i, 1], c[i, 0]))
            for i in range(3)))

    @property
    def retracted_m(self) -> np.ndarray:
        """Retracted pin-to-pin lengths, one per cylinder."""
        return np.array([c.retracted_m for c in self.cylinders])

    @property
    def stroke_m(self) -> np.ndarray:
        """Strokes, one per cylinder."""
        return np.array([c.stroke_m for c in self.cylinders])

    @property
    def piston_area_m2(self) -> np.ndarray:
        """Piston areas (extending), one per cylinder."""
        return np.array([c.piston_area_m2 for c in self.cylinders])

    @property
    def annulus_area_m2(self) -> np.ndarray:
        """Annulus areas (retracting), one per cylinder."""
        return np.array([c.annulus_area_m2 for c in self.cylinders])

    def joint_offsets(self) -> tuple[np.ndarray, np.ndarray]:
        """Hinge vectors relative to each cylinder's joint: base in the parent frame, rod in the child frame.

        The joint pivots are O1 (0,0) in the base and boom frames, B (boom_length, 0) in the boom frame,
        A (arm_length, 0) in the arm frame; the rod hinge is already relative to the child's origin = the pivot.
        """
        pivot_in_parent = np.array([[0.0, 0.0], [self.boom_length_m, 0.0], [self.arm_length_m, 0.0]])
        return self.base_local - pivot_in_parent, self.rod_local.copy()


def _number(table: dict[str, Any], key: str, where: str, source: str, *, positive: bool = True,
            default: float | None = None) -> float:
    """Read one finite number from a TOML table, raising ConfigError naming the file and dotted field."""
    dotted = f"{where}.{key}" if where else key
    if key not in table:
        if default is not None:
            return float(default)
        raise ConfigError(source, dotted, "missing field")
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(source, dotted, f"must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(source, dotted, f"must be finite, got {value}")
    if positive and value <= 0.0:
        raise ConfigError(source, dotted, f"must be positive, got {value:g}")
    return value


def _table(data: dict[str, Any], key: str, source: str, *, required: bool = True,
           where: str = "") -> dict[str, Any]:
    """Read a sub-table, raising ConfigError (naming the dotted field) when it is missing or not a table."""
    dotted = f"{where}.{key}" if where else key
    if key not in data:
        if required:
            raise ConfigError(source, dotted, "missing section")
        return {}
    value = data[key]
    if not isinstance(value, dict):
        raise ConfigError(source, dotted, "must be a table (a [section])")
    return value


def _cylinder(name: str, table: dict[str, Any], source: str) -> Cylinder:
    """Read and check one [cylinders.<name>] table."""
    where = f"cylinders.{name}"
    bore = _number(table, "bore_mm", where, source) / 1000.0
    rod = _number(table, "rod_mm", where, source) / 1000.0
    stroke = _number(table, "stroke_mm", where, source) / 1000.0
    retracted = _number(table, "retracted_mm", where, source) / 1000.0
    if rod >= bore:
        raise ConfigError(source, f"{where}.rod_mm",
                          f"rod diameter {rod * 1000:g} mm must be smaller than the bore {bore * 1000:g} mm")
    if retracted <= stroke:
        raise ConfigError(source, f"{where}.retracted_mm",
                          f"retracted length {retracted * 1000:g} mm is shorter than possible: a cylinder's "
                          f"closed pin-to-pin length must exceed its stroke ({stroke * 1000:g} mm)")
    coords = [_number(table, k, where, source, positive=False) for k in ("base_x_m", "base_y_m", "rod_x_m", "rod_y_m")]
    return Cylinder(name, bore, rod, stroke, retracted, (coords[0], coords[1]), (coords[2], coords[3]))


def parse_machine(data: dict[str, Any], source: str) -> Machine:
    """Build a Machine from parsed TOML, checking every field; the coverage of the reach range is checked too."""
    machine_t = _table(data, "machine", source, required=False)
    name = str(machine_t.get("name", Path(source).stem))
    links = _table(data, "links", source)
    boom = _number(links, "boom_length_m", "links", source)
    arm = _number(links, "arm_length_m", "links", source)
    attitude = math.radians(_number(links, "cgd_attitude_deg", "links", source, positive=False))
    approach_t = _table(data, "approach", source)
    approach = Approach(
        height_m=_number(approach_t, "height_m", "approach", source, positive=False),
        min_reach_m=_number(approach_t, "min_reach_m", "approach", source),
        max_reach_m=_number(approach_t, "max_reach_m", "approach", source),
        min_height_m=_number(approach_t, "min_height_m", "approach", source, positive=False, default=-math.inf),
        max_height_m=_number(approach_t, "max_height_m", "approach", source, positive=False, default=math.inf),
    )
    if approach.max_reach_m <= approach.min_reach_m:
        raise ConfigError(source, "approach.max_reach_m",
                          f"must exceed approach.min_reach_m ({approach.min_reach_m:g} m), got {approach.max_reach_m:g}")
    if not approach.min_height_m < approach.height_m < approach.max_height_m:
        raise ConfigError(source, "approach.height_m", f"the approach line ({approach.height_m:g} m) must lie inside "
                                                       f"the height band {approach.min_height_m:g}..{approach.max_height_m:g} m")
    cyl_t = _table(data, "cylinders", source)
    cylinders = tuple(_cylinder(n, _table(cyl_t, n, source, where="cylinders"), source) for n in CYLINDER_NAMES)
    hyd_t = _table(data, "hydraulics", source, required=False)
    hydraulics = Hydraulics(
        pump_flow_l_min=_number(hyd_t, "pump_flow_l_min", "hydraulics", source, default=260.0),
        diverter_flow_l_min=_number(hyd_t, "diverter_flow_l_min", "hydraulics", source, positive=False, default=0.0),
        pressure_mpa=_number(hyd_t, "pressure_mpa", "hydraulics", source, default=20.0),
        valve_flow_l_min=_number(hyd_t, "valve_flow_l_min", "hydraulics", source, default=200.0),
        valve_deadband_permille=_number(hyd_t, "valve_deadband_permille", "hydraulics", source,
                                        positive=False, default=80.0),
    )
    if not 0.0 <= hydraulics.valve_deadband_permille < 1000.0:
        raise ConfigError(source, "hydraulics.valve_deadband_permille",
                          f"must be in 0..1000, got {hydraulics.valve_deadband_permille:g}")
    if hydraulics.diverter_flow_l_min < 0.0:
        raise ConfigError(source, "hydraulics.diverter_flow_l_min",
                          f"must be zero or positive, got {hydraulics.diverter_flow_l_min:g}")
    modes_t = _table(data, "modes", source, required=False)
    limits = ModeLimits(
        rod_accel_limit_m_s2=_per_cylinder(modes_t, "rod_accel_limit_m_s2", source, 0.05),
        rod_jerk_limit_m_s3=_per_cylinder(modes_t, "rod_jerk_limit_m_s3", source, 0.5),
        reach_margin_m=_number(modes_t, "reach_margin_m", "modes", source, default=0.3),
        stroke_margin_m=_number(modes_t, "stroke_margin_mm", "modes", source, default=50.0) / 1000.0,
        singularity_condition=_number(modes_t, "singularity_condition", "modes", source, default=10.0),
        velocity_ratio_tolerance_rad=math.radians(
            _number(modes_t, "velocity_ratio_tolerance_deg", "modes", source, default=10.0)),
        velocity_ratio_min_speed_m_s=_number(modes_t, "velocity_ratio_min_speed_m_s", "modes", source, default=0.01),
    )
    if limits.singularity_condition <= 1.0:
        raise ConfigError(source, "modes.singularity_condition",
                          f"a condition number is at least 1, got {limits.singularity_condition:g}")
    machine = Machine(name, source, boom, arm, attitude, cylinders, approach, hydraulics, limits)  # type: ignore[arg-type]
    object.__setattr__(machine, "branch", _check_coverage(machine))
    return machine


def _per_cylinder(table: dict[str, Any], key: str, source: str, default: float) -> tuple[float, float, float]:
    """A limit given per cylinder as {boom=…, arm=…, stand=…}, or one number for all three."""
    if key not in table:
        return (default, default, default)
    value = table[key]
    if isinstance(value, dict):
        return tuple(_number(value, n, f"modes.{key}", source) for n in CYLINDER_NAMES)  # type: ignore[return-value]
    v = _number(table, key, "modes", source)
    return (v, v, v)


def _check_coverage(machine: Machine) -> np.ndarray:
    """Refuse a machine that cannot cover its own approach range: out of reach, out of stroke, or a cylinder
    passing its dead centre (where it cannot drive its joint). Returns each cylinder's triangle branch."""
    from .cylinders import cylinder_lengths, lever_arms_m
    from .inverse import solve_position

    src = machine.source
    a = machine.approach
    far = math.hypot(a.max_reach_m, a.height_m)
    near = math.hypot(a.min_reach_m, a.height_m)
    outer = machine.boom_length_m + machine.arm_length_m
    inner = abs(machine.boom_length_m - machine.arm_length_m)
    if far >= outer:
        raise ConfigError(src, "approach.max_reach_m",
                          f"reach {a.max_reach_m:g} m at height {a.height_m:g} m is {far:.3f} m from O1, "
                          f"beyond the fully stretched boom + arm ({outer:.3f} m)")
    if near <= inner:
        raise ConfigError(src, "approach.min_reach_m",
                          f"reach {a.min_reach_m:g} m at height {a.height_m:g} m is {near:.3f} m from O1, "
                          f"inside the fully folded boom - arm ({inner:.3f} m)")
    x = np.linspace(a.min_reach_m, a.max_reach_m, 201)
    joints = solve_position(machine, x, np.full_like(x, a.height_m))
    lengths = np.stack(cylinder_lengths(machine, joints.theta1, joints.theta2))
    for i, cyl in enumerate(machine.cylinders):
        lo, hi = float(lengths[i].min()), float(lengths[i].max())
        if lo < cyl.retracted_m or hi > cyl.extended_m:
            worst = x[int(np.argmin(lengths[i]))] if lo < cyl.retracted_m else x[int(np.argmax(lengths[i]))]
            raise ConfigError(
                src, f"cylinders.{cyl.name}",
                f"over the approach {a.min_reach_m:g}-{a.max_reach_m:g} m the hinges are {lo * 1000:.0f}-"
                f"{hi * 1000:.0f} mm apart, outside the cylinder's {cyl.retracted_m * 1000:.0f}-"
                f"{cyl.extended_m * 1000:.0f} mm (worst at reach {worst:.2f} m)")
    levers = np.stack(lever_arms_m(machine, joints.theta1, joints.theta2))
    branch = np.sign(levers[:, levers.shape[1] // 2])
    for i, cyl in enumerate(machine.cylinders):
        if np.any(np.abs(levers[i]) < MIN_LEVER_M) or np.any(np.sign(levers[i]) != branch[i]):
            worst = x[int(np.argmin(np.abs(levers[i])))]
            raise ConfigError(
                src, f"cylinders.{cyl.name}",
                f"the cylinder's lever arm about its joint falls to {np.min(np.abs(levers[i])) * 1000:.0f} mm "
                f"at reach {worst:.2f} m (dead centre below {MIN_LEVER_M * 1000:.0f} mm): move its hinges")
    return tuple(float(b) for b in branch)  # type: ignore[return-value]


def load_machine(path: str | Path | None = None) -> Machine:
    """Load a machine file (TOML); None loads the packaged LP-19 default. Bad input raises ConfigError."""
    if path is None:
        text = resources.files(__package__).joinpath(DEFAULT_MACHINE_FILE).read_text(encoding="utf-8")
        source = f"<package>/{DEFAULT_MACHINE_FILE}"
        data = parse_toml(text, source)
    else:
        source = str(path)
        data = read_toml(path)
    return parse_machine(data, source)
