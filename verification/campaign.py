"""Randomised fault campaign (issue 11): single-point faults at random times, poses, commands and speed modes.

    .venv/bin/python -m verification.campaign --cases 10000 --jobs 2     # writes docs/plausibility.md
    .venv/bin/python -m verification.campaign --cases 200 --no-doc       # quick look

Each case draws a start reach, a held stick command (slow and zero included), a speed mode, a fault class with
its parameters, an injection time and how long after it the operator lets go (then the machine rests 2 s),
and runs the lock-step rig (verification.rig.Lockstep, no bus, 2 ms sim
steps) twice from the same seed:

    monitored   the gateway as it is: when (if) it goes to FAULT, the gap between the true CGD and the
                gateway's belief then, and whether the true CGD ever left the reach limits or a rod hit an
                end stop (the monitored run goes on 1 s after the detection: the coast is counted too)
    blind       the same gateway with its supervisor shown a healthy machine (it never stops for a fault):
                the fault is dangerous when, undetected, it moves the true CGD more than 20 mm from where the
                gateway believes it, or beyond a reach limit by more than 10 mm, or into an end stop

With --warm every case starts from learners that converged in one approach session on the same machine
(GatewayCore.adopt_learners): a fault that comes after the machine has worked a while, when the learned check
(gateway.adaptation.learned_check) is armed. Without it every case is a cold start, where only the machine
file's twin checks.

Diagnostic coverage = dangerous faults detected / dangerous faults. Per class: time to detection (p50, p99, max)
from the injection, and the gap at detection. Seeded: the same --seed and --cases give the same table.
"""

from __future__ import annotations

import argparse
import logging
import math
import multiprocessing
import random
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from gateway import safety
from gateway.config import GatewayConfig
from gateway.core import GatewayCore
from gateway.docsection import replace_section
from gateway.kinematics import load_machine
from gateway.kinematics.geometry import Machine
from sim.faults import parse_fault
from sim.operators import JoystickCommand, OperatorState
from sim.scenarios import build_node

from .rig import Lockstep

ROOT = Path(__file__).resolve().parent.parent
DOC_PATH = ROOT / "docs" / "plausibility.md"
ENABLE = 1
ENABLE_AT_S = 0.1
COMMAND_AT_S = 0.2
HOLD_S = (0.3, 3.0)
"""The operator holds the stick this long after the injection (drawn), then lets go: neutral, enable released."""
REST_S = 2.0
"""... and the machine rests this long before the case ends."""
AFTER_DETECT_S = 1.0
GAP_DANGER_M = 0.020
REACH_TOLERANCE_M = 0.010
END_STOP_M = 0.0005
"""A rod this close to an end of its stroke has hit the end stop."""
STICKS = (-1.0, -0.6, -0.3, -0.15, 0.0, 0.0, 0.15, 0.3, 0.6, 1.0)
"""Held stick deflections drawn for each axis (zero twice as often: the machine at rest matters too)."""
CLASSES = ("frozen", "offset", "drift", "gain", "noise", "stuck_valve", "creep", "dropped", "late", "button")
CONTROL_EVERY = 10
"""Every 10th case injects nothing (the same random poses, commands and modes): any FAULT there is a false alarm."""
GAIN_FAULT = (0.2, 1.0)
"""A sensor scale fault: |gain - 1| in 0.2..1.0 (0.5..0.8 or 1.2..2.0). Smaller gain errors lie inside the
model's tolerance, where a sensor's scale and a valve section's gain cannot be told apart by any rate check:
they are a calibration matter (docs/plausibility.md)."""


@dataclass(frozen=True)
class Case:
    """One drawn case."""

    index: int
    fault_class: str
    fault: str
    """A sim.faults spec, times from the case's start."""
    start_reach_m: float
    stick_x: float
    stick_y: float
    diverter: bool
    inject_at_s: float
    release_at_s: float
    seed: int


