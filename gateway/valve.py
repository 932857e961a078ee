"""The valve characteristic: spool command (per mille) <-> flow to the cylinder <-> rod velocity.

A pressure-compensated proportional section gives a flow roughly proportional to the spool travel beyond
its deadband, up to the section's flow at full spool. The gateway inverts this (deadband compensation);
the simulator runs it forward. Flow becomes rod velocity through the piston area when extending and the
annulus area when retracting (eq. 7).
"""

from __future__ import annotations

from dataclasses import dataclass
from math import copysign
from typing import Iterable

from .kinematics.cylinders import M3_S_TO_L_MIN
from .kinematics.geometry import Cylinder, Machine

SPOOL_FULL = 1000.0


@dataclass(frozen=True)
class ValveCharacteristic:
    """Static model of one valve section: deadband (per mille) and flow at full spool (L/min)."""

    flow_at_full_l_min: float
    deadband_permille: float
    min_flow_l_min: float = 0.5
    retract_flow_at_full_l_min: float | None = None
    """The retract side's own flow at full spool (a calibration's); None: the same as extending."""
    retract_deadband_permille: float | None = None
    """The retract side's own deadband (a calibration's); None: the same as extending."""

    def side(self, sign: float) -> tuple[float, float]:
        """(flow at full spool, deadband) of the side a signed spool or flow opens: retract's own where given."""
        if sign < 0.0:
            full, deadband = self.retract_flow_at_full_l_min, self.retract_deadband_permille
            return (self.flow_at_full_l_min if full is None else full,
                    self.deadband_permille if deadband is None else deadband)
        return self.flow_at_full_l_min, self.deadband_permille

    def full_flow_l_min(self, sign: float) -> float:
        """Flow at full spool on the side a signed spool or flow opens."""
        return self.side(sign)[0]

    def flow_l_min(self, spool_permille: float) -> float:
        """Flow for a spool command: zero inside the deadband, then linear to full flow at +/-1000."""
        s = min(max(spool_permille, -SPOOL_FULL), SPOOL_FULL)
        full, deadband = self.side(s)
        travel = abs(s) - deadband
        if travel <= 0.0:
            return 0.0
        return copysign(full * travel / (SPOOL_FULL - deadband), s)      # travel > 0: s is not 0

    def spool_permille(self, flow_l_min: float) -> float:
        """Spool command for a wanted flow, with deadband compensation; flows below min_flow give 0 (closed)."""
        q = abs(flow_l_min)
        if q < self.min_flow_l_min:
            return 0.0
        full, deadband = self.side(flow_l_min)
        s = deadband + (SPOOL_FULL - deadband) * min(q / full, 1.0)
        return s if flow_l_min > 0 else -s


def pump_scale(flows_l_min: Iterable[float], pump_capacity_l_min: float | None) -> float:
    """The one factor on every section's flow when the pump cannot supply their sum (1.0 when it can, or unlimited)."""
    demand = sum(abs(q) for q in flows_l_min)
    if pump_capacity_l_min is None or demand <= pump_capacity_l_min:
        return 1.0
    return max(pump_capacity_l_min, 0.0) / demand


def velocity_for_flow_m_s(cylinder: Cylinder, flow_l_min: float) -> float:
    """Inverse of eq. 7 (kinematics.cylinders.flow_l_min): rod velocity (m/s) that a signed flow (L/min) gives."""
    area = cylinder.piston_area_m2 if flow_l_min >= 0.0 else cylinder.annulus_area_m2
    return flow_l_min / M3_S_TO_L_MIN / area


def machine_valves(machine: Machine) -> tuple[ValveCharacteristic, ValveCharacteristic, ValveCharacteristic]:
    """The three valve sections as the machine file describes them (same section size for all three)."""
    h = machine.hydraulics
    v = ValveCharacteristic(h.valve_flow_l_min, h.valve_deadband_permille)
    return (v, v, v)
