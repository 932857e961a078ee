"""Soak: hours of machine time at the 10 ms cycle, simulated clock, no sleeping (issue 5).

    .venv/bin/python benchmarks/soak.py --hours 8            # writes docs/soak.md
    .venv/bin/python benchmarks/soak.py --hours 0.1 --no-doc # quick look

GatewayCore and SimNode on the one lock-step rig (verification.rig.Lockstep without a bus, for speed: the same
Frame bytes a bus would carry): the SimNode steps every 2 ms with the valve frames the gateway sent, and each
10 ms the gateway steps with the frames the SimNode sent since its last cycle. The SimNode trace is off
(trace_period_s huge).

The operator (verification.faultmatrix.RecoveringOperator, cycling) repeats approach 3.8 -> 8.0 m and return;
after a fault it does what the cab display asks (neutral, enable, enable) and goes back home. Between cycles
the driver re-homes the machine: at rest, the rods creep (0.1 mm per cycle) to the exact start state. That is
motion with every valve closed, which the gateway's twin (gateway/plausibility.py) flags as it should, so the
gateway is then power-cycled (a fresh GatewayCore, as after a service move; counted), which adopts the valve
learners as they were at the end of the first approach (GatewayCore.adopt_learners: the learned valves and the
learned check from the cycle's start, as in a gateway that has worked a while). On a cycle number that
is a multiple of 16 (so every rolling counter of the sim has the same phase), the sensor noise is re-seeded
with the cycle's seed and, 1.6 s later, the next cycle starts. So two fault-free cycles with the same seed
start from the same sim and gateway state: their valve-frame streams (full bytes, counter and CRC included)
must hash equal. One process runs the whole soak, so RSS growth covers every module; a leak held inside one
GatewayCore instance would be reset with it each cycle (a long-lived core without re-homing is not soaked). Fault-free cycles use seeds 1000..1002 in turn; a seeded
schedule gives about one cycle in three a fault (kind, target, time and duration drawn at random).

Checked: RSS (/proc/self/statm) and tracemalloc (with --tracemalloc; about 6x slower with the default one frame,
20x with --tracemalloc-frames 5) every --sample-min simulated minutes, and the top growth sites between the
sample after the warm-up and the end; missed cycles (a gateway step without its 3 valve frames, a sensor tick the
SimNode missed, a valve-controller setpoint timeout in the sim); faults injected / raised / recovered;
identical-cycle hashes. SIGTERM/SIGINT stop the run early and still write the report (marked as partial).
The driver's own bookkeeping is bounded: each cycle starts the operator with empty marks and phase history,
and per-cycle results are kept as sums and counts (only the first DIFFS_KEPT differing cycles in full).
"""

from __future__ import annotations

import argparse
import copy
import gc
import hashlib
import os
import random
import signal
import sys
import time
import tracemalloc
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gateway.config import GatewayConfig  # noqa: E402
from gateway.core import GatewayCore  # noqa: E402
from verification.faultmatrix import RecoveringOperator  # noqa: E402
from gateway.kinematics import load_machine  # noqa: E402
from gateway.safety import FaultKind, State  # noqa: E402
from sim.faults import FaultInjector, FaultSpec  # noqa: E402
from sim.operators import _enter  # noqa: E402
from sim.scenarios import build_node  # noqa: E402
from verification import catalogue  # noqa: E402
from verification.rig import Lockstep  # noqa: E402

CYCLE_S = 0.010
CREEP_M = 0.0001
"""Re-homing creep per cycle (10 mm/s): a smooth ramp the Kalman filter follows without a rejection."""
SETTLE_CYCLES = 160
REFERENCE_SEEDS = (1000, 1001, 1002)
FAULT_PROBABILITY = 1 / 3
STUCK_S = 120.0
"""A cycle longer than this is counted stuck and the gateway is power-cycled (a fresh GatewayCore)."""
WARM_SAMPLES = 6
"""The growth baseline is this sample (1 if the run has at most 8 samples)."""
DIFFS_KEPT = 30
TOP_GROWTH = 5
PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


_NETWORK_KINDS = frozenset({FaultKind.SECOND_TALKER, FaultKind.NAME, FaultKind.ADDRESS})
"""Fault classes of other nodes on the bus (issue 13, 17): the soak injects none of them."""


def fault_menu() -> list[tuple[str, str, dict]]:
    """(kind, target, params) the schedule draws from: the catalogue's soak cases."""
    return [(c.kind, c.target, dict(c.params)) for c in catalogue.for_harness(catalogue.SOAK)]


