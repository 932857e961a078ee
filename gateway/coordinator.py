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
    expo: float = 0.3
    speed_standard_m_s: float = 0.39
    speed_diverter_m_s: float = 0.67
    max_accel_m_s2: float = 0.6
    max_jerk_m_s3: float = 4.0
    brake_accel_m_s2: float = 0.35
    approach_time_constant_s: float = 0.12
    reach_stop_margin_m: float = 0.003
    stroke_stop_margin_m: float = 0.025
    rod_brake_accel_m_s2: float = 0.3
    singularity_slow_condition: float = 6.0
    path_hold_gain_1_s: float = 2.5
    path_hold_integral_1_s2: float = 3.0
    path_hold_max_m_s: float = 0.12
    attitude_gain_1_s: float = 3.0
    attitude_deadband_rad: float = 0.003
    attitude_max_rad_s: float = 0.3
    manual_expo: float = 0.0
    manual_rod_accel_m_s2: float = 1.0


BOUNDS: Mapping[str, Bound] = {
    "deadband": Bound(0.0, 0.5, "a share of the lever's travel"),
    "expo": Bound(0.0, 1.0, "0 linear .. 1 cubic"),
    "speed_standard_m_s": Bound(0.01, 0.67, "at most Table 1's diverter speed, what the valves and pump are sized for"),
    "speed_diverter_m_s": Bound(0.01, 0.67, "at most Table 1's diverter speed"),
    "max_accel_m_s2": Bound(0.05, 2.0, "the CGD's acceleration: more swings the felling head"),
    "max_jerk_m_s3": Bound(0.5, 20.0, "the CGD's jerk"),
    "brake_accel_m_s2": Bound(0.05, 2.0, "the deceleration planned toward a reach limit"),
    "approach_time_constant_s": Bound(0.02, 1.0, "a few cycles .. a second"),
    "reach_stop_margin_m": Bound(0.0, 0.1, "stop inside the reach limits, never beyond"),
    "stroke_stop_margin_m": Bound(0.005, 0.2, "at least the 5 mm stroke tolerance before an end stop"),
    "rod_brake_accel_m_s2": Bound(0.05, 2.0, "the rod deceleration planned toward an end stop"),
    "singularity_slow_condition": Bound(1.0, 1000.0, "a condition number (and below the machine's limit, checked "
                                                     "against the machine file)"),
    "path_hold_gain_1_s": Bound(0.0, 10.0, "more than 10 /s oscillates against the 60 ms valve lag"),
    "path_hold_integral_1_s2": Bound(0.0, 20.0, "the path hold's integral gain"),
    "path_hold_max_m_s": Bound(0.0, 0.3, "a correction, not a motion of its own"),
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
class CoordinatorState:
    """What the coordinator carries from one cycle to the next (reset whenever motion is not allowed)."""

    vx_m_s: float = 0.0
    vy_m_s: float = 0.0
    ax_m_s2: float = 0.0
    ay_m_s2: float = 0.0
    line_y_m: float | None = None
    line_integral_m_s: float = 0.0
    attitude_ref_rad: float | None = None
    rods_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)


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


