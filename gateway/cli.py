"""The `gateway` command line: argparse subcommands over pure cores; bad input is one stderr line and exit 2.

A subcommand is an `add_<name>_parser(subparsers)` that registers its options, plus a handler in COMMANDS
taking the parsed namespace and returning the exit code.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Any

from . import analyze as an
from .errors import InputError, WorkspaceError
from .kinematics import load_machine
from .kinematics.motion import PROFILES

EXIT_USAGE = 2


class UsageError(ValueError):
    """Arguments that parse but do not make sense together (from >= to, a missing --accel, ...)."""


def _finite(text: str) -> float:
    """argparse type: a finite number."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def _positive(text: str) -> float:
    """argparse type: a finite number > 0."""
    value = _finite(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text!r}")
    return value


def _samples(text: str) -> int:
    """argparse type: a sample count in [2, MAX_SAMPLES]."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if not 2 <= value <= an.MAX_SAMPLES:
        raise argparse.ArgumentTypeError(f"must be between 2 and {an.MAX_SAMPLES}, got {value}")
    return value


def _point(text: str) -> tuple[float, float]:
    """argparse type: 'X,Y' in metres."""
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"must be X,Y in metres, got {text!r}")
    return _finite(parts[0]), _finite(parts[1])


def add_analyze_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `gateway analyze`: offline evaluation of a CGD approach (summary, CSV, plot)."""
    p = subparsers.add_parser(
        "analyze", help="evaluate a CGD approach offline: summary, CSV, plot",
        description="Evaluate the kinematic layer along a straight CGD path (default: the machine file's "
                    "approach line from its minimum to its maximum reach) and summarise rod velocities, "
                    "accelerations, flows and flagged sections.")
    p.add_argument("--speed", type=_positive, default=an.DEFAULT_SPEED_M_S, metavar="M_S",
                   help="CGD speed V_A, m/s (default %(default)s)")
    p.add_argument("--from", dest="from_m", type=_finite, metavar="M",
                   help="start reach x, m (default: the machine's min reach)")
    p.add_argument("--to", dest="to_m", type=_finite, metavar="M",
                   help="end reach x, m (default: the machine's max reach)")
    p.add_argument("--height", dest="height_m", type=_finite, metavar="M",
                   help="height y of the approach line, m (default: the machine file's)")
    p.add_argument("--from-xy", dest="from_xy", type=_point, metavar="X,Y",
                   help="start point of a straight path in any direction, m (with --to-xy)")
    p.add_argument("--to-xy", dest="to_xy", type=_point, metavar="X,Y", help="end point of that path, m")
    p.add_argument("--profile", choices=PROFILES, default="steady",
                   help="motion law along the path (default %(default)s)")
    p.add_argument("--accel", dest="accel_m_s2", type=_positive, metavar="M_S2",
                   help="CGD acceleration limit, m/s^2 (trapezoid, scurve)")
    p.add_argument("--jerk", dest="jerk_m_s3", type=_positive, metavar="M_S3", help="CGD jerk limit, m/s^3 (scurve)")
    step = p.add_mutually_exclusive_group()
    step.add_argument("--samples", type=_samples, metavar="N", help=f"number of samples (default {an.DEFAULT_SAMPLES})")
    step.add_argument("--dt", dest="dt_s", type=_positive, metavar="S", help="time step, s")
    p.add_argument("--geometry", metavar="FILE", help="machine file (TOML; default: the packaged LP-19)")
    p.add_argument("--csv", metavar="PATH", help="write one row per sample (SI units) to this CSV file")
    p.add_argument("--plot", metavar="PATH.png", help="write rod velocity/acceleration curves to this PNG")
    p.add_argument("--json", action="store_true", help="print the summary as JSON (and nothing else) on stdout")
    p.add_argument("--diverter", action=argparse.BooleanOptionalAction, default=None,
                   help=f"add the diverter's flow to the pump (default: on above {an.DIVERTER_SPEED_M_S} m/s)")
    p.add_argument("--map", action="store_true",
                   help="the parametric study: the whole workspace grid x --speeds x --directions (CSV with --csv, "
                        "heat maps PATH_<kind>_<speed>.png with --plot)")
    p.add_argument("--grid", type=_grid, default=None, metavar="NXxNY", help="--map grid (default 100x60)")
    p.add_argument("--speeds", type=_speeds, default=None, metavar="V,V", help="--map CGD speeds, m/s (default 0.39,0.67)")
    p.add_argument("--directions", type=int, default=None, metavar="N",
                   help="--map directions of motion, evenly from 0 = toward the tree (default 8)")
    return p


def _grid(text: str) -> tuple[int, int]:
    """argparse type: NXxNY, each 2..2000."""
    parts = text.lower().split("x")
    try:
        nx, ny = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be NXxNY, e.g. 100x60, got {text!r}") from None
    if not (2 <= nx <= 2000 and 2 <= ny <= 2000):
        raise argparse.ArgumentTypeError(f"each side must be 2..2000, got {text!r}")
    return nx, ny


