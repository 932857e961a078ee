"""The kinematic layer as one call: blocks 2-5 chained for one pose (each gateway cycle) or N samples (offline).

Both callers run this same code: scalars in, scalars out at scalar speed; arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import WorkspaceError
from . import cylinders as cyl
from .geometry import Machine
from .inverse import Joints, condition_number, solve_position
from .modes import ModeFlags, detect
from .rates import LinkRates, link_rates
from .xp import namespace


@dataclass(frozen=True)
class Evaluation:
    """Everything the kinematic layer computes for a CGD motion; per-cylinder values are 3-tuples."""

    x_m: Any
    y_m: Any
    vx_m_s: Any
    vy_m_s: Any
    ax_m_s2: Any
    ay_m_s2: Any
    jx_m_s3: Any
    jy_m_s3: Any
    joints: Joints
    rates: LinkRates
    elbow_x_m: Any
    elbow_y_m: Any
    cylinders: cyl.CylinderMotion
    extension_m: tuple
    flow_l_min: tuple
    pump_flow_l_min: Any
    condition: Any
    flags: ModeFlags

    @property
    def valid(self) -> Any:
        """Per sample: reachable and not singular (the rates are only meaningful there)."""
        return np.logical_and(self.joints.reachable, np.logical_not(self.rates.singular))


def evaluate_joints(machine: Machine, theta1, theta2, vx, vy, ax=0.0, ay=0.0, jx=0.0, jy=0.0, *,
                    cgd_rad=None, cgd_omega=0.0, pump_capacity_l_min: float | None = None,
                    measured_rod_velocity_m_s: tuple | None = None, reachable: Any = True) -> Evaluation:
    """Blocks 3-5 at given link angles (the gateway's measured pose) for a commanded CGD motion."""
    xp = namespace(theta1, theta2)
    rates = link_rates(machine, theta1, theta2, vx, vy, ax, ay, jx, jy)
    l1, l2 = machine.boom_length_m, machine.arm_length_m
    bx, by = l1 * xp.cos(theta1), l1 * xp.sin(theta1)
    x, y = bx + l2 * xp.cos(theta2), by + l2 * xp.sin(theta2)
    motion = cyl.cylinder_motion(machine, theta1, theta2, rates, (vx, vy, ax, ay, jx, jy), cgd_rad, cgd_omega)
    extension = cyl.rod_extension_m(machine, motion.length_m)
    flow = cyl.flow_l_min(machine, motion.velocity_m_s)
    pump = abs(flow[0]) + abs(flow[1]) + abs(flow[2])
    cond = condition_number(machine, theta1, theta2)
    cap = machine.hydraulics.pump_flow_l_min if pump_capacity_l_min is None else pump_capacity_l_min
    flags = detect(machine, x, vx, extension, motion.velocity_m_s, motion.acceleration_m_s2, motion.jerk_m_s3,
                   pump, cond, cap, measured_rod_velocity_m_s)
    joints = Joints(theta1, theta2, reachable)
    return Evaluation(x, y, vx, vy, ax, ay, jx, jy, joints, rates, bx, by, motion, extension, flow, pump, cond,
                      flags)


def evaluate_path(machine: Machine, x, y, vx, vy, ax=0.0, ay=0.0, jx=0.0, jy=0.0, *, strict: bool = True,
                  pump_capacity_l_min: float | None = None,
                  measured_rod_velocity_m_s: tuple | None = None) -> Evaluation:
    """Blocks 2-5 for a prescribed CGD motion: IK, link rates, cylinder motion, flows, flags.

    With strict=True a sample outside the workspace or at a singular pose raises WorkspaceError; with
    strict=False it is marked in Evaluation.valid and its rates are zero (never NaN).
    """
    joints = solve_position(machine, x, y, strict=strict)
    ev = evaluate_joints(machine, joints.theta1, joints.theta2, vx, vy, ax, ay, jx, jy,
                         pump_capacity_l_min=pump_capacity_l_min,
                         measured_rod_velocity_m_s=measured_rod_velocity_m_s, reachable=joints.reachable)
    if strict and np.any(ev.rates.singular):
        bad = int(np.flatnonzero(np.ravel(ev.rates.singular))[0])
        raise WorkspaceError(f"sample {bad}: the arm is stretched or folded (singular pose); "
                             "the link rates are undefined there")
    return ev
