"""Helpers of the HIL tests: OS processes with timeouts and teardown, candump records, frame analysis, figures.

Everything here runs in the test process; the gateway (`gateway run`), the simulated machine (`python -m
sim`), candump, cansend and cangen are separate OS processes on the SocketCAN interface.  Frame times come
from the kernel (candump's and python-can's socket timestamps), so a slow reader does not blur them.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

from gateway.codec import SENSOR_MESSAGES, VALVE_MESSAGES, GatewayDatabase

REPO = Path(__file__).resolve().parents[2]
DBC = REPO / "dbc" / "lp19_gateway.dbc"
FIGURES = REPO / "out" / "hil_figures.json"
PYTHON = sys.executable
RCVBUF = 8 * 1024 * 1024

_IDS = GatewayDatabase().ids
"""Every frame id of the packaged DBC with the default addresses, as `gateway run` uses them."""
GATEWAY_SA = _IDS["GatewayStatus"] & 0xFF
MARKER_ID = 0x18FFAAFE
"""Bench.wait_recording's marker: proprietary B PGN 0xFFAA from the null address, which no node here answers."""
ID_BJM1 = _IDS["BJM1"]
ID_SENSORS = tuple(_IDS[m] for m in SENSOR_MESSAGES)
ID_BOOM = ID_SENSORS[0]
"""The first actuator's sensor: the one the HIL fault injections tamper with."""
ID_VALVES = tuple(_IDS[m] for m in VALVE_MESSAGES)
ID_STATUS, ID_COUNTERS, ID_DM1 = _IDS["GatewayStatus"], _IDS["GatewayCounters"], _IDS["DM1"]
ID_TP_CM, ID_TP_DT = _IDS["TP_CM_BAM"], _IDS["TP_DT"]
GATEWAY_IDS = (*ID_VALVES, ID_STATUS, ID_COUNTERS, ID_DM1, ID_TP_CM, ID_TP_DT)
CYCLE_S = 0.010


# --------------------------------------------------------------------------- processes
GATEWAY_RT_PRIORITY = 40
"""SCHED_FIFO priority of the gateway, as deploy/lp19-gateway@.service gives it (CPUSchedulingPriority=40)."""
SIM_RT_PRIORITY = 30
"""The simulated machine stands for ECUs with CPUs of their own: real-time too, below the gateway."""
SIM_STEP_MS = 2.0
"""The sim's loop step, as in the virtual-bus bench (verification.bench.SIM_STEP_S); 1 ms costs twice the CPU."""
_RT: list[str] | None = None


def realtime(priority: int) -> list[str]:
    """["chrt", "-f", priority] with LP19_HIL_RT=1 (root, chrt found), else []."""
    global _RT
    if _RT is None:
        chrt = shutil.which("chrt")
        _RT = []
        if chrt and os.environ.get("LP19_HIL_RT", "0") == "1":
            ok = subprocess.run([chrt, "-f", "1", "true"], capture_output=True, timeout=10).returncode == 0
            _RT = [chrt] if ok else []
    return [*_RT, "-f", str(priority)] if _RT else []


