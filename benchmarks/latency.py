"""Latency and throughput of the gateway loop (issue 5): a benchmark that reports, it is not a timed test.

What it measures, with the gateway ACTIVE and coordinating (enable held, the joystick sweeping the CGD back
and forth along the approach line, the sensors fed by a SimNode driven by the gateway's own setpoints):

  (a) processing latency   the cycle's recv() returning the BJM1 frame -> bus.send() of the boom valve frame
                           of the same cycle returning (the gateway's own added time: decode, estimator,
                           coordinator, safety, encode, the sends before it);
  (b) end-to-end latency   the peer sending BJM1 -> the peer receiving that cycle's boom valve frame; it
                           includes the wait of up to one cycle for the next cycle to pick the frame up.
                           Bus-timestamp figure: on the virtual bus msg.timestamp is python-can's time.time()
                           at send; on vcan it is the kernel's receive timestamp (the peer sees its own BJM1
                           echoed with CAN_RAW_RECV_OWN_MSGS). Peer-observed figure: monotonic time in the
                           peer's user space around send and after recv (includes the peer's own delays);
  cycle-period jitter      LoopStats.periods_s of run_realtime (the real loop, unmodified);
  CPU per cycle            thread / process CPU time over the run divided by the cycles, and core.step alone
                           (perf_counter around it), and % of one core at the 10 ms cycle;
  highest sustained rate   core.step back-to-back on a replay of recorded inputs (no bus, no sim), then the
                           real-time loop at 10, 5, 2, 1, 0.5 ms for a few seconds each, with overruns/misses.

Frames are matched by order, not by time: the k-th BJM1 the gateway picks up is the k-th the peer sent and
the v-th boom valve frame the peer receives is the v-th the gateway sent (the run checks none were lost).

Modes (all print a table; --json FILE also writes the figures):
  step     lock-step closed loop (simulated clock) records 10^5 cycles of inputs; then core.step is timed
           back-to-back on a replay of them (deterministic: the same decode->...->encode path).
  paced    the same recorded cycles back to back, then paced at 10 ms with sleep (as the real loop), then with
           a spin: the host's idle penalty (this machine's VM multiplies a cycle after a sleep by about 4).
  profile  pyinstrument over >= 10^4 replayed ACTIVE cycles: top functions by self time, and an HTML tree.
  virtual  run_realtime on python-can's in-process virtual bus; the peer (SimNode) is a THREAD (the virtual
           bus is in-process only), so the peer's Python work competes for the GIL and shows in the figures.
  vcan     run_realtime on SocketCAN; the peer is a separate PROCESS. Needs vcan0: inside the bench guest,
             deploy/hil/run-in-guest --timeout 2400 -- .venv/bin/python benchmarks/latency.py vcan
  sweep    the real-time loop at decreasing cycle times (--bus virtual|socketcan) for --seconds each.

Run from the repo root, e.g.:
  .venv/bin/python benchmarks/latency.py step --cycles 100000
  .venv/bin/python benchmarks/latency.py virtual --cycles 100000
  .venv/bin/python benchmarks/latency.py sweep --bus virtual --seconds 10
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import resource
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from gateway.codec import GatewayDatabase  # noqa: E402
from gateway.config import ButtonConfig, GatewayConfig, LoopConfig  # noqa: E402
from gateway.core import GatewayCore  # noqa: E402
from gateway.kinematics import load_machine  # noqa: E402
from gateway.kinematics.geometry import Machine  # noqa: E402
from gateway import runtime  # noqa: E402
from gateway.runtime import LoopStats, run_realtime  # noqa: E402
from gateway.safety import State  # noqa: E402
from sim import machine as mach  # noqa: E402
from sim.node import NodeConfig, SimNode  # noqa: E402
from sim.operators import GatewayView, JoystickCommand, OperatorState, _enter  # noqa: E402
from sim.scenarios import pump_capacity_l_min  # noqa: E402
from verification.rig import SIM_STEP_S, Lockstep  # noqa: E402

# ----------------------------------------------------------------------------------------------- constants
BITRATE = 250_000
FRAME_BITS_UNSTUFFED = 1 + 11 + 1 + 1 + 18 + 1 + 2 + 4 + 64 + 15 + 1 + 2 + 7 + 3
"""Extended data frame, 8 bytes: SOF, base id, SRR, IDE, id ext, RTR, r1 r0, DLC, data, CRC, CRC delimiter,
ACK slot + delimiter, EOF, intermission = 131 bits."""
STUFFED_SPAN = 1 + 11 + 1 + 1 + 18 + 1 + 2 + 4 + 64 + 15
"""SOF .. CRC sequence: the 118 bits that are bit-stuffed (at most one stuff bit per 4 after the first)."""
FRAME_BITS_STUFFED_MAX = FRAME_BITS_UNSTUFFED + (STUFFED_SPAN - 1) // 4
FRAME_TIME_S = (FRAME_BITS_UNSTUFFED / BITRATE, FRAME_BITS_STUFFED_MAX / BITRATE)

TARGET_P99_PROCESSING_S = 1e-3
TARGET_RATE_HZ = 1000.0
TARGET_CORE_PCT_AT_10MS = 5.0
NOMINAL_CYCLE_S = 0.010

PEER_STEP_S = 0.001
JOYSTICK_PERIOD_S = 0.0201
"""BJM1 nominally every 20 ms; a real joystick's clock is not locked to the gateway's, so a 0.5 % offset
makes the frame's phase sweep the whole gateway cycle (the end-to-end figure then samples every phase)."""
RCVBUF = 8 * 1024 * 1024
MISS_FACTOR = 1.5
"""A cycle period longer than this many cycle times is a miss (the cycle started half a cycle late)."""


def db_ids() -> tuple[int, int, int]:
    db = GatewayDatabase()
    return db.ids["BJM1"], db.ids["ValveBoomSetpoint"], db.gateway_sa


JS_ID, VALVE_ID, GATEWAY_SA = db_ids()


