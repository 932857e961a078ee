"""Block 4, cylinder motion: length, rod velocity, acceleration and jerk (eq. 5-6), flow (eq. 7), force (eq. 8).

Each cylinder is the vector d = Q - P between its base hinge P and its rod hinge Q. Its length L = |d| gives
the rod velocity L' = d.d'/L and the rod acceleration  L'' = (d.d'' + |d'|^2 - L'^2)/L, where
(|d'|^2 - L'^2)/L = L w_c^2 is the part due to the rotating cylinder body (w_c its angular velocity): the
rod slides in a rotating barrel, the Coriolis/centripetal part of eq. 6. Differentiating once more,
L''' = (3 d'.d'' + d.d''' - 3 L' L'')/L.

Per-cylinder results are tuples (boom, arm, stand) of scalars or arrays: written with plain arithmetic and
the namespace `xp` (math for one pose, numpy for N samples, see xp.py), the same formulas evaluate one pose
at scalar speed and N samples at array speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from .geometry import CHILD_LINK, PARENT_LINK, Machine
from .rates import LinkRates, cgd_velocity
from .xp import namespace

M3_S_TO_L_MIN = 60_000.0
TWO_PI = 2.0 * math.pi

Triple = tuple[Any, Any, Any]


@dataclass(frozen=True)
class CylinderMotion:
    """Per-cylinder results, each a tuple (boom, arm, stand); stack() gives a (3, N) array."""

    base_x_m: Triple
    base_y_m: Triple
    rod_x_m: Triple
    rod_y_m: Triple
    length_m: Triple
    velocity_m_s: Triple
    acceleration_m_s2: Triple
    jerk_m_s3: Triple
    rotation_accel_m_s2: Triple
    omega_rad_s: Triple

    def stack(self, name: str) -> np.ndarray:
        """One field as an array of shape (3, ...)."""
        return np.stack(np.broadcast_arrays(*getattr(self, name)))


def _link_poses(machine: Machine, theta1, theta2, cgd_rad, xp: SimpleNamespace) -> list[tuple]:
    """(origin x, origin y, cos, sin) of the links base, boom, arm, cgd."""
    l1, l2 = machine.boom_length_m, machine.arm_length_m
    c1, s1 = xp.cos(theta1), xp.sin(theta1)
    c2, s2 = xp.cos(theta2), xp.sin(theta2)
    bx, by = l1 * c1, l1 * s1
    return [(0.0, 0.0, 1.0, 0.0), (0.0, 0.0, c1, s1), (bx, by, c2, s2),
            (bx + l2 * c2, by + l2 * s2, xp.cos(cgd_rad), xp.sin(cgd_rad))]


def _link_rates(machine: Machine, poses: list[tuple], rates: LinkRates, point: tuple,
                cgd_omega, cgd_eps) -> list[tuple | None]:
    """(w, eps, zeta, origin velocity, acceleration and jerk) of each link; None for the fixed base."""
    l1 = machine.boom_length_m
    _, _, c1, s1 = poses[1]
    w1, e1, z1 = rates.omega1, rates.eps1, rates.zeta1
    vbx, vby = -l1 * w1 * s1, l1 * w1 * c1
    abx, aby = -l1 * (e1 * s1 + w1 * w1 * c1), l1 * (e1 * c1 - w1 * w1 * s1)
    jbx = -l1 * (z1 * s1 + 3.0 * w1 * e1 * c1 - w1 * w1 * w1 * s1)
    jby = l1 * (z1 * c1 - 3.0 * w1 * e1 * s1 - w1 * w1 * w1 * c1)
    vx, vy, ax, ay, jx, jy = point
    return [None, (w1, e1, z1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            (rates.omega2, rates.eps2, rates.zeta2, vbx, vby, abx, aby, jbx, jby),
            (cgd_omega, cgd_eps, 0.0, vx, vy, ax, ay, jx, jy)]


def _point(pose: tuple, local: tuple[float, float]) -> tuple:
    """World position of a hinge fixed in a link, and its offset from the link origin."""
    ox, oy, c, s = pose
    lx, ly = local
    rx = c * lx - s * ly
    ry = s * lx + c * ly
    return ox + rx, oy + ry, rx, ry


def _point_rates(rate: tuple | None, rx, ry) -> tuple:
    """Velocity, acceleration, jerk of a point at offset r on a link rotating with (w, eps, zeta)."""
    if rate is None:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    w, e, z, vox, voy, aox, aoy, jox, joy = rate
    w2 = w * w
    k = 3.0 * w * e
    w3 = w2 * w
    return (vox - w * ry, voy + w * rx, aox - e * ry - w2 * rx, aoy + e * rx - w2 * ry,
            jox - z * ry - k * rx + w3 * ry, joy + z * rx - k * ry - w3 * rx)


def cylinder_lengths(machine: Machine, theta1, theta2, cgd_rad=None) -> Triple:
    """Pin-to-pin lengths (boom, arm, stand) for absolute link angles (CGD at its attitude unless given)."""
    cgd = machine.cgd_attitude_rad if cgd_rad is None else cgd_rad
    xp = namespace(theta1, theta2, cgd)
    poses = _link_poses(machine, theta1, theta2, cgd, xp)
    out = []
    for i, cyl in enumerate(machine.cylinders):
        px, py, _, _ = _point(poses[PARENT_LINK[i]], cyl.base_local_m)
        qx, qy, _, _ = _point(poses[CHILD_LINK[i]], cyl.rod_local_m)
        dx, dy = qx - px, qy - py
        out.append(xp.sqrt(dx * dx + dy * dy))
    return tuple(out)  # type: ignore[return-value]


def cylinder_motion(machine: Machine, theta1, theta2, rates: LinkRates, point: tuple,
                    cgd_rad=None, cgd_omega=0.0, cgd_eps=0.0) -> CylinderMotion:
    """Hinge positions and rod kinematics of the three cylinders for one pose or N samples.

    `point` is the CGD motion (vx, vy, ax, ay, jx, jy); the CGD's own attitude is held (cgd_omega = 0) in the
    paper's translational motion, and may be given when the gateway corrects a measured attitude.
    """
    cgd = machine.cgd_attitude_rad if cgd_rad is None else cgd_rad
    xp = namespace(theta1, theta2, cgd)
    poses = _link_poses(machine, theta1, theta2, cgd, xp)
    lrates = _link_rates(machine, poses, rates, point, cgd_omega, cgd_eps)
    rows: list[tuple] = []
    for i, cyl in enumerate(machine.cylinders):
        px, py, prx, pry = _point(poses[PARENT_LINK[i]], cyl.base_local_m)
        qx, qy, qrx, qry = _point(poses[CHILD_LINK[i]], cyl.rod_local_m)
        pvx, pvy, pax, pay, pjx, pjy = _point_rates(lrates[PARENT_LINK[i]], prx, pry)
        qvx, qvy, qax, qay, qjx, qjy = _point_rates(lrates[CHILD_LINK[i]], qrx, qry)
        dx, dy = qx - px, qy - py
        vx, vy = qvx - pvx, qvy - pvy
        ax, ay = qax - pax, qay - pay
        jx, jy = qjx - pjx, qjy - pjy
        length = xp.sqrt(dx * dx + dy * dy)
        inv = 1.0 / length
        vel = (dx * vx + dy * vy) * inv
        rot = (vx * vx + vy * vy - vel * vel) * inv
        acc = (dx * ax + dy * ay) * inv + rot
        jerk = (3.0 * (vx * ax + vy * ay) + dx * jx + dy * jy - 3.0 * vel * acc) * inv
        omega = (dx * vy - dy * vx) * inv * inv
        rows.append((px, py, qx, qy, length, vel, acc, jerk, rot, omega))
    return CylinderMotion(*zip(*rows))  # type: ignore[arg-type]


def rod_extension_m(machine: Machine, length_m: Triple) -> Triple:
    """Rod extension from the retracted position (what a position sensor reads), per cylinder."""
    return tuple(length_m[i] - c.retracted_m for i, c in enumerate(machine.cylinders))  # type: ignore[return-value]


def flow_l_min(machine: Machine, velocity_m_s: Triple) -> Triple:
    """Eq. 7, Q = A v in L/min: piston area when extending, annulus area when retracting.

    Signed like the velocity (+ into the piston side, - into the rod side); its magnitude is the pump flow.
    """
    out = []
    for (piston, annulus), v in zip(machine.areas_m2, velocity_m_s):
        out.append((annulus + (v >= 0.0) * (piston - annulus)) * v * M3_S_TO_L_MIN)
    return tuple(out)  # type: ignore[return-value]


def force_n(machine: Machine, pressure_pa, velocity_m_s: Triple) -> Triple:
    """Eq. 8, ideal force F = p A (N) on the chamber that drives the motion, signed like the velocity."""
    out = []
    for c, v in zip(machine.cylinders, velocity_m_s):
        ext = v >= 0.0
        area = c.annulus_area_m2 + ext * (c.piston_area_m2 - c.annulus_area_m2)
        out.append(area * pressure_pa * (2.0 * ext - 1.0))
    return tuple(out)  # type: ignore[return-value]


def joint_angles_from_lengths(machine: Machine, length_m: Triple) -> tuple[Any, Any, Any, Any]:
    """Cylinder lengths (boom, arm, stand) -> (theta1, theta2, cgd_rad, valid): the actuators' forward map.

    Each cylinder closes a triangle with its joint pivot, so its joint angle has a closed form; the branch
    is the one the machine's own approach range uses (Machine.branch). `valid` is False where a length
    cannot close its triangle (the angle is then that of the nearest closing length, clamped explicitly so
    that arccos never sees a value outside [-1, 1]; a NaN length stays NaN and invalid).
    """
    xp = namespace(*length_m)
    q = []
    valid = True
    for i in range(3):
        rp, ap, rc, ac = machine.triangles[i]
        cosv = (rp * rp + rc * rc - length_m[i] * length_m[i]) / (2.0 * rp * rc)
        ok = abs(cosv) <= 1.0
        valid = valid & ok
        psi = xp.arccos(xp.clip(cosv, -1.0, 1.0)) * machine.branch[i]
        q.append((psi + ap - ac + math.pi) % TWO_PI - math.pi)
    theta1 = q[0]
    theta2 = theta1 + q[1]
    return theta1, theta2, theta2 + q[2], valid


def lever_arms_m(machine: Machine, theta1, theta2, cgd_rad=None) -> Triple:
    """dL/dq per cylinder: the rod velocity per unit joint rate (m/rad); near 0 means a dead centre."""
    cgd = machine.cgd_attitude_rad if cgd_rad is None else cgd_rad
    xp = namespace(theta1, theta2, cgd)
    q = (theta1, theta2 - theta1, cgd - theta2)
    out = []
    for i in range(3):
        rp, ap, rc, ac = machine.triangles[i]
        psi = q[i] + ac - ap
        length = xp.sqrt(rp * rp + rc * rc - 2.0 * rp * rc * xp.cos(psi))
        out.append(rp * rc * xp.sin(psi) / length)
    return tuple(out)  # type: ignore[return-value]


def rod_velocities_m_s(machine: Machine, theta1, theta2, omega1, omega2, cgd_rad=None, cgd_omega=0.0) -> Triple:
    """Rod velocities from link angular velocities through the lever arms: L' = (dL/dq) q' per joint.

    The same numbers as cylinder_motion's velocity (the tests check it), for the per-cycle command where
    accelerations are not needed.
    """
    levers = lever_arms_m(machine, theta1, theta2, cgd_rad)
    return (levers[0] * omega1, levers[1] * (omega2 - omega1), levers[2] * (cgd_omega - omega2))


def cgd_velocity_from_rods(machine: Machine, theta1, theta2, rod_velocity_m_s: tuple,
                           cgd_rad=None) -> tuple[Any, Any]:
    """CGD velocity (vx, vy) that the boom and arm rod velocities give at a pose: lever arms -> link rates -> eq. 1.

    The inverse of rod_velocities_m_s for the two links (the stand only turns the CGD); a zero lever arm
    (dead centre) divides by zero: ZeroDivisionError for floats, inf for arrays.
    """
    levers = lever_arms_m(machine, theta1, theta2, cgd_rad)
    w1 = rod_velocity_m_s[0] / levers[0]
    w2 = w1 + rod_velocity_m_s[1] / levers[1]
    return cgd_velocity(machine, theta1, theta2, w1, w2)
