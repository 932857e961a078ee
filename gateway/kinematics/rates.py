"""Block 3, velocities and accelerations of points and links (the paper's eq. 1-4), and their jerk.

The velocity relations V_B = V_A + V_BA = V_O1 + V_BO1 with V_BA perpendicular to BA and V_BO1 perpendicular
to O1B (eq. 1) are the 2x2 system  V_A = L1 w1 n1 + L2 w2 n2  (n_i the unit normal of link i), solved here
by Cramer's rule; eq. 2 (w = V/l) is its solution. Differentiating once more gives the normal components
a^n = w^2 l (eq. 3) and the tangential ones a^t = eps l (eq. 4) from the same system; once more again the
angular jerks, which block 5 needs to detect a sharp rise of rod acceleration. Exact derivatives, no
finite differences: they hold in the steady phase (V_A constant) and in transient phases alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import Machine
from .xp import namespace


@dataclass(frozen=True)
class LinkRates:
    """Angular velocity (omega, rad/s), acceleration (eps, rad/s^2) and jerk (zeta, rad/s^3) of boom and arm."""

    omega1: np.ndarray
    omega2: np.ndarray
    eps1: np.ndarray
    eps2: np.ndarray
    zeta1: np.ndarray
    zeta2: np.ndarray
    singular: np.ndarray

    def normal_accel_m_s2(self, machine: Machine) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 3: normal accelerations w^2 l of B about O1 and of A about B."""
        return self.omega1**2 * machine.boom_length_m, self.omega2**2 * machine.arm_length_m

    def tangential_accel_m_s2(self, machine: Machine) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 4: tangential accelerations eps l of B about O1 and of A about B."""
        return self.eps1 * machine.boom_length_m, self.eps2 * machine.arm_length_m


SINGULAR_SIN = 1e-6
"""|sin q2| below this is a stretched or folded arm, where the link rates are undefined."""


def link_rates(machine: Machine, theta1: np.ndarray, theta2: np.ndarray,
               vx: np.ndarray | float, vy: np.ndarray | float,
               ax: np.ndarray | float = 0.0, ay: np.ndarray | float = 0.0,
               jx: np.ndarray | float = 0.0, jy: np.ndarray | float = 0.0) -> LinkRates:
    """Link rates that give the CGD point A velocity (vx, vy), acceleration (ax, ay) and jerk (jx, jy).

    At a singular pose (|sin q2| < SINGULAR_SIN) the rates are returned as 0 and flagged in `singular`: the
    reciprocal (1 - singular) / (sq + singular) is 1/sq where regular and 0 there, never a division by zero.
    """
    xp = namespace(theta1, theta2)
    l1, l2 = machine.boom_length_m, machine.arm_length_m
    c1, s1 = xp.cos(theta1), xp.sin(theta1)
    c2, s2 = xp.cos(theta2), xp.sin(theta2)
    sq = s2 * c1 - c2 * s1
    singular = abs(sq) < SINGULAR_SIN
    inv = (1.0 - singular) / (sq + singular)
    k1 = inv / l1
    k2 = inv / l2

    def solve(rx, ry):
        return (rx * c2 + ry * s2) * k1, -(rx * c1 + ry * s1) * k2

    w1, w2 = solve(vx, vy)
    p1 = l1 * w1 * w1
    p2 = l2 * w2 * w2
    e1, e2 = solve(ax + p1 * c1 + p2 * c2, ay + p1 * s1 + p2 * s2)
    t1 = 3.0 * l1 * w1 * e1
    t2 = 3.0 * l2 * w2 * e2
    u1 = p1 * w1
    u2 = p2 * w2
    z1, z2 = solve(jx + t1 * c1 - u1 * s1 + t2 * c2 - u2 * s2, jy + t1 * s1 + u1 * c1 + t2 * s2 + u2 * c2)
    return LinkRates(w1, w2, e1, e2, z1, z2, singular)


def point_motion(machine: Machine, theta1: np.ndarray, theta2: np.ndarray,
                 rates: LinkRates) -> tuple[np.ndarray, ...]:
    """Velocity and acceleration of the elbow B: (vbx, vby, abx, aby); the CGD's are the motion law's."""
    xp = namespace(theta1)
    l1 = machine.boom_length_m
    c1, s1 = xp.cos(theta1), xp.sin(theta1)
    w, e = rates.omega1, rates.eps1
    return (-l1 * w * s1, l1 * w * c1, -l1 * (e * s1 + w * w * c1), l1 * (e * c1 - w * w * s1))


def cgd_velocity(machine: Machine, theta1: np.ndarray | float, theta2: np.ndarray | float,
                 omega1: np.ndarray | float, omega2: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 1 forward, V_A = L1 w1 n1 + L2 w2 n2: the CGD point's velocity (vx, vy) for given link rates."""
    xp = namespace(theta1, theta2)
    l1, l2 = machine.boom_length_m, machine.arm_length_m
    return (-l1 * omega1 * xp.sin(theta1) - l2 * omega2 * xp.sin(theta2),
            l1 * omega1 * xp.cos(theta1) + l2 * omega2 * xp.cos(theta2))
