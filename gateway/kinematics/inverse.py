"""Block 2, inverse kinematics: closed-form joint angles for a CGD position, and the forward map to check it.

The arm works elbow-up as on the real machine: the elbow B lies above the line O1->A, so the arm's angle
relative to the boom, q2 = theta2 - theta1, lies in (-pi, 0). Angles are absolute, from the base x axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import WorkspaceError
from .geometry import Machine
from .xp import namespace


@dataclass(frozen=True)
class Joints:
    """Absolute link angles of one pose or of many samples, with the reachability of each sample."""

    theta1: Any
    theta2: Any
    reachable: Any

    @property
    def q2(self) -> Any:
        """Arm angle relative to the boom (negative: elbow up)."""
        return self.theta2 - self.theta1


def solve_position(machine: Machine, x: Any, y: Any, *, strict: bool = False) -> Joints:
    """Closed-form IK of the boom/arm pair for CGD positions (x, y) in metres (scalars or arrays).

    Samples outside the annulus |L1-L2| < |O1A| < L1+L2 are marked unreachable and given the nearest
    boundary pose (never NaN); with strict=True the first one raises WorkspaceError instead.
    """
    xp = namespace(x, y)
    l1, l2 = machine.boom_length_m, machine.arm_length_m
    c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    reachable = abs(c2) < 1.0
    if not xp.all(reachable):
        if strict:
            bad = int(np.flatnonzero(~np.ravel(reachable))[0])
            xb, yb = (float(np.ravel(np.broadcast_to(v, np.shape(reachable)))[bad]) for v in (x, y))
            raise WorkspaceError(
                f"sample {bad}: CGD at ({xb:.3f}, {yb:.3f}) m is {np.hypot(xb, yb):.3f} m from O1, outside "
                f"the workspace {abs(l1 - l2):.3f}..{l1 + l2:.3f} m")
        c2 = xp.clip(c2, -1.0, 1.0)
    s2 = -xp.sqrt(1.0 - c2 * c2)
    theta1 = xp.arctan2(y, x) - xp.arctan2(l2 * s2, l1 + l2 * c2)
    theta2 = theta1 + xp.arctan2(s2, c2)
    return Joints(theta1, theta2, reachable)


def forward(machine: Machine, theta1: Any, theta2: Any) -> tuple[Any, Any, Any, Any]:
    """Positions of the elbow B and the CGD point A for absolute link angles: (bx, by, ax, ay)."""
    xp = namespace(theta1, theta2)
    bx = machine.boom_length_m * xp.cos(theta1)
    by = machine.boom_length_m * xp.sin(theta1)
    ax = bx + machine.arm_length_m * xp.cos(theta2)
    ay = by + machine.arm_length_m * xp.sin(theta2)
    return bx, by, ax, ay


def condition_number(machine: Machine, theta1: Any, theta2: Any) -> Any:
    """2-norm condition number of the CGD-velocity Jacobian [L1 n1, L2 n2]; huge (1e12) at a singular pose.

    For a 2x2 Jacobian J, J^T J has trace L1^2 + L2^2 and determinant (L1 L2 sin q2)^2, which gives the
    singular values in closed form; the small one as det/big avoids cancellation near the singularity.
    """
    xp = namespace(theta1, theta2)
    l1, l2 = machine.boom_length_m, machine.arm_length_m
    half_trace = 0.5 * (l1 * l1 + l2 * l2)
    det = l1 * l2 * abs(xp.sin(theta2 - theta1))
    big = half_trace + xp.sqrt(xp.maximum(half_trace * half_trace - det * det, 0.0))
    small = det * det / big
    return xp.sqrt(big / xp.maximum(small, half_trace * 1e-24))