@dataclass(frozen=True)
class Outcome:
    """What one case did: the monitored run's detection and the blind run's danger."""

    case: Case
    detected: bool
    ttd_s: float | None
    faults: tuple[str, ...]
    gap_at_detect_m: float | None
    monitored_reach_excursion_m: float
    monitored_end_stop: bool
    blind_gap_m: float
    blind_reach_excursion_m: float
    blind_end_stop: bool

    @property
    def dangerous(self) -> bool:
        return (self.blind_gap_m > GAP_DANGER_M or self.blind_reach_excursion_m > REACH_TOLERANCE_M
                or self.blind_end_stop)

    @property
    def violation(self) -> bool:
        """The monitored run let the true CGD leave the reach limits by more than 10 mm or hit an end stop."""
        return self.monitored_reach_excursion_m > REACH_TOLERANCE_M or self.monitored_end_stop


def draw(index: int, seed: int, machine: Machine) -> Case:
    """Case `index` of the campaign with this seed."""
    rng = random.Random(seed * 1_000_003 + index)
    a = machine.approach
    cls = "none" if index % CONTROL_EVERY == CONTROL_EVERY - 1 else CLASSES[(index - index // CONTROL_EVERY) % len(CLASSES)]
    rod = rng.choice(("boom", "arm", "stand"))
    t0 = round(rng.uniform(0.6, 2.5), 2)
    t1 = 600.0
    sign = rng.choice((-1.0, 1.0))
    if cls == "none":
        fault = ""
    elif cls == "frozen":
        fault = f"freeze:{rod}:{t0}:{t1}"
    elif cls == "offset":
        fault = f"offset:{rod}:{t0}:{t1}:offset_m={sign * rng.uniform(0.005, 0.2):.4f}"
    elif cls == "drift":
        fault = f"drift:{rod}:{t0}:{t1}:rate_m_s={sign * 10 ** rng.uniform(-3, math.log10(0.2)):.5f}"
    elif cls == "gain":
        fault = f"gain:{rod}:{t0}:{t1}:gain={1.0 + sign * rng.uniform(*GAIN_FAULT) * (0.5 if sign < 0 else 1.0):.3f}"
    elif cls == "noise":
        fault = f"noise:{rod}:{t0}:{t1}:std_m={10 ** rng.uniform(math.log10(0.0005), math.log10(0.02)):.5f}," \
                f"seed={rng.randrange(10_000)}"
    elif cls == "stuck_valve":
        spool = rng.choice((0, 0, int(sign * rng.uniform(150, 800))))
        fault = f"stuck_valve:{rod}:{t0}:{t1}:spool_permille={spool}"
    elif cls == "creep":
        fault = f"creep:{rod}:{t0}:{t1}:rate_m_s={sign * 10 ** rng.uniform(-3, math.log10(0.05)):.5f}"
    elif cls == "dropped":
        target = rng.choice(("joystick", rod))
        fault = f"drop:{target}:{t0}:{t0 + rng.uniform(0.02, 1.0):.3f}"
    elif cls == "late":
        target = rng.choice(("joystick", rod))
        fault = f"delay:{target}:{t0}:{t0 + rng.uniform(0.1, 1.0):.3f}:delay_s={rng.uniform(0.01, 0.2):.3f}"
    else:
        fault = f"button:joystick:{t0}:{t0 + rng.uniform(0.02, 1.0):.3f}:button={rng.choice((1, 2))}," \
                f"state={rng.choice((2, 3))}"
    return Case(index, cls, fault, round(rng.uniform(a.min_reach_m + 0.1, a.max_reach_m - 0.1), 3),
                rng.choice(STICKS), rng.choice(STICKS), rng.random() < 0.3, t0,
                round(t0 + rng.uniform(*HOLD_S), 2), rng.randrange(1 << 30))


class HoldOperator:
    """At neutral, then the enable pressed, then the case's stick held with the enable, then let go."""

    def __init__(self, x: float, y: float, release_at_s: float = math.inf) -> None:
        self.x, self.y, self.release_at_s = x, y, release_at_s

    def start(self) -> OperatorState:
        return OperatorState("hold", (("hold", 0.0),))

    def step(self, state: OperatorState, t_s: float, pose, gateway=None) -> tuple[OperatorState, JoystickCommand]:
        if t_s < ENABLE_AT_S:
            return state, JoystickCommand()
        if t_s < COMMAND_AT_S:
            return state, JoystickCommand(0.0, 0.0, {ENABLE: 1})
        if t_s >= self.release_at_s:
            return state, JoystickCommand()
        return state, JoystickCommand(self.x, self.y, {ENABLE: 1})


class BlindCore(GatewayCore):
    """The gateway with its supervisor shown a healthy machine: what the machine does if nothing is detected."""

    def _inputs(self, now_s, events, command_finite, compute_ok, clock_ok) -> safety.CycleInputs:
        real = super()._inputs(now_s, events, command_finite, compute_ok, clock_ok)
        js = real.joystick
        return safety.CycleInputs(now_s, safety.JoystickInput(age_s=0.0, neutral=js.neutral,
                                                              enable_pressed=js.enable_pressed),
                                  tuple(safety.SensorInput(age_s=0.0) for _ in safety.CYLINDERS))  # type: ignore


def _excursion_m(machine: Machine, x_m: float) -> float:
    a = machine.approach
    return max(0.0, a.min_reach_m - x_m, x_m - a.max_reach_m)


def _end_stop(machine: Machine, extension_m: tuple[float, ...]) -> bool:
    return any(e <= END_STOP_M or e >= c.stroke_m - END_STOP_M for e, c in zip(extension_m, machine.cylinders))


def warm_learners(machine: Machine) -> tuple:
    """The learners at the end of one approach session on the simulated machine (converged on every section and
    direction it moves), for the warm cases."""
    from .bench import run_session

    return run_session("approach-standard", machine=machine).learners


def _run(case: Case, machine: Machine, blind: bool, warm: tuple = ()) -> tuple[float | None, tuple[str, ...],
                                                                             float | None, float, float, bool]:
    """One run: (detection time, faults then, gap then, max gap, max reach excursion, end stop hit)."""
    config = GatewayConfig(speed_mode="diverter" if case.diverter else "standard")
    core = (BlindCore if blind else GatewayCore)(config, machine)
    if warm:
        core.adopt_learners(warm)
    node = build_node("approach-diverter" if case.diverter else "approach", machine=machine,
                      start_reach_m=case.start_reach_m, faults=[parse_fault(case.fault)] if case.fault else [],
                      seed=case.seed,
                      trace_period_s=1e12)
    node.operator = HoldOperator(case.stick_x, case.stick_y, case.release_at_s)
    node.operator_state = node.operator.start()
    rig = Lockstep(core, node, bus=False)
    end_s = case.release_at_s + REST_S
    detect_s = gap_detect = None
    faults: tuple[str, ...] = ()
    max_gap = excursion = 0.0
    end_stop = False
    while True:
        rig.cycle()
        t = rig.t - rig.sim_step_s
        report = core.report
        true = node.pose
        excursion = max(excursion, _excursion_m(machine, true.cgd_x_m))
        end_stop = end_stop or (t >= case.inject_at_s and _end_stop(machine, node.machine.extension_m))
        gap = None
        if report.pose is not None and report.pose.valid:
            gap = math.hypot(true.cgd_x_m - report.pose.x_m, true.cgd_y_m - report.pose.y_m)
            if t >= case.inject_at_s and detect_s is None:
                max_gap = max(max_gap, gap)
        if (not blind and detect_s is None and t >= case.inject_at_s - 1e-9
                and report.state == safety.State.FAULT):
            detect_s, gap_detect = t, gap
            faults = tuple(sorted(f.name for f in report.active_faults))
            end_s = min(end_s, t + AFTER_DETECT_S)
        if t >= end_s - 1e-9:
            break
        if blind and (max_gap > GAP_DANGER_M and excursion > REACH_TOLERANCE_M):
            break
    return detect_s, faults, gap_detect, max_gap, excursion, end_stop


def run_case(case: Case, machine: Machine | None = None, warm: tuple = ()) -> Outcome:
    """The monitored and the blind run of one case (both from the warm learners, if given)."""
    machine = machine or load_machine()
    detect_s, faults, gap_detect, _, exc, stop = _run(case, machine, blind=False, warm=warm)
    _, _, _, blind_gap, blind_exc, blind_stop = _run(case, machine, blind=True, warm=warm)
    return Outcome(case, detect_s is not None, None if detect_s is None else round(detect_s - case.inject_at_s, 3),
                   faults, gap_detect, exc, stop, blind_gap, blind_exc, blind_stop)


_MACHINE: Machine | None = None
_WARM: tuple | None = None


def _worker(args: tuple[int, int, bool]) -> Outcome:
    global _MACHINE, _WARM
    if _MACHINE is None:
        _MACHINE = load_machine()
        logging.getLogger("gateway").setLevel(logging.CRITICAL)     # every case is a fault: the outcome says it
    index, seed, warm = args
    if warm and _WARM is None:
        _WARM = warm_learners(_MACHINE)
    return run_case(draw(index, seed, _MACHINE), _MACHINE, _WARM if warm else ())


def run_campaign(cases: int, seed: int = 0, jobs: int = 1, progress=None, warm: bool = False) -> list[Outcome]:
    """Every case, in index order."""
    work = [(i, seed, warm) for i in range(cases)]
    if jobs <= 1:
        out = []
        for k, w in enumerate(work):
            out.append(_worker(w))
            if progress and k and k % 500 == 0:
                progress(k)
        return out
    with multiprocessing.get_context("fork").Pool(jobs) as pool:
        out = []
        for k, o in enumerate(pool.imap(_worker, work, chunksize=20)):
            out.append(o)
            if progress and k and k % 500 == 0:
                progress(k)
        return out


def _pct(values: list[float], q: float) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, max(0, math.ceil(q * len(v)) - 1))]