def _rate_limit(v: float, a: float, target: float, dt: float, amax: float, jmax: float) -> tuple[float, float]:
    """Move v toward target with |a| <= amax and |da/dt| <= jmax, easing in so the target is met without overshoot."""
    err = target - v
    want = math.copysign(min(amax, math.sqrt(2.0 * jmax * abs(err))), err) if err else 0.0
    if abs(err) < 1e-12:
        want = 0.0
    a_new = a + max(-jmax * dt, min(jmax * dt, want - a))
    v_new = v + 0.5 * (a + a_new) * dt
    if (target - v_new) * err < 0.0:
        v_new, a_new = target, 0.0
    return v_new, a_new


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

    def max_speed_m_s(self, diverter: bool) -> float:
        """CGD speed at full deflection in the active speed mode (Table 1: 0.39 / 0.67 m/s)."""
        return self.config.speed_diverter_m_s if diverter else self.config.speed_standard_m_s

    def pump_capacity_l_min(self, diverter: bool) -> float:
        """Pump flow available to the three sections in the active speed mode."""
        return self.machine.hydraulics.pump_capacity_l_min(diverter)

    def reach_cap(self, pose: Pose, vx: float, vy: float) -> tuple[float, float]:
        """Largest velocity components toward the reach limits that still stop at them (direction-aware)."""
        cfg = self.config
        appr = self.machine.approach
        vx_cap = abs(vx)
        if vx > 0.0:
            vx_cap = min(vx, stop_speed(appr.max_reach_m - cfg.reach_stop_margin_m - pose.x_m,
                                        cfg.brake_accel_m_s2, cfg.approach_time_constant_s))
        elif vx < 0.0:
            vx_cap = min(-vx, stop_speed(pose.x_m - appr.min_reach_m - cfg.reach_stop_margin_m,
                                         cfg.brake_accel_m_s2, cfg.approach_time_constant_s))
        return vx_cap, abs(vy)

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
            allowed = stop_speed(room, cfg.rod_brake_accel_m_s2, cfg.approach_time_constant_s)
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

    def _path_hold(self, state: CoordinatorState, pose: Pose, want_vx: float, want_vy: float,
                   dt_s: float) -> tuple[float | None, float, float]:
        """PI correction back toward the line latched when a straight horizontal approach began.

        Latched while the operator asks for horizontal motion only; released by any vertical command. The
        integral removes the steady offset a valve's deadband or gain error would leave; it is clamped with
        the output (anti-windup).
        """
        cfg = self.config
        if want_vy != 0.0 or want_vx == 0.0:
            return None, 0.0, 0.0
        line_y = pose.y_m if state.line_y_m is None else state.line_y_m
        err = line_y - pose.y_m
        lim = cfg.path_hold_max_m_s
        integral = max(-lim, min(lim, state.line_integral_m_s + cfg.path_hold_integral_1_s2 * err * dt_s))
        hold = max(-lim, min(lim, cfg.path_hold_gain_1_s * err + integral))
        return line_y, integral, hold

    def coordinated(self, state: CoordinatorState, pose: Pose, command: Command, dt_s: float,
                    diverter: bool) -> tuple[CoordinatorState, Output]:
        """One cycle of coordinated (CGD) control.

        A joystick back at neutral stops at once (valves centred, as when a lever is let go): the acceleration and
        jerk limits shape every motion the operator asks for, never the stop. The kinematic layer runs once, at
        the measured pose for the operator's wanted velocity (steady phase):
        that prediction sets the acceleration cap and every unfavourable-mode flag the cab sees. The command
        itself only needs rod velocities, from the link rates through the lever arms.
        """
        cfg = self.config
        vmax = self.max_speed_m_s(diverter)
        want_vx = shape_axis(command.y, cfg.deadband, cfg.expo) * vmax
        want_vy = shape_axis(command.x, cfg.deadband, cfg.expo) * vmax
        if want_vx == 0.0 and want_vy == 0.0:
            return replace(reset(state), attitude_ref_rad=state.attitude_ref_rad), Output(
                NEUTRAL, NEUTRAL, (0.0, 0.0), 1.0)
        steady = _steady_eval(self.machine, pose, want_vx, want_vy, self.pump_capacity_l_min(diverter))
        caps = {
            "accel": self.accel_cap(steady) if (want_vx or want_vy) else 1.0,
            "singularity": self.singularity_cap(float(steady.condition)),
        }
        factor = min(caps.values())
        tvx, tvy = want_vx * factor, want_vy * factor
        vx, ax = _rate_limit(state.vx_m_s, state.ax_m_s2, tvx, dt_s, cfg.max_accel_m_s2, cfg.max_jerk_m_s3)
        vy, ay = _rate_limit(state.vy_m_s, state.ay_m_s2, tvy, dt_s, cfg.max_accel_m_s2, cfg.max_jerk_m_s3)
        cap_x, _ = self.reach_cap(pose, vx, vy)
        if abs(vx) > cap_x:
            caps["reach"] = cap_x / abs(vx)
            vx = math.copysign(cap_x, vx)
            ax = 0.0
        line_y, integral, hold = self._path_hold(state, pose, want_vx, want_vy, dt_s)
        att_ref = pose.cgd_rad if state.attitude_ref_rad is None else state.attitude_ref_rad
        att_err = att_ref - pose.cgd_rad
        att_err = 0.0 if abs(att_err) < cfg.attitude_deadband_rad else att_err
        att_rate = max(-cfg.attitude_max_rad_s, min(cfg.attitude_max_rad_s, cfg.attitude_gain_1_s * att_err))
        rates = link_rates(self.machine, pose.theta1, pose.theta2, vx, vy + hold)
        rods = tuple(float(v) for v in rod_velocities_m_s(self.machine, pose.theta1, pose.theta2, rates.omega1,
                                                          rates.omega2, pose.cgd_rad, att_rate))
        stroke = self.stroke_cap(pose, rods)
        if stroke < 1.0:
            caps["stroke"] = stroke
            rods = tuple(v * stroke for v in rods)
        spools, rods, pump_scale = self._to_spools(rods, diverter)
        flags = int(steady.flags.bits())
        scale = stroke * pump_scale
        new_state = CoordinatorState(vx * scale, vy * scale, ax, ay, line_y, integral, att_ref)
        cap_total = min([1.0] + list(caps.values())) * pump_scale
        return new_state, Output(spools, rods, (vx * scale, (vy + hold) * scale), cap_total, caps, pump_scale,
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
            flow = shape_axis(lever, cfg.deadband, cfg.manual_expo) * valve.flow_at_full_l_min
            wanted.append(velocity_for_flow_m_s(cyl, flow))
        step = cfg.manual_rod_accel_m_s2 * dt_s
        rods = tuple(0.0 if w == 0.0 else prev + max(-step, min(step, w - prev))
                     for prev, w in zip(state.rods_m_s, wanted))
        caps: dict[str, float] = {}
        vx, vy = cgd_velocity_from_rods(self.machine, pose.theta1, pose.theta2, rods, pose.cgd_rad)
        cap_x, _ = self.reach_cap(pose, vx, vy)
        factor = 1.0
        if abs(vx) > cap_x:
            factor = cap_x / abs(vx)
            caps["reach"] = factor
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
            if abs(q) > valve.flow_at_full_l_min:
                scale = min(scale, valve.flow_at_full_l_min / abs(q))
        if total * scale > cap:
            scale = cap / total
        spools = tuple(v.spool_permille(q * scale) for v, q in zip(self._valves(), flows))
        return spools, tuple(r * scale for r in rods), scale  # type: ignore[return-value]


def _steady_eval(machine: Machine, pose: Pose, vx: float, vy: float,
                 pump_capacity_l_min: float | None = None) -> Evaluation:
    """The kinematic layer at the measured pose for a steady CGD velocity: the caps' prediction and the flags."""
    return evaluate_joints(machine, pose.theta1, pose.theta2, vx, vy, cgd_rad=pose.cgd_rad,
                           pump_capacity_l_min=pump_capacity_l_min, measured_rod_velocity_m_s=pose.rod_velocity_m_s)


def reset(state: CoordinatorState) -> CoordinatorState:
    """The state after motion stopped: no velocity, no latched line or attitude."""
    return replace(state, vx_m_s=0.0, vy_m_s=0.0, ax_m_s2=0.0, ay_m_s2=0.0, line_y_m=None, line_integral_m_s=0.0,
                   attitude_ref_rad=None, rods_m_s=(0.0, 0.0, 0.0))


__all__ = ["Command", "Coordinator", "CoordinatorConfig", "CoordinatorState", "NEUTRAL", "Output", "Pose",
           "pose_from_rods", "reset", "shape_axis", "stop_speed"]