def _speeds(text: str) -> tuple[float, ...]:
    """argparse type: comma-separated positive speeds."""
    return tuple(_positive(t) for t in text.split(","))


def run_analyze_map(args: argparse.Namespace, machine: Any) -> int:
    """`gateway analyze --map`: the workspace map, its summary (text or JSON), CSV and heat maps."""
    from . import analyze_map as am

    path_options = {"--from": args.from_m, "--to": args.to_m, "--height": args.height_m, "--from-xy": args.from_xy,
                    "--to-xy": args.to_xy, "--accel": args.accel_m_s2, "--jerk": args.jerk_m_s3,
                    "--samples": args.samples, "--dt": args.dt_s}
    given = [k for k, v in path_options.items() if v is not None] + (["--profile"] if args.profile != "steady" else [])
    if given:
        raise UsageError(f"{', '.join(given)}: a path option, not one of --map's (--grid, --speeds, --directions)")
    if args.directions is not None and not 1 <= args.directions <= 72:
        raise UsageError(f"--directions {args.directions}: must be 1..72")
    nx, ny = args.grid or am.DEFAULT_GRID
    speeds = args.speeds or am.DEFAULT_SPEEDS
    directions = args.directions or am.DEFAULT_DIRECTIONS
    if nx * ny * len(speeds) * directions > am.MAX_POINTS:
        raise UsageError(f"--grid {nx}x{ny} x {len(speeds)} speeds x {directions} directions is more than "
                         f"{am.MAX_POINTS} evaluations")
    started = time.perf_counter()
    result = am.analyze_map(machine, am.MapRequest(nx, ny, tuple(speeds), directions, args.diverter))
    outputs: dict[str, Any] = {}
    if args.csv:
        outputs["csv"] = args.csv
        outputs["csv_rows"] = _write("--csv", args.csv, lambda: am.write_csv(result, args.csv))
    if args.plot:
        outputs["plots"] = [str(p) for p in _write("--plot", args.plot, lambda: am.write_plots(result, args.plot))]
    outputs["total_s"] = time.perf_counter() - started
    if args.json:
        doc = am.summary(result)
        doc["outputs"] = outputs
        print(json.dumps(doc, indent=2, allow_nan=False))
    else:
        print(am.format_summary(result))
        if args.csv:
            print(f"\nwrote {args.csv}: {outputs['csv_rows']} rows x {len(am.CSV_COLUMNS)} columns")
        for p in outputs.get("plots", []):
            print(f"wrote {p}")
        print(f"total {outputs['total_s']:.2f} s (evaluation {result.elapsed_s:.2f} s)")
    return 0


def analyze_request(args: argparse.Namespace, machine: Any) -> an.Request:
    """Check the options against each other and the machine, and build the analysis request."""
    common = dict(speed_m_s=args.speed, profile=args.profile, accel_m_s2=args.accel_m_s2,
                  jerk_m_s3=args.jerk_m_s3, samples=args.samples, dt_s=args.dt_s, diverter=args.diverter)
    if args.profile in ("trapezoid", "scurve") and args.accel_m_s2 is None:
        raise UsageError(f"--profile {args.profile} needs --accel (the CGD acceleration, m/s^2)")
    if args.profile == "scurve" and args.jerk_m_s3 is None:
        raise UsageError("--profile scurve needs --jerk (the CGD jerk, m/s^3)")
    if args.profile == "steady" and args.accel_m_s2 is not None:
        raise UsageError("--accel has no effect with --profile steady (use trapezoid or scurve)")
    if args.profile != "scurve" and args.jerk_m_s3 is not None:
        raise UsageError(f"--jerk has no effect with --profile {args.profile} (use scurve)")
    if (args.from_xy is None) != (args.to_xy is None):
        raise UsageError("--from-xy and --to-xy must be given together")
    if args.from_xy is not None:
        if any(v is not None for v in (args.from_m, args.to_m, args.height_m)):
            raise UsageError("--from-xy/--to-xy cannot be combined with --from, --to or --height")
        if math.hypot(args.to_xy[0] - args.from_xy[0], args.to_xy[1] - args.from_xy[1]) < 1e-9:
            raise UsageError(f"--from-xy and --to-xy are the same point {args.from_xy}: the path has no length")
        return an.Request(start_m=args.from_xy, end_m=args.to_xy, **common)
    req = an.approach_request(machine, from_m=args.from_m, to_m=args.to_m, height_m=args.height_m, **common)
    if req.start_m[0] >= req.end_m[0]:
        raise UsageError(f"--from ({req.start_m[0]:g} m) must be less than --to ({req.end_m[0]:g} m); "
                         "for a retracting path use --from-xy/--to-xy")
    return req