class Proc:
    """One child process, its stdout/stderr in files; always stopped by Bench teardown."""

    def __init__(self, name: str, argv: Sequence[str], workdir: Path, *, stdin=subprocess.DEVNULL,
                 env: dict[str, str] | None = None) -> None:
        self.name = name
        self.argv = [str(a) for a in argv]
        self.out_path = workdir / f"{name}.out"
        self.err_path = workdir / f"{name}.err"
        self._out = open(self.out_path, "wb")
        self._err = open(self.err_path, "wb")
        self.started = time.time()
        self.popen = subprocess.Popen(self.argv, stdin=stdin, stdout=self._out, stderr=self._err, cwd=REPO,
                                      env={**os.environ, **(env or {})})

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def wait(self, timeout: float) -> int:
        """Wait for the exit; on timeout kill it and fail with its stderr."""
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"{self.name} did not finish within {timeout:.0f} s\n{self.describe()}") from None

    def signal(self, sig: int) -> None:
        if self.alive():
            self.popen.send_signal(sig)

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM, then SIGKILL if it does not end within timeout; close the files."""
        if self.alive():
            try:
                self.popen.send_signal(signal.SIGCONT)
                self.popen.terminate()
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.kill()
        self._close()
        return self.popen.returncode

    def kill(self) -> None:
        if self.alive():
            self.popen.kill()
        try:
            self.popen.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass
        self._close()

    def _close(self) -> None:
        for f in (self._out, self._err):
            if not f.closed:
                f.flush()
                f.close()

    def stdout(self) -> str:
        if not self._out.closed:
            self._out.flush()
        return self.out_path.read_text(errors="replace")

    def stderr(self) -> str:
        if not self._err.closed:
            self._err.flush()
        return self.err_path.read_text(errors="replace")

    def describe(self, lines: int = 25) -> str:
        err = self.stderr().splitlines()[-lines:]
        rc = self.popen.poll()
        return (f"--- {self.name} (pid {self.pid}, exit {rc}): {' '.join(self.argv)}\n"
                f"--- {self.name} stderr (last {lines} lines):\n" + "\n".join(err))


class Bench:
    """The processes of one HIL test; `close()` (a fixture's teardown) always kills what is left."""

    def __init__(self, workdir: Path, channel: str) -> None:
        self.workdir = workdir
        self.channel = channel
        self.procs: list[Proc] = []
        self.monitor: Monitor | None = None

    def start(self, name: str, argv: Sequence[str], **kw) -> Proc:
        p = Proc(name, argv, self.workdir, **kw)
        self.procs.append(p)
        return p

    def gateway(self, *extra: str, name: str = "gateway", duration_s: float = 60.0, env=None) -> Proc:
        log = self.workdir / f"{name}.log"
        return self.start(name, [*realtime(GATEWAY_RT_PRIORITY), PYTHON, "-m", "gateway", "run", "--interface",
                                 "socketcan", "--channel", self.channel, "--log", log,
                                 "--duration", f"{duration_s:g}", *extra], env=env)

    def sim(self, scenario: str = "approach", *extra: str, duration_s: float = 40.0, name: str = "sim") -> Proc:
        return self.start(name, [*realtime(SIM_RT_PRIORITY), PYTHON, "-m", "sim", "--interface", "socketcan",
                                 "--channel", self.channel, "--scenario", scenario, "--duration", f"{duration_s:g}",
                                 "--step-ms", f"{SIM_STEP_MS:g}", "--trace", self.workdir / f"{name}.npz", *extra])

    def candump(self, name: str = "candump", filters: str = "") -> Proc:
        return self.start(name, [need("candump"), "-L", "-r", str(RCVBUF), self.channel + filters])

    def wait_recording(self, dump: Proc, timeout_s: float = 15.0) -> None:
        """Until `dump` records: a marker frame from the null address (MARKER_ID) sent every 0.2 s until it is in
        the dump's file (candump flushes each line). Without it a stalled guest can start the gateway before
        candump has bound its socket, and the dump misses the gateway's first frames. The dump's filters must pass
        source address 0xFE."""
        deadline = time.monotonic() + timeout_s
        marker = f"{MARKER_ID:08X}#"
        while time.monotonic() < deadline:
            run_tool([need("cansend"), self.channel, marker + "00"])
            time.sleep(0.2)
            if marker in dump.out_path.read_text(errors="replace"):
                return
        raise AssertionError(f"{dump.name} recorded nothing within {timeout_s:.0f} s\n{dump.describe()}")

    def describe(self) -> str:
        return "\n".join(p.describe() for p in self.procs)

    def stop_monitor(self) -> None:
        """Close the live monitor once a test no longer waits on it: on the guest's one vCPU its python-can
        reader (every gateway frame, ~330/s) takes CPU from the processes under test."""
        if self.monitor is not None:
            self.monitor.close()
            self.monitor = None

    def close(self) -> None:
        self.stop_monitor()
        for p in reversed(self.procs):
            try:
                p.stop(timeout=5.0)
            except Exception:  # noqa: BLE001 - teardown must go on
                p.kill()


def need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        raise AssertionError(f"{tool} not found on PATH (can-utils; deploy/hil/run-in-guest provides it)")
    return path


def run_tool(argv: Sequence[str], timeout: float = 20.0, **kw) -> subprocess.CompletedProcess:
    """A short-lived peer (cansend, cangen -n, cantools decode) with a timeout and its stderr on failure."""
    try:
        r = subprocess.run([str(a) for a in argv], capture_output=True, timeout=timeout, cwd=REPO, **kw)
    except subprocess.TimeoutExpired as exc:
        raise AssertionError(f"{argv[0]} timed out after {timeout} s: {exc.stderr!r}") from None
    if r.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, argv))} exited {r.returncode}: {r.stderr.decode(errors='replace')}")
    return r


# --------------------------------------------------------------------------- live monitor (python-can)
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


