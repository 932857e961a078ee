"""`gateway bench`: the gateway, the simulated machine and a scripted operator together on python-can's
in-process virtual bus, no hardware, no root.

Each session puts a GatewayCore and a SimNode on their own python-can `virtual` bus instances of one channel
and moves every frame through it. The clock is simulated by default (lock-step, as fast as the machine
allows, reproducible); `--clock real` paces the same loop on time.monotonic(). Sessions:
    approach-standard   coordinated approach 3.8 -> 8.0 m and back, 0.39 m/s mode
    approach-diverter   the same in the 0.67 m/s mode (pump + diverter)
    manual-standard     the manual-lever baseline: a person working boom and arm levers separately
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from gateway.config import GatewayConfig, frame_database
from gateway.core import GatewayCore
from gateway.kinematics import load_machine, motion
from gateway.kinematics.geometry import CYLINDER_NAMES, Machine
from gateway.runtime import FrameLog

from sim.scenarios import JOBS, job_of

from .rig import SIM_STEP_S, Lockstep

SESSIONS: dict[str, tuple[str, str]] = {
    "approach-standard": ("approach", "standard"),
    "approach-diverter": ("approach-diverter", "diverter"),
    "manual-standard": ("manual", "standard"),
    **{k: v for job in JOBS for k, v in ((f"{job}-standard", (job, "standard")),
                                              (f"{job}-diverter", (f"{job}-diverter", "diverter")),
                                              (f"manual-{job}", (f"manual-{job}", "standard")))},
}
"""Session name -> (sim scenario, speed mode). Each job runs coordinated in both speed modes and as its
manual-lever counterpart."""
SERVICE_SESSIONS: dict[str, tuple[str, str]] = {"calibration": ("calibration", "standard")}
"""Sessions run by name only (`--session calibration`: the excitation `gateway calibrate` identifies a machine
from, sim/calibration.py), not part of the default bench."""
ALL_SESSIONS: dict[str, tuple[str, str]] = {**SESSIONS, **SERVICE_SESSIONS}
HEADING_SKIP_M = 0.02
"""The heading error is judged after the first 2 cm of a leg (the issue's rule) and before its last 2 cm (the
controlled stop's slow tail, where the path hold removes the last millimetres at a few mm/s)."""
CHORD_M = 0.02
"""The heading is that of 2 cm chords of the path (the issue measures it over 2 cm and longer stretches)."""
ARRIVE_TOL_M = 0.01


@dataclass
class SessionResult:
    """What one bench session measured (SI units) and the arrays behind its plots."""

    name: str
    """The session, a key of SESSIONS."""
    scenario: str
    """The sim scenario it ran (sim.scenarios)."""
    speed_mode: str
    """"standard" or "diverter"."""
    duration_s: float
    """Simulated time at the end: the operator's script done, or max_duration_s."""
    approach_time_s: float | None
    """From the start of motion to max reach (coordinated: within ARRIVE_TOL_M; manual: 'arrived'); None: never."""
    predicted_time_s: float | None
    """The kinematic layer's S-curve time for the same approach (predicted_approach_s); None off the approaches."""
    vertical_dev_max_m: float | None
    """Largest |true CGD height - the approach line's| during the approach (from its start, if it never arrived)."""
    vertical_dev_rms_m: float | None
    """RMS of that deviation."""
    peak_reach_m: float
    """Largest true CGD reach x."""
    reach_cap_from_m: float | None
    """The gateway's CGD x where its reach cap first acted; None if it never did."""
    peak_rod_velocity_m_s: dict[str, float]
    """Per cylinder, the largest |rod velocity| of the simulated machine."""
    peak_rod_accel_m_s2: dict[str, float]
    """Per cylinder, the largest |rod acceleration|: the velocity's gradient, averaged over 5 trace rows."""
    frames_gateway_rx: int
    """Frames the gateway received."""
    frames_gateway_tx: int
    """Frames the gateway sent."""
    frames_sim_rx: int
    """Frames the simulated machine received."""
    frames_sim_tx: int
    """Frames the simulated machine sent (after its fault injector)."""
    rejected: dict[str, int]
    """The gateway's rejected frames by RejectReason name (reasons with none left out)."""
    faults: list[str]
    """Every fault that was active at any time in the session."""
    final_state: str
    """The gateway's state at the end ('-' if it never ran a cycle)."""
    legs: list[dict[str, Any]] = field(default_factory=list)
    """Per straight leg of a job: time, deviation from its line, heading error, reach, stop distance."""
    trace: dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    """The arrays behind the plots: the true CGD path, spools and extensions, the gateway's cap, state and flags."""
    learned: Any = field(repr=False, default=None)
    """What the coordinator had learned at the end (gateway.calibration.Calibration, valves only; None without the
    learner): `--warm` starts the measured run from it, as gateway run's learned file would."""
    learners: tuple = field(repr=False, default=())
    """The learners themselves at the end (gateway.adaptation.RodLearner: estimates and spreads), for
    GatewayCore.adopt_learners (the fault campaign's warm cases)."""

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly summary (no arrays)."""
        return {k: v for k, v in self.__dict__.items() if k not in ("trace", "learned", "learners")}


def predicted_approach_s(machine: Machine, config: GatewayConfig) -> float:
    """The kinematic layer's prediction of the measured event: an S-curve over the reach range with the
    coordinator's limits, until it is within ARRIVE_TOL_M of the maximum reach (as the bench times the approach;
    the full stop comes 0.28 s later)."""
    c = config.coordination
    v = c.speed_diverter_m_s if config.diverter else c.speed_standard_m_s
    d = machine.approach.max_reach_m - machine.approach.min_reach_m
    return motion.scurve(d, v, c.max_accel_m_s2, c.max_jerk_m_s3, c.brake_accel_m_s2).time_at(d - ARRIVE_TOL_M)


def run_session(name: str, *, machine: Machine | None = None, clock: str = "sim", log_path: Path | None = None,
                max_duration_s: float = 240.0, seed: int = 0, config: GatewayConfig | None = None,
                progress: Callable[[str], None] | None = None,
                tap: Callable[[float, int, bytes, bool], None] | None = None, learned: Any = None) -> SessionResult:
    """Run one session to the end of its operator script (or max_duration_s) and measure it; tap (the twin
    view's) sees every frame the gateway received and sent, at its session time."""
    from sim.scenarios import build_node

    scenario, speed_mode = ALL_SESSIONS[name]
    machine = machine or load_machine()
    config = replace(config or GatewayConfig(), speed_mode=speed_mode)
    if name in SERVICE_SESSIONS:          # its spool levels are designed through the starting model: nothing learned
        config = replace(config, adaptation=replace(config.adaptation, enabled=False))
    core = GatewayCore(config, machine, learned=learned)
    node = build_node(scenario, machine=machine, seed=seed, trace_period_s=0.01, db=frame_database(config))
    rig = Lockstep(core, node, sim_step_s=SIM_STEP_S, name="lp19-bench")
    log = FrameLog(log_path, channel="vcan0", keep_previous=False) if log_path is not None else None
    rec: dict[str, list] = {k: [] for k in ("t", "state", "spool", "cap", "reach_cap", "flags", "x", "y")}
    gw_rx = gw_tx = 0
    seen_faults: set[str] = set()
    start_wall = time.monotonic()
    next_progress = 0.0
    try:
        while True:
            t = rig.t
            if t > max_duration_s or node.operator_state.phase == "done":
                break
            if clock == "real":
                pause = start_wall + t - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
            rig.sim()
            if rig.gateway_due:
                frames, out = rig.gateway()
                gw_rx += len(frames)
                gw_tx += len(out)
                if log is not None:
                    log.write_cycle(t, frames, out)
                if tap is not None:
                    for i, d, ext in frames:
                        tap(t, i, d, ext)
                    for f in out:
                        tap(t, f.arbitration_id, f.data, True)
                r = core.report
                seen_faults.update(f.name for f in r.active_faults)
                rec["t"].append(t)
                rec["state"].append(int(r.state))
                rec["spool"].append(r.spool_permille)
                rec["cap"].append(r.speed_cap)
                rec["reach_cap"].append(r.caps.get("reach", 1.0))
                rec["flags"].append(r.flags)
                rec["x"].append(r.pose.x_m if r.pose else math.nan)
                rec["y"].append(r.pose.y_m if r.pose else math.nan)
            if progress is not None and t >= next_progress:
                next_progress += 1.0
                p = node.pose
                progress(f"[{name}] t={t:5.1f} s  CGD x={p.cgd_x_m:5.2f} m y={p.cgd_y_m:+.3f} m  "
                         f"gateway {core.report.state.name if core.report else '-'}  "
                         f"operator {node.operator_state.phase}")
            rig.advance()
    finally:
        rig.close()
        if log is not None:
            log.close()
    result = _measure(name, scenario, speed_mode, machine, config, core, node, rec, gw_rx, gw_tx, rig.t, seen_faults)
    if core.learners:
        from gateway.learned import as_calibration

        result.learned = as_calibration(core, f"<learned in session {name}>")
        result.learners = core.learners
    return result


def _measure(name: str, scenario: str, speed_mode: str, machine: Machine, config: GatewayConfig,
             core: GatewayCore, node: Any, rec: dict[str, list], gw_rx: int, gw_tx: int,
             duration_s: float, seen_faults: set[str]) -> SessionResult:
    """Approach time, vertical deviation, reach, rod peaks and frame counts from the two nodes' records."""
    tr = node.trace.arrays()
    t, x, y = tr["t_s"], tr["cgd_x_m"], tr["cgd_y_m"]
    vel = tr["velocity_m_s"].reshape(-1, 3)
    appr = machine.approach
    coordinated = scenario.startswith("approach")
    start = node.phase_time("forward") if coordinated else node.phase_time("work")
    if coordinated:
        arrive_idx = np.flatnonzero(x >= appr.max_reach_m - ARRIVE_TOL_M)
        t_arrive = float(t[arrive_idx[0]]) if arrive_idx.size else None
    else:
        t_arrive = node.phase_time("arrived")
    approach_time = dev_max = dev_rms = None
    if start is not None and t_arrive is not None:
        approach_time = t_arrive - start
        seg = (t >= start) & (t <= t_arrive)
        dev = y[seg] - appr.height_m
        dev_max = float(np.max(np.abs(dev)))
        dev_rms = float(np.sqrt(np.mean(dev * dev)))
    elif start is not None:
        seg = t >= start
        dev = y[seg] - appr.height_m
        if dev.size:
            dev_max = float(np.max(np.abs(dev)))
            dev_rms = float(np.sqrt(np.mean(dev * dev)))
    acc = np.gradient(vel, t, axis=0) if len(t) > 2 else np.zeros_like(vel)
    kernel = np.ones(5) / 5.0
    acc = np.stack([np.convolve(acc[:, i], kernel, mode="same") for i in range(3)], axis=1) if len(t) > 5 else acc
    reach_cap = np.asarray(rec["reach_cap"])
    capped = np.flatnonzero(reach_cap < 0.999)
    rx = np.asarray(rec["x"])
    faults = sorted(seen_faults)
    predicted = predicted_approach_s(machine, config) if scenario.startswith("approach") else None
    arrays = {
        "t_s": t, "cgd_x_m": x, "cgd_y_m": y, "extension_m": tr["extension_m"].reshape(-1, 3),
        "spool_permille": tr["spool_permille"].reshape(-1, 3), "gw_t_s": np.asarray(rec["t"]),
        "gw_cap": np.asarray(rec["cap"]), "gw_reach_cap": reach_cap, "gw_state": np.asarray(rec["state"]),
        "gw_flags": np.asarray(rec["flags"]),
    }
    legs = leg_figures(tr, node.operator_state, node.operator) if job_of(scenario) else []
    return SessionResult(
        name=name, scenario=scenario, speed_mode=speed_mode, duration_s=duration_s, legs=legs,
        approach_time_s=approach_time, predicted_time_s=predicted,
        vertical_dev_max_m=dev_max, vertical_dev_rms_m=dev_rms, peak_reach_m=float(np.max(x)),
        reach_cap_from_m=float(rx[capped[0]]) if capped.size else None,
        peak_rod_velocity_m_s={n: float(np.max(np.abs(vel[:, i]))) for i, n in enumerate(CYLINDER_NAMES)},
        peak_rod_accel_m_s2={n: float(np.max(np.abs(acc[:, i]))) for i, n in enumerate(CYLINDER_NAMES)},
        frames_gateway_rx=gw_rx, frames_gateway_tx=gw_tx, frames_sim_rx=node.stats.frames_received,
        frames_sim_tx=node.stats.frames_sent,
        rejected={r.name: n for r, n in core.counters.items() if n},
        faults=faults, final_state=core.report.state.name if core.report else "-", trace=arrays)


def leg_figures(trace: dict[str, np.ndarray], state: Any, operator: Any) -> list[dict[str, Any]]:
    """Each leg of a job measured on the true CGD path: the line is from where the leg began to its end point."""
    from sim.operators import mark_time

    t, x, y = trace["t_s"], trace["cgd_x_m"], trace["cgd_y_m"]
    out = []
    for k, leg in enumerate(operator.legs, 1):
        t0, t_rel, t1 = (mark_time(state, f"{p}{k}") for p in ("leg", "stop", "dwell"))
        if t0 is None:
            break
        t1 = float(t[-1]) if t1 is None else t1
        seg = (t >= t0) & (t <= t1)
        xs, ys, ts = x[seg], y[seg], t[seg]
        length = math.hypot(leg.x_m - xs[0], leg.y_m - ys[0])
        ux, uy = (leg.x_m - xs[0]) / length, (leg.y_m - ys[0]) / length
        along = (xs - xs[0]) * ux + (ys - ys[0]) * uy
        perp = (ys - ys[0]) * ux - (xs - xs[0]) * uy
        path = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xs), np.diff(ys)))])
        marks = np.searchsorted(path, np.arange(0.0, path[-1], CHORD_M))
        heading = [abs(math.degrees(math.atan2((ys[j] - ys[i]) * ux - (xs[j] - xs[i]) * uy,
                                               (xs[j] - xs[i]) * ux + (ys[j] - ys[i]) * uy)))
                   for i, j in zip(marks[:-1], marks[1:])
                   if HEADING_SKIP_M <= along[i] and along[j] <= along[-1] - HEADING_SKIP_M]
        rel = None if t_rel is None else int(np.searchsorted(ts, t_rel))
        out.append({
            "leg": k, "from_m": [float(xs[0]), float(ys[0])], "to_m": [leg.x_m, leg.y_m],
            "direction_deg": math.degrees(math.atan2(uy, ux)), "length_m": length, "time_s": t1 - t0,
            "dev_max_m": float(np.max(np.abs(perp))), "dev_rms_m": float(np.sqrt(np.mean(perp * perp))),
            "heading_err_max_deg": max(heading) if heading else None,
            "peak_reach_m": float(np.max(xs)), "min_reach_m": float(np.min(xs)),
            "stop_distance_m": None if rel is None or rel >= len(xs) else float(along[-1] - along[rel]),
            "overshoot_m": float(np.max(along) - length), "end_error_m": float(math.hypot(xs[-1] - leg.x_m,
                                                                                      ys[-1] - leg.y_m)),
        })
    return out