class Soak:
    def __init__(self, hours: float, seed: int, sample_min: float, use_tracemalloc: bool,
                 tracemalloc_frames: int = 1) -> None:
        self.machine = load_machine()
        self.config = GatewayConfig()
        self.core = GatewayCore(self.config, self.machine)
        self.node = build_node("approach", machine=self.machine, seed=0, trace_period_s=1e12)
        self.home = self.node.machine
        self.node.operator = RecoveringOperator(max_reach_m=self.machine.approach.max_reach_m,
                                                return_x_m=self.machine.approach.min_reach_m, resume_s=None,
                                                cycle=True)
        self.node.operator_state = self.node.operator.start()
        self.rig = Lockstep(self.core, self.node, bus=False)
        self.total = round(hours * 3600 / CYCLE_S)
        self.rng = random.Random(seed)
        self.sample_every = max(1, round(sample_min * 60 / CYCLE_S))
        self.use_tracemalloc = use_tracemalloc
        self.tracemalloc_frames = tracemalloc_frames
        planned = self.total // self.sample_every + 2
        self.warm_index = WARM_SAMPLES if planned > WARM_SAMPLES + 2 else min(1, planned - 1)
        self.stop = False
        # cycle bookkeeping
        self.learned: tuple | None = None
        """The learners at the end of the first (fault-free) approach; every power-cycled gateway adopts them."""
        self.phase = "first"          # first (initial approach), run, rest_creep, rest_align, rest_settle
        self.cycle_no = 0
        self.cycle_start_k = 0
        self.cycle_fault: FaultSpec | None = None
        self.cycle_seed: int | None = None
        self.cycle_had_fault_state = False
        self.cycle_hash = hashlib.sha256()
        self.settle_left = 0
        self.faultfree = 0
        self.hashes: dict[int, dict[str, int]] = {}
        self.cycles_done = 0
        self.faults_injected = 0
        self.faults_raised = 0
        self.faults_recovered = 0
        self.faults_no_effect = 0
        self.stuck = 0
        self.power_cycles = 0
        self.twin_max_ratio = 0.0
        """The largest residual / allowance of the twin in a fault-free cycle: the false-alarm margin."""
        self.twin_max_at: tuple[int, float] = (0, 0.0)
        self.learned_max_ratio = 0.0
        """The learned check's largest residual / allowance in a fault-free cycle (gateway.adaptation.learned_check)."""
        self.learned_max_at: tuple[int, float] = (0, 0.0)
        self.learned_armed_cycles = 0
        """Gateway cycles of fault-free approach cycles with the learned check armed on every rod."""
        self.run_cycles = 0
        self.twin_false_alarms = 0
        """Cycles of fault-free approach cycles with a NOT_RESPONDING fault active (each one a false alarm)."""
        self.network_false_alarms = 0
        """Gateway cycles, in the whole run, with a SECOND_TALKER_*, NAME_* or ADDRESS_LOST fault active: nothing here
        injects a second node or a claim, so each one is a false alarm (whatever else was injected)."""
        self.by_kind: dict[str, list[int]] = {}
        self.missed_valve_steps = 0
        self.max_setpoint_gap_s = 0.0
        self.samples: list[tuple[float, int, int]] = []
        self.snap_warm: tracemalloc.Snapshot | None = None
        self.snap_end: tracemalloc.Snapshot | None = None
        self.cycle_time_s = 0.0
        self.cycle_frames: list[bytes] = []
        self.reference: dict[int, list[bytes]] = {}
        self.compared = 0
        self.identical = 0
        self.differing = 0
        self.diffs: list[tuple[int, int, int, int, int]] = []
        """The first DIFFS_KEPT differing cycles: (seed, cycle, steps, steps differing, max |spool diff| ‰)."""

    def _diff(self, ref: list[bytes], cur: list[bytes]) -> None:
        differing, worst = 0, 0
        for a, b in zip(ref, cur):
            if a != b:
                differing += 1
                for i in range(0, min(len(a), len(b)), 8):
                    sa = int.from_bytes(a[i:i + 2], "little", signed=True)
                    sb = int.from_bytes(b[i:i + 2], "little", signed=True)
                    worst = max(worst, abs(sa - sb))
        differing += abs(len(ref) - len(cur))
        self.compared += 1
        if not differing:
            self.identical += 1
            return
        self.differing += 1
        if len(self.diffs) < DIFFS_KEPT:
            self.diffs.append((self.cycle_seed or 0, self.cycle_no, len(cur), differing, worst))

    # -- the driver between cycles ------------------------------------------------------------------------
    def _creep(self) -> bool:
        """Move the rods toward home by at most CREEP_M; True once exactly home (state replaced)."""
        m = self.node.machine
        if any(abs(v) > 1e-6 for v in m.velocity_m_s):
            return False
        ext = []
        done = True
        for x, h in zip(m.extension_m, self.home.extension_m):
            d = h - x
            if abs(d) > CREEP_M:
                done = False
                x += CREEP_M if d > 0 else -CREEP_M
            else:
                x = h
            ext.append(x)
        self.node.machine = self.home if done else replace(m, extension_m=tuple(ext), velocity_m_s=(0.0, 0.0, 0.0))
        return done

    def _start_cycle(self, k: int, t: float) -> None:
        self.cycle_no += 1
        self.cycle_start_k = k
        self.cycle_hash = hashlib.sha256()
        self.cycle_frames: list[bytes] = []
        self.cycle_had_fault_state = False
        if self.rng.random() < FAULT_PROBABILITY:
            kind, target, params = self.rng.choice(fault_menu())
            if kind == "noise":
                params = {**params, "seed": self.rng.randrange(1_000_000)}
            t0 = t + self.rng.uniform(1.0, 12.0)
            spec = FaultSpec(kind, target, t0, t0 + self.rng.uniform(0.03, 0.5), params)
            self.cycle_fault = spec
            self.faults_injected += 1
        else:
            self.cycle_fault = None
        self.node.injector = FaultInjector(self.node.db, self.machine, () if self.cycle_fault is None
                                           else (self.cycle_fault,))
        self.node.injector_state = self.node.injector.start()
        os_ = self.node.operator_state
        self.node.operator_state = _enter(replace(os_, marks=(), phase_times=()), "neutral", t)

    def _end_cycle(self, k: int) -> None:
        self.cycles_done += 1
        self.cycle_time_s += (k - self.cycle_start_k) * CYCLE_S
        spec = self.cycle_fault
        if spec is not None:
            key = f"{spec.kind.value}:{spec.target}" + (f":{int(spec.params['raw'])}" if "raw" in spec.params else "")
            stats = self.by_kind.setdefault(key, [0, 0, 0])
            stats[0] += 1
            if self.cycle_had_fault_state:
                self.faults_raised += 1
                stats[1] += 1
                if self.core.report.state == State.READY:
                    self.faults_recovered += 1
                    stats[2] += 1
            else:
                self.faults_no_effect += 1
        elif self.cycle_seed is not None and not self.cycle_had_fault_state:
            h = self.cycle_hash.hexdigest()[:16]
            ref = self.reference.setdefault(self.cycle_seed, self.cycle_frames)
            if ref is not self.cycle_frames:
                self._diff(ref, self.cycle_frames)
            self.hashes.setdefault(self.cycle_seed, {}).setdefault(h, 0)
            self.hashes[self.cycle_seed][h] += 1

    # -- the loop --------------------------------------------------------------------------------------------
    def run(self) -> None:
        node, config = self.node, self.config
        if self.use_tracemalloc:
            tracemalloc.start(self.tracemalloc_frames)
        gc.collect()
        self.wall0 = time.monotonic()
        self.cpu0 = time.process_time()
        self._sample(0)
        valve_ids = {node.db.ids[n] for n in ("ValveBoomSetpoint", "ValveArmSetpoint", "ValveStandSetpoint")}
        k = 0
        while k < self.total and not self.stop:
            t = k * CYCLE_S
            _, gw = self.rig.cycle()
            valves = [f for f in gw if f.arbitration_id in valve_ids]
            if len(valves) != 3:
                self.missed_valve_steps += 1
            state = self.core.report.state
            if any(f.kind in _NETWORK_KINDS for f in self.core.report.active_faults):
                self.network_false_alarms += 1
            ph = node.operator_state.phase
            if self.phase in ("first", "run"):
                if state == State.FAULT:
                    self.cycle_had_fault_state = True
                if self.phase == "run" and self.cycle_fault is None:
                    ratio = max(v.ratio for v in self.core.twin_verdicts)
                    if ratio > self.twin_max_ratio:
                        self.twin_max_ratio, self.twin_max_at = ratio, (self.cycle_no, round(t - self.cycle_start_k
                                                                                             * CYCLE_S, 2))
                    self.run_cycles += 1
                    if all(self.core.learned_twins):
                        self.learned_armed_cycles += 1
                    learned = max(v.ratio for v in self.core.learned_verdicts)
                    if learned > self.learned_max_ratio:
                        self.learned_max_ratio, self.learned_max_at = learned, (
                            self.cycle_no, round(t - self.cycle_start_k * CYCLE_S, 2))
                    if any(f.kind is FaultKind.NOT_RESPONDING for f in self.core.report.active_faults):
                        self.twin_false_alarms += 1
                if self.phase == "run":
                    self.cycle_hash.update((k - self.cycle_start_k).to_bytes(4, "little"))
                    for f in valves:
                        self.cycle_hash.update(f.data)
                    self.cycle_frames.append(b"".join(f.data for f in valves))
                if ph == "rest":
                    if self.phase == "run":
                        self._end_cycle(k)
                    elif self.core.learners and not self.core.report.active_faults:
                        self.learned = copy.deepcopy(self.core.learners)
                    self.phase = "rest_creep"
                elif t - self.cycle_start_k * CYCLE_S > STUCK_S:
                    self.stuck += 1
                    self.core = self.rig.core = self._boot(config)
                    node.operator_state = _enter(node.operator_state, "back", t)
                    self.cycle_start_k = k
            elif self.phase == "rest_creep":
                if self._creep():
                    self.phase = "rest_align"
            if self.phase == "rest_align" and k % 16 == 0:
                if self.rng.random() < 2.0:  # keep the schedule's draws independent of alignment
                    pass
                self.cycle_seed = REFERENCE_SEEDS[self.faultfree % len(REFERENCE_SEEDS)]
                node.rng = np.random.default_rng(self.cycle_seed)
                # the re-homing moved the rods with every valve closed, which the twin rightly flags: the
                # machine is power-cycled, as after a service move, and the next cycle starts from a fresh boot
                self.core = self.rig.core = self._boot(config)
                self.power_cycles += 1
                self.settle_left = SETTLE_CYCLES
                self.phase = "rest_settle"
            elif self.phase == "rest_settle":
                self.settle_left -= 1
                if self.settle_left == 0 and state == State.READY:
                    self._start_cycle(k, t)
                    if self.cycle_fault is None:
                        self.faultfree += 1
                    else:
                        self.cycle_seed = None
                    self.phase = "run"
                elif self.settle_left <= 0:
                    self.settle_left = 16
            for i, last in enumerate(node.valves.last_frame_s):
                if last is not None:
                    self.max_setpoint_gap_s = max(self.max_setpoint_gap_s, t - last)
            k += 1
            if k % self.sample_every == 0:
                self._sample(k)
        self.k_end = k
        self.wall = time.monotonic() - self.wall0
        self.cpu = time.process_time() - self.cpu0
        self._sample(k, final=True)

    def _boot(self, config: GatewayConfig) -> GatewayCore:
        """A fresh gateway after a re-homing, with the learners of the first approach (the same every cycle, so
        identical cycles stay identical): the coordinator plans with the learned valves and the learned check is
        armed, as in a gateway that has worked the machine a while in this run."""
        core = GatewayCore(config, self.machine)
        if self.learned is not None:
            core.adopt_learners(self.learned)
        return core

    def _sample(self, k: int, final: bool = False) -> None:
        rss, snap_bytes = rss_bytes(), 0
        if self.use_tracemalloc:
            snap = tracemalloc.take_snapshot().filter_traces(
                [tracemalloc.Filter(False, tracemalloc.__file__), tracemalloc.Filter(False, "<frozen importlib._bootstrap>")])
            snap_bytes = sum(s.size for s in snap.statistics("filename"))
            if len(self.samples) == self.warm_index:
                self.snap_warm = snap
            if final:
                self.snap_end = snap
        self.samples.append((k * CYCLE_S, rss, snap_bytes))
        if k:
            h = k * CYCLE_S / 3600
            print(f"soak: {h:6.3f} h sim, wall {time.monotonic() - self.wall0:7.1f} s, cycles {k}, "
                  f"RSS {self.samples[-1][1] / 2**20:.1f} MiB, traced {snap_bytes / 2**20:.2f} MiB, approach cycles "
                  f"{self.cycles_done}, faults {self.faults_injected}, rejected_log {len(self.core.rejected_log)}",
                  file=sys.stderr, flush=True)


