"""The simulated hydraulic machine: valve sections, pump flow limit, rod velocity lag, end stops, pose.

Pure: a frozen SimMachine state and step functions with the time step as an argument. The valves are the
gateway's characteristic (gateway/valve.py) with per-section "true" gain and deadband that differ from the
nominal model, because a real machine never matches the gateway's model exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from gateway.kinematics.cylinders import cylinder_lengths, joint_angles_from_lengths
from gateway.kinematics.geometry import Machine
from gateway.kinematics.inverse import forward, solve_position
from gateway.valve import ValveCharacteristic, machine_valves, pump_scale, velocity_for_flow_m_s

Triple = tuple[float, float, float]

TRUE_GAIN: Triple = (0.94, 1.05, 0.97)
"""Default true flow gain of each section relative to the nominal valve (boom, arm, stand)."""
TRUE_DEADBAND_PERMILLE: Triple = (90.0, 90.0, 90.0)
"""Default true deadband of each section; the gateway's model says 80 per mille."""
VELOCITY_LAG_S = 0.060
"""Default time constant of the rod velocity's first-order lag toward its flow-given target."""


@dataclass(frozen=True)
class MachineParams:
    """Everything fixed about one simulated machine: geometry, true valve sections, velocity lag."""

    machine: Machine
    """The geometry and cylinders, the same machine file the gateway reads."""
    valves: tuple[ValveCharacteristic, ValveCharacteristic, ValveCharacteristic]
    """The sections' true characteristics (boom, arm, stand), apart from the gateway's model unless nominal."""
    velocity_lag_s: float = VELOCITY_LAG_S
    """Time constant of each rod velocity's first-order lag toward what its flow gives."""


def machine_params(machine: Machine, *, nominal: bool = False, gain: Triple = TRUE_GAIN,
                   deadband_permille: Triple = TRUE_DEADBAND_PERMILLE,
                   velocity_lag_s: float = VELOCITY_LAG_S) -> MachineParams:
    """Sim parameters: nominal=True gives exactly the gateway's valve model, else the per-section true ones."""
    if velocity_lag_s <= 0.0 or not math.isfinite(velocity_lag_s):
        raise ValueError(f"velocity_lag_s must be a positive number, got {velocity_lag_s!r}")
    base = machine_valves(machine)
    if nominal:
        return MachineParams(machine, base, velocity_lag_s)
    valves = tuple(ValveCharacteristic(v.flow_at_full_l_min * g, d, v.min_flow_l_min)
                   for v, g, d in zip(base, gain, deadband_permille))
    return MachineParams(machine, valves, velocity_lag_s)  # type: ignore[arg-type]


@dataclass(frozen=True)
class SimMachine:
    """State of the machine: rod extensions (m from retracted) and rod velocities, boom/arm/stand."""

    params: MachineParams
    """What does not change while it runs."""
    extension_m: Triple
    """Rod extensions from retracted, each within 0..stroke (the end stops hold them there)."""
    velocity_m_s: Triple = (0.0, 0.0, 0.0)
    """Rod velocities, + extending; zero toward an end stop the rod is at."""
    flow_l_min: Triple = (0.0, 0.0, 0.0)
    """Flow delivered to each section in the last step (after the pump limit), signed like the rod motion."""
    pump_scale: float = 1.0
    """Factor the pump limit applied to all flows in the last step (1.0: not limiting)."""


@dataclass(frozen=True)
class MachinePose:
    """Where the machine is: CGD point A, its attitude, the elbow B, and the absolute link angles."""

    cgd_x_m: float
    """CGD point A's reach, from the boom pivot O1 toward the tree."""
    cgd_y_m: float
    """A's height above O1 (the approach line is at the machine file's height_m)."""
    cgd_attitude_rad: float
    """The CGD's absolute attitude, which the stand cylinder sets."""
    elbow_x_m: float
    """The boom-arm joint B, x."""
    elbow_y_m: float
    """The boom-arm joint B, y."""
    theta1_rad: float
    """The boom's angle, absolute (from the base x axis)."""
    theta2_rad: float
    """The arm's angle, absolute as well."""
    valid: bool
    """False where a rod length cannot close its triangle (the angles are then the nearest closing length's)."""


