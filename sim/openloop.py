"""Open-loop runs without a gateway: an operator's manual-mode levers drive the valves directly.

A stand-in for checking operators and the machine model offline (spool = lever x 1000, see manual_spools).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import machine as mach
from .operators import JoystickCommand, Operator, OperatorState, manual_spools


@dataclass(frozen=True)
class OpenLoopRun:
    """Trace of an open-loop run (one row per joystick period) and the operator's final state."""

    t_s: np.ndarray
    cgd_x_m: np.ndarray
    cgd_y_m: np.ndarray
    cgd_attitude_rad: np.ndarray
    extension_m: np.ndarray
    spool_permille: np.ndarray
    operator: OperatorState
    machine: mach.SimMachine


def run_open_loop(operator: Operator, state: mach.SimMachine, duration_s: float, *, dt_s: float = 0.002,
                  joystick_period_s: float = 0.02, pump_capacity_l_min: float | None = None,
                  stand_spool_permille: float = 600.0) -> OpenLoopRun:
    """Run the operator against the machine for duration_s, its levers mapped straight to spools."""
    op_state = operator.start()
    per_joystick = max(1, round(joystick_period_s / dt_s))
    rows = []
    cmd = JoystickCommand()
    n_steps = int(round(duration_s / dt_s))
    for k in range(n_steps + 1):
        t = k * dt_s
        if k % per_joystick == 0:
            p = mach.pose(state)
            op_state, cmd = operator.step(op_state, t, p, None)
            spools = manual_spools(cmd, stand_spool_permille=stand_spool_permille)
            rows.append((t, p.cgd_x_m, p.cgd_y_m, p.cgd_attitude_rad, *state.extension_m, *spools))
        if k < n_steps:
            state = mach.step(state, dt_s, spools, pump_capacity_l_min)
    a = np.array(rows)
    return OpenLoopRun(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4:7], a[:, 7:10], op_state, state)