def raise_rcvbuf(sock: socket.socket, size: int = RCVBUF) -> None:
    """A reader that must not lose frames: past net.core.rmem_max as root, else as far as allowed."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, size)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)


class Monitor:
    """A python-can reader in a thread of the test process: the 29-bit frames the kernel filter lets through (ids,
    or source addresses, or None for all), with kernel timestamps, for 'wait until' checks and as a record."""

    def __init__(self, channel: str, ids: Iterable[int] | None = GATEWAY_IDS, *,
                 source_addresses: Iterable[int] | None = None, rcvbuf: int = RCVBUF) -> None:
        import can

        if source_addresses is not None:
            filters = [{"can_id": sa, "can_mask": 0xFF, "extended": True} for sa in source_addresses]
        elif ids is not None:
            filters = [{"can_id": i, "can_mask": 0x1FFFFFFF, "extended": True} for i in ids]
        else:
            filters = None
        self.bus = can.Bus(interface="socketcan", channel=channel, ignore_config=True, can_filters=filters)
        raise_rcvbuf(self.bus.socket, rcvbuf)
        self.frames: list[tuple[float, int, bytes]] = []
        self._lock = threading.Lock()
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            msg = self.bus.recv(timeout=0.05)
            if msg is not None and msg.is_extended_id and not msg.is_error_frame:
                with self._lock:
                    self.frames.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))

    def snapshot(self) -> list[tuple[float, int, bytes]]:
        with self._lock:
            return list(self.frames)

    def wait_for(self, what: str, cond: Callable[[list[tuple[float, int, bytes]]], bool], timeout: float,
                 bench: Bench | None = None, poll: float = 0.05, check: Callable[[], None] | None = None) -> None:
        """Until cond(frames so far); fail on timeout, or when a bench process has died (or check() raises)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if cond(self.snapshot()):
                return
            if check is not None:
                check()
            if bench is not None:
                dead = [p for p in bench.procs if not p.alive() and p.popen.returncode not in (0, None)]
                if dead:
                    raise AssertionError(f"while waiting for {what}: {dead[0].name} exited\n{bench.describe()}")
            time.sleep(poll)
        raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}\n"
                             + (bench.describe() if bench else ""))

    def close(self) -> list[tuple[float, int, bytes]]:
        """Stop reading; the frames recorded."""
        self._stop = True
        self._thread.join(timeout=2)
        self.bus.shutdown()
        return self.snapshot()


def moving(frames: list[tuple[float, int, bytes]]) -> bool:
    """True once a valve setpoint with a non-zero spool command has been seen."""
    return any(fid in ID_VALVES and spool(data) != 0 for _, fid, data in frames[-60:])


# --------------------------------------------------------------------------- frames
@dataclass(frozen=True)
class Rec:
    """One frame as candump -L saw it: kernel time (s, CLOCK_REALTIME), id, extended flag, data."""

    t: float
    fid: int
    ext: bool
    data: bytes

    @property
    def line(self) -> str:
        return f"({self.t:.6f}) vcan0 {self.fid:08X}#{self.data.hex().upper()}" if self.ext else \
            f"({self.t:.6f}) vcan0 {self.fid:03X}#{self.data.hex().upper()}"


def parse_candump_line(line: str) -> Rec | None:
    """'(1700000000.123456) vcan0 0CFF402A#0011...' (python-can's own .log adds ' T' or ' R')."""
    parts = line.split()
    if len(parts) < 3 or not parts[0].startswith("("):
        return None
    t = float(parts[0][1:-1])
    ident, _, hexdata = parts[2].partition("#")
    return Rec(t, int(ident, 16), len(ident) > 3, bytes.fromhex(hexdata))


def read_candump(path: Path) -> list[Rec]:
    out = []
    with open(path, errors="replace") as f:
        for line in f:
            r = parse_candump_line(line)
            if r is not None:
                out.append(r)
    return out


def read_gateway_log(path: Path) -> tuple[list[Rec], list[Rec]]:
    """The gateway's own --log (python-can candump text): (tx frames, rx frames) in file order."""
    tx, rx = [], []
    with open(path, errors="replace") as f:
        for line in f:
            r = parse_candump_line(line)
            if r is None:
                continue
            (tx if line.rstrip().endswith(" T") else rx).append(r)
    return tx, rx


def spool(data: bytes) -> int:
    """SpoolCommand (signed 16 bit, bytes 0-1 little endian) of a valve setpoint frame."""
    return int.from_bytes(data[0:2], "little", signed=True)


def failsafe(data: bytes) -> bool:
    import cantools  # noqa: F401  (the bit position comes from the DBC below)

    return bool(_valve_signal(data, "FailSafe"))


_DB = None