def legs_table(results: list[SessionResult]) -> str:
    """One row per leg of every job session: the figures the issue asks for, coordinated beside manual."""
    head = ("session", "leg", "dir", "len", "time", "dev max", "dev RMS", "heading", "reach", "stop", "overshoot")
    unit = ("", "", "deg", "m", "s", "mm", "mm", "deg", "m", "mm", "mm")
    rows = [head, unit]

    def mm(v: float | None) -> str:
        return "-" if v is None else f"{v * 1000:.1f}"

    for r in results:
        for g in r.legs:
            rows.append((r.name, str(g["leg"]), f"{g['direction_deg']:.0f}", f"{g['length_m']:.2f}",
                         f"{g['time_s']:.2f}", mm(g["dev_max_m"]), mm(g["dev_rms_m"]),
                         "-" if g["heading_err_max_deg"] is None else f"{g['heading_err_max_deg']:.2f}",
                         f"{g['min_reach_m']:.3f}-{g['peak_reach_m']:.3f}", mm(g["stop_distance_m"]),
                         mm(g["overshoot_m"])))
    if len(rows) == 2:
        return ""
    widths = [max(len(row[i]) for row in rows) + 2 for i in range(len(head))]
    return "\n".join("".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths)))
                     for row in rows)


def summary_table(results: list[SessionResult]) -> str:
    """The bench's closing table, one column per session."""
    def f(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    rows = [
        ("approach time 3.8 -> 8.0 m (*)", lambda r: f(r.approach_time_s, ".2f") + " s"),
        ("predicted (S-curve, kinematic layer)", lambda r: f(r.predicted_time_s, ".2f") + " s"),
        ("vertical deviation max", lambda r: f(None if r.vertical_dev_max_m is None else r.vertical_dev_max_m * 1000, ".1f") + " mm"),
        ("vertical deviation RMS", lambda r: f(None if r.vertical_dev_rms_m is None else r.vertical_dev_rms_m * 1000, ".1f") + " mm"),
        ("peak reach", lambda r: f(r.peak_reach_m, ".4f") + " m"),
        ("reach cap engaged from", lambda r: f(r.reach_cap_from_m, ".3f") + " m"),
        *[(f"peak rod velocity {n}", (lambda n: lambda r: f(r.peak_rod_velocity_m_s[n], ".3f") + " m/s")(n))
          for n in CYLINDER_NAMES],
        *[(f"peak rod accel {n}", (lambda n: lambda r: f(r.peak_rod_accel_m_s2[n], ".3f") + " m/s^2")(n))
          for n in CYLINDER_NAMES],
        ("frames gateway rx / tx", lambda r: f"{r.frames_gateway_rx} / {r.frames_gateway_tx}"),
        ("frames sim rx / tx", lambda r: f"{r.frames_sim_rx} / {r.frames_sim_tx}"),
        ("rejected frames", lambda r: str(sum(r.rejected.values()))),
        ("faults", lambda r: ", ".join(r.faults) or "none"),
        ("session length", lambda r: f(r.duration_s, ".1f") + " s"),
    ]
    width = max(len(label) for label, _ in rows) + 2
    cols = [max(len(r.name), 14) + 2 for r in results]
    lines = ["".ljust(width) + "".join(r.name.rjust(c) for r, c in zip(results, cols))]
    for label, get in rows:
        lines.append(label.ljust(width) + "".join(get(r).rjust(c) for r, c in zip(results, cols)))
    lines.append("(*) coordinated: from the push until within 10 mm of the maximum reach; manual: until the "
                 "operator judges the CGD arrived")
    return "\n".join(lines)


def write_plots(results: list[SessionResult], out_dir: Path) -> list[Path]:
    """PNG plots: the CGD paths, and per session cylinder positions, setpoints and the speed cap."""
    from gateway.errors import require_plotting

    require_plotting("gateway bench (plots; --no-plots skips them)")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    families: dict[str, list[SessionResult]] = {}
    for r in results:
        families.setdefault(job_of(r.scenario) or "approach", []).append(r)
    cols = min(len(families), 2)
    rows = (len(families) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(7 * cols, 3.6 * rows), squeeze=False)
    for ax, (family, members) in zip(axes.flat, families.items()):
        for r in members:
            ax.plot(r.trace["cgd_x_m"], r.trace["cgd_y_m"], label=r.name,
                    linestyle="--" if r.name.startswith("manual") else "-")
        ax.set_xlabel("CGD reach x (m)")
        ax.set_ylabel("CGD height y (m)")
        ax.set_title(f"{family}: coordinated in both speed modes against the manual levers", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(families):]:
        ax.set_visible(False)
    p = out_dir / "bench_cgd_path.png"
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    for r in results:
        fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        tt = r.trace["t_s"]
        for i, n in enumerate(CYLINDER_NAMES):
            axes[0].plot(tt, r.trace["extension_m"][:, i] * 1000, label=n)
            axes[1].plot(tt, r.trace["spool_permille"][:, i], label=n)
        axes[0].set_ylabel("rod extension (mm)")
        axes[1].set_ylabel("spool run (per mille)")
        axes[2].plot(r.trace["gw_t_s"], r.trace["gw_cap"], label="speed cap (all caps x pump)")
        axes[2].plot(r.trace["gw_t_s"], r.trace["gw_reach_cap"], label="reach cap", linestyle="--")
        axes[2].set_ylabel("cap factor")
        axes[2].set_xlabel("time (s)")
        axes[2].set_ylim(-0.05, 1.05)
        for a in axes:
            a.grid(True, alpha=0.3)
            a.legend(loc="best", fontsize=8)
        axes[0].set_title(f"{r.name}: cylinders, setpoints and speed cap")
        fig.tight_layout()
        p = out_dir / f"bench_{r.name}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    return paths


def run_bench(sessions: list[str], *, out_dir: Path, clock: str = "sim", log: bool = True, plots: bool = True,
              as_json: bool = False, seed: int = 0, machine_file: str | None = None,
              calibration: Any = None, tap: Callable[[float, int, bytes, bool], None] | None = None,
              warm: bool = False) -> int:
    """The main job: run each session, print progress and the summary table, write the log and the plots;
    with a calibration (gateway.calibration) the gateway runs on the calibrated valves; warm: each session runs
    once unmeasured and is then measured starting from what the coordinator learned in it (a gateway that has
    worked this machine before: gateway run's learned file)."""
    machine = load_machine(machine_file)
    config = GatewayConfig(calibration=calibration) if calibration is not None else None
    out_dir.mkdir(parents=True, exist_ok=True)
    results = []
    echo = (lambda s: print(s, file=sys.stderr)) if as_json else (lambda s: print(s, flush=True))
    for name in sessions:
        log_path = out_dir / f"bench_{name}.log" if log else None
        echo(f"== session {name} ({'simulated' if clock == 'sim' else 'real-time'} clock)")
        learned = None
        if warm:
            learned = run_session(name, machine=machine, clock="sim", seed=seed, config=config).learned
            echo(f"[{name}] warm: measured from the valves the coordinator learned in one run of it before")
        results.append(run_session(name, machine=machine, clock=clock, log_path=log_path, seed=seed,
                                   config=config, progress=echo, tap=tap, learned=learned))
    written = write_plots(results, out_dir) if plots else []
    if as_json:
        doc = {"sessions": {r.name: r.as_dict() for r in results}, "plots": [str(p) for p in written],
               "logs": [str(out_dir / f"bench_{r.name}.log") for r in results] if log else []}
        print(json.dumps(doc, indent=2))
    else:
        print()
        approach = [r for r in results if not r.legs]
        if approach:
            print(summary_table(approach))
            print()
        legs = legs_table(results)
        if legs:
            print("Jobs, per straight leg (true CGD; line from the leg's start to its end; heading of 2 cm chords "
                  "after the first and before the last 2 cm; stop = travel after the stick is let go):")
            print(legs)
            print()
        if log:
            print(f"frame logs (candump -L format; replay: python -m can.player FILE): "
                  f"{', '.join(str(out_dir / f'bench_{r.name}.log') for r in results)}")
        if written:
            print(f"plots: {', '.join(str(p) for p in written)}")
    return 0
