"""Scripted operators: what a person does with the joystick, as pure step functions of time and observed pose.

Each operator is a frozen dataclass of parameters with ``start() -> state`` and
``step(state, t_s, pose, gateway) -> (state, JoystickCommand)``; ``Scripted`` wraps one with its state for
callers that want ``command(t, pose)``. Joystick axes (BJM1): Y forward +, X right +. Coordinated mode:
Y moves the CGD toward the tree (+x), X moves it up (+y). Manual mode: Y drives the boom valve (+ extend),
X the arm valve (+ extend), the stand buttons the stand valve. The gateway toggles the mode on a
mode-button press while it is READY (joystick at neutral, enable released).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Mapping, Protocol

from gateway.codec import ActiveMode
from gateway.config import ButtonConfig
from gateway.coordinator import CoordinatorConfig
from gateway.kinematics.cylinders import lever_arms_m
from gateway.kinematics.geometry import Machine
from gateway.kinematics.motion import stop_from
from gateway.safety import State

from .machine import MachinePose


@dataclass(frozen=True)
class JoystickCommand:
    """One joystick reading: axes in -1..1 and the buttons that are pressed ({n: 1}; missing = released)."""

    x: float = 0.0
    y: float = 0.0
    buttons: Mapping[int, int] = field(default_factory=dict)

    def pressed(self, n: int) -> bool:
        """True if button n is pressed."""
        return self.buttons.get(n, 0) == 1

    @property
    def neutral(self) -> bool:
        """Both axes at rest."""
        return self.x == 0.0 and self.y == 0.0


@dataclass(frozen=True)
class GatewayView:
    """What the operator sees of the gateway on the cab display (from GatewayStatus)."""

    state: State
    mode: ActiveMode
    cgd_x_m: float | None = None
    cgd_y_m: float | None = None


@dataclass(frozen=True)
class OperatorState:
    """Common memory of a scripted operator: its phase, when each phase began, and timed marks."""

    phase: str
    phase_times: tuple[tuple[str, float], ...] = ()
    marks: tuple[tuple[str, float], ...] = ()
    phase_start_s: float = 0.0
    last_t_s: float | None = None
    anchor: tuple[float, float, float] | None = None
    """(t, x, y) where the CGD last moved by more than the stop distance: the stop detector."""
    extra: Mapping[str, Any] = field(default_factory=dict)


class Operator(Protocol):
    """A scripted operator: pure step from (state, time, observed pose, gateway display) to a command."""

    def start(self) -> OperatorState: ...

    def step(self, state: OperatorState, t_s: float, pose: MachinePose,
             gateway: GatewayView | None = None) -> tuple[OperatorState, JoystickCommand]: ...


def _enter(state: OperatorState, phase: str, t_s: float) -> OperatorState:
    return replace(state, phase=phase, phase_start_s=t_s, phase_times=state.phase_times + ((phase, t_s),))


def _mark(state: OperatorState, name: str, t_s: float) -> OperatorState:
    if any(n == name for n, _ in state.marks):
        return state
    return replace(state, marks=state.marks + ((name, t_s),))


def mark_time(state: OperatorState, name: str) -> float | None:
    """Time of a mark or of a phase's start (first occurrence), None if it has not happened."""
    for n, t in state.marks + state.phase_times:
        if n == name:
            return t
    return None


def _track_stop(state: OperatorState, t_s: float, pose: MachinePose, distance_m: float) -> OperatorState:
    """Move the stop detector's anchor whenever the CGD has moved more than distance_m from it."""
    a = state.anchor
    if a is None or math.hypot(pose.cgd_x_m - a[1], pose.cgd_y_m - a[2]) > distance_m:
        return replace(state, anchor=(t_s, pose.cgd_x_m, pose.cgd_y_m))
    return state


def _stopped_for(state: OperatorState, t_s: float) -> float:
    """How long the CGD has stayed within the stop distance (s)."""
    return 0.0 if state.anchor is None else t_s - state.anchor[0]


ACK_PERIOD_S = 0.6
ACK_PRESS_S = 0.1
"""Before moving, an operator who sees FAULT (e.g. a node that came up late) acknowledges it as a person
would: joystick at neutral, a short enable press every ACK_PERIOD_S until the display shows READY."""