# ----------------------------------------------------------------------------------------------- operator
@dataclass(frozen=True)
class SweepOperator:
    """Enable held, Y sweeping the CGD between lo_m and hi_m for ever, a slow X wave for the height.

    Phases: neutral (hands off until the gateway shows READY), enable (held, neutral), forward, back.
    If the gateway is not ACTIVE for rearm_s while sweeping, the operator lets go and starts again (counted
    in extra["rearms"]), so a fault does not end the run; the benchmark reports the ACTIVE fraction.
    """

    lo_m: float
    """Reach where the sweep turns forward again."""
    hi_m: float
    """Reach where the sweep turns back."""
    deflection: float = 0.8
    """Y deflection of the sweep, forward and back."""
    lift: float = 0.25
    """Amplitude of the slow X wave, so the height changes too."""
    lift_period_s: float = 7.0
    """Period of that wave."""
    neutral_s: float = 0.3
    """At neutral at least this long before enable is pressed."""
    enable_settle_s: float = 0.2
    """Enable held at neutral this long before the sweep starts."""
    rearm_s: float = 0.5
    """Not ACTIVE on the display this long while sweeping: let go and start again from neutral."""
    neutral_timeout_s: float = 5.0
    """Press enable after this long at neutral even if the display never shows READY."""
    buttons: ButtonConfig = ButtonConfig()
    """The gateway's button assignment: which one is enable."""

    def start(self) -> OperatorState:
        return OperatorState("neutral", (("neutral", 0.0),), extra={"rearms": 0, "inactive_since": None})

    def step(self, state: OperatorState, t_s: float, pose: Any,
             gateway: GatewayView | None = None) -> tuple[OperatorState, JoystickCommand]:
        s = replace(state, last_t_s=t_s)
        in_phase = t_s - s.phase_start_s
        x = pose.cgd_x_m
        extra = dict(s.extra)
        if s.phase == "neutral":
            ready = gateway is None or gateway.state == State.READY
            if in_phase >= self.neutral_s and (ready or in_phase >= self.neutral_timeout_s):
                s = _enter(s, "enable", t_s)
        elif s.phase == "enable":
            if in_phase >= self.enable_settle_s:
                s = _enter(s, "forward", t_s)
        else:
            if s.phase == "forward" and x >= self.hi_m:
                s = _enter(s, "back", t_s)
            elif s.phase == "back" and x <= self.lo_m:
                s = _enter(s, "forward", t_s)
            active = gateway is None or gateway.state == State.ACTIVE
            if active:
                extra["inactive_since"] = None
            elif extra["inactive_since"] is None:
                extra["inactive_since"] = t_s
            elif t_s - extra["inactive_since"] >= self.rearm_s:
                extra["rearms"] += 1
                extra["inactive_since"] = None
                s = _enter(s, "neutral", t_s)
        s = replace(s, extra=extra)
        if s.phase in ("forward", "back"):
            y = self.deflection if s.phase == "forward" else -self.deflection
            xcmd = self.lift * math.sin(2 * math.pi * t_s / self.lift_period_s)
            return s, JoystickCommand(xcmd, y, {self.buttons.enable: 1})
        if s.phase == "enable":
            return s, JoystickCommand(0.0, 0.0, {self.buttons.enable: 1})
        return s, JoystickCommand()


def build_peer_node(machine: Machine, seed: int = 0) -> SimNode:
    """The simulated machine + the sweeping operator, CGD starting 0.5 m inside the approach range."""
    a = machine.approach
    lo, hi = a.min_reach_m + 0.5, a.max_reach_m - 0.7
    params = mach.machine_params(machine)
    state = mach.initial_state_at(machine, lo, a.height_m, params)
    config = NodeConfig(pump_capacity_l_min=pump_capacity_l_min("approach", machine), trace_period_s=1e12,
                        max_substep_s=0.001, joystick_period_s=JOYSTICK_PERIOD_S)
    return SimNode(state, SweepOperator(lo, hi), config=config, seed=seed)


# ----------------------------------------------------------------------------------------------- statistics
def dist(values: Any, scale: float = 1e3) -> dict[str, float]:
    """median / p90 / p99 / p99.9 / max / mean (ms by default) of a sample."""
    a = np.asarray(values, dtype=float) * scale
    if a.size == 0:
        return {"n": 0}
    q = np.percentile(a, [50, 90, 99, 99.9])
    return {"n": int(a.size), "median": float(q[0]), "p90": float(q[1]), "p99": float(q[2]),
            "p999": float(q[3]), "max": float(a.max()), "mean": float(a.mean()), "min": float(a.min())}


def fmt(d: dict[str, float], unit: str = "ms", digits: int = 3) -> str:
    if not d or d.get("n", 0) == 0:
        return "-"
    return (f"median {d['median']:.{digits}f}  p99 {d['p99']:.{digits}f}  p99.9 {d['p999']:.{digits}f}  "
            f"max {d['max']:.{digits}f} {unit}  (n={d['n']})")


def code_version() -> dict[str, Any]:
    """Which code was measured: HEAD, and a hash of the gateway/ and sim/ sources as they are in the tree."""
    import hashlib

    h = hashlib.sha256()
    for p in sorted([*ROOT.glob("gateway/**/*.py"), *ROOT.glob("gateway/**/*.toml"), *ROOT.glob("sim/*.py")]):
        h.update(p.relative_to(ROOT).as_posix().encode())
        h.update(p.read_bytes())
    try:
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--", "gateway", "sim"],
                               capture_output=True, text=True, timeout=10).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        head, dirty = "?", []
    return {"head": head, "sources_sha256": h.hexdigest()[:12], "dirty": [d for d in dirty if d]}


def scheduling() -> str:
    try:
        pol = os.sched_getscheduler(0)
        names = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}
        return f"{names.get(pol, pol)} {os.sched_getparam(0).sched_priority}"
    except (OSError, AttributeError):
        return "?"