def _check_output(option: str, path: str | None, suffix: str | None = None) -> None:
    """Fail before the computation if an output path cannot be written."""
    if path is None:
        return
    p = Path(path)
    if suffix is not None and p.suffix.lower() != suffix:
        raise UsageError(f"{option} {path}: the file name must end in {suffix}")
    if p.is_dir():
        raise UsageError(f"{option} {path}: is a directory")
    if not p.parent.is_dir():
        raise UsageError(f"{option} {path}: no such directory {str(p.parent)!r}")


def run_analyze(args: argparse.Namespace) -> int:
    """`gateway analyze`: analyse, print the summary (text or JSON), write the CSV and the plot if asked."""
    _check_output("--csv", args.csv)
    _check_output("--plot", args.plot, ".png")
    machine = load_machine(args.geometry)
    if args.map:
        return run_analyze_map(args, machine)
    if args.grid or args.speeds or args.directions is not None:
        raise UsageError("--grid, --speeds and --directions need --map")
    result = an.analyze(machine, analyze_request(args, machine))
    outputs: dict[str, Any] = {}
    if args.csv:
        outputs["csv"] = args.csv
        outputs["csv_rows"] = _write("--csv", args.csv, lambda: an.write_csv(result, args.csv))
    if args.plot:
        _write("--plot", args.plot, lambda: an.write_plot(result, args.plot))
        outputs["plot"] = args.plot
    if args.json:
        doc = result.summary.as_dict()
        doc["outputs"] = outputs
        print(json.dumps(doc, indent=2, allow_nan=False))
    else:
        print(an.format_summary(result.summary))
        if args.csv:
            print(f"\nwrote {args.csv}: {outputs['csv_rows']} rows x {len(an.COLUMNS)} columns")
        if args.plot:
            print(f"wrote {args.plot}")
    return 0


def _write(option: str, path: str, write: Callable[[], Any]) -> Any:
    """Run a file-writing edge, turning an OS error into a usage error that names the option."""
    try:
        return write()
    except OSError as exc:
        raise UsageError(f"{option} {path}: cannot write: {exc.strerror or exc}") from None


def _bus_options(p: argparse.ArgumentParser) -> None:
    """CAN bus options shared by `run`: CLI values override the config file, which overrides python-can's."""
    p.add_argument("--config", metavar="FILE", help="gateway config (TOML; see deploy/gateway.example.toml)")
    p.add_argument("--interface", help="python-can interface, e.g. socketcan, virtual (overrides the config)")
    p.add_argument("--channel", help="CAN channel, e.g. can0, vcan0 (overrides the config)")
    p.add_argument("--bitrate", type=int, help="bit rate, bit/s (overrides the config)")


def _bus_config(cfg: Any, args: argparse.Namespace) -> Any:
    """The config's bus with the command line's --interface/--channel/--bitrate over it."""
    import dataclasses

    return dataclasses.replace(cfg.bus, **{k: v for k, v in (("interface", args.interface), ("channel", args.channel),
                                                             ("bitrate", args.bitrate)) if v is not None})


def _checked_setup(args: argparse.Namespace, trusted: Collection[int] | None = None) -> tuple[Any, Any]:
    """(config, machine) from --config, --speed-mode and --geometry, refused as a whole (exit 2) when a bound or the
    machine's limit is crossed: what `run` and `replay` both start from. With trusted uids (`run`), a config,
    machine or calibration file that others could change is refused before it is used (gateway.filetrust)."""
    import dataclasses

    from .config import config_problem, frame_database, frame_problem, load_config
    from .filetrust import require_trusted

    if trusted is not None:
        require_trusted(args.config, trusted)
    cfg = load_config(args.config)
    if args.speed_mode:
        cfg = dataclasses.replace(cfg, speed_mode=args.speed_mode)
    if getattr(args, "calibration", None):
        from .config import with_calibration

        cfg = with_calibration(cfg, args.calibration)
    if trusted is not None:
        require_trusted(args.geometry or cfg.machine_file, trusted)
        require_trusted(cfg.calibration_file, trusted)
        require_trusted(cfg.dbc_file, trusted)
        require_trusted(cfg.learned_file, trusted)
    machine = load_machine(args.geometry or cfg.machine_file)
    problem = config_problem(cfg, machine) or frame_problem(frame_database(cfg), machine)
    if problem is not None:
        raise problem
    return cfg, machine