def summary_rows(outcomes: list[Outcome]) -> list[dict]:
    """Per fault class, then all: injected, dangerous, detected, coverage, TTD, gaps, violations."""
    rows = []
    for cls in (*CLASSES, "all"):
        group = [o for o in outcomes if o.case.fault_class != "none" and cls in ("all", o.case.fault_class)]
        if not group:
            continue
        dangerous = [o for o in group if o.dangerous]
        caught = [o for o in dangerous if o.detected]
        ttd = [o.ttd_s for o in caught if o.ttd_s is not None]
        gaps = [o.gap_at_detect_m for o in caught if o.gap_at_detect_m is not None]
        rows.append({"class": cls, "injected": len(group), "detected": sum(o.detected for o in group),
                     "dangerous": len(dangerous), "dangerous_detected": len(caught),
                     "coverage": len(caught) / len(dangerous) if dangerous else math.nan,
                     "ttd_p50_ms": 1e3 * _pct(ttd, 0.5) if ttd else math.nan,
                     "ttd_p99_ms": 1e3 * _pct(ttd, 0.99) if ttd else math.nan,
                     "ttd_max_ms": 1e3 * max(ttd) if ttd else math.nan,
                     "gap_p99_mm": 1e3 * _pct(gaps, 0.99) if gaps else math.nan,
                     "violations": sum(o.violation for o in group)})
    return rows