def database():
    global _DB
    if _DB is None:
        import cantools

        _DB = cantools.database.load_file(str(DBC))
    return _DB


def _valve_signal(data: bytes, name: str):
    return database().get_message_by_name("ValveBoomSetpoint").decode(data, decode_choices=False)[name]


def decode(fid: int, data: bytes) -> dict:
    return dict(database().get_message_by_frame_id(fid).decode(data, decode_choices=False))


def valve_sets(recs: list[Rec]) -> list[tuple[float, tuple[int, int, int]]]:
    """Valve setpoint triples as seen on the bus: (time of the boom frame, (boom, arm, stand) spool)."""
    out: list[tuple[float, list]] = []
    for r in recs:
        if r.fid == ID_VALVES[0]:
            out.append((r.t, [spool(r.data), None, None]))
        elif r.fid in ID_VALVES[1:] and out:
            out[-1][1][ID_VALVES.index(r.fid)] = spool(r.data)
    return [(t, tuple(s)) for t, s in out]  # type: ignore[misc]


def stats(values: Sequence[float]) -> dict[str, float]:
    """Mean, sd, min, max and count, in the values' unit."""
    n = len(values)
    if n == 0:
        return {"n": 0, "mean": math.nan, "sd": math.nan, "min": math.nan, "max": math.nan}
    mean = sum(values) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / n)
    return {"n": n, "mean": mean, "sd": sd, "min": min(values), "max": max(values)}


def periods_ms(recs: list[Rec], fid: int, t0: float = -math.inf, t1: float = math.inf) -> dict[str, float]:
    """Inter-arrival times (ms) of one id between t0 and t1, as mean/sd/min/max/n."""
    ts = [r.t for r in recs if r.fid == fid and t0 <= r.t <= t1]
    return {k: (round(v * 1000.0, 3) if k != "n" else v) for k, v in
            stats([b - a for a, b in zip(ts, ts[1:])]).items()}


def dm1_dtcs_after(recs: list[Rec], t0: float) -> list[tuple[float, list[tuple[int, int]]]]:
    """Every DM1 of the gateway after t0 (a single frame, or a TP BAM at its last packet): (time, [(spn, fmi)])."""
    from gateway.j1939 import Frame, read_dm1s

    return [(m.t_s, [(d.spn, d.fmi) for d in m.dtcs])
            for m in read_dm1s(((r.t, Frame(r.fid, r.data)) for r in recs if r.t >= t0), GATEWAY_SA)]


# --------------------------------------------------------------------------- figures
def record_figures(key: str, figures: dict, printer: Callable[[str], None] = print) -> None:
    """Print one test's measured figures (they land in the CI log) and merge them into out/hil_figures.json."""
    printer(f"\n[hil] {key}: {json.dumps(figures, default=_plain)}")
    FIGURES.parent.mkdir(parents=True, exist_ok=True)
    try:
        doc = json.loads(FIGURES.read_text())
    except (OSError, ValueError):
        doc = {}
    doc.setdefault("tests", {})[key] = figures
    FIGURES.write_text(json.dumps(doc, indent=2, default=_plain) + "\n")


def start_figures_file(meta: dict) -> None:
    FIGURES.parent.mkdir(parents=True, exist_ok=True)
    FIGURES.write_text(json.dumps({"meta": meta, "tests": {}}, indent=2) + "\n")


def _plain(v):
    if hasattr(v, "item"):
        return v.item()
    return str(v)


@dataclass
class Timer:
    """Wall time of a test's phases, for the figures."""

    t0: float = field(default_factory=time.monotonic)

    def elapsed(self) -> float:
        return round(time.monotonic() - self.t0, 2)


# --------------------------------------------------------------------------- CPU left free
_SPIN = ("import signal, sys, time\n"
         "stop = []\n"
         "signal.signal(signal.SIGTERM, lambda *_: stop.append(1))\n"
         "n, t0 = 0, time.monotonic()\n"
         "while not stop:\n"
         "    for _ in range(20000):\n"
         "        pass\n"
         "    n += 1\n"
         "print(n, time.monotonic() - t0, flush=True)\n")