def per_hour(grown: int, hours: float) -> str:
    """'+x MiB over h h (+y MiB/h)'."""
    rate = f" ({grown / 2**20 / hours:+.3f} MiB/h)" if hours > 0 else ""
    return f"{grown / 2**20:+.3f} MiB over {hours:.2f} h{rate}"


def growth_sites(before: tracemalloc.Snapshot, after: tracemalloc.Snapshot, frames: int) -> list[str]:
    """The TOP_GROWTH largest size deltas by line (by traceback, innermost frame first, when tracing frames > 1)."""
    out = []
    for st in after.compare_to(before, "lineno" if frames == 1 else "traceback")[:TOP_GROWTH]:
        inner, *callers = reversed(st.traceback)
        out.append(f"{st.size_diff / 1024:+9.1f} KiB {st.count_diff:+7d} blocks  now {st.size / 1024:8.1f} KiB  "
                   f"{inner.filename}:{inner.lineno}")
        out += [f"{'':30}from {f.filename}:{f.lineno}" for f in callers]
    return out


def report(s: Soak, hours: float, command: str) -> str:
    k = s.k_end
    sim_h = k * CYCLE_S / 3600
    partial = k < s.total
    rss = [r for _, r, _ in s.samples]
    warm = s.samples[min(s.warm_index, len(s.samples) - 1)]  # first sample after warm-up
    after_h = (s.samples[-1][0] - warm[0]) / 3600
    lines = ["# Soak run", "", "Generated by:", "", f"    {command}", "",
             "GatewayCore + SimNode in lock-step, directly (no python-can bus; the same Frame bytes a bus would "
             "carry), simulated clock, no sleeping. See the docstring of `benchmarks/soak.py` for the design "
             "(operator, re-homing, seeded noise and fault schedule).", "",
             "| figure | value |", "|---|---|",
             f"| hours simulated | {sim_h:.3f} h of {hours:g} h requested" + (" (**stopped early**)" if partial else "") + " |",
             f"| gateway cycles (10 ms) | {k} |",
             f"| wall time | {s.wall:.0f} s ({s.wall / 60:.1f} min), {s.wall / max(k, 1) * 1e3:.3f} ms per cycle |",
             f"| CPU time (this process) | {s.cpu:.0f} s, {s.cpu / max(k, 1) * 1e3:.3f} ms per cycle |",
             f"| extrapolated to 8 h (2.88 M cycles) | {s.cpu / max(k, 1) * 2.88e6 / 60:.0f} min of CPU; "
             f"{s.wall / max(k, 1) * 2.88e6 / 60:.0f} min wall at this run's share of the CPU |",
             f"| approach-and-return cycles | {s.cycles_done} (mean {s.cycle_time_s / max(s.cycles_done, 1):.1f} s) |",
             f"| RSS start / after warm-up / end / max | {rss[0] / 2**20:.1f} / {warm[1] / 2**20:.1f} / "
             f"{rss[-1] / 2**20:.1f} / {max(rss) / 2**20:.1f} MiB |",
             f"| RSS growth after warm-up | {per_hour(rss[-1] - warm[1], after_h)} |",
             f"| GatewayCore.rejected_log at the end | {len(s.core.rejected_log)} entries |",
             f"| missed cycles: gateway steps without 3 valve frames | {s.missed_valve_steps} |",
             f"| missed cycles: sensor ticks the SimNode missed | {s.node.stats.missed_sensor_ticks} |",
             f"| sim valve controller setpoint timeouts | {sum(s.node.valves.timeouts)} |",
             f"| longest gap between setpoints at the sim | {s.max_setpoint_gap_s * 1e3:.1f} ms |",
             f"| faults injected / raised FAULT / recovered by neutral + enable / no effect | {s.faults_injected} / "
             f"{s.faults_raised} / {s.faults_recovered} / {s.faults_no_effect} |",
             f"| cycles stuck (> {STUCK_S:g} s, gateway power-cycled) | {s.stuck} |",
             f"| gateway power-cycled after re-homing (the twin flags the uncommanded move) | {s.power_cycles} |",
             f"| twin (plausibility) false alarms: gateway cycles with NOT_RESPONDING in fault-free approach cycles "
             f"| {s.twin_false_alarms} |",
             f"| twin margin: largest residual / allowance in fault-free approach cycles (alarm above 1) | "
             f"{s.twin_max_ratio:.2f} (approach cycle {s.twin_max_at[0]}, {s.twin_max_at[1]:g} s into it) |",
             f"| learned check (against the learned valves, within the learners' spread): armed on every rod / "
             f"margin, in fault-free approach cycles | {s.learned_armed_cycles / max(1, s.run_cycles):.1%} of their "
             f"gateway cycles / {s.learned_max_ratio:.2f} (approach cycle {s.learned_max_at[0]}, "
             f"{s.learned_max_at[1]:g} s into it) |",
             f"| second-talker / NAME / address false alarms: gateway cycles with SECOND_TALKER_*, NAME_* or "
             f"ADDRESS_LOST active, all cycles (nothing injected of those) | {s.network_false_alarms} |"]
    if s.use_tracemalloc:
        t_mem = [b for _, _, b in s.samples]
        lines.append(f"| tracemalloc traced start / after warm-up / end | {t_mem[0] / 2**20:.2f} / "
                     f"{warm[2] / 2**20:.2f} / {t_mem[-1] / 2**20:.2f} MiB |")
        lines.append(f"| tracemalloc traced growth after warm-up | {per_hour(t_mem[-1] - warm[2], after_h)} "
                     "(RSS here includes tracemalloc's own tables) |")
    lines += ["", "## Identical results for identical cycles", "",
              "Fault-free cycles started from the same sim state (re-homed, counters in phase, noise re-seeded); "
              "sha256 of every valve frame (full 8 bytes) of the cycle, per step:", "",
              "| noise seed | cycles | distinct hashes | hash (count) |", "|---:|---:|---:|---|"]
    for seed, hs in sorted(s.hashes.items()):
        lines.append(f"| {seed} | {sum(hs.values())} | {len(hs)} | "
                     + ", ".join(f"`{h}` ({n})" for h, n in sorted(hs.items(), key=lambda x: -x[1])) + " |")
    lines += ["", f"Compared with the first cycle of the same seed: {s.compared} cycles, {s.identical} identical.",
              "Where not identical: steps whose valve frames differ, and the largest SpoolCommand difference:", ""]
    if s.diffs:
        lines += ["| seed | cycle | steps | steps differing | max spool difference (‰) |", "|---:|---:|---:|---:|---:|"]
        lines += [f"| {a} | {b} | {c} | {d} | {e} |" for a, b, c, d, e in s.diffs]
        if s.differing > len(s.diffs):
            lines.append(f"| … | {s.differing - len(s.diffs)} more | | | |")
    if s.snap_warm is not None and s.snap_end is not None:
        lines += ["", f"## tracemalloc: top {TOP_GROWTH} growth sites from after warm-up ({warm[0] / 3600:.3f} h) "
                  f"to the end ({s.samples[-1][0] / 3600:.3f} h), by size delta", ""]
        lines += ["```"] + growth_sites(s.snap_warm, s.snap_end, s.tracemalloc_frames) + ["```"]
    lines += ["", "## Faults by kind (injected / raised FAULT / recovered)", "", "| fault | counts |", "|---|---|"]
    for key, (a, b, c) in sorted(s.by_kind.items()):
        lines.append(f"| `{key}` | {a} / {b} / {c} |")
    lines += ["", "## Samples (every sample: simulated h, RSS MiB, traced MiB)", "", "```"]
    step = max(1, len(s.samples) // 40)
    for t, r, b in s.samples[::step] + ([s.samples[-1]] if (len(s.samples) - 1) % step else []):
        lines.append(f"{t / 3600:7.3f} h  RSS {r / 2**20:8.2f}  traced {b / 2**20:8.3f}")
    lines += ["```", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hours", type=float, default=8.0)
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--sample-min", type=float, default=10.0, help="sample memory every N simulated minutes")
    p.add_argument("--tracemalloc", action="store_true", help="also trace Python allocations (slower)")
    p.add_argument("--tracemalloc-frames", type=int, default=1, help="frames per traceback (more: slower)")
    p.add_argument("--doc", default=str(ROOT / "docs" / "soak.md"))
    p.add_argument("--no-doc", action="store_true")
    args = p.parse_args(argv)
    s = Soak(args.hours, args.seed, args.sample_min, args.tracemalloc, args.tracemalloc_frames)

    def _stop(*_):
        s.stop = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    s.run()
    cmd = "python benchmarks/soak.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = report(s, args.hours, cmd)
    print(text)
    if not args.no_doc:
        Path(args.doc).write_text(text, encoding="utf-8")
        print(f"wrote {args.doc}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