def _ready(gateway: GatewayView | None) -> bool:
    """No display seen (no gateway) counts as ready; otherwise the gateway must show READY."""
    return gateway is None or gateway.state == State.READY


def _remember(history: tuple[tuple[float, MachinePose], ...], t_s: float, pose: MachinePose,
              keep_s: float) -> tuple[tuple[float, MachinePose], ...]:
    """Add the pose seen now and forget what is older than keep_s (the oldest kept is what a person reacts to)."""
    history = history + ((t_s, pose),)
    while len(history) > 1 and history[1][0] <= t_s - keep_s:
        history = history[1:]
    return history


MODE_PHASES = ("neutral", "mode", "mode_release")


def _mode_switch(op: Any, s: OperatorState, extra: dict[str, Any], t_s: float, in_phase: float,
                 gateway: GatewayView | None) -> OperatorState:
    """A person switching the gateway to manual: at rest press the mode button, let go, check the display, try
    again (at most op.mode_tries) if it does not show MANUAL; then on to 'enable'."""
    if s.phase == "neutral" and in_phase >= op.neutral_s and _ready(gateway):
        extra["tries"] += 1
        return _enter(s, "mode", t_s)
    if s.phase == "mode" and in_phase >= op.press_s:
        return _enter(s, "mode_release", t_s)
    if s.phase == "mode_release" and in_phase >= op.mode_confirm_s:
        retry = gateway is not None and gateway.mode != ActiveMode.MANUAL and extra["tries"] < op.mode_tries
        return _enter(s, "neutral" if retry else "enable", t_s)
    return s


def _stand_button(op: Any, seen: MachinePose, stand_j: float, held: int) -> int:
    """The stand button a person presses to level the CGD (+1 extend, -1 retract, 0 none): from attitude_tol_rad
    off level, and held until within attitude_settle_rad."""
    e_att = op.machine.cgd_attitude_rad - seen.cgd_attitude_rad
    if abs(e_att) > op.attitude_tol_rad or (held != 0 and abs(e_att) > op.attitude_settle_rad):
        return int(_sign(e_att * stand_j))
    return 0


@dataclass(frozen=True)
class IdleOperator:
    """Hands off: joystick at neutral, no buttons."""

    def start(self) -> OperatorState:
        return OperatorState("idle", (("idle", 0.0),))

    def step(self, state: OperatorState, t_s: float, pose: MachinePose,
             gateway: GatewayView | None = None) -> tuple[OperatorState, JoystickCommand]:
        return replace(state, last_t_s=t_s), JoystickCommand()