def set_realtime(priority: int) -> None:
    """SCHED_FIFO at `priority` for this process (threads started later inherit it), as the systemd unit does."""
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def environment() -> dict[str, Any]:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    return {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
            "kernel": platform.release(), "guest": os.environ.get("LP19_HIL_GUEST") == "1",
            "loadavg_start": [round(x, 2) for x in load], "python_can": can.__version__,
            "scheduling": scheduling(), "code": code_version(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}


# ----------------------------------------------------------------------------------------------- lock-step
def record_lockstep(machine: Machine, cycles: int, cycle_s: float = NOMINAL_CYCLE_S,
                    progress: Callable[[str], None] | None = None) -> tuple[list, dict[str, Any]]:
    """Run gateway + SimNode on the lock-step rig (simulated clock, no bus) and record every cycle's inputs."""
    core = GatewayCore(replace(GatewayConfig(), loop=replace(LoopConfig(), cycle_s=cycle_s)), machine)
    node = build_peer_node(machine)
    rig = Lockstep(core, node, sim_step_s=min(SIM_STEP_S, cycle_s), bus=False)
    inputs: list[tuple[float, list[tuple[int, bytes, bool]]]] = []
    active = moving = 0
    xs = []
    for c in range(cycles):
        t0 = c * cycle_s
        frames, _ = rig.cycle()
        inputs.append((t0, frames))
        r = core.report
        active += r.state == State.ACTIVE
        moving += any(abs(s) > 0 for s in r.spool_permille)
        if c % 100 == 0:
            xs.append(node.pose.cgd_x_m)
        if progress is not None and c and c % 20000 == 0:
            progress(f"  recorded {c} cycles, t={t0:.0f} s, CGD x={node.pose.cgd_x_m:.2f} m, "
                     f"state {core.report.state.name}")
    info = {"cycles": cycles, "active_fraction": active / cycles, "moving_fraction": moving / cycles,
            "cgd_x_range_m": [float(min(xs)), float(max(xs))], "rearms": node.operator_state.extra["rearms"],
            "rejected": {r.name: n for r, n in core.counters.items() if n},
            "faults_at_end": sorted(f.name for f in core.report.active_faults)}
    return inputs, info


def replay(machine: Machine, inputs: list,
           cycle_s: float = NOMINAL_CYCLE_S) -> tuple[np.ndarray, np.ndarray, float, float]:
    """core.step back-to-back on recorded inputs: per-step wall (perf_counter) and CPU (thread_time) times,
    total wall and CPU time. The CPU figure excludes time the OS gave to other processes."""
    core = GatewayCore(replace(GatewayConfig(), loop=replace(LoopConfig(), cycle_s=cycle_s)), machine)
    freeze = getattr(runtime, "freeze_heap", None)
    if freeze is not None:  # what run_realtime does before its first cycle (absent in older trees)
        freeze()
    times = np.empty(len(inputs))
    cpu_times = np.empty(len(inputs))
    pc, tt = time.perf_counter, time.thread_time
    cpu0, wall0 = time.process_time(), pc()
    for i, (t, frames) in enumerate(inputs):
        c = tt()
        a = pc()
        core.step(t, frames)
        times[i] = pc() - a
        cpu_times[i] = tt() - c
    return times, cpu_times, pc() - wall0, time.process_time() - cpu0


def mode_step(args: argparse.Namespace) -> dict[str, Any]:
    machine = load_machine()
    echo(f"== step: recording {args.cycles} lock-step cycles (gateway + SimNode, simulated 10 ms clock)")
    t0 = time.perf_counter()
    inputs, info = record_lockstep(machine, args.cycles, progress=echo)
    echo(f"  recorded in {time.perf_counter() - t0:.1f} s; ACTIVE {info['active_fraction']:.1%} of cycles, "
         f"moving {info['moving_fraction']:.1%}, CGD x {info['cgd_x_range_m'][0]:.2f}..{info['cgd_x_range_m'][1]:.2f} m")
    res: dict[str, Any] = {"closed_loop": info, "runs": []}
    for r in range(args.repeats):
        ru0 = resource.getrusage(resource.RUSAGE_SELF)
        times, cpu_times, wall, cpu = replay(machine, inputs)
        ru1 = resource.getrusage(resource.RUSAGE_SELF)
        d, dc = dist(times, 1e6), dist(cpu_times, 1e6)
        res["runs"].append({"step_us": d, "step_cpu_us": dc, "wall_s": wall, "cpu_s": cpu,
                            "cpu_per_cycle_us": cpu / len(inputs) * 1e6,
                            "involuntary_switches": ru1.ru_nivcsw - ru0.ru_nivcsw,
                            "max_rate_wall_hz": len(inputs) / wall, "max_rate_cpu_hz": len(inputs) / cpu,
                            "max_rate_p99_cpu_hz": 1e6 / dc["p99"]})
        echo(f"  replay {r + 1}: core.step wall {fmt(d, 'us', 1)}")
        echo(f"            core.step CPU  {fmt(dc, 'us', 1)}")
        echo(f"            CPU/cycle {cpu / len(inputs) * 1e6:.1f} us; back-to-back {len(inputs) / wall:,.0f} cycles/s "
             f"wall, {len(inputs) / cpu:,.0f} per CPU-second; {ru1.ru_nivcsw - ru0.ru_nivcsw} preemptions")
    best = min(res["runs"], key=lambda x: x["step_cpu_us"]["median"])
    res["best"] = best
    res["pct_core_at_10ms"] = best["cpu_per_cycle_us"] * 1e-6 / NOMINAL_CYCLE_S * 100
    return res


def replay_paced(machine: Machine, inputs: list, wait: str, cycle_s: float = NOMINAL_CYCLE_S) -> np.ndarray:
    """core.step's CPU time (thread_time, s) per replayed cycle with the rest of each cycle spent as `wait` says:
    "none" (back to back), "sleep" (time.sleep to the next cycle, as run_realtime) or "spin" (busy until then)."""
    core = GatewayCore(replace(GatewayConfig(), loop=replace(LoopConfig(), cycle_s=cycle_s)), machine)
    runtime.freeze_heap()
    cpu_times = np.empty(len(inputs))
    tt, mono = time.thread_time, time.monotonic
    deadline = mono()
    for i, (t, frames) in enumerate(inputs):
        c = tt()
        core.step(t, frames)
        cpu_times[i] = tt() - c
        deadline += cycle_s
        if wait == "sleep":
            pause = deadline - mono()
            if pause > 0:
                time.sleep(pause)
        elif wait == "spin":
            while mono() < deadline:
                pass
    return cpu_times


def mode_paced(args: argparse.Namespace) -> dict[str, Any]:
    """The host's idle penalty: the same recorded cycles stepped back to back, then paced at the cycle with the
    thread asleep between them (what run_realtime does), then paced with it spinning. Same code, same inputs:
    the ratio sleep / back-to-back is what this host adds to a cycle that follows an idle wait (cold caches and
    TLB after the vCPU halted), so CPU per cycle in real time is only comparable between runs on one host."""
    machine = load_machine()
    echo(f"== paced: recording {args.cycles} lock-step cycles, then core.step back to back, paced with sleep, "
         f"paced with spin ({args.cycles * NOMINAL_CYCLE_S:.0f} s each paced run)")
    inputs, info = record_lockstep(machine, args.cycles + 500)
    res: dict[str, Any] = {"closed_loop": info}
    for wait in ("none", "sleep", "spin", "none"):
        cpu = replay_paced(machine, inputs, wait)[500:]
        d = dist(cpu, 1e6)
        res.setdefault(wait, []).append({"step_cpu_us": d, "mean_us": float(cpu.mean() * 1e6)})
        echo(f"  {wait:5s}: core.step CPU {fmt(d, 'us', 1)}  mean {cpu.mean() * 1e6:.1f} us")
    base = min(r["step_cpu_us"]["median"] for r in res["none"])
    res["idle_penalty"] = res["sleep"][0]["step_cpu_us"]["median"] / base
    res["spin_ratio"] = res["spin"][0]["step_cpu_us"]["median"] / base
    echo(f"  idle penalty (sleep / back to back, medians): x{res['idle_penalty']:.2f}; spin / back to back: "
         f"x{res['spin_ratio']:.2f}; load average at the end {[round(x, 2) for x in os.getloadavg()]}")
    return res


def mode_record(args: argparse.Namespace) -> dict[str, Any]:
    """Record a closed loop's inputs to a file, for replays of the same input on other versions of the code."""
    import pickle

    inputs, info = record_lockstep(load_machine(), args.cycles, progress=echo)
    with open(args.out, "wb") as f:
        pickle.dump({"inputs": inputs, "info": info}, f)
    echo(f"  wrote {args.out}: {len(inputs)} cycles, ACTIVE {info['active_fraction']:.1%}")
    return info


def mode_replay(args: argparse.Namespace) -> dict[str, Any]:
    """Time core.step of the code on sys.path (this tree, or --root) on recorded inputs (A/B of hot-path changes)."""
    import pickle

    with open(args.inputs, "rb") as f:
        inputs = pickle.load(f)["inputs"][:args.cycles]
    machine = load_machine()
    runs = []
    for r in range(args.repeats):
        times, cpu_times, wall, cpu = replay(machine, inputs)
        dc = dist(cpu_times, 1e6)
        runs.append({"step_cpu_us": dc, "step_us": dist(times, 1e6), "cpu_per_cycle_us": cpu / len(inputs) * 1e6})
        echo(f"  replay {r + 1} [{code_version()['sources_sha256']}]: core.step CPU {fmt(dc, 'us', 1)}; "
             f"CPU/cycle {cpu / len(inputs) * 1e6:.1f} us")
    return {"runs": runs}


# ----------------------------------------------------------------------------------------------- profile
def mode_profile(args: argparse.Namespace) -> dict[str, Any]:
    from pyinstrument import Profiler
    from pyinstrument.renderers import ConsoleRenderer

    machine = load_machine()
    echo(f"== profile: recording {args.cycles} lock-step cycles, then pyinstrument over their replay")
    inputs, info = record_lockstep(machine, args.cycles)
    warm = min(500, len(inputs) // 10)
    core = GatewayCore(GatewayConfig(), machine)
    for t, frames in inputs[:warm]:
        core.step(t, frames)
    prof = Profiler(interval=args.interval)
    prof.start()
    for t, frames in inputs[warm:]:
        core.step(t, frames)
    prof.stop()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    html = out / "latency_profile.html"
    html.write_text(prof.output_html())
    session = prof.last_session
    # self time per function over the whole tree
    self_time: dict[str, float] = {}
    total = session.duration

    def walk(frame: Any) -> None:
        key = f"{frame.function}  {Path(frame.file_path or '?').name}:{frame.line_no}"
        if frame.identifier and not frame.is_synthetic:
            self_time[key] = self_time.get(key, 0.0) + frame.total_self_time
        for ch in frame.children:
            walk(ch)

    incl: dict[str, float] = {}

    def walk_incl(frame: Any, on_stack: frozenset) -> None:
        key = f"{frame.function}  {Path(frame.file_path or '?').name}:{frame.line_no}"
        if frame.identifier and not frame.is_synthetic and key not in on_stack:
            incl[key] = incl.get(key, 0.0) + frame.time
            on_stack = on_stack | {key}
        for ch in frame.children:
            walk_incl(ch, on_stack)

    root = session.root_frame()
    walk(root)
    walk_incl(root, frozenset())
    top = sorted(self_time.items(), key=lambda kv: -kv[1])[: args.top]
    n = len(inputs) - warm
    rows = [{"function": k, "self_s": v, "self_pct": 100 * v / total, "self_us_per_cycle": v / n * 1e6}
            for k, v in top]
    top_incl = sorted(incl.items(), key=lambda kv: -kv[1])[: args.top + 10]
    rows_incl = [{"function": k, "total_s": v, "total_pct": 100 * v / total, "total_us_per_cycle": v / n * 1e6}
                 for k, v in top_incl]
    tree = prof.output(ConsoleRenderer(show_all=False, unicode=False, color=False, time="percent_of_total"))
    (out / "latency_profile.txt").write_text(tree)
    echo(f"  profiled {n} cycles ({info['active_fraction']:.1%} ACTIVE) in {total:.2f} s "
         f"= {total / n * 1e6:.0f} us/cycle under the profiler; HTML {html}")
    echo("  top self time:")
    for r in rows:
        echo(f"    {r['self_pct']:5.1f} %  {r['self_us_per_cycle']:7.1f} us/cycle  {r['function']}")
    echo("  top inclusive time:")
    for r in rows_incl:
        echo(f"    {r['total_pct']:5.1f} %  {r['total_us_per_cycle']:7.1f} us/cycle  {r['function']}")
    return {"cycles": n, "closed_loop": info, "duration_s": total, "top_self": rows, "top_inclusive": rows_incl,
            "html": str(html),
            "tree_txt": str(out / "latency_profile.txt")}


def summarise_pyspy(path: str, within: str = "replay (", root: str = "GatewayCore.step (",
                    top: int = 25) -> dict[str, Any]:
    """Self and inclusive shares per function from `py-spy record -f raw` output, below `root` inside `within`.

    Functions are keyed by qualified name and file (py-spy gives the line being executed, not the def)."""
    from collections import Counter

    self_c: Counter = Counter()
    incl: Counter = Counter()
    total = 0
    for line in open(path, encoding="utf-8"):
        stack, _, n_text = line.rstrip("\n").rpartition(" ")
        frames = stack.split(";")
        if not any(f.startswith(within) for f in frames):
            continue
        starts = [i for i, f in enumerate(frames) if f.startswith(root)]
        if not starts:
            continue
        n = int(n_text)
        names = [f.rsplit(":", 1)[0] + ")" if ":" in f else f for f in frames[starts[0]:]]
        total += n
        self_c[names[-1]] += n
        for f in set(names):
            incl[f] += n
    return {"samples": total,
            "self": [{"function": k, "pct": 100 * c / total} for k, c in self_c.most_common(top)],
            "inclusive": [{"function": k, "pct": 100 * c / total} for k, c in incl.most_common(top + 15)]}


def mode_pyspy(args: argparse.Namespace) -> dict[str, Any]:
    r = summarise_pyspy(args.raw, top=args.top)
    echo(f"== py-spy {args.raw}: {r['samples']} samples inside core.step (replay)")
    echo("  self:")
    for row in r["self"]:
        echo(f"    {row['pct']:5.1f} %  {row['function']}")
    echo("  inclusive:")
    for row in r["inclusive"]:
        echo(f"    {row['pct']:5.1f} %  {row['function']}")
    return r


# ----------------------------------------------------------------------------------------------- real time
class TimedBus:
    """A python-can bus with the gateway's side of the latency measurement: recv/send pass straight through.

    recv: a BJM1 frame's pick-up time (monotonic, right after recv returns it) and bus timestamp, and which
    boom valve frame (by count) answers it. send: the time bus.send of each boom valve frame returned.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.js_pickup: list[float] = []
        self.js_bus_ts: list[float] = []
        self.js_valve_index: list[int] = []
        self.valve_sent: list[float] = []
        self.processing: list[float] = []
        self._pending: list[float] = []

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is not None and msg.arbitration_id == JS_ID:
            t = time.monotonic()
            self.js_pickup.append(t)
            self.js_bus_ts.append(msg.timestamp)
            self.js_valve_index.append(len(self.valve_sent))
            self._pending.append(t)
        return msg

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)
        if msg.arbitration_id == VALVE_ID:
            t = time.monotonic()
            self.valve_sent.append(t)
            for p in self._pending:
                self.processing.append(t - p)
            self._pending.clear()

    def shutdown(self) -> None:
        self.bus.shutdown()


class Peer:
    """The machine side: SimNode on its own fixed 1 ms step; BJM1 send times and valve receive times."""

    def __init__(self, bus: can.BusABC, node: SimNode, *, echo_own: bool = False) -> None:
        self.bus = bus
        self.node = node
        self.echo_own = echo_own
        self.js_send: list[float] = []
        self.js_echo_ts: list[float] = []
        self.valve_rx: list[float] = []
        self.valve_ts: list[float] = []
        self.late_steps = 0
        self.send_errors = 0
        self.stop = threading.Event()
        self.states: list[int] = []

    def run(self, duration_s: float) -> None:
        bus, node = self.bus, self.node
        t0 = time.monotonic()
        k = 0
        received: list[tuple[int, bytes]] = []
        mono = time.monotonic
        while not self.stop.is_set():
            tick = t0 + k * PEER_STEP_S
            while True:
                remaining = tick - mono()
                msg = bus.recv(timeout=max(remaining, 0.0))
                if msg is not None:
                    aid = msg.arbitration_id
                    if aid == VALVE_ID:
                        self.valve_rx.append(mono())
                        self.valve_ts.append(msg.timestamp)
                    if (aid & 0xFF) == GATEWAY_SA:
                        received.append((aid, bytes(msg.data)))
                    elif aid == JS_ID and self.echo_own:
                        self.js_echo_ts.append(msg.timestamp)
                    continue
                if remaining <= 0.0:
                    break
            now = mono() - t0
            if now > duration_s:
                break
            for f in node.step(now, received):
                m = can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=True)
                if f.arbitration_id == JS_ID:
                    self.js_send.append(mono())
                try:
                    bus.send(m)
                except can.CanError:
                    self.send_errors += 1
                    if f.arbitration_id == JS_ID:
                        self.js_send.pop()
            received = []
            k += 1
            behind = (mono() - t0) / PEER_STEP_S - k
            if behind > 20:
                self.late_steps += int(behind)
                k += int(behind)

    def result(self) -> dict[str, Any]:
        return {"js_send": self.js_send, "js_echo_ts": self.js_echo_ts, "valve_rx": self.valve_rx,
                "valve_ts": self.valve_ts, "late_steps": self.late_steps, "send_errors": self.send_errors,
                "sim_stats": dataclasses.asdict(self.node.stats),
                "valve_timeouts": list(self.node.valves.timeouts),
                "rearms": self.node.operator_state.extra["rearms"]}


def run_gateway(bus: can.BusABC, machine: Machine, cycle_s: float, cycles: int) -> dict[str, Any]:
    """The real run_realtime loop on a TimedBus, with core.step timed; returns the gateway-side records."""
    cfg = replace(GatewayConfig(), loop=replace(LoopConfig(), cycle_s=cycle_s))
    core = GatewayCore(cfg, machine)
    tbus = TimedBus(bus)
    step_times: list[float] = []
    step_cpu: list[float] = []
    busy: list[float] = []
    cycle_start = [0.0]
    orig = core.step
    pc, tt = time.perf_counter, time.thread_time

    def timed_step(now_s: float, frames: Any) -> Any:
        cycle_start[0] = now_s
        c = tt()
        a = pc()
        out = orig(now_s, frames)
        step_times.append(pc() - a)
        step_cpu.append(tt() - c)
        return out

    core.step = timed_step  # type: ignore[method-assign]
    count = {"cycles": 0, "active": 0, "moving": 0}

    def on_cycle(c: GatewayCore) -> None:
        busy.append(time.monotonic() - cycle_start[0])
        count["cycles"] += 1
        r = c.report
        if r.state == State.ACTIVE:
            count["active"] += 1
            if r.spool_permille[0] or r.spool_permille[1]:
                count["moving"] += 1

    ru0 = resource.getrusage(resource.RUSAGE_THREAD)
    thr0, proc0, wall0 = time.thread_time(), time.process_time(), time.monotonic()
    stats: LoopStats = run_realtime(core, tbus, should_stop=lambda: count["cycles"] >= cycles, on_cycle=on_cycle,
                                    keep_periods=cycles + 10)
    wall = time.monotonic() - wall0
    thr, proc = time.thread_time() - thr0, time.process_time() - proc0
    ru1 = resource.getrusage(resource.RUSAGE_THREAD)
    return {
        "cycle_s": cycle_s, "cycles": stats.cycles, "wall_s": wall, "overruns": stats.overruns,
        "frames_in": stats.frames_in, "frames_out": stats.frames_out, "send_errors": stats.send_errors,
        "periods": stats.periods_s, "step_times": step_times, "step_cpu": step_cpu, "busy": busy, "processing": tbus.processing,
        "js_pickup": tbus.js_pickup, "js_bus_ts": tbus.js_bus_ts, "js_valve_index": tbus.js_valve_index,
        "valve_sent": tbus.valve_sent, "thread_cpu_s": thr, "process_cpu_s": proc,
        "rusage_thread_cpu_s": (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime),
        "rusage_thread_sys_s": ru1.ru_stime - ru0.ru_stime,
        "involuntary_switches": ru1.ru_nivcsw - ru0.ru_nivcsw,
        "loadavg_end": [round(x, 2) for x in os.getloadavg()],
        "active_fraction": count["active"] / max(1, count["cycles"]),
        "moving_fraction": count["moving"] / max(1, count["cycles"]),
        "rejected": {r.name: n for r, n in core.counters.items() if n},
        "faults_at_end": sorted(f.name for f in core.report.active_faults) if core.report else [],
    }


def analyse(gw: dict[str, Any], peer: dict[str, Any], bus_kind: str) -> dict[str, Any]:
    """Join the gateway and peer records by frame order; the figures of one real-time run."""
    cycle = gw["cycle_s"]
    n = gw["cycles"]
    periods = np.asarray(gw["periods"])
    jitter = periods - cycle
    res: dict[str, Any] = {
        "bus": bus_kind, "cycle_ms": cycle * 1e3, "cycles": n, "wall_s": gw["wall_s"],
        "rate_hz": n / gw["wall_s"], "overruns": gw["overruns"],
        "misses": int(np.sum(periods > MISS_FACTOR * cycle)),
        "period_ms": dist(periods), "jitter_ms": {**dist(np.abs(jitter)), "std": float(np.std(periods) * 1e3)},
        "step_ms": dist(gw["step_times"]), "step_cpu_ms": dist(gw["step_cpu"]),
        "busy_ms": dist(gw["busy"]), "processing_ms": dist(gw["processing"]),
        "cpu_per_cycle_us": gw["thread_cpu_s"] / n * 1e6,
        "cpu_per_cycle_rusage_us": gw["rusage_thread_cpu_s"] / n * 1e6,
        "sys_per_cycle_us": gw["rusage_thread_sys_s"] / n * 1e6,
        "process_cpu_per_cycle_us": gw["process_cpu_s"] / n * 1e6,
        "step_cpu_share": float(np.sum(gw["step_cpu"]) / max(gw["thread_cpu_s"], 1e-12)),
        "active_fraction": gw["active_fraction"], "moving_fraction": gw["moving_fraction"],
        "rejected": gw["rejected"], "faults_at_end": gw["faults_at_end"],
        "frames_in": gw["frames_in"], "frames_out": gw["frames_out"], "send_errors": gw["send_errors"],
        "involuntary_switches": gw["involuntary_switches"], "loadavg_end": gw["loadavg_end"],
        "peer": {k: peer[k] for k in ("late_steps", "send_errors", "sim_stats", "valve_timeouts", "rearms")},
    }
    res["pct_core"] = res["cpu_per_cycle_us"] * 1e-6 / cycle * 100
    res["busy_pct_of_cycle"] = res["busy_ms"]["mean"] / (cycle * 1e3) * 100
    # join: k-th BJM1 picked up = k-th sent; v-th valve sent = v-th received
    js_send = np.asarray(peer["js_send"], dtype=float)
    k = min(len(js_send), len(gw["js_pickup"]))
    vidx = np.asarray(gw["js_valve_index"][:k], dtype=np.int64)
    vrx, vts = np.asarray(peer["valve_rx"], dtype=float), np.asarray(peer["valve_ts"], dtype=float)
    ok = vidx < min(len(vrx), len(vts), len(gw["valve_sent"]))
    vidx_ok = vidx[ok]
    res["matched_joystick_frames"] = int(ok.sum())
    res["joystick_sent"] = len(js_send)
    res["joystick_picked_up"] = len(gw["js_pickup"])
    res["valve_sent"] = len(gw["valve_sent"])
    res["valve_received"] = len(vrx)
    # ordering check: the pick-up of frame k is after its send, and its answer leaves after the pick-up
    pick = np.asarray(gw["js_pickup"][:k], dtype=float)[ok]
    sent = js_send[:k][ok]
    vsent = np.asarray(gw["valve_sent"], dtype=float)[vidx_ok]
    res["order_violations"] = int(np.sum(pick < sent) + np.sum(vsent < pick))
    # a frame missed at the start would shift the matching by a whole BJM1 period (20 ms): the wait for the
    # cycle would then exceed a cycle for most frames
    res["alignment_ok"] = bool(pick.size == 0 or np.median(pick - sent) < cycle + 0.005)
    res["e2e_peer_ms"] = dist(vrx[vidx_ok] - sent)
    res["wait_for_cycle_ms"] = dist(pick - sent)
    if bus_kind == "virtual":
        js_ts = np.asarray(gw["js_bus_ts"][:k], dtype=float)[ok]
        res["e2e_bus_ts_ms"] = dist(vts[vidx_ok] - js_ts)
        res["e2e_bus_ts_note"] = "python-can virtual: msg.timestamp = time.time() in send()"
    else:
        echo_ts = np.asarray(peer["js_echo_ts"], dtype=float)
        kk = min(len(echo_ts), k)
        okk = ok[:kk]
        res["e2e_bus_ts_ms"] = dist(vts[vidx[:kk][okk]] - echo_ts[:kk][okk])
        gts = np.asarray(gw["js_bus_ts"][:kk], dtype=float)[okk]
        res["gateway_rx_ts_vs_echo_ts_ms"] = dist(np.abs(gts - echo_ts[:kk][okk]))
        res["e2e_bus_ts_note"] = "SocketCAN kernel receive timestamps (peer's own BJM1 echo -> valve frame)"
    return res


def print_realtime(r: dict[str, Any]) -> None:
    echo(f"  {r['bus']} bus, cycle {r['cycle_ms']:g} ms: {r['cycles']} cycles in {r['wall_s']:.1f} s "
         f"({r['rate_hz']:.1f} Hz), overruns {r['overruns']}, misses (> {MISS_FACTOR} cycles) {r['misses']}; "
         f"ACTIVE {r['active_fraction']:.1%}, moving {r['moving_fraction']:.1%}, rearms {r['peer']['rearms']}")
    echo(f"    processing (BJM1 recv -> boom valve send): {fmt(r['processing_ms'])}")
    echo(f"    end-to-end, bus timestamps:                {fmt(r['e2e_bus_ts_ms'])}")
    echo(f"    end-to-end, peer-observed:                 {fmt(r['e2e_peer_ms'])}")
    echo(f"    wait for the cycle (peer send -> pick-up): {fmt(r['wait_for_cycle_ms'])}")
    echo(f"    cycle period:                              {fmt(r['period_ms'])}  sd {r['jitter_ms']['std']:.3f} ms")
    echo(f"    |period - cycle| (jitter):                 {fmt(r['jitter_ms'])}")
    echo(f"    core.step wall:                            {fmt(r['step_ms'])}")
    echo(f"    core.step CPU:                             {fmt(r['step_cpu_ms'])}")
    echo(f"    busy (cycle start -> last send, wall):     {fmt(r['busy_ms'])}  mean "
         f"{r['busy_pct_of_cycle']:.1f} % of the cycle")
    echo(f"    CPU/cycle (gateway thread) {r['cpu_per_cycle_us']:.0f} us (sys {r['sys_per_cycle_us']:.0f} us) = "
         f"{r['pct_core']:.1f} % of one core at {r['cycle_ms']:g} ms; core.step is {r['step_cpu_share']:.0%} of it")
    echo(f"    joystick frames sent {r['joystick_sent']}, picked up {r['joystick_picked_up']}, matched "
         f"{r['matched_joystick_frames']}, order violations {r['order_violations']}, alignment "
         f"{'ok' if r['alignment_ok'] else 'WRONG'}; valve frames sent "
         f"{r['valve_sent']}, received {r['valve_received']}; rejected {r['rejected'] or 'none'}; "
         f"peer late steps {r['peer']['late_steps']}; gateway preempted {r['involuntary_switches']} times; "
         f"load average at the end {r['loadavg_end']}")


def virtual_run(machine: Machine, cycle_s: float, cycles: int) -> dict[str, Any]:
    """Gateway (this thread) and peer (a thread) on one python-can virtual channel."""
    channel = f"lp19-latency-{uuid.uuid4().hex[:8]}"
    gw_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    peer_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    peer = Peer(peer_bus, build_peer_node(machine))
    th = threading.Thread(target=peer.run, args=(1e9,), daemon=True)
    th.start()
    try:
        gw = run_gateway(gw_bus, machine, cycle_s, cycles)
    finally:
        peer.stop.set()
        th.join(5.0)
        gw_bus.shutdown()
        peer_bus.shutdown()
    time.sleep(0.0)
    return analyse(gw, peer.result(), "virtual")


def mode_virtual(args: argparse.Namespace) -> dict[str, Any]:
    machine = load_machine()
    cycle = args.cycle_ms / 1e3
    echo(f"== virtual: run_realtime on python-can virtual, peer SimNode in a thread, {args.cycles} cycles "
         f"at {args.cycle_ms:g} ms (~{args.cycles * cycle:.0f} s)")
    r = virtual_run(machine, cycle, args.cycles)
    print_realtime(r)
    return r


# ----------------------------------------------------------------------------------------------- socketcan
def open_socketcan(channel: str, *, own: bool = False) -> can.BusABC:
    bus = can.Bus(interface="socketcan", channel=channel, ignore_config=True, receive_own_messages=own)
    try:
        bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUFFORCE, RCVBUF)
    except (OSError, AttributeError):
        bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
    return bus


def mode_peer(args: argparse.Namespace) -> dict[str, Any]:
    """The peer process (internal): SimNode on socketcan until SIGTERM / --duration, records to --out."""
    import signal

    machine = load_machine()
    bus = open_socketcan(args.channel, own=True)
    peer = Peer(bus, build_peer_node(machine), echo_own=True)
    signal.signal(signal.SIGTERM, lambda *_: peer.stop.set())
    print("READY", flush=True)
    # wait until the gateway's socket is open: a BJM1 sent before it would be missed, and the k-th frame
    # picked up would no longer be the k-th sent (the matching is by order)
    sys.stdin.readline()
    try:
        peer.run(args.duration)
    finally:
        bus.shutdown()
    with open(args.out, "w") as f:
        json.dump(peer.result(), f)
    return {}


def socketcan_run(machine: Machine, channel: str, cycle_s: float, cycles: int,
                  peer_nice: int = 0, peer_rt: bool = False) -> dict[str, Any]:
    """Gateway in this process, peer in a child process, on SocketCAN `channel`."""
    out = Path(tempfile.mkdtemp(prefix="lp19-lat-")) / "peer.json"
    cmd = [sys.executable, str(Path(__file__).resolve()), "_peer", "--channel", channel, "--out", str(out),
           "--duration", str(cycles * cycle_s * 3 + 60)]

    def pre() -> None:
        # the peer stands for the other ECUs (their own hardware on a real machine): ordinary scheduling, so
        # on a single CPU it never pre-empts a real-time gateway; --peer-nice lowers it further. --peer-rt keeps
        # the gateway's SCHED_FIFO priority (needed at <= 2 ms on the 1-vCPU guest, or the peer starves)
        if os.sched_getscheduler(0) != os.SCHED_OTHER and not peer_rt:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        if peer_nice:
            os.nice(peer_nice)

    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, preexec_fn=pre)
    try:
        line = proc.stdout.readline().strip()  # type: ignore[union-attr]
        if line != "READY":
            raise RuntimeError(f"peer did not start: {line!r}")
        bus = open_socketcan(channel)
        proc.stdin.write("GO\n")  # type: ignore[union-attr]
        proc.stdin.flush()  # type: ignore[union-attr]
        try:
            gw = run_gateway(bus, machine, cycle_s, cycles)
        finally:
            bus.shutdown()
        time.sleep(0.05)
        proc.terminate()
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    peer = json.loads(out.read_text())
    out.unlink()
    return analyse(gw, peer, "socketcan")


def need_socketcan(channel: str) -> None:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError) as exc:
        sys.exit(f"latency.py: no SocketCAN here ({exc}); run inside the bench guest: "
                 f"deploy/hil/run-in-guest --timeout 2400 -- .venv/bin/python benchmarks/latency.py ...")
    if not Path("/sys/class/net", channel).exists():
        sys.exit(f"latency.py: no interface {channel}")


def mode_vcan(args: argparse.Namespace) -> dict[str, Any]:
    need_socketcan(args.channel)
    machine = load_machine()
    cycle = args.cycle_ms / 1e3
    echo(f"== vcan: run_realtime on socketcan {args.channel}, peer SimNode in a separate process, "
         f"{args.cycles} cycles at {args.cycle_ms:g} ms (~{args.cycles * cycle:.0f} s)")
    r = socketcan_run(machine, args.channel, cycle, args.cycles, args.peer_nice, args.peer_rt)
    print_realtime(r)
    return r


# ----------------------------------------------------------------------------------------------- sweep
def mode_sweep(args: argparse.Namespace) -> dict[str, Any]:
    machine = load_machine()
    if args.bus == "socketcan":
        need_socketcan(args.channel)
    rates = [float(x) for x in args.cycles_ms.split(",")]
    echo(f"== sweep on {args.bus}: cycle {', '.join(f'{x:g}' for x in rates)} ms, {args.seconds:g} s each")
    rows = []
    for ms in rates:
        cycle = ms / 1e3
        n = max(100, int(args.seconds / cycle))
        if args.bus == "virtual":
            r = virtual_run(machine, cycle, n)
        else:
            r = socketcan_run(machine, args.channel, cycle, n, args.peer_nice, args.peer_rt)
        late = r["misses"] / max(1, r["cycles"])
        # sustained: the rate is held (mean period within 1 %) and at most 0.1 % of cycles are lost (overruns:
        # a cycle started more than one cycle late, so run_realtime dropped its schedule); late cycles
        # (misses, > 1.5 cycle periods) are reported beside it
        r["sustained"] = (r["overruns"] <= 1e-3 * r["cycles"] and abs(r["period_ms"]["mean"] - ms) <= 0.01 * ms)
        rows.append(r)
        echo(f"  {ms:5g} ms: {r['rate_hz']:7.1f} Hz achieved ({1e3 / ms:6.0f} wanted), overruns {r['overruns']:5d}, "
             f"misses {r['misses']:5d} ({late:.2%}), period mean {r['period_ms']['mean']:.3f} p99 "
             f"{r['period_ms']['p99']:.3f} max {r['period_ms']['max']:.3f} ms, step p99 {r['step_ms']['p99']:.3f} ms, "
             f"processing p99 {r['processing_ms'].get('p99', math.nan):.3f} ms, CPU {r['pct_core']:.0f} % -> "
             f"{'sustained' if r['sustained'] else 'NOT sustained'}")
    best = [r for r in rows if r["sustained"]]
    return {"bus": args.bus, "seconds": args.seconds, "rows": rows,
            "fastest_sustained_cycle_ms": min((r["cycle_ms"] for r in best), default=None)}


# ----------------------------------------------------------------------------------------------- main
def echo(s: str) -> None:
    print(s, file=sys.stderr, flush=True)


def strip_arrays(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: strip_arrays(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [strip_arrays(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="benchmarks/latency.py", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sub = p.add_subparsers(dest="mode", required=True)

    def common(s: argparse.ArgumentParser) -> None:
        s.add_argument("--json", metavar="FILE", help="also write the figures as JSON to FILE")
        s.add_argument("--rt", type=int, metavar="PRIO", default=0,
                       help="run under SCHED_FIFO at PRIO (the systemd unit uses 40); peers inherit it")

    s = sub.add_parser("step", help="core.step back-to-back on a replay of a recorded closed loop")
    s.add_argument("--cycles", type=int, default=100_000)
    s.add_argument("--repeats", type=int, default=3)
    common(s)
    s = sub.add_parser("paced", help="the host's idle penalty: core.step back to back vs paced at the cycle")
    s.add_argument("--cycles", type=int, default=3000)
    common(s)
    s = sub.add_parser("record", help="record a lock-step closed loop's inputs to a pickle (for replay)")
    s.add_argument("--cycles", type=int, default=20_000)
    s.add_argument("--out", required=True)
    common(s)
    s = sub.add_parser("replay", help="time core.step on recorded inputs; run a copy of this file in another "
                                      "tree (git archive REV gateway sim) for an A/B")
    s.add_argument("inputs")
    s.add_argument("--repeats", type=int, default=3)
    s.add_argument("--cycles", type=int, default=None, help="replay only the first CYCLES inputs (e.g. under "
                                                              "callgrind: the difference of two lengths is per cycle)")
    common(s)
    s = sub.add_parser("profile", help="pyinstrument over replayed ACTIVE cycles")
    s.add_argument("--cycles", type=int, default=20_000)
    s.add_argument("--top", type=int, default=25)
    s.add_argument("--interval", type=float, default=0.0005, help="pyinstrument sampling interval, s")
    s.add_argument("--out", default="out/perf")
    common(s)
    for name in ("virtual", "vcan"):
        s = sub.add_parser(name, help=f"real-time loop on the {name} bus with the SimNode peer")
        s.add_argument("--cycles", type=int, default=100_000)
        s.add_argument("--cycle-ms", type=float, default=10.0)
        s.add_argument("--channel", default=os.environ.get("LP19_HIL_CHANNEL", "vcan0"))
        s.add_argument("--peer-nice", type=int, default=0, help="nice value for the peer process (vcan)")
        s.add_argument("--peer-rt", action="store_true", help="the peer process keeps --rt's SCHED_FIFO (vcan)")
        common(s)
    s = sub.add_parser("sweep", help="real-time loop at decreasing cycle times")
    s.add_argument("--bus", choices=("virtual", "socketcan"), default="virtual")
    s.add_argument("--cycles-ms", default="10,5,2,1,0.5")
    s.add_argument("--seconds", type=float, default=10.0)
    s.add_argument("--channel", default=os.environ.get("LP19_HIL_CHANNEL", "vcan0"))
    s.add_argument("--peer-nice", type=int, default=0)
    s.add_argument("--peer-rt", action="store_true", help="the peer process keeps --rt's SCHED_FIFO")
    common(s)
    s = sub.add_parser("pyspy", help="summarise a `py-spy record -f raw` file of the step mode (core.step only)")
    s.add_argument("raw")
    s.add_argument("--top", type=int, default=25)
    common(s)
    s = sub.add_parser("_peer", help=argparse.SUPPRESS)
    s.add_argument("--rt", type=int, default=0)
    s.add_argument("--channel", default="vcan0")
    s.add_argument("--out", required=True)
    s.add_argument("--duration", type=float, default=3600.0)
    return p


MODES = {"step": mode_step, "paced": mode_paced, "profile": mode_profile, "virtual": mode_virtual, "vcan": mode_vcan,
         "sweep": mode_sweep, "pyspy": mode_pyspy, "record": mode_record, "replay": mode_replay, "_peer": mode_peer}


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if getattr(args, "rt", None):
        set_realtime(args.rt)
    env = environment()
    if args.mode != "_peer":
        echo(f"env: {json.dumps(env)}")
        echo(f"physical: one 8-byte extended frame = {FRAME_BITS_UNSTUFFED}..{FRAME_BITS_STUFFED_MAX} bits = "
             f"{FRAME_TIME_S[0] * 1e3:.3f}..{FRAME_TIME_S[1] * 1e3:.3f} ms at {BITRATE // 1000} kbit/s")
    res = MODES[args.mode](args)
    if getattr(args, "json", None):
        doc = {"mode": args.mode, "argv": sys.argv[1:], "env": env, "frame_time_ms": [x * 1e3 for x in FRAME_TIME_S],
               "targets": {"p99_processing_ms": TARGET_P99_PROCESSING_S * 1e3, "rate_hz": TARGET_RATE_HZ,
                           "pct_core_at_10ms": TARGET_CORE_PCT_AT_10MS},
               "result": strip_arrays(res)}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=1))
        echo(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