def section_flows_l_min(params: MachineParams, spool_permille: Triple,
                        pump_capacity_l_min: float | None) -> tuple[Triple, float]:
    """Flows of the three sections for a spool command, scaled down together when the pump cannot supply them."""
    flows = [v.flow_l_min(float(s)) for v, s in zip(params.valves, spool_permille)]
    scale = pump_scale(flows, pump_capacity_l_min)
    return (flows[0] * scale, flows[1] * scale, flows[2] * scale), scale


def step(state: SimMachine, dt_s: float, spool_permille: Triple,
         pump_capacity_l_min: float | None = None) -> SimMachine:
    """Advance by dt_s with the spools held: flow -> velocity target (eq. 7) -> first-order lag -> end stops.

    The lag is integrated exactly for a constant target, so any dt_s is stable; end stops are applied at the
    end of the step, so a caller sub-steps (1-2 ms) where the moment a rod hits its stop matters.
    """
    if dt_s < 0.0:
        raise ValueError(f"dt_s must not be negative, got {dt_s}")
    params = state.params
    flows, scale = section_flows_l_min(params, spool_permille, pump_capacity_l_min)
    tau = params.velocity_lag_s
    decay = math.exp(-dt_s / tau)
    ext: list[float] = []
    vel: list[float] = []
    for cyl, x0, v0, q in zip(params.machine.cylinders, state.extension_m, state.velocity_m_s, flows):
        target = velocity_for_flow_m_s(cyl, q)
        v1 = target + (v0 - target) * decay
        x1 = x0 + target * dt_s + (v0 - target) * tau * (1.0 - decay)
        if x1 <= 0.0:
            x1, v1 = 0.0, max(v1, 0.0)
        elif x1 >= cyl.stroke_m:
            x1, v1 = cyl.stroke_m, min(v1, 0.0)
        ext.append(x1)
        vel.append(v1)
    return replace(state, extension_m=tuple(ext), velocity_m_s=tuple(vel), flow_l_min=flows, pump_scale=scale)


def creep(state: SimMachine, dt_s: float, rate_m_s: Triple) -> SimMachine:
    """Rods moving with no flow (a leaking cylinder or load-holding valve), inside their strokes."""
    if not any(rate_m_s):
        return state
    ext = tuple(min(max(x + r * dt_s, 0.0), c.stroke_m)
                for x, r, c in zip(state.extension_m, rate_m_s, state.params.machine.cylinders))
    return replace(state, extension_m=ext)  # type: ignore[arg-type]


def pose(state: SimMachine) -> MachinePose:
    """The true pose from the rods through the kinematic layer: lengths -> joint angles -> forward map."""
    machine = state.params.machine
    lengths = tuple(c.retracted_m + x for c, x in zip(machine.cylinders, state.extension_m))
    theta1, theta2, cgd_rad, valid = joint_angles_from_lengths(machine, lengths)
    bx, by, ax, ay = forward(machine, theta1, theta2)
    return MachinePose(float(ax), float(ay), float(cgd_rad), float(bx), float(by), float(theta1), float(theta2),
                bool(valid))


def extensions_at(machine: Machine, x_m: float, y_m: float) -> Triple:
    """Rod extensions that put the CGD at (x, y) with its nominal attitude (IK -> cylinder lengths)."""
    joints = solve_position(machine, x_m, y_m, strict=True)
    lengths = cylinder_lengths(machine, joints.theta1, joints.theta2)
    ext = tuple(float(length) - c.retracted_m for length, c in zip(lengths, machine.cylinders))
    for c, e in zip(machine.cylinders, ext):
        if not 0.0 <= e <= c.stroke_m:
            raise ValueError(f"CGD at ({x_m:g}, {y_m:g}) m needs the {c.name} rod at {e * 1e3:.0f} mm, "
                             f"outside its stroke 0..{c.stroke_m * 1e3:.0f} mm")
    return ext  # type: ignore[return-value]


def initial_state_at(machine: Machine, x_m: float, y_m: float, params: MachineParams | None = None) -> SimMachine:
    """A machine at rest with the CGD at (x, y) and the nominal attitude; params default to the true valves."""
    return SimMachine(params or machine_params(machine), extensions_at(machine, x_m, y_m))