@dataclass(frozen=True)
class ApproachOperator:
    """Coordinated approach: neutral, enable (held), Y full forward to max reach, hold, Y back, release.

    Phases: neutral, enable, forward, hold, back, release, done. Marks: left_start (CGD moved 10 mm),
    at_max_reach (within arrive_tol_m of max_reach_m), stopped_forward, back_at_start; the bench measures
    the approach time from them.
    """

    deflection: float = 1.0
    """Y deflection pushed forward, and pulled back on the way home (1: full stick)."""
    max_reach_m: float = 8.0
    """Where the push forward goes: the reach limit of the packaged LP-19's approach."""
    return_x_m: float = 3.8
    """Where the way back ends: the approach's minimum reach."""
    neutral_s: float = 0.3
    """At neutral at least this long, and READY on the display, before enable is pressed."""
    enable_settle_s: float = 0.2
    """Enable held at neutral this long before the stick moves (the gateway arms on the press)."""
    hold_s: float = 0.5
    """At the far end, enable held at neutral this long before the way back."""
    release_s: float = 0.3
    """After the way back, enable held at neutral this long, then done."""
    near_reach_m: float = 0.5
    """Stopping closer than this to max reach ends the forward push."""
    arrive_tol_m: float = 0.02
    """Within this of max_reach_m the CGD is there: the at_max_reach mark."""
    return_tol_m: float = 0.05
    """Within this of return_x_m the CGD is home: the back_at_start mark."""
    stop_distance_m: float = 0.005
    """The CGD staying within this of where it was counts as standing still (the stop detector)."""
    stop_window_s: float = 0.3
    """Standing still this long ends a push (near max reach) or the way back (away from it)."""
    forward_timeout_s: float = 40.0
    """The push forward ends after this long whatever the CGD does."""
    back_timeout_s: float = 40.0
    """The way back ends after this long likewise."""
    neutral_timeout_s: float = 5.0
    """Press enable after this long at neutral even if the gateway never shows READY."""
    buttons: ButtonConfig = ButtonConfig()
    """The gateway's button assignment: which one is enable."""

    def start(self) -> OperatorState:
        return OperatorState("neutral", (("neutral", 0.0),))

    def step(self, state: OperatorState, t_s: float, pose: MachinePose,
             gateway: GatewayView | None = None) -> tuple[OperatorState, JoystickCommand]:
        s = _track_stop(replace(state, last_t_s=t_s), t_s, pose, self.stop_distance_m)
        in_phase = t_s - s.phase_start_s
        x = pose.cgd_x_m
        released_s = t_s - s.extra.get("ack_t", -1.0)
        if s.phase == "neutral" and in_phase >= self.neutral_s and released_s >= ACK_PRESS_S and (
                _ready(gateway) or in_phase >= self.neutral_timeout_s):
            s = _enter(s, "enable", t_s)
        elif s.phase == "enable" and in_phase >= self.enable_settle_s:
            s = replace(_enter(s, "forward", t_s), extra={"x0": x})
        elif s.phase == "forward":
            if x > s.extra["x0"] + 0.01:
                s = _mark(s, "left_start", t_s)
            if x >= self.max_reach_m - self.arrive_tol_m:
                s = _mark(s, "at_max_reach", t_s)
            stopped = _stopped_for(s, t_s) >= self.stop_window_s and x >= self.max_reach_m - self.near_reach_m
            if stopped or in_phase >= self.forward_timeout_s:
                s = _enter(_mark(s, "stopped_forward", t_s), "hold", t_s)
        elif s.phase == "hold" and in_phase >= self.hold_s:
            s = replace(_enter(s, "back", t_s), anchor=(t_s, pose.cgd_x_m, pose.cgd_y_m))
        elif s.phase == "back":
            home = x <= self.return_x_m + self.return_tol_m
            stopped = _stopped_for(s, t_s) >= self.stop_window_s and x < self.max_reach_m - self.near_reach_m
            if home:
                s = _mark(s, "back_at_start", t_s)
            if home or stopped or in_phase >= self.back_timeout_s:
                s = _enter(s, "release", t_s)
        elif s.phase == "release" and in_phase >= self.release_s:
            s = _enter(s, "done", t_s)
        enable = {self.buttons.enable: 1} if s.phase in ("enable", "forward", "hold", "back", "release") else {}
        if s.phase == "neutral" and gateway is not None and gateway.state == State.FAULT:
            acknowledge = in_phase >= self.neutral_s and (in_phase % ACK_PERIOD_S) < ACK_PRESS_S
            if acknowledge:
                enable = {self.buttons.enable: 1}
                s = replace(s, extra={**s.extra, "ack_t": t_s})
        y = {"forward": self.deflection, "back": -self.deflection}.get(s.phase, 0.0)
        return s, JoystickCommand(0.0, y, enable)


def cgd_per_rod(machine: Machine, pose: MachinePose) -> tuple[tuple[float, float], tuple[float, float], float]:
    """CGD motion per metre of rod, each cylinder alone: (dx, dy) for boom and arm, d(attitude) for the stand.

    From the lever arms dL/dq of the kinematic layer: the boom rotates A about O1, the arm A about B, the
    stand turns the CGD frame.
    """
    lb, la, ls = lever_arms_m(machine, pose.theta1_rad, pose.theta2_rad, pose.cgd_attitude_rad)
    ax, ay, bx, by = pose.cgd_x_m, pose.cgd_y_m, pose.elbow_x_m, pose.elbow_y_m
    boom = (-ay / float(lb), ax / float(lb))
    arm = (-(ay - by) / float(la), (ax - bx) / float(la))
    return boom, arm, 1.0 / float(ls)


