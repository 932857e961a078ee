"""The model-based kinematic layer (the paper's five blocks) and its motion laws.

    geometry   block 1  links, hinges, cylinders; the machine file (TOML)
    inverse    block 2  closed-form inverse kinematics (and the forward map)
    rates      block 3  link angular velocities, accelerations, jerks; point motion
    cylinders  block 4  cylinder length, rod velocity/acceleration/jerk, flow, force
    modes      block 5  unfavourable modes, flagged sections, recommendations
    motion     motion laws along a straight CGD path (steady, trapezoid, S-curve)
    evaluate   blocks 2-5 in one call, for one pose or N samples
    xp         the number namespaces the formulas use: math for one pose, numpy for N samples
"""

from .evaluate import Evaluation, evaluate_joints, evaluate_path
from .geometry import CYLINDER_NAMES, Machine, load_machine

__all__ = ["CYLINDER_NAMES", "Evaluation", "Machine", "evaluate_joints", "evaluate_path", "load_machine"]