def add_run_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `gateway run`: the gateway on a CAN bus."""
    p = subparsers.add_parser(
        "run", help="run the gateway on a CAN bus",
        description="Run the gateway on a CAN bus at its fixed cycle: joystick and cylinder positions in, "
                    "coordinated valve setpoints, status and DM1 out. Stops on SIGINT/SIGTERM (valves neutral).")
    _bus_options(p)
    p.add_argument("--geometry", metavar="FILE", help="machine file (TOML; overrides machine_file in the config)")
    p.add_argument("--speed-mode", choices=("standard", "diverter"), help="override the config's speed_mode")
    _calibration_option(p)
    p.add_argument("--log", metavar="FILE", help="record every frame in and out (.log candump text, .blf, .asc)")
    p.add_argument("--duration", type=_positive, metavar="S", help="stop after this many seconds")
    p.add_argument("--quiet", action="store_true", help="no status line on stderr")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default="info",
                   help="journal verbosity (default info: state changes and each fault's setting and clearing)")
    return p


JOURNAL_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}
"""syslog priorities journald reads from a "<N>" line prefix (sd-daemon(3))."""


class _JournalFormatter(logging.Formatter):
    """Under systemd (JOURNAL_STREAM set): "<N>" priority prefixes, no timestamp (journald has its own)."""

    def format(self, record: logging.LogRecord) -> str:
        return f"<{JOURNAL_PRIORITY.get(record.levelno, 6)}>{record.name}: {record.getMessage()}"


def setup_logging(level: str) -> None:
    """The gateway's log on stderr: journald priorities under systemd, timestamped lines elsewhere."""
    handler = logging.StreamHandler(sys.stderr)
    if os.environ.get("JOURNAL_STREAM"):
        handler.setFormatter(_JournalFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(getattr(logging, level.upper()))


def version_text(machine_file: str | None = None) -> str:
    """The package version, the packaged DBC's and the machine file's sha256 (what a service report needs; SOFT
    states a machine's own DBC, dbc_file, the same way)."""
    from importlib import metadata, resources

    from dbc import DBC_PATH

    from .answers import digest16
    from .kinematics import geometry

    try:
        version = metadata.version("lp19-gateway")
    except metadata.PackageNotFoundError:
        version = "unknown (not installed)"
    if machine_file is None:
        name = f"<package>/{geometry.DEFAULT_MACHINE_FILE}"
        data = resources.files(geometry.__package__).joinpath(geometry.DEFAULT_MACHINE_FILE).read_bytes()
    else:
        name, data = machine_file, Path(machine_file).read_bytes()
    return (f"lp19-gateway {version}\nDBC {Path(DBC_PATH).name} sha256 {digest16(Path(DBC_PATH).read_bytes())}\n"
            f"machine file {name} sha256 {digest16(data)}")


def _check_link(bus: Any, bus_cfg: Any) -> None:
    """On SocketCAN, the kernel's bit rate and controller state against the config (gateway.link); the bus is
    shut down (nothing sent) when the link is refused."""
    from . import link

    if type(bus).__name__ != "SocketcanBus":         # the interface python-can opened, whatever the config said
        return
    log = logging.getLogger("gateway")
    try:
        state = link.read_link(bus_cfg.channel or "can0")
        if state is None:
            log.info("CAN link %s: bit rate and state not checked (no `ip` to ask)", bus_cfg.channel)
            return
        warning = link.check(state, bus_cfg.bitrate)
    except Exception:
        bus.shutdown()
        raise
    if warning:
        log.warning("%s", warning)
    elif state.bitrate is None:
        log.info("CAN link %s: %s without bit timing, nothing to check", state.channel, state.kind)
    else:
        log.info("CAN link %s: %s, %d bit/s, sample point %s", state.channel, state.state, state.bitrate,
                 state.sample_point)


RUN_UMASK = 0o027
"""`gateway run` creates files 0640 and directories 0750 at most (the unit's UMask=0027, also when run by hand)."""


def run_run(args: argparse.Namespace) -> int:
    """`gateway run` with RUN_UMASK in force while it runs (restored after, for an in-process caller)."""
    previous = os.umask(RUN_UMASK)
    try:
        return _run_gateway(args)
    finally:
        os.umask(previous)


def _run_gateway(args: argparse.Namespace) -> int:
    """`gateway run`: load and check everything first (nothing is sent on a bad input or an untrusted file), then
    loop."""
    import signal

    from . import learned, runtime
    from .core import GatewayCore
    from .filetrust import trusted_uids

    setup_logging(args.log_level)
    cfg, machine = _checked_setup(args, trusted_uids())
    bus_cfg = _bus_config(cfg, args)
    core = GatewayCore(cfg, machine, learned=learned.load(cfg.learned_file))
    saver = learned.Saver(cfg.learned_file)
    log = runtime.FrameLog(args.log, channel=bus_cfg.channel or "can0") if args.log else None
    bus = runtime.open_bus(bus_cfg)
    _check_link(bus, bus_cfg)
    if bus_cfg.kernel_filters and type(bus).__name__ == "SocketcanBus":
        filters = core.receive_filters()
        bus.set_filters(filters)
        logging.getLogger("gateway").info("kernel CAN filters: %d, for what the gateway consumes "
                                          "(bus.kernel_filters)", len(filters))
    stop = {"now": False}

    def _stop(signum: int, frame: Any) -> None:
        stop["now"] = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    last = {"t": 0.0}

    def _status(c: GatewayCore) -> None:
        r = c.report
        if args.quiet or r is None or r.now_s - last["t"] < 1.0:
            return
        last["t"] = r.now_s
        pose = f"x={r.pose.x_m:.3f} y={r.pose.y_m:.3f} m" if r.pose else "no pose"
        faults = ",".join(sorted(f.name for f in r.active_faults)) or "-"
        try:
            print(f"gateway: {r.state.name:12s} {r.mode.name:11s} {pose} cap={r.speed_cap:.2f} faults={faults} "
                  f"rejected={sum(c.counters.values())}", file=sys.stderr, flush=True)
        except (OSError, ValueError):
            args.quiet = True                   # a status line that cannot be written is dropped, never the loop

    stats = runtime.LoopStats()
    try:
        stats = runtime.run_realtime(core, bus, log=log, duration_s=args.duration, should_stop=lambda: stop["now"],
                                     on_cycle=lambda c: (_status(c), saver.tick(c)))
    finally:
        saver.flush(core)
        # however the loop ended (stop, signal, an exception), the valves get neutral with the fail-safe bit
        stop_frames = core.neutral_frames()
        try:
            runtime.send_frames(bus, stop_frames, stats)    # counts bus errors itself
        except (OSError, ValueError):
            pass
        if log is not None:
            for f in stop_frames:
                log.write(time.time(), f.arbitration_id, f.data, True, False)
        bus.shutdown()
        if log is not None:
            log.close()
    period = stats.period_summary()
    print(f"gateway: {stats.cycles} cycles, {stats.overruns} overruns, period {period['mean_s'] * 1000:.3f} ms "
          f"(sd {period['std_s'] * 1000:.3f} ms, max {period['max_s'] * 1000:.3f} ms), frames in {stats.frames_in}, "
          f"out {stats.frames_out}, send errors {stats.send_errors}", file=sys.stderr)
    return 0


def add_bench_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `gateway bench`: the main job on a fresh machine (no hardware, no root). Its sessions are checked
    when it runs, so that building the parser (as `gateway run` does) imports nothing of the verification layer."""
    p = subparsers.add_parser(
        "bench", help="gateway + simulated machine + scripted operator on python-can's virtual bus",
        description="Run the gateway, the simulated LP-19 and a scripted operator together on python-can's "
                    "in-process virtual bus: the coordinated approach in each speed mode and the manual-lever "
                    "baseline. Prints progress and a summary table; writes frame logs and PNG plots.")
    p.add_argument("--session", action="append", dest="sessions", metavar="NAME",
                   help="run only this session (repeatable; default: all; an unknown name lists them)")
    p.add_argument("--out", default="out/bench", metavar="DIR", help="where logs and plots go (default %(default)s)")
    p.add_argument("--clock", choices=("sim", "real"), default="sim",
                   help="simulated lock-step clock (fast, reproducible; default) or real time")
    p.add_argument("--geometry", metavar="FILE", help="machine file (TOML; default: the packaged LP-19)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default %(default)s)")
    p.add_argument("--no-log", action="store_true", help="do not write frame logs")
    p.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout (progress on stderr)")
    _calibration_option(p)
    p.add_argument("--warm", action="store_true",
                   help="run each session once unmeasured, then measure it starting from the valves the coordinator "
                        "learned (as gateway run's learned_file carries them into the next start)")
    p.add_argument("--twin", nargs="?", type=int, const=TWIN_DEFAULT_PORT, metavar="PORT",
                   help="serve the live twin view on 127.0.0.1:PORT (default %(const)s) while the bench runs, in "
                        "real time (implies --clock real)")
    return p


def _calibration_option(p: argparse.ArgumentParser) -> None:
    """--calibration FILE: the valves as `gateway calibrate` identified them (overrides calibration_file)."""
    p.add_argument("--calibration", metavar="FILE",
                   help="calibration file from `gateway calibrate` (TOML; overrides the config's calibration_file)")


def run_bench_command(args: argparse.Namespace) -> int:
    """`gateway bench`."""
    from verification.bench import ALL_SESSIONS, SESSIONS, run_bench

    for name in args.sessions or ():
        if name not in ALL_SESSIONS:
            raise UsageError(f"--session {name}: no such session (choose from {', '.join(ALL_SESSIONS)})")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: is not a directory")
    calibration = None
    if args.calibration:
        from .config import GatewayConfig, config_problem, with_calibration

        cfg = with_calibration(GatewayConfig(), args.calibration)
        problem = config_problem(cfg, load_machine(args.geometry))   # the check run and replay make
        if problem is not None:
            raise problem
        calibration = cfg.calibration
    viewer = None
    if args.twin is not None:
        from .twin_view.app import start_bench_viewer

        viewer = start_bench_viewer(args)           # serves the view; the bench runs on the real clock
    try:
        return run_bench(args.sessions or list(SESSIONS), out_dir=out, clock="real" if viewer else args.clock,
                         log=not args.no_log, plots=not args.no_plots, as_json=args.json, seed=args.seed,
                         machine_file=args.geometry, calibration=calibration,
                         tap=None if viewer is None else viewer.source, warm=args.warm)
    finally:
        if viewer is not None:
            viewer.stop()


def add_replay_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `gateway replay`: a recorded log through a fresh core, compared frame by frame."""
    p = subparsers.add_parser(
        "replay", help="replay a recorded frame log through the gateway and compare what it sends",
        description="Feed a recorded log (gateway run --log, gateway bench; candump -L text, BLF, ASC) to a fresh "
                    "gateway core cycle by cycle and compare every frame it sends with the recorded ones. Exit 0 "
                    "when identical, 1 at the first difference (printed). With another --config or --geometry: what "
                    "that version would have done on the recorded inputs.")
    p.add_argument("log", metavar="LOG", help="the recorded frame log")
    p.add_argument("--config", metavar="FILE", help="gateway config (TOML) to replay with")
    p.add_argument("--geometry", metavar="FILE", help="machine file (TOML) to replay with")
    p.add_argument("--speed-mode", choices=("standard", "diverter"), help="override the config's speed_mode")
    _calibration_option(p)
    p.add_argument("--setpoints-only", action="store_true",
                   help="compare the valve setpoints alone (a SocketCAN log, whose periodic frames the kernel sent)")
    return p


def run_replay(args: argparse.Namespace) -> int:
    """`gateway replay`: 0 identical, 1 a difference, 2 a bad input."""
    from . import replay as rp
    from .core import GatewayCore

    cfg, machine = _checked_setup(args)
    if not Path(args.log).is_file():
        raise UsageError(f"LOG {args.log}: no such file")
    try:
        cycles = rp.cycles_of(rp.read_log(args.log))
    except (OSError, ValueError) as exc:
        raise UsageError(f"LOG {args.log}: cannot read it as a frame log: {exc}") from None
    if not cycles:
        raise UsageError(f"LOG {args.log}: no frames the gateway sent (T): not a gateway's log")
    logging.getLogger("gateway").setLevel(logging.ERROR)
    core = GatewayCore(cfg, machine)
    only = frozenset(core.db.valve_ids) if args.setpoints_only else None
    r = rp.replay(core, cycles, only)
    print(f"gateway replay: {r.cycles} cycles, {r.identical} identical, {r.frames_compared} frames compared")
    if r.first is not None:
        d = r.first

        def show(f: tuple[int, bytes] | None) -> str:
            return "none" if f is None else f"{f[0]:08X}#{f[1].hex().upper()}"

        print(f"first difference: cycle {d.cycle} (t={d.t_s:.3f} s), frame {d.index}: recorded {show(d.recorded)}, "
              f"replayed {show(d.replayed)}; {len(r.differing_cycles)} cycles differ")
    return 0 if r.ok else 1


def add_monitor_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `gateway monitor`: a live view of a running gateway from the bus."""
    p = subparsers.add_parser(
        "monitor", help="watch a running gateway from the bus (never sends)",
        description="A live text view from the bus, beside a running gateway and without disturbing it (it never "
                    "sends): state, mode, CGD position, caps and flags, the cab's recommendation, active DTCs with "
                    "their text, setpoints, sensor readings, the joystick, frame rates and rejected frames.")
    _bus_options(p)
    p.add_argument("--period", type=_positive, default=1.0, metavar="S", help="refresh every S seconds (default 1)")
    p.add_argument("--duration", type=_positive, metavar="S", help="stop after this many seconds")
    return p


def run_monitor(args: argparse.Namespace) -> int:
    """`gateway monitor`: read the bus, print the view every --period (the screen redrawn on a terminal)."""
    import signal

    from . import runtime
    from .config import frame_database, load_config
    from .monitor import MonitorView

    cfg = load_config(args.config)
    bus_cfg = _bus_config(cfg, args)
    view = MonitorView(frame_database(cfg))
    bus = runtime.open_bus(bus_cfg)
    stop = {"now": False}
    signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    start = time.monotonic()
    next_show = start + args.period
    tty = sys.stdout.isatty()
    try:
        while not stop["now"] and (args.duration is None or time.monotonic() - start < args.duration):
            msg = bus.recv(timeout=0.05)
            if msg is not None and not (msg.is_error_frame or msg.is_remote_frame):
                view.feed(msg.timestamp, msg.arbitration_id, bytes(msg.data), msg.is_extended_id)
            if time.monotonic() >= next_show:
                next_show += args.period
                print(("\x1b[H\x1b[J" if tty else "") + view.render(), flush=True)
    finally:
        bus.shutdown()
    if not tty:
        print(view.render())
    return 0


TWIN_DEFAULT_PORT = 8019
"""The twin view's port unless --port (or bench --twin PORT) says otherwise."""


def add_twin_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `gateway twin`: the read-only live web view of the crane (its package is imported only to run)."""
    p = subparsers.add_parser(
        "twin", help="live web view of the crane from the bus or a recorded log (never sends)",
        description="Serve a live web view of the crane: a to-scale side view from the machine file and the rod "
                    "extensions, the workspace and reach limits, the CGD trail and held line, the gateway's pose "
                    "beside the sensors', state, mode, caps, flags, the cab's advice, active DTCs with their text "
                    "and recovery, live plots; JSON at /api/state, server-sent events at /api/events. Follows a "
                    "bus (any python-can interface, read only) or plays a log (--replay).")
    _bus_options(p)
    p.add_argument("--geometry", metavar="FILE", help="machine file (TOML; overrides machine_file in the config)")
    p.add_argument("--replay", metavar="LOG", help="play this frame log (candump -L text, .asc, .blf) instead of a bus")
    p.add_argument("--speed", type=_positive, default=1.0, metavar="X",
                   help="replay at X times the log's pace (default %(default)s; the page can change it)")
    p.add_argument("--start", type=_finite, default=0.0, metavar="S", help="replay from S seconds into the log")
    p.add_argument("--paused", action="store_true", help="start the replay paused (play from the page)")
    p.add_argument("--bind", default="127.0.0.1", metavar="ADDR",
                   help="address to serve on (default %(default)s; any other needs a token)")
    p.add_argument("--port", type=int, default=TWIN_DEFAULT_PORT,
                   help="port to serve on (default %(default)s; 0: any free port)")
    p.add_argument("--token", metavar="TOKEN",
                   help="access token for every request and the stream (generated and printed for a non-local "
                        "--bind when not given)")
    p.add_argument("--rate", type=_positive, default=20.0, metavar="HZ",
                   help="page updates per second (default %(default)s)")
    p.add_argument("--duration", type=_positive, metavar="S", help="stop after this many seconds")
    return p


def run_twin_command(args: argparse.Namespace) -> int:
    """`gateway twin`: the view's package is imported here, never by `gateway run`."""
    from .twin_view.app import run_twin

    return run_twin(args)


def add_calibrate_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `gateway calibrate`: valve sections, lag, pump limit and sensor offsets from recorded logs."""
    p = subparsers.add_parser(
        "calibrate", help="identify the valve sections, flow lag, pump limit and sensor offsets from logs",
        description="Fit the twin's hydraulic model to recorded logs (candump -L, BLF, ASC; the gateway's own or a "
                    "logger's): per valve section and direction the gain (relative to the machine file's valve) and "
                    "the deadband, the flow lag, the pump limit where the recording reached it and the sensor zero "
                    "offsets where end stops were reached, each with its standard error and fit quality. Writes "
                    "the calibration file that run, bench, replay and validate load (--calibration). Exit 0: all "
                    "valve parameters and the lag identified; 3: some refused (named, the file has the rest); 2: a "
                    "bad input. Needs scipy (the calibrate extra). See docs/calibration.md.")
    p.add_argument("logs", nargs="+", metavar="LOG", help="recorded frame logs (bench --session calibration "
                                                          "records one)")
    p.add_argument("--out", default="calibration.toml", metavar="FILE",
                   help="calibration file to write (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print the result as JSON (the issue's shape) on stdout")
    p.add_argument("--geometry", metavar="FILE", help="machine file (TOML; default: the packaged LP-19)")
    p.add_argument("--config", metavar="FILE", help="gateway config: its addresses decode the frames")
    p.add_argument("--speed-mode", choices=("standard", "diverter"),
                   help="speed mode of logs without the gateway's status frames (default: from the log, else standard)")
    return p


def _recordings(args: argparse.Namespace) -> tuple[Any, Any, list[Any]]:
    """(config, machine, recordings) of `calibrate`/`validate`: each LOG read and checked (exit 2 when unusable)."""
    import numpy as np

    from .config import frame_database, load_config
    from .recording import read_recording

    cfg = load_config(args.config)
    machine = load_machine(args.geometry or cfg.machine_file)
    db = frame_database(cfg)
    mode = None if args.speed_mode is None else args.speed_mode == "diverter"
    recordings = []
    for path in args.logs:
        if not Path(path).is_file():
            raise UsageError(f"LOG {path}: no such file")
        try:
            rec = read_recording(path, db, mode)
        except (OSError, ValueError) as exc:
            raise UsageError(f"LOG {path}: cannot read it as a frame log: {exc}") from None
        if rec.t_s.size == 0 or not (rec.spool_permille != 0).any() or rec.reading_m.size == 0 or \
                bool(np.isnan(rec.reading_m).all()):
            raise UsageError(f"LOG {path}: no valve setpoints with motion and position readings of the DBC's frames")
        recordings.append(rec)
    return cfg, machine, recordings


def run_calibrate(args: argparse.Namespace) -> int:
    """`gateway calibrate`: fit, print (text or JSON), write the calibration file; 0, 3 (some refused) or 2."""
    try:
        from . import calibrate as cal
    except ImportError as exc:
        raise UsageError(f"calibrate needs scipy, which the crane's install leaves out: pip install "
                         f"'lp19-gateway[calibrate]' (make bench does) ({exc})") from None
    from .calibration import calibration_toml

    out = Path(args.out)
    if out.is_dir() or not out.parent.is_dir():
        raise UsageError(f"--out {out}: {'is a directory' if out.is_dir() else 'no such directory'}")
    _, machine, recordings = _recordings(args)
    result = cal.calibrate(machine, recordings)
    calibration = result.calibration()
    written = any(s.gain is not None or s.deadband_permille is not None for pair in calibration.valves for s in pair)
    if written:
        header = (f"LP-19 calibration: gateway calibrate {' '.join(args.logs)}\nmachine {machine.name}\n"
                  f"values with their standard errors and fit quality: gateway calibrate --json, docs/calibration.md\n"
                  + cal.format_result(result))
        _write("--out", str(out), lambda: out.write_text(calibration_toml(calibration, header), encoding="utf-8"))
    if args.json:
        doc = result.as_dict()
        doc["fit"]["calibration_file"] = str(out) if written else None
        print(json.dumps(doc, indent=2, allow_nan=False))
    else:
        print(cal.format_result(result))
        print(f"\nwrote {out}" if written else "\nno calibration file written: nothing was identified")
    for e in result.unidentified:
        print(f"gateway calibrate: unidentified {e.name}: {e.reason}", file=sys.stderr)
    return result.exit_code


def add_validate_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `gateway validate`: the recorded spools through the nominal (and calibrated) twin vs the sensors."""
    p = subparsers.add_parser(
        "validate", help="replay a log's valve commands through the twin and compare with the measured rods",
        description="Replay the valve commands recorded in a log through the twin's hydraulic model (the machine "
                    "file's, and a calibration's with --calibration) and compare the predicted rod positions and "
                    "CGD path with the measured ones: RMS and max error per cylinder and for the CGD, over time, "
                    "with a plot. Each motion is predicted from where the sensors had the rod at rest before it; "
                    "--free-run predicts the whole log from its first reading. See docs/calibration.md.")
    p.add_argument("logs", nargs=1, metavar="LOG", help="the recorded frame log")
    _calibration_option(p)
    p.add_argument("--free-run", action="store_true", help="never re-anchor on the sensors (drift accumulates)")
    p.add_argument("--plot", metavar="PATH.png", help="write predicted vs measured rods, errors and CGD path")
    p.add_argument("--json", action="store_true", help="print the comparison as JSON on stdout")
    p.add_argument("--geometry", metavar="FILE", help="machine file (TOML; default: the packaged LP-19)")
    p.add_argument("--config", metavar="FILE", help="gateway config: its addresses and calibration_file")
    p.add_argument("--speed-mode", choices=("standard", "diverter"),
                   help="speed mode of a log without the gateway's status frames")
    return p


def run_validate(args: argparse.Namespace) -> int:
    """`gateway validate`: print (or JSON) the error table, write the plot if asked."""
    from . import validate as va
    from .calibration import load_calibration

    _check_output("--plot", args.plot, ".png")
    cfg, machine, (rec,) = _recordings(args)
    calibration = load_calibration(args.calibration) if args.calibration else cfg.calibration
    result = va.validate(machine, rec, calibration, free_run=args.free_run, lag_s=cfg.twin.lag_s)
    if args.plot:
        _write("--plot", args.plot, lambda: va.write_plot(result, args.plot))
    if args.json:
        doc = result.as_dict()
        doc["plot"] = args.plot
        print(json.dumps(doc, indent=2, allow_nan=False))
    else:
        print(va.format_result(result))
        if args.plot:
            print(f"wrote {args.plot}")
    return 0


COMMANDS: dict[str, tuple[Callable[[Any], argparse.ArgumentParser], Callable[[argparse.Namespace], int]]] = {
    "analyze": (add_analyze_parser, run_analyze),
    "run": (add_run_parser, run_run),
    "bench": (add_bench_parser, run_bench_command),
    "replay": (add_replay_parser, run_replay),
    "monitor": (add_monitor_parser, run_monitor),
    "calibrate": (add_calibrate_parser, run_calibrate),
    "validate": (add_validate_parser, run_validate),
    "twin": (add_twin_parser, run_twin_command),
}
"""Subcommand name -> (register its parser, run it)."""


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with one subparser per entry of COMMANDS."""
    return _build()[0]


def _build() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The parser and its subparsers by name (so a subcommand reports its own unknown options)."""
    parser = argparse.ArgumentParser(prog="gateway", description="LP-19 operator-assist CAN gateway tools.")
    parser.add_argument("--version", action="store_true", help="package version, DBC and machine file hashes")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    return parser, {name: add(sub) for name, (add, _) in COMMANDS.items()}


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse, dispatch, and report input errors as `gateway <cmd>: error: ...` with exit 2."""
    parser, subparsers = _build()
    if argv is None:
        argv = sys.argv[1:]
    if argv[:1] == ["--version"]:
        print(version_text())
        return 0
    args, extra = parser.parse_known_args(argv)
    if extra:
        subparsers[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return COMMANDS[args.command][1](args)
    except (InputError, WorkspaceError, UsageError, an.RequestError) as exc:
        print(f"gateway {args.command}: error: {exc}", file=sys.stderr)
        return getattr(exc, "exit_code", EXIT_USAGE)
