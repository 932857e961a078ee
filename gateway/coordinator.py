"""The coordinator: operator command -> limits -> valve setpoints, one pure step per cycle.

Coordinated (CGD) mode, in the order of a MoveIt-Servo-like pipeline:
    joystick -> desired CGD velocity (deadband, expo, speed of the speed mode)
    -> speed caps (reach limits, stroke ends, predicted rod accelerations, singularity), each a factor 0..1
    -> CGD acceleration and jerk limits (the command never steps)
    -> path hold (back toward the approach line) and attitude hold (the stand keeps the CGD level)
    -> differential inverse kinematics -> rod velocities -> flows (eq. 7)
    -> one common scale factor when the pump cannot supply them all (the CGD keeps its direction)
    -> spool commands through the valve characteristic.
Manual mode maps one lever axis to one valve section, behind the same stroke, reach and pump limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Mapping

from .bounds import Bound

from .kinematics import modes
from .kinematics.cylinders import cgd_velocity_from_rods, flow_l_min, joint_angles_from_lengths, rod_velocities_m_s
from .kinematics.evaluate import Evaluation, evaluate_joints
from .kinematics.geometry import Machine
from .kinematics.rates import link_rates
from .valve import ValveCharacteristic, machine_valves, velocity_for_flow_m_s

NEUTRAL: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class CoordinatorConfig:
    """Tuning of the coordination pipeline; every limit is data (the gateway config's [coordination])."""

    deadband: float = 0.05
    """Share of the stick's (or a manual lever's) travel around neutral that asks for nothing."""
    expo: float = 0.3
    """Stick response beyond the deadband: 0 linear .. 1 cubic, for fine control near neutral."""
    speed_standard_m_s: float = 0.39
    """CGD speed at full deflection in the standard speed mode (Table 1)."""
    speed_diverter_m_s: float = 0.67
    """CGD speed at full deflection with the diverter's flow added (Table 1)."""
    max_accel_m_s2: float = 0.6
    """Limit on the CGD velocity vector's acceleration, so the command never steps and the head does not swing."""
    max_jerk_m_s3: float = 4.0
    """Limit on the rate of change of that acceleration (an S-curve start and end)."""
    stop_accel_m_s2: float = 1.0
    """Deceleration of the controlled stop when the stick is let go (a fault still goes neutral at once)."""
    stop_jerk_m_s3: float = 8.0
    """Jerk of the controlled stop; with stop_accel_m_s2 it sets how far the CGD runs on after a let-go."""
    brake_accel_m_s2: float = 0.35
    """Deceleration planned toward a reach or height limit; at most max_accel_m_s2 (checked on load)."""
    approach_time_constant_s: float = 0.12
    """Exponential tail of every stop at a limit (speed <= room / T, no overshoot); also how fast a pose found
    beyond a margin is pushed back inside."""
    reach_stop_margin_m: float = 0.003
    """The CGD stops this far inside the machine file's reach and height limits, never beyond them."""
    stroke_stop_margin_m: float = 0.025
    """A rod stops this far before its cylinder's end stop (at least the 5 mm stroke tolerance)."""
    rod_brake_accel_m_s2: float = 0.3
    """Rod deceleration planned toward an end stop: the stroke cap lets each rod go only as fast as it can stop."""
    stroke_cushion_m: float = 0.05
    """End-stop damping: within this distance of a stroke end a rod's speed toward it falls linearly, from
    stroke_cushion_speed_m_s where the cushion starts to 0 at the stop margin (like a cylinder's own cushion)."""
    stroke_cushion_speed_m_s: float = 0.1
    """The fastest a rod may enter the cushion (a full-flow rod runs at about 0.2 m/s)."""
    singularity_slow_condition: float = 6.0
    """Jacobian condition number where the CGD starts to slow, linearly to 0 at the machine file's limit."""
    path_hold_gain_1_s: float = 12.0
    """Sideways correction speed per metre off the held line (m/s per m): 8 /s left 6.5 mm and 4.7° on the jobs,
    12 /s 4.9 mm and 2.2°; stiffer follows a drifting sensor longer before the twin catches it (see BOUNDS)."""
    path_hold_integral_1_s2: float = 40.0
    """Integral gain of that correction: removes the steady offset a valve's deadband or gain error leaves."""
    path_hold_max_m_s: float = 0.12
    """Clamp on the correction and on its integral (anti-windup): a correction, never a motion of its own."""
    path_relatch_rad: float = 0.05
    """A stick direction this far from the held line starts a new line from where the CGD is; closer, the
    command is kept on the held line (a hand's wobble does not bend the path)."""
    attitude_gain_1_s: float = 3.0
    """Stand correction rate per radian the CGD's attitude is off the one it had when the motion began."""
    attitude_deadband_rad: float = 0.003
    """Attitude errors below this are left alone, so the stand does not chatter at its valve's deadband."""
    attitude_max_rad_s: float = 0.3
    """Clamp on the stand's correction rate."""
    manual_expo: float = 0.0
    """Manual levers' response: 0 linear, so a full lever asks for its section's full flow."""
    manual_rod_accel_m_s2: float = 1.0
    """Manual mode's rod acceleration limit: a lever step never slams a cylinder (a let-go lever stops at once)."""

    @property
    def cushion_rate_1_s(self) -> float:
        """Slope of the end-stop cushion: allowed speed toward an end per metre of room before its stop margin."""
        return self.stroke_cushion_speed_m_s / (self.stroke_cushion_m - self.stroke_stop_margin_m)


BOUNDS: Mapping[str, Bound] = {
    "deadband": Bound(0.0, 0.5, "a share of the lever's travel"),
    "expo": Bound(0.0, 1.0, "0 linear .. 1 cubic"),
    "speed_standard_m_s": Bound(0.01, 0.67, "at most Table 1's diverter speed, what the valves and pump are sized for"),
    "speed_diverter_m_s": Bound(0.01, 0.67, "at most Table 1's diverter speed"),
    "max_accel_m_s2": Bound(0.05, 2.0, "the CGD's acceleration: more swings the felling head"),
    "max_jerk_m_s3": Bound(0.5, 20.0, "the CGD's jerk"),
    "stop_accel_m_s2": Bound(0.2, 2.0, "the controlled stop's deceleration: at least a stop within ~1.5 s from "
                                       "the diverter's speed, at most what swings the felling head"),
    "stop_jerk_m_s3": Bound(1.0, 30.0, "the controlled stop's jerk"),
    "brake_accel_m_s2": Bound(0.05, 2.0, "the deceleration planned toward a reach limit"),
    "approach_time_constant_s": Bound(0.02, 1.0, "a few cycles .. a second"),
    "reach_stop_margin_m": Bound(0.0, 0.1, "stop inside the reach limits, never beyond"),
    "stroke_stop_margin_m": Bound(0.005, 0.2, "at least the 5 mm stroke tolerance before an end stop"),
    "rod_brake_accel_m_s2": Bound(0.05, 2.0, "the rod deceleration planned toward an end stop"),
    "stroke_cushion_m": Bound(0.03, 0.2, "longer than the stop margin: at least the last 50 mm are damped"),
    "stroke_cushion_speed_m_s": Bound(0.01, 0.2, "a rod enters the cushion no faster than full flow"),
    "singularity_slow_condition": Bound(1.0, 1000.0, "a condition number (and below the machine's limit, checked "
                                                     "against the machine file)"),
    "path_hold_gain_1_s": Bound(0.0, 15.0, "stiffer chases a drifting sensor: a 20 mm/s boom drift was caught "
                                           "in 120 ms at 8 /s, 140 at 12, 160 at 15, 180 at 20"),
    "path_hold_integral_1_s2": Bound(0.0, 50.0, "the path hold's integral gain (the same trade as its gain)"),
    "path_hold_max_m_s": Bound(0.0, 0.3, "a correction, not a motion of its own"),
    "path_relatch_rad": Bound(0.005, 0.3, "between a hand's wobble and a deliberate change of direction"),
    "attitude_gain_1_s": Bound(0.0, 10.0, "the attitude correction's gain"),
    "attitude_deadband_rad": Bound(0.0, 0.05, "under 3°"),
    "attitude_max_rad_s": Bound(0.0, 1.0, "the stand's correction rate"),
    "manual_expo": Bound(0.0, 1.0, "0 linear .. 1 cubic"),
    "manual_rod_accel_m_s2": Bound(0.05, 3.0, "a lever step never slams a cylinder"),
}
"""Hard bounds of the coordination tuning (gateway.bounds)."""


@dataclass(frozen=True)
class Pose:
    """The machine's pose as the estimator sees it: rod extensions and velocities, and what follows from them."""

    extension_m: tuple[float, float, float]
    rod_velocity_m_s: tuple[float, float, float]
    theta1: float
    theta2: float
    cgd_rad: float
    x_m: float
    y_m: float
    valid: bool


def pose_from_rods(machine: Machine, extension_m: tuple[float, float, float],
                   rod_velocity_m_s: tuple[float, float, float]) -> Pose:
    """Rod extensions -> link angles, CGD attitude and position (the actuators' forward kinematics)."""
    lengths = tuple(e + c.retracted_m for e, c in zip(extension_m, machine.cylinders))
    t1, t2, cgd, valid = joint_angles_from_lengths(machine, lengths)  # type: ignore[arg-type]
    l1, l2 = machine.boom_length_m, machine.arm_length_m
    x = l1 * math.cos(t1) + l2 * math.cos(t2)
    y = l1 * math.sin(t1) + l2 * math.sin(t2)
    return Pose(extension_m, rod_velocity_m_s, float(t1), float(t2), float(cgd), x, y, bool(valid))


@dataclass(frozen=True)
class Line:
    """A straight CGD path: through (x0_m, y0_m) with unit direction (ux, uy), any direction in the plane."""

    x0_m: float
    y0_m: float
    ux: float
    uy: float

    def offset_m(self, x_m: float, y_m: float) -> float:
        """Signed distance of (x, y) from the line, positive to the left of its direction."""
        return (y_m - self.y0_m) * self.ux - (x_m - self.x0_m) * self.uy


@dataclass(frozen=True)
class CoordinatorState:
    """What the coordinator carries from one cycle to the next (reset whenever motion is not allowed)."""

    vx_m_s: float = 0.0
    """The rate limit's CGD velocity along x last cycle, scaled by the stroke and pump caps (path hold not added)."""
    vy_m_s: float = 0.0
    """Likewise along y."""
    ax_m_s2: float = 0.0
    """The rate limit's CGD acceleration along x: the jerk limit bounds how fast it may change."""
    ay_m_s2: float = 0.0
    """The rate limit's CGD acceleration along y."""
    line: Line | None = None
    """The line the CGD is held on while it moves (None at rest: the next motion starts a new one)."""
    line_integral_m_s: float = 0.0
    """The path hold's integral term (m/s), clamped to path_hold_max_m_s; 0 again on every new line."""
    attitude_ref_rad: float | None = None
    """The CGD attitude the stand holds: latched when coordinated motion begins, kept at rest until a reset."""
    rods_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Manual mode's rod velocities sent last cycle, where its rod acceleration limit starts (boom, arm, stand)."""


@dataclass(frozen=True)
class Command:
    """The operator's input for one cycle: lever axes in -1..1 and the manual stand buttons."""

    x: float
    y: float
    stand: float = 0.0


@dataclass(frozen=True)
class Output:
    """One cycle's result: spools (per mille), the caps that acted, flags and what the cab should show."""

    spool_permille: tuple[float, float, float]
    rod_velocity_m_s: tuple[float, float, float]
    cgd_velocity_m_s: tuple[float, float]
    speed_cap: float
    caps: dict[str, float] = field(default_factory=dict)
    pump_scale: float = 1.0
    flags: int = 0
    recommendation: modes.Recommendation = modes.Recommendation.NONE


def shape_axis(value: float, deadband: float, expo: float) -> float:
    """Joystick shaping: zero inside the deadband, then a blend of linear and cubic (expo) up to +/-1."""
    a = abs(value)
    if a <= deadband:
        return 0.0
    u = min((a - deadband) / (1.0 - deadband), 1.0)
    u = (1.0 - expo) * u + expo * u * u * u
    return u if value > 0 else -u


def stop_speed(distance_m: float, brake_m_s2: float, time_constant_s: float) -> float:
    """Highest speed toward a limit that can still stop at it: sqrt(2 a d), ending in an exponential tail d/T."""
    if distance_m <= 0.0:
        return 0.0
    return min(math.sqrt(2.0 * brake_m_s2 * distance_m), distance_m / time_constant_s)


def shape_stick(x_axis: float, y_axis: float, deadband: float, expo: float) -> tuple[float, float]:
    """The stick as a vector: deadband and expo on its deflection's magnitude, its direction kept.

    Returns (forward, up) in the unit disc: forward (toward the tree, +x) from the Y axis, up (+y) from the X
    axis, so a diagonal stick asks for motion in the stick's own direction.
    """
    r = math.hypot(y_axis, x_axis)
    m = shape_axis(min(r, 1.0), deadband, expo)
    if m == 0.0:
        return 0.0, 0.0
    return m * y_axis / r, m * x_axis / r


def rate_limit_vector(v: tuple[float, float], a: tuple[float, float], target: tuple[float, float], dt: float,
                      amax: float, jmax: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Move the velocity vector v toward target with |a| <= amax and |da/dt| <= jmax, easing in without overshoot.

    One limit on the vector, not one per axis: from rest the acceleration, and so the velocity, points along
    target - v, which is the stick's direction.
    """
    ex, ey = target[0] - v[0], target[1] - v[1]
    e = math.hypot(ex, ey)
    if e < 1e-12:
        wax = way = 0.0
    else:
        k = min(amax, math.sqrt(2.0 * jmax * e)) / e
        wax, way = k * ex, k * ey
    dax, day = wax - a[0], way - a[1]
    d, lim = math.hypot(dax, day), jmax * dt
    if d > lim:
        dax, day = dax * lim / d, day * lim / d
    nax, nay = a[0] + dax, a[1] + day
    nvx, nvy = v[0] + 0.5 * (a[0] + nax) * dt, v[1] + 0.5 * (a[1] + nay) * dt
    if (target[0] - nvx) * ex + (target[1] - nvy) * ey <= 0.0:
        return target, (0.0, 0.0)
    return (nvx, nvy), (nax, nay)


@dataclass(frozen=True)
class Coordinator:
    """The pure coordination pipeline for one machine and one configuration."""

    machine: Machine
    config: CoordinatorConfig = CoordinatorConfig()
    valves: tuple[ValveCharacteristic, ValveCharacteristic, ValveCharacteristic] | None = None

    def __post_init__(self) -> None:
        if self.valves is None:
            object.__setattr__(self, "valves", machine_valves(self.machine))

    def _valves(self) -> tuple[ValveCharacteristic, ...]:
        return self.valves  # type: ignore[return-value]

    def with_valves(self, valves: tuple[ValveCharacteristic, ...]) -> "Coordinator":
        """The same pipeline planning with other valve characteristics (the online learner's, gateway.adaptation)."""
        return replace(self, valves=valves)

    def max_speed_m_s(self, diverter: bool) -> float:
        """CGD speed at full deflection in the active speed mode (Table 1: 0.39 / 0.67 m/s)."""
        return self.config.speed_diverter_m_s if diverter else self.config.speed_standard_m_s

    def pump_capacity_l_min(self, diverter: bool) -> float:
        """Pump flow available to the three sections in the active speed mode."""
        return self.machine.hydraulics.pump_capacity_l_min(diverter)

    def _workspace(self, pose: Pose) -> tuple[tuple[str, float, float, float], ...]:
        """The workspace's limits at the measured pose: (cap name, outward normal x, y, room to the limit)."""
        appr, margin = self.machine.approach, self.config.reach_stop_margin_m
        return (("reach", 1.0, 0.0, appr.max_reach_m - margin - pose.x_m),
                ("reach", -1.0, 0.0, pose.x_m - appr.min_reach_m - margin),
                ("height", 0.0, 1.0, appr.max_height_m - margin - pose.y_m),
                ("height", 0.0, -1.0, pose.y_m - appr.min_height_m - margin))

    def _stop_speed(self, room_m: float) -> float:
        cfg = self.config
        return stop_speed(room_m, cfg.brake_accel_m_s2, cfg.approach_time_constant_s)

    def workspace_slide(self, pose: Pose, vx: float, vy: float) -> tuple[float, float, dict[str, float]]:
        """The CGD velocity with each component into a workspace limit cut to what still stops at it.

        Direction-aware: motion away from a limit is never cut, motion along it (sliding) keeps its tangential
        part. A measured pose beyond a limit's stop margin (a valve's mismatch while sliding along it) gets a
        component back inside, room / approach_time_constant_s. Returns (vx, vy, {cap name: remaining share of
        the speed toward that limit}).
        """
        caps: dict[str, float] = {}
        for name, nx, ny, room in self._workspace(pose):
            toward = vx * nx + vy * ny
            allowed = self._stop_speed(room) if room > 0.0 else room / self.config.approach_time_constant_s
            if toward > allowed:
                vx, vy = vx - (toward - allowed) * nx, vy - (toward - allowed) * ny
                if toward > 0.0:                 # a cap on motion toward the limit (a push back in is not)
                    caps[name] = min(caps.get(name, 1.0), max(0.0, allowed / toward))
        return vx, vy, caps

    def workspace_factor(self, pose: Pose, vx: float, vy: float) -> tuple[float, str | None]:
        """One factor on the whole CGD velocity that keeps it able to stop at every workspace limit (manual
        mode, where the levers' proportions are the operator's); the limit that set it."""
        factor, which = 1.0, None
        for name, nx, ny, room in self._workspace(pose):
            toward = vx * nx + vy * ny
            if toward > 0.0 and self._stop_speed(room) < factor * toward:
                factor, which = self._stop_speed(room) / toward, name
        return factor, which

    def stroke_cap(self, pose: Pose, rod_velocity: tuple[float, ...]) -> float:
        """Common factor that keeps every rod able to stop before its end stop (direction-aware)."""
        cfg = self.config
        factor = 1.0
        for ext, v, cyl in zip(pose.extension_m, rod_velocity, self.machine.cylinders):
            if v > 0.0:
                room = cyl.stroke_m - cfg.stroke_stop_margin_m - ext
            elif v < 0.0:
                room = ext - cfg.stroke_stop_margin_m
            else:
                continue
            allowed = min(stop_speed(room, cfg.rod_brake_accel_m_s2, cfg.approach_time_constant_s),
                          cfg.cushion_rate_1_s * max(room, 0.0))
            factor = min(factor, allowed / abs(v))
        return factor

    def accel_cap(self, ev: Evaluation) -> float:
        """Factor on the CGD speed that keeps the velocity-induced rod accelerations inside their limits.

        In steady motion the rod acceleration scales with V^2, so the factor is sqrt(a_lim / a). The
        transient part is bounded separately by the CGD acceleration and jerk limits.
        """
        factor = 1.0
        for a, lim in zip(ev.cylinders.acceleration_m_s2, self.machine.limits.rod_accel_limit_m_s2):
            if abs(a) > lim:
                factor = min(factor, math.sqrt(lim / abs(a)))
        return factor

    def singularity_cap(self, condition: float) -> float:
        """Linear slow-down from 1 at singularity_slow_condition to 0 at the machine's singularity limit."""
        lo = self.config.singularity_slow_condition
        hi = self.machine.limits.singularity_condition
        if condition <= lo:
            return 1.0
        if condition >= hi:
            return 0.0
        return (hi - condition) / (hi - lo)

    def _hold_line(self, state: CoordinatorState, pose: Pose, want: tuple[float, float],
                   moving: tuple[float, float]) -> tuple[Line, tuple[float, float]]:
        """The line to hold this cycle and the wanted velocity on it.

        A motion from rest starts a line from where the CGD is, along the stick; a stick within path_relatch_rad
        of the held line is kept on it; a larger turn starts a new line from the CGD's position. While stopping
        (stick let go) the line is kept.
        """
        wx, wy = want
        speed = math.hypot(wx, wy)
        line = state.line
        if speed == 0.0:
            if line is None:
                m = math.hypot(*moving)
                line = Line(pose.x_m, pose.y_m, moving[0] / m, moving[1] / m)
            return line, want
        ux, uy = wx / speed, wy / speed
        if line is None or ux * line.ux + uy * line.uy < math.cos(self.config.path_relatch_rad):
            return Line(pose.x_m, pose.y_m, ux, uy), want
        along = wx * line.ux + wy * line.uy
        return line, (along * line.ux, along * line.uy)

    def _path_hold(self, state: CoordinatorState, line: Line, pose: Pose, dt_s: float) -> tuple[float, float]:
        """PI correction back onto the held line, perpendicular to it: (integral, correction speed m/s).

        The integral removes the steady offset a valve's deadband or gain error would leave; it is clamped with
        the output (anti-windup) and starts at 0 on every new line.
        """
        cfg = self.config
        err = -line.offset_m(pose.x_m, pose.y_m)
        lim = cfg.path_hold_max_m_s
        integral = state.line_integral_m_s if line is state.line else 0.0
        integral = max(-lim, min(lim, integral + cfg.path_hold_integral_1_s2 * err * dt_s))
        return integral, max(-lim, min(lim, cfg.path_hold_gain_1_s * err + integral))

    def coordinated(self, state: CoordinatorState, pose: Pose, command: Command, dt_s: float,
                    diverter: bool) -> tuple[CoordinatorState, Output]:
        """One cycle of coordinated (CGD) control: the stages of the module's pipeline, in order.

        The stick is a vector (its direction is the path's from the first cycle); one acceleration and jerk
        limit acts on the CGD velocity vector; the path hold keeps the CGD on the line it started along; the
        workspace limits act on the measured pose in every direction. Letting the stick go is a controlled
        stop along the line within stop_accel/stop_jerk (a fault is not: the core sends neutral at once).
        The kinematic layer runs once, at the measured pose for the wanted velocity (steady phase): that
        prediction sets the acceleration cap and every unfavourable-mode flag the cab sees.
        """
        cfg = self.config
        vmax = self.max_speed_m_s(diverter)
        fwd, up = shape_stick(command.x, command.y, cfg.deadband, cfg.expo)
        v0, a0 = (state.vx_m_s, state.vy_m_s), (state.ax_m_s2, state.ay_m_s2)
        stopping = fwd == 0.0 and up == 0.0
        if stopping and v0 == (0.0, 0.0):
            return _at_rest(state)
        line, (want_vx, want_vy) = self._hold_line(state, pose, (fwd * vmax, up * vmax), v0)
        caps: dict[str, float] = {}
        if stopping:
            target, amax, jmax = (0.0, 0.0), cfg.stop_accel_m_s2, cfg.stop_jerk_m_s3
            steady = _steady_eval(self.machine, pose, v0[0], v0[1], self.pump_capacity_l_min(diverter))
        else:
            steady = _steady_eval(self.machine, pose, want_vx, want_vy, self.pump_capacity_l_min(diverter))
            caps["accel"] = self.accel_cap(steady)
            caps["singularity"] = self.singularity_cap(float(steady.condition))
            factor = min(caps.values())
            target, amax, jmax = (want_vx * factor, want_vy * factor), cfg.max_accel_m_s2, cfg.max_jerk_m_s3
        (vx, vy), (ax, ay) = rate_limit_vector(v0, a0, target, dt_s, amax, jmax)
        if stopping and (vx, vy) == (0.0, 0.0):
            return _at_rest(state)
        svx, svy, slid = self.workspace_slide(pose, vx, vy)
        caps.update(slid)
        if (svx, svy) != (vx, vy):
            turned = svx * line.ux + svy * line.uy < math.cos(cfg.path_relatch_rad) * math.hypot(svx, svy)
            if turned:
                line = Line(pose.x_m, pose.y_m, line.ux, line.uy)
            dx, dy = svx - vx, svy - vy
            d = math.hypot(dx, dy)
            into = -(ax * dx + ay * dy) / d if d > 0.0 else 0.0
            if into > 0.0:                       # the acceleration's part into the limit goes, the sliding part stays
                ax, ay = ax + into * dx / d, ay + into * dy / d
            vx, vy = svx, svy
        integral, hold = self._path_hold(state, line, pose, dt_s)
        cvx, cvy, slid_hold = self.workspace_slide(pose, vx - hold * line.uy, vy + hold * line.ux)
        for name, share in slid_hold.items():
            caps[name] = min(caps.get(name, 1.0), share)
        att_ref = pose.cgd_rad if state.attitude_ref_rad is None else state.attitude_ref_rad
        att_err = att_ref - pose.cgd_rad
        att_err = math.copysign(max(abs(att_err) - cfg.attitude_deadband_rad, 0.0), att_err)  # no step at its edge
        att_rate = max(-cfg.attitude_max_rad_s, min(cfg.attitude_max_rad_s, cfg.attitude_gain_1_s * att_err))
        rates = link_rates(self.machine, pose.theta1, pose.theta2, cvx, cvy)
        rods = tuple(float(v) for v in rod_velocities_m_s(self.machine, pose.theta1, pose.theta2, rates.omega1,
                                                          rates.omega2, pose.cgd_rad, att_rate))
        stroke = self.stroke_cap(pose, rods)
        if stroke < 1.0:
            caps["stroke"] = stroke
            rods = tuple(v * stroke for v in rods)
        spools, rods, pump_scale = self._to_spools(rods, diverter)
        flags = int(steady.flags.bits())
        scale = stroke * pump_scale
        new_state = CoordinatorState(vx * scale, vy * scale, ax, ay, line, integral, att_ref)
        cap_total = min([1.0] + list(caps.values())) * pump_scale
        return new_state, Output(spools, rods, (cvx * scale, cvy * scale), cap_total, caps, pump_scale,
                                 flags, modes.recommendation(flags))

    def manual(self, state: CoordinatorState, pose: Pose, command: Command, dt_s: float,
               diverter: bool) -> tuple[CoordinatorState, Output]:
        """Manual mode: one lever per valve section (Y boom, X arm, buttons stand), as on a conventional machine.

        A full lever asks for the section's full flow; the rod velocity that gives is then held to the rod
        acceleration limit (a lever let go stops its section at once) and passed through the same stroke, reach
        and pump limits as coordinated motion.
        """
        cfg = self.config
        levers_in = (command.y, command.x, command.stand)
        wanted = []
        for lever, cyl, valve in zip(levers_in, self.machine.cylinders, self._valves()):
            flow = shape_axis(lever, cfg.deadband, cfg.manual_expo) * valve.full_flow_l_min(lever)
            wanted.append(velocity_for_flow_m_s(cyl, flow))
        step = cfg.manual_rod_accel_m_s2 * dt_s
        rods = tuple(0.0 if w == 0.0 else prev + max(-step, min(step, w - prev))
                     for prev, w in zip(state.rods_m_s, wanted))
        caps: dict[str, float] = {}
        vx, vy = cgd_velocity_from_rods(self.machine, pose.theta1, pose.theta2, rods, pose.cgd_rad)
        factor, limit = self.workspace_factor(pose, vx, vy)
        if limit is not None:
            caps[limit] = factor
        stroke = self.stroke_cap(pose, rods)
        if stroke < 1.0:
            caps["stroke"] = stroke
        factor = min(factor, stroke)
        rods = tuple(v * factor for v in rods)
        spools, rods, pump_scale = self._to_spools(rods, diverter)
        flags = 0
        if "reach" in caps:
            flags |= int(modes.Mode.MAX_REACH if vx > 0 else modes.Mode.MIN_REACH)
        if "stroke" in caps:
            flags |= int(modes.Mode.STROKE_END)
        if pump_scale < 1.0:
            flags |= int(modes.Mode.PUMP_FLOW)
        new_state = replace(reset(state), rods_m_s=rods)  # type: ignore[arg-type]
        return new_state, Output(spools, rods, (vx * factor * pump_scale, vy * factor * pump_scale),
                                 factor * pump_scale, caps, pump_scale, flags, modes.recommendation(flags))

    def _to_spools(self, rods: tuple[float, ...], diverter: bool) -> tuple[tuple[float, float, float], tuple[float, ...], float]:
        """Rod velocities -> flows -> one common pump scale -> spools through each section's characteristic."""
        flows = flow_l_min(self.machine, rods)  # type: ignore[arg-type]
        total = abs(flows[0]) + abs(flows[1]) + abs(flows[2])
        cap = self.pump_capacity_l_min(diverter)
        scale = 1.0
        for q, valve in zip(flows, self._valves()):
            full = valve.full_flow_l_min(q)
            if abs(q) > full:
                scale = min(scale, full / abs(q))
        if total * scale > cap:
            scale = cap / total
        spools = tuple(v.spool_permille(q * scale) for v, q in zip(self._valves(), flows))
        return spools, tuple(r * scale for r in rods), scale  # type: ignore[return-value]


def _steady_eval(machine: Machine, pose: Pose, vx: float, vy: float,
                 pump_capacity_l_min: float | None = None) -> Evaluation:
    """The kinematic layer at the measured pose for a steady CGD velocity: the caps' prediction and the flags."""
    return evaluate_joints(machine, pose.theta1, pose.theta2, vx, vy, cgd_rad=pose.cgd_rad,
                           pump_capacity_l_min=pump_capacity_l_min, measured_rod_velocity_m_s=pose.rod_velocity_m_s)


def _at_rest(state: CoordinatorState) -> tuple[CoordinatorState, Output]:
    """Coordinated motion at rest (stick at neutral, stop finished): valves centred, the attitude reference kept."""
    return replace(reset(state), attitude_ref_rad=state.attitude_ref_rad), Output(NEUTRAL, NEUTRAL, (0.0, 0.0), 1.0)


def reset(state: CoordinatorState) -> CoordinatorState:
    """The state after motion stopped: no velocity, no latched line or attitude."""
    return replace(state, vx_m_s=0.0, vy_m_s=0.0, ax_m_s2=0.0, ay_m_s2=0.0, line=None, line_integral_m_s=0.0,
                   attitude_ref_rad=None, rods_m_s=(0.0, 0.0, 0.0))


__all__ = ["Command", "Coordinator", "CoordinatorConfig", "CoordinatorState", "Line", "NEUTRAL", "Output", "Pose",
           "pose_from_rods", "rate_limit_vector", "reset", "shape_axis", "shape_stick", "stop_speed"]