def _sign(v: float) -> float:
    return 1.0 if v > 0.0 else -1.0 if v < 0.0 else 0.0


def _slew(current: float, target: float, max_step: float) -> float:
    return current + min(max(target - current, -max_step), max_step)


@dataclass(frozen=True)
class ManualLeverOperator:
    """Baseline: a person reaching out to target_x_m in manual mode, one valve lever at a time (or roughly both).

    Switches the gateway to manual (mode button at neutral, enable released), presses enable, then works the
    arm lever toward the tree and the boom lever in bursts whenever the height they see (reaction_s old)
    leaves the tolerance band; the stand buttons correct the CGD's attitude the same way. Lever directions
    come from the kinematics at the observed pose (cgd_per_rod), so the operator adapts along the way.
    Phases: neutral, mode, mode_release, enable, work, arrived, done.
    """

    machine: Machine
    """The kinematics the operator reads the levers' directions from (cgd_per_rod) and the level attitude."""
    target_x_m: float = 8.0
    """The reach worked toward; arrived within arrive_tol_m of it, as seen."""
    height_m: float | None = None
    """Height to hold; None holds the height at the start of work."""
    tolerance_m: float = 0.15
    """Height error, as seen, that starts a boom burst."""
    settle_m: float = 0.05
    """A burst goes on until the height error is within this."""
    reaction_s: float = 0.3
    """The operator acts on the pose seen this long ago: a person's reaction time."""
    reach_lever: float = 0.4
    """Arm lever while farther than slow_zone_m from the target."""
    slow_lever: float = 0.2
    """Arm lever within slow_zone_m of the target."""
    slow_zone_m: float = 0.8
    """Distance to the target where the arm lever eases to slow_lever."""
    burst_lever: float = 0.2
    """Boom lever in a burst per tolerance_m of height error (in proportion to the error, full at most)."""
    arm_during_burst: float = 0.3
    """Arm lever kept during a boom burst, as a fraction: 0 = strictly one lever at a time."""
    lever_rate_per_s: float = 4.0
    """How fast a hand moves a lever, in lever travel per second (4: from neutral to full in 0.25 s)."""
    attitude_tol_rad: float = math.radians(8.0)
    """CGD attitude error, as seen, at which a stand button is pressed."""
    attitude_settle_rad: float = math.radians(2.0)
    """The stand button is held until the error is within this."""
    correct_attitude: bool = True
    """False: the stand buttons are never pressed."""
    arrive_tol_m: float = 0.1
    """Within this of target_x_m, as seen, the work is done."""
    neutral_s: float = 0.3
    """At neutral this long, and READY on the display, before the mode press."""
    press_s: float = 0.15
    """How long the mode button is held."""
    mode_confirm_s: float = 0.4
    """Wait after the mode press before checking the display: GatewayStatus comes every 100 ms."""
    enable_settle_s: float = 0.2
    """Enable held this long before the levers move."""
    hold_s: float = 0.5
    """After arriving, enable held at rest this long, then done."""
    mode_tries: int = 3
    """Mode presses at the most while the display does not show MANUAL."""
    work_timeout_s: float = 120.0
    """The work ends after this long even short of the target."""
    buttons: ButtonConfig = ButtonConfig()
    """The gateway's button assignment: enable, the mode button and the stand buttons."""

    def start(self) -> OperatorState:
        return OperatorState("neutral", (("neutral", 0.0),),
                             extra={"history": (), "lever": (0.0, 0.0), "burst": False, "stand": 0, "tries": 0})

    def step(self, state: OperatorState, t_s: float, pose: MachinePose,
             gateway: GatewayView | None = None) -> tuple[OperatorState, JoystickCommand]:
        dt_s = 0.0 if state.last_t_s is None else max(t_s - state.last_t_s, 0.0)
        s = replace(state, last_t_s=t_s)
        extra = dict(s.extra)
        extra["history"] = _remember(extra["history"], t_s, pose, self.reaction_s)
        seen = extra["history"][0][1]
        in_phase = t_s - s.phase_start_s
        b = self.buttons
        if s.phase in MODE_PHASES:
            s = _mode_switch(self, s, extra, t_s, in_phase, gateway)
        elif s.phase == "enable" and in_phase >= self.enable_settle_s:
            s = _enter(s, "work", t_s)
            if self.height_m is None:
                extra["height"] = pose.cgd_y_m
        elif s.phase == "work" and (seen.cgd_x_m >= self.target_x_m - self.arrive_tol_m
                                    or in_phase >= self.work_timeout_s):
            s = _enter(s, "arrived", t_s)
        elif s.phase == "arrived" and in_phase >= self.hold_s:
            s = _enter(s, "done", t_s)

        arm_target, boom_target, stand = 0.0, 0.0, 0
        if s.phase == "work":
            arm_target, boom_target, stand, extra["burst"] = self._levers(seen, extra)
            extra["stand"] = stand
        step_max = self.lever_rate_per_s * dt_s
        arm, boom = extra["lever"]
        arm, boom = _slew(arm, arm_target, step_max), _slew(boom, boom_target, step_max)
        if s.phase != "work":
            arm, boom = 0.0, 0.0
        extra["lever"] = (arm, boom)
        pressed: dict[int, int] = {}
        if s.phase == "mode":
            pressed[b.mode_toggle] = 1
        if s.phase in ("enable", "work", "arrived"):
            pressed[b.enable] = 1
        if stand > 0:
            pressed[b.stand_extend] = 1
        elif stand < 0:
            pressed[b.stand_retract] = 1
        return replace(s, extra=extra), JoystickCommand(arm, boom, pressed)

    def _levers(self, seen: MachinePose, extra: dict[str, Any]) -> tuple[float, float, int, bool]:
        """Lever targets (arm = X, boom = Y), stand button (+1 extend, -1 retract) and whether a boom burst runs."""
        height = self.height_m if self.height_m is not None else extra["height"]
        boom_j, arm_j, stand_j = cgd_per_rod(self.machine, seen)
        ex = self.target_x_m - seen.cgd_x_m
        ey = height - seen.cgd_y_m
        burst = abs(ey) > self.tolerance_m or (extra["burst"] and abs(ey) > self.settle_m)
        boom = 0.0
        if burst:
            boom = _sign(ey) * _sign(boom_j[1]) * min(1.0, self.burst_lever * abs(ey) / self.tolerance_m)
        arm = _sign(ex) * _sign(arm_j[0]) * (self.reach_lever if ex > self.slow_zone_m else self.slow_lever)
        if burst:
            arm *= self.arm_during_burst
        stand = _stand_button(self, seen, stand_j, extra["stand"]) if self.correct_attitude else 0
        return arm, boom, stand, burst