class Spinner:
    """A SCHED_IDLE process that counts loops: its rate beside the bench, over its rate on the idle guest, is the
    share of the vCPU the bench leaves free. Not per-process CPU times: in the UML guest they are counted in whole
    ticks (sum_exec_runtime in 10 ms steps, utime/stime sampled), and a 10 ms loop that wakes in phase with the
    tick shows as 0 % or 100 %."""

    def __init__(self, workdir: Path, name: str = "spinner") -> None:
        self.out = workdir / f"{name}.out"
        chrt = shutil.which("chrt")
        prefix = [chrt, "-i", "0"] if chrt else []
        self.popen = subprocess.Popen([*prefix, PYTHON, "-c", _SPIN], stdout=open(self.out, "w"),
                                      stderr=subprocess.DEVNULL)
        time.sleep(0.2)  # started (imports done) before the window counts

    def stop(self) -> float:
        """Loops per second over its run."""
        self.popen.terminate()
        self.popen.wait(timeout=10)
        n, dt = self.out.read_text().split()
        return int(n) / float(dt)


def idle_rate(workdir: Path, seconds: float = 1.5) -> float:
    """The spinner's loops per second on the guest as it is now (nothing under test running)."""
    sp = Spinner(workdir, "spinner-idle")
    time.sleep(seconds)
    return sp.stop()


# --------------------------------------------------------------------------- a gateway + sim session
def start_pair(bench: Bench, scenario: str = "approach", *, sim_duration_s: float = 40.0,
               gw_duration_s: float = 90.0, sim_extra: Sequence[str] = (), gw_env=None,
               ready_timeout_s: float = 30.0, gw_extra: Sequence[str] = ()) -> tuple[Proc, Proc]:
    """Gateway first; the sim only once the gateway's GatewayStatus is on the bus (else its operator, seeing no
    display, presses enable before the gateway is up, and the gateway waits for a release that never comes)."""
    if bench.monitor is None:
        bench.monitor = Monitor(bench.channel)
    gw = bench.gateway(*gw_extra, duration_s=gw_duration_s, env=gw_env)
    bench.monitor.wait_for("the gateway's first GatewayStatus frame",
                           lambda fr: any(fid == ID_STATUS for _, fid, _ in fr), ready_timeout_s, bench)
    sim = bench.sim(scenario, *sim_extra, duration_s=sim_duration_s)
    return gw, sim


def wait_stderr(proc: Proc, text: str, timeout_s: float, bench: Bench | None = None) -> None:
    """Wait until a line containing text appears in a process's stderr (the sim's status lines: 1/s)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if text in proc.stderr():
            return
        if not proc.alive():
            break
        time.sleep(0.1)
    raise AssertionError(f"{proc.name}: no {text!r} on stderr within {timeout_s:.0f} s\n"
                         + (bench.describe() if bench else proc.describe()))


def sim_summary(proc: Proc) -> dict:
    """The JSON summary the sim prints on stdout at its end."""
    lines = [ln for ln in proc.stdout().splitlines() if ln.startswith("{")]
    if not lines:
        raise AssertionError(f"the sim printed no JSON summary\n{proc.describe()}")
    return json.loads(lines[-1])


def gateway_loop_figures(proc: Proc) -> dict:
    """`gateway run`'s last stderr line: cycles, overruns, period mean/sd/max, frames in/out."""
    import re

    for line in reversed(proc.stderr().splitlines()):
        m = re.search(r"(\d+) cycles, (\d+) overruns, period ([\d.na]+) ms \(sd ([\d.na]+) ms, max ([\d.na]+) ms\), "
                      r"frames in (\d+), out (\d+), send errors (\d+)", line)
        if m:
            return {"cycles": int(m[1]), "overruns": int(m[2]), "period_mean_ms": float(m[3]),
                    "period_sd_ms": float(m[4]), "period_max_ms": float(m[5]), "frames_in": int(m[6]),
                    "frames_out": int(m[7]), "send_errors": int(m[8])}
    raise AssertionError(f"gateway printed no loop summary\n{proc.describe()}")


def drained(path: Path, quiet_s: float = 0.3, timeout_s: float = 5.0) -> None:
    """Until a recorder's output file has stopped growing for quiet_s: candump runs SCHED_OTHER below the real-time
    gateway and sim and may still be reading its socket's backlog; SIGTERM before that would lose the tail."""
    deadline = time.monotonic() + timeout_s
    size, since = -1, time.monotonic()
    while time.monotonic() < deadline:
        now_size = path.stat().st_size if path.exists() else 0
        if now_size != size:
            size, since = now_size, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return
        time.sleep(0.05)


def finish(bench: Bench, *procs: Proc, timeout_s: float = 20.0) -> None:
    """SIGTERM in order and wait for each (so the sim writes its summary and trace, candump has read all and flushes)."""
    for p in procs:
        if p.name.startswith("candump"):
            drained(p.out_path)
        if p.alive():
            p.popen.terminate()
            p.wait(timeout_s)
        p._close()