def markdown(outcomes: list[Outcome], cases: int, seed: int, wall_s: float, warm: bool = False) -> str:
    rows = summary_rows(outcomes)

    def f(v: float, fmt: str) -> str:
        return "–" if isinstance(v, float) and math.isnan(v) else format(v, fmt)

    lines = ["| fault class | injected | detected | dangerous | dangerous detected | coverage | TTD p50 / p99 / max (ms) "
             "| gap at detection p99 (mm) | CGD out of 3.8–8.0 m by > 10 mm, or an end stop hit |",
             "|---|---:|---:|---:|---:|---:|---|---:|---:|"]
    for r in rows:
        name = "**all**" if r["class"] == "all" else r["class"]
        lines.append(f"| {name} | {r['injected']} | {r['detected']} | {r['dangerous']} | {r['dangerous_detected']} "
                     f"| {f(100 * r['coverage'], '.2f')} % | {f(r['ttd_p50_ms'], '.0f')} / {f(r['ttd_p99_ms'], '.0f')} "
                     f"/ {f(r['ttd_max_ms'], '.0f')} | {f(r['gap_p99_mm'], '.1f')} | {r['violations']} |")
    missed = [o for o in outcomes if o.dangerous and not o.detected and o.case.fault_class != "none"]
    control = [o for o in outcomes if o.case.fault_class == "none"]
    false = [o for o in control if o.detected]
    out = [f"Generated by `python -m verification.campaign --cases {cases} --seed {seed}{' --warm' if warm else ''}` "
           f"({wall_s / 60:.0f} min wall).", "", *lines, "",
           f"Control cases (nothing injected, the same random poses, commands and modes): {len(control)}, "
           f"false alarms (any FAULT): {len(false)}" + (": " + ", ".join(f"{o.case.index} {o.faults}" for o in false[:10])
                                                        if false else "") + ".", ""]
    if missed:
        out += ["Dangerous and not detected (first 20):", "", "| case | fault | start reach | stick x / y | "
                "diverter | blind gap (mm) | blind reach excursion (mm) | blind end stop |", "|---:|---|---:|---|---|---:|---:|---|"]
        for o in missed[:20]:
            c = o.case
            out.append(f"| {c.index} | `{c.fault}` | {c.start_reach_m:.2f} | {c.stick_x:g} / {c.stick_y:g} | "
                       f"{c.diverter} | {1e3 * o.blind_gap_m:.1f} | {1e3 * o.blind_reach_excursion_m:.1f} | "
                       f"{o.blind_end_stop} |")
        out.append("")
    violations = [o for o in outcomes if o.violation and o.case.fault_class != "none"]
    if violations:
        out += ["Monitored runs in which the true CGD left 3.8–8.0 m by more than 10 mm or a rod hit an end stop "
                "(first 20):", "", "| case | fault | start reach | stick x / y | diverter | detected after (s) | "
                "faults | reach excursion (mm) | end stop |", "|---:|---|---:|---|---|---:|---|---:|---|"]
        for o in violations[:20]:
            c = o.case
            ttd = "–" if o.ttd_s is None else f"{o.ttd_s:.2f}"
            out.append(f"| {c.index} | `{c.fault}` | {c.start_reach_m:.2f} | {c.stick_x:g} / {c.stick_y:g} | "
                       f"{c.diverter} | {ttd} | {', '.join(o.faults) or '–'} | "
                       f"{1e3 * o.monitored_reach_excursion_m:.1f} | {o.monitored_end_stop} |")
        out.append("")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m verification.campaign", description=__doc__.split("\n")[0])
    p.add_argument("--cases", type=int, default=10_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=max(1, (multiprocessing.cpu_count() or 1)))
    p.add_argument("--no-doc", action="store_true", help="print the table, do not rewrite docs/plausibility.md")
    p.add_argument("--warm", action="store_true", help="every case from converged learners (the learned check armed)")
    args = p.parse_args(argv)
    t0 = time.monotonic()
    outcomes = run_campaign(args.cases, args.seed, args.jobs,
                            progress=lambda k: print(f"  {k} cases, {time.monotonic() - t0:.0f} s", file=sys.stderr),
                            warm=args.warm)
    text = markdown(outcomes, args.cases, args.seed, time.monotonic() - t0, warm=args.warm)
    print(text)
    if not args.no_doc:
        section = "campaign-warm" if args.warm else "campaign"
        DOC_PATH.write_text(replace_section(DOC_PATH.read_text(encoding="utf-8"), section, text), encoding="utf-8")
        print(f"wrote {DOC_PATH}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["BlindCore", "Case", "Outcome", "draw", "markdown", "run_campaign", "run_case", "summary_rows",
           "warm_learners", "asdict"]