@dataclass(frozen=True)
class Leg:
    """One straight leg of a job: to (x_m, y_m), then dwell_s at rest (enable held) before the next leg."""

    x_m: float
    y_m: float
    dwell_s: float = 0.5
    deflection: float = 1.0


@dataclass(frozen=True)
class LegsOperator:
    """A job made of straight legs, coordinated (the stick points along each leg) or manual (two levers).

    Coordinated: at each leg's start the stick is set along the line from where the CGD is to the leg's end
    and held there; it is let go when the remaining distance is what the controlled stop needs at the speed
    seen, then the operator waits until the CGD is at rest and dwells. Manual (the baseline): the gateway is
    switched to manual first; a person re-aims the boom and arm levers at the leg's end from the pose they
    saw reaction_s ago, in lever steps of lever_step, and corrects the attitude with the stand buttons.
    Phases: neutral, [mode, mode_release,] enable, then legK, stopK, dwellK per leg (K from 1), release, done.
    """

    legs: tuple[Leg, ...]
    machine: Machine | None = None
    manual: bool = False
    stop_accel_m_s2: float = CoordinatorConfig.stop_accel_m_s2
    """The gateway's controlled stop, as the operator has learnt it (the default coordination tuning's)."""
    stop_jerk_m_s3: float = CoordinatorConfig.stop_jerk_m_s3
    release_lead_s: float = 0.08
    """Let go this much earlier than the stop needs: a joystick period and the valves' flow lag (an operator
    learns it)."""
    neutral_s: float = 0.3
    press_s: float = 0.15
    mode_confirm_s: float = 0.4
    mode_tries: int = 3
    enable_settle_s: float = 0.2
    release_s: float = 0.3
    stop_distance_m: float = 0.002
    stop_window_s: float = 0.3
    arrive_tol_m: float = 0.01
    manual_arrive_tol_m: float = 0.05
    """A person with levers calls a leg done within this of its end (as seen, reaction_s late); at 3 cm the
    scripted person circled the end point for the 40 s leg timeout on 4 of 19 legs."""
    leg_timeout_s: float = 40.0
    reaction_s: float = 0.3
    lever_step: float = 0.1
    lever_rate_per_s: float = 4.0
    slow_zone_m: float = 0.3
    min_deflection: float = 0.15
    """The smallest lever deflection a person uses near a leg's end (inside slow_zone_m the levers ease off
    toward it; 0.3 overshot by more than the arrival tolerance, seen 0.3 s late)."""
    attitude_tol_rad: float = math.radians(8.0)
    attitude_settle_rad: float = math.radians(2.0)
    buttons: ButtonConfig = ButtonConfig()

    def start(self) -> OperatorState:
        return OperatorState("neutral", (("neutral", 0.0),),
                             extra={"history": (), "lever": (0.0, 0.0), "stand": 0, "tries": 0, "leg": 0})

    def _stop_distance_m(self, speed_m_s: float) -> float:
        """What the gateway's controlled stop needs from this speed (its S-curve)."""
        return stop_from(speed_m_s, self.stop_accel_m_s2, self.stop_jerk_m_s3)[1] if speed_m_s > 0.0 else 0.0

    def step(self, state: OperatorState, t_s: float, pose: MachinePose,
             gateway: GatewayView | None = None) -> tuple[OperatorState, JoystickCommand]:
        dt_s = 0.0 if state.last_t_s is None else max(t_s - state.last_t_s, 0.0)
        s = _track_stop(replace(state, last_t_s=t_s), t_s, pose, self.stop_distance_m)
        extra = dict(s.extra)
        history = extra["history"] = _remember(extra["history"], t_s, pose, max(self.reaction_s, 0.05))
        seen = history[0][1]
        speed = 0.0
        recent = next((h for h in history if h[0] >= t_s - 0.05), history[0])
        if t_s > recent[0]:
            speed = math.hypot(pose.cgd_x_m - recent[1].cgd_x_m, pose.cgd_y_m - recent[1].cgd_y_m) / (t_s - recent[0])
        in_phase = t_s - s.phase_start_s + 1e-9
        k = extra["leg"]
        ph = s.phase
        if self.manual and ph in MODE_PHASES:
            s = _mode_switch(self, s, extra, t_s, in_phase, gateway)
        elif ph == "neutral" and in_phase >= self.neutral_s and _ready(gateway):
            s = _enter(s, "enable", t_s)
        elif (ph == "enable" and in_phase >= self.enable_settle_s) or (
                ph.startswith("dwell") and in_phase >= self.legs[k - 1].dwell_s):
            if k == len(self.legs):
                s = _enter(s, "release", t_s)
            else:
                k += 1
                s = _enter(s, f"leg{k}", t_s)
                leg = self.legs[k - 1]
                dx, dy = leg.x_m - pose.cgd_x_m, leg.y_m - pose.cgd_y_m
                d = math.hypot(dx, dy) or 1.0
                extra.update(leg=k, start=(pose.cgd_x_m, pose.cgd_y_m), dir=(dx / d, dy / d), length=d)
        elif ph.startswith("leg"):
            leg = self.legs[k - 1]
            (x0, y0), (ux, uy) = extra["start"], extra["dir"]
            along = (pose.cgd_x_m - x0) * ux + (pose.cgd_y_m - y0) * uy
            remaining = extra["length"] - along
            blocked = _stopped_for(s, t_s) >= self.stop_window_s and in_phase > 1.0
            if self.manual:
                done = math.hypot(leg.x_m - seen.cgd_x_m, leg.y_m - seen.cgd_y_m) <= self.manual_arrive_tol_m
            else:
                done = remaining <= self._stop_distance_m(speed) + speed * self.release_lead_s
            if done or blocked or in_phase >= self.leg_timeout_s:
                s = _enter(s, f"stop{k}", t_s)
        elif ph.startswith("stop") and _stopped_for(s, t_s) >= self.stop_window_s:
            s = _enter(s, f"dwell{k}", t_s)
        elif ph == "release" and in_phase >= self.release_s:
            s = _enter(s, "done", t_s)

        x_axis = y_axis = 0.0
        stand = 0
        if s.phase.startswith("leg"):
            if self.manual:
                x_axis, y_axis, stand = self._levers(seen, self.legs[k - 1], extra, dt_s)
            else:
                ux, uy = extra["dir"]
                x_axis, y_axis = uy * self.legs[k - 1].deflection, ux * self.legs[k - 1].deflection
        if self.manual:
            extra["lever"] = (x_axis, y_axis)
            extra["stand"] = stand
        pressed: dict[int, int] = {}
        if s.phase == "mode":
            pressed[self.buttons.mode_toggle] = 1
        if s.phase not in ("neutral", "mode", "mode_release", "done"):
            pressed[self.buttons.enable] = 1
        if stand:
            pressed[self.buttons.stand_extend if stand > 0 else self.buttons.stand_retract] = 1
        return replace(s, extra=extra), JoystickCommand(x_axis, y_axis, pressed)

    def _levers(self, seen: MachinePose, leg: Leg, extra: dict[str, Any], dt_s: float) -> tuple[float, float, int]:
        """A person's two levers toward the leg's end (arm = X, boom = Y) and the stand button."""
        assert self.machine is not None, "a manual LegsOperator needs the machine (its lever directions)"
        boom_j, arm_j, stand_j = cgd_per_rod(self.machine, seen)
        ex, ey = leg.x_m - seen.cgd_x_m, leg.y_m - seen.cgd_y_m
        dist = math.hypot(ex, ey)
        det = boom_j[0] * arm_j[1] - boom_j[1] * arm_j[0]
        boom = (ex * arm_j[1] - ey * arm_j[0]) / det
        arm = (boom_j[0] * ey - boom_j[1] * ex) / det
        big = max(abs(boom), abs(arm)) or 1.0
        gain = leg.deflection * min(1.0, max(self.min_deflection, dist / self.slow_zone_m))
        boom_t = round(boom / big * gain / self.lever_step) * self.lever_step
        arm_t = round(arm / big * gain / self.lever_step) * self.lever_step
        arm_now, boom_now = extra["lever"]
        step_max = self.lever_rate_per_s * dt_s
        arm_l, boom_l = _slew(arm_now, arm_t, step_max), _slew(boom_now, boom_t, step_max)
        return arm_l, boom_l, _stand_button(self, seen, stand_j, extra["stand"])


class Scripted:
    """An operator together with its state, for callers that want ``command(t, pose)``."""

    def __init__(self, operator: Operator) -> None:
        self.operator = operator
        self.state = operator.start()

    def command(self, t_s: float, pose: MachinePose, gateway: GatewayView | None = None) -> JoystickCommand:
        """Advance the operator to t_s and return what the joystick shows."""
        self.state, cmd = self.operator.step(self.state, t_s, pose, gateway)
        return cmd

    @property
    def phase(self) -> str:
        """The phase the operator is in."""
        return self.state.phase


def manual_spools(cmd: JoystickCommand, buttons: ButtonConfig = ButtonConfig(),
                  stand_spool_permille: float = 600.0) -> tuple[float, float, float]:
    """Open-loop stand-in for the gateway's manual mode: spool = lever x 1000 (boom = Y, arm = X), stand buttons."""
    stand = stand_spool_permille * (int(cmd.pressed(buttons.stand_extend)) - int(cmd.pressed(buttons.stand_retract)))
    return cmd.y * 1000.0, cmd.x * 1000.0, stand
