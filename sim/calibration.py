"""The calibration session's operator: a service technician exciting each valve section alone, in manual mode.

What `gateway calibrate` needs from one short recording: every section moved in both directions at several
spool levels (a deadband and a gain are only told apart by two levels or more), with rests between (where the
fit anchors each motion on the sensors) and sharp starts and stops (the flow lag). The boom and arm levers run
at CALIBRATION_LEVELS, each burst out by a fixed rod travel and back to where it began, so the CGD stays in the
workspace; the stand, which manual mode drives with its two buttons at full flow only, is run end to end into
its stroke cushions (the gateway then slows it through every low spool level down to the deadband) and with
short taps (ramps of the manual rod acceleration limit). About 80 s of simulated time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from gateway.config import ButtonConfig
from gateway.kinematics.cylinders import cylinder_lengths
from gateway.kinematics.geometry import Machine

from .machine import MachinePose
from .operators import MODE_PHASES, GatewayView, JoystickCommand, OperatorState, _enter, _mode_switch

CALIBRATION_LEVELS: tuple[float, ...] = (0.2, 0.35, 0.55, 0.8, 1.0)
"""Lever deflections of the boom and arm bursts: spools of about 225, 370, 565, 805 and 1000 per mille through the
gateway's manual mode (its 5 % stick deadband and the nominal valve's deadband compensation)."""


@dataclass(frozen=True)
class Burst:
    """One lever (or stand button) held: section 0 boom, 1 arm, 2 stand; lever signed (+ extends).

    Released when the rod, as seen, has passed its start extension + to_offset_m in the lever's direction; with
    to_offset_m None when it has stood still stall_s (an end-stop cushion), or after hold_s (a timed tap or the
    timeout of the others)."""

    section: int
    lever: float
    to_offset_m: float | None = None
    hold_s: float = 8.0
    until_stalled: bool = False


def calibration_script(levels: tuple[float, ...] = CALIBRATION_LEVELS, boom_travel_m: float = 0.15,
                       arm_travel_m: float = 0.12) -> tuple[Burst, ...]:
    """The session's bursts: boom and arm out and back at each level, then the stand end to end and tapped."""
    bursts: list[Burst] = []
    for section, travel in ((0, boom_travel_m), (1, arm_travel_m)):
        for lever in levels:
            bursts += [Burst(section, lever, travel), Burst(section, -lever, 0.0)]
    bursts += [Burst(2, -1.0, until_stalled=True), Burst(2, 1.0, until_stalled=True), Burst(2, -1.0, 0.0)]
    for tap_s in (0.1, 0.2, 0.3):
        bursts += [Burst(2, 1.0, hold_s=tap_s), Burst(2, -1.0, hold_s=tap_s)]
    return tuple(bursts)


def start_xy_m(machine: Machine) -> tuple[float, float]:
    """Where the session starts: mid-reach and mid-height of the workspace (LP-19: 5.9, -0.35 m; the stand then
    sits mid-stroke), the approach line's height where the file sets no height band."""
    a = machine.approach
    mid = 0.5 * (a.min_height_m + a.max_height_m)
    return 0.5 * (a.min_reach_m + a.max_reach_m), mid if math.isfinite(mid) else a.height_m


@dataclass(frozen=True)
class CalibrationOperator:
    """Plays calibration_script() in manual mode. Phases: neutral, mode, mode_release, enable, then burstK and
    restK per burst (K from 1), release, done."""

    machine: Machine
    bursts: tuple[Burst, ...] = calibration_script()
    rest_s: float = 0.8
    """At rest between bursts (enable held, levers neutral): the fit's anchor, and the lag's decay."""
    stall_speed_m_s: float = 0.002
    """A rod slower than this, as seen, stands still (a burst into a cushion ends)."""
    stall_s: float = 0.4
    """Standing still this long ends a burst into a cushion."""
    neutral_s: float = 0.3
    press_s: float = 0.15
    mode_confirm_s: float = 0.4
    mode_tries: int = 3
    enable_settle_s: float = 0.3
    release_s: float = 0.3
    buttons: ButtonConfig = ButtonConfig()

    def start(self) -> OperatorState:
        return OperatorState("neutral", (("neutral", 0.0),), extra={"tries": 0, "k": 0})

    def _rods_m(self, pose: MachinePose) -> tuple[float, float, float]:
        """The rod extensions the technician reads off the pose (the kinematic layer's cylinder lengths)."""
        lengths = cylinder_lengths(self.machine, pose.theta1_rad, pose.theta2_rad, pose.cgd_attitude_rad)
        return tuple(float(n) - c.retracted_m for n, c in zip(lengths, self.machine.cylinders))  # type: ignore

    def step(self, state: OperatorState, t_s: float, pose: MachinePose,
             gateway: GatewayView | None = None) -> tuple[OperatorState, JoystickCommand]:
        dt_s = 0.0 if state.last_t_s is None else max(t_s - state.last_t_s, 0.0)
        s = replace(state, last_t_s=t_s)
        extra = dict(s.extra)
        in_phase = t_s - s.phase_start_s + 1e-9
        rods = self._rods_m(pose)
        k = extra["k"]
        if s.phase in MODE_PHASES:
            s = _mode_switch(self, s, extra, t_s, in_phase, gateway)
        elif (s.phase == "enable" and in_phase >= self.enable_settle_s) or (
                s.phase.startswith("rest") and in_phase >= self.rest_s):
            if s.phase == "enable":
                extra["home"] = rods
            if k == len(self.bursts):
                s = _enter(s, "release", t_s)
            else:
                k += 1
                extra.update(k=k, still_s=0.0, last=rods)
                s = _enter(s, f"burst{k}", t_s)
        elif s.phase.startswith("burst"):
            b = self.bursts[k - 1]
            rod, last = rods[b.section], extra["last"][b.section]
            moving = dt_s > 0.0 and abs(rod - last) / dt_s > self.stall_speed_m_s
            extra["still_s"] = 0.0 if moving else extra["still_s"] + dt_s
            extra["last"] = rods
            target = None if b.to_offset_m is None else extra["home"][b.section] + b.to_offset_m
            passed = target is not None and (rod - target) * b.lever >= 0.0
            stalled = b.until_stalled and extra["still_s"] >= self.stall_s and in_phase > 1.0
            if passed or stalled or in_phase >= b.hold_s:
                s = _enter(s, f"rest{k}", t_s)
        elif s.phase == "release" and in_phase >= self.release_s:
            s = _enter(s, "done", t_s)
        x_axis = y_axis = 0.0
        pressed: dict[int, int] = {}
        if s.phase.startswith("burst"):
            b = self.bursts[k - 1]
            if b.section == 0:
                y_axis = b.lever
            elif b.section == 1:
                x_axis = b.lever
            else:
                pressed[self.buttons.stand_extend if b.lever > 0 else self.buttons.stand_retract] = 1
        if s.phase == "mode":
            pressed[self.buttons.mode_toggle] = 1
        if s.phase not in ("neutral", "mode", "mode_release", "done"):
            pressed[self.buttons.enable] = 1
        return replace(s, extra=extra), JoystickCommand(x_axis, y_axis, pressed)
