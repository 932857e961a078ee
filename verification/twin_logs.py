"""Frame logs for the twin view's tests and pictures: a bench-like session with faults injected mid-motion.

`gateway bench` logs the fault-free sessions; the view's tests also need a log where a fault appears, so this
runs the same lock-step rig (gateway core + simulated machine + scripted operator) with sim fault specs
(sim.faults, e.g. "drop:boom:4:4.6", counted from the operator's push with fault_from="forward") and writes
every frame the gateway received and sent in the bench's candump format.

    .venv/bin/python -m verification.twin_logs OUT.log --fault drop:boom:4:4.6 --duration 12
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import Sequence

from gateway.config import GatewayConfig
from gateway.core import GatewayCore
from gateway.kinematics import load_machine
from gateway.runtime import FrameLog

from .rig import SIM_STEP_S, Lockstep


def record_log(path: Path, *, scenario: str = "approach", faults: Sequence[str] = (),
               fault_from: str | None = "forward", duration_s: float = 12.0, seed: int = 0,
               speed_mode: str = "standard") -> dict[str, object]:
    """Run a scenario for duration_s with the faults, log it to path; what faults the gateway raised, and when."""
    from sim.faults import parse_fault
    from sim.scenarios import build_node

    machine = load_machine()
    core = GatewayCore(replace(GatewayConfig(), speed_mode=speed_mode), machine)
    node = build_node(scenario, machine=machine, seed=seed, faults=[parse_fault(f) for f in faults],
                      fault_clock_phase=fault_from if faults else None)
    rig = Lockstep(core, node, sim_step_s=SIM_STEP_S, bus=False)
    log = FrameLog(path, channel="vcan0", keep_previous=False)
    first: dict[str, float] = {}
    try:
        while rig.t <= duration_s:
            t = rig.t
            rig.sim()
            if rig.gateway_due:
                frames, out = rig.gateway()
                log.write_cycle(t, frames, out)
                for fault in core.report.active_faults:
                    first.setdefault(fault.name, t)
            rig.advance()
    finally:
        rig.close()
        log.close()
    return {"path": str(path), "duration_s": duration_s, "faults_first_s": first}


def main(argv: list[str] | None = None) -> int:
    """Command line: write one log."""
    p = argparse.ArgumentParser(prog="python -m verification.twin_logs", description=__doc__.split("\n")[0])
    p.add_argument("out", metavar="OUT.log")
    p.add_argument("--scenario", default="approach")
    p.add_argument("--fault", action="append", default=[], metavar="KIND:TARGET:T0:T1")
    p.add_argument("--fault-from", default="forward", metavar="PHASE")
    p.add_argument("--duration", type=float, default=12.0)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    print(record_log(Path(a.out), scenario=a.scenario, faults=a.fault, fault_from=a.fault_from,
                     duration_s=a.duration, seed=a.seed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
