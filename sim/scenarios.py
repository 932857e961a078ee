"""Ready-made runs: the machine, its operator and its pump for each scenario the CLI and the bench offer."""

from __future__ import annotations

from typing import Iterable

from gateway.codec import GatewayDatabase
from gateway.kinematics.geometry import Machine, load_machine

from . import machine as mach
from .faults import FaultSpec
from .node import NodeConfig, SimNode
from .operators import ApproachOperator, IdleOperator, ManualLeverOperator, Operator

SCENARIOS: tuple[str, ...] = ("approach", "approach-diverter", "manual", "idle")


def scenario_operator(scenario: str, machine: Machine, start_reach_m: float) -> Operator:
    """The operator a scenario plays on the joystick."""
    if scenario in ("approach", "approach-diverter"):
        return ApproachOperator(max_reach_m=machine.approach.max_reach_m, return_x_m=start_reach_m)
    if scenario == "manual":
        return ManualLeverOperator(machine, target_x_m=machine.approach.max_reach_m)
    if scenario == "idle":
        return IdleOperator()
    raise ValueError(f"scenario {scenario!r}: expected one of {', '.join(SCENARIOS)}")


def pump_capacity_l_min(scenario: str, machine: Machine) -> float:
    """Standard pump, or pump plus diverter for the diverter scenario."""
    return machine.hydraulics.pump_capacity_l_min(scenario == "approach-diverter")


def build_node(scenario: str = "approach", *, machine: Machine | None = None, start_reach_m: float | None = None,
               faults: Iterable[FaultSpec] = (), seed: int = 0, nominal_valves: bool = False,
               db: GatewayDatabase | None = None, trace_period_s: float = 0.0,
               max_substep_s: float = 0.001, fault_clock_phase: str | None = None) -> SimNode:
    """A SimNode for a scenario: CGD at start_reach_m on the approach line, at rest, the scenario's operator."""
    machine = machine or load_machine()
    start = machine.approach.min_reach_m if start_reach_m is None else start_reach_m
    params = mach.machine_params(machine, nominal=nominal_valves)
    state = mach.initial_state_at(machine, start, machine.approach.height_m, params)
    config = NodeConfig(pump_capacity_l_min=pump_capacity_l_min(scenario, machine),
                        trace_period_s=trace_period_s, max_substep_s=max_substep_s,
                        fault_clock_phase=fault_clock_phase)
    return SimNode(state, scenario_operator(scenario, machine, start), db=db, faults=faults, seed=seed,
                   config=config)
