"""The fault matrix on the vcan bench: `gateway run` and `python -m sim` as separate processes on SocketCAN.

Marker hil_matrix (also hil). Run it by hand with:

    deploy/hil/run-in-guest -- .venv/bin/python -m pytest -m hil_matrix tests/hil/test_hil_fault_matrix.py -q
    .venv/bin/python -m verification.faultmatrix --merge-vcan out/fault_matrix_vcan.json

Each case starts `gateway run --interface socketcan --channel vcan0`, waits for its first GatewayStatus (Python
starts in 2-3 s in the guest; a sim started earlier has its operator push the stick before the gateway is up, and
the gateway rightly waits for neutral), then `python -m sim --scenario approach --fault ... --fault-from
forward` with the fault FAULT_AFTER_FORWARD_S after the operator pushed forward (the CGD is moving then, also when
a start-up fault had to be acknowledged first: the operator does that at neutral, with enable presses), and
records every frame in this process (python-can socketcan, kernel timestamps, large receive buffer; the flood
case records the flood with candump). The figures are measured from the frames with the same code as the
virtual bus (verification.faultmatrix.measure). The fault's first frame is taken on the sim's clock: the sim's
first frame on the bus is its t = 0, and its summary gives when the operator pushed forward. The gateway and the
sim run SCHED_FIFO 40 / 30 with LP19_HIL_RT=1, as in the other HIL tests.

Not on vcan: the operator's recovery (python -m sim plays the ApproachOperator, which acknowledges only a
start-up fault, before its push), enable released and stick deflected at start-up (they need a scripted operator on the joystick).
The gateway-killed case is a real SIGKILL; time to neutral there is from the last setpoint frame to the rods
standing still in the sensor frames (the sim's valve timeout 100 ms plus the rods' velocity lag), and the sim's
own summary reports the setpoint timeouts.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from verification import catalogue
from verification import faultmatrix as fm
from gateway.codec import GatewayDatabase, SensorFrame
from gateway.safety import CYLINDERS, Fault, FaultKind, fault_for
from helpers import (
    GATEWAY_RT_PRIORITY, GATEWAY_SA, ID_BJM1, ID_SENSORS, ID_STATUS, SIM_RT_PRIORITY, Monitor, moving, need,
    read_candump, realtime,
)

pytestmark = [pytest.mark.hil, pytest.mark.hil_matrix]

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "out" / "fault_matrix_vcan.json"
FAULT_AFTER_FORWARD_S = 2.5
"""The fault's start after the operator's push (the sim's --fault-from forward; the push comes 0.5 s after the
sim's start when the gateway is READY at once): the CGD is at full coordinated speed by then."""
WINDOW_S = 0.3
SIM_DURATION_S = 6.0
DTC_FOLLOW_S = 0.2
"""After a sensor timeout that won the race, the expected DTC must be in a DM1 within this time."""
SIM_SAS = (ID_BJM1 & 0xFF, *(i & 0xFF for i in ID_SENSORS))
"""Source addresses of the sim's joystick and sensors."""
GATEWAY_UP_S = 30.0
RECORDER_RCVBUF = 16 * 1024 * 1024
"""The matrix records every frame of the session (the flood's too) in this process."""
DB = GatewayDatabase()
VCAN_CASES = tuple(c.key for c in catalogue.for_harness(catalogue.VCAN))
"""The catalogue's cases for the vcan matrix."""
RESULTS: dict[str, dict] = {}


def _wait_for_gateway(rec: Monitor, gw: subprocess.Popen) -> None:
    """Until the gateway's first GatewayStatus is on the bus; fail with its stderr if it exits or is late."""
    def alive() -> None:
        if gw.poll() is not None:
            raise AssertionError(f"gateway exited {gw.returncode} before its first status: {gw.stderr.read()}")

    rec.wait_for("the gateway's first GatewayStatus", lambda fr: any(i == ID_STATUS for _, i, _ in fr[:400]),
                 GATEWAY_UP_S, check=alive)


def _wait_for_motion(rec: Monitor, timeout_s: float = 20.0) -> None:
    rec.wait_for("a valve setpoint with a non-zero spool command", moving, timeout_s)


def _gateway(channel: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([*realtime(GATEWAY_RT_PRIORITY), sys.executable, "-m", "gateway", "run", "--interface",
                             "socketcan", "--channel", channel, "--quiet", *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _sim(channel: str, faults: tuple[str, ...]) -> subprocess.Popen:
    args = [*realtime(SIM_RT_PRIORITY), sys.executable, "-m", "sim", "--interface", "socketcan", "--channel",
            channel, "--scenario", "approach",
            "--duration", str(SIM_DURATION_S)]
    for f in faults:
        args += ["--fault", f]
    if faults:
        args += ["--fault-from", "forward"]
    return subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _shift(spec: str) -> str:
    """The virtual case's fault spec moved to FAULT_AFTER_FORWARD_S after the operator's push."""
    kind, target, _, _, *rest = spec.split(":")
    return ":".join([kind, target, f"{FAULT_AFTER_FORWARD_S:g}", f"{FAULT_AFTER_FORWARD_S + WINDOW_S:g}", *rest])


def _recorded(frames: list[tuple[float, int, bytes]], t0: float) -> fm.Recorded:
    rec = fm.Recorded()
    rec.frames = [(round(t - t0, 4), i, d, "gw" if (i & 0xFF) == GATEWAY_SA else "sim") for t, i, d in frames]
    return rec


def _sim_t0(frames: list[tuple[float, int, bytes]]) -> float:
    return next(t for t, i, _ in frames if (i & 0xFF) != GATEWAY_SA)


def _dm1s_between(rec: fm.Recorded, t0: float, t1: float) -> list[tuple[float, list[tuple[int, int]]]]:
    """Every DM1 with DTCs the gateway sent between t0 and t1: (time, [(SPN, FMI)])."""
    out, t = [], t0
    while (hit := fm.dm1_after(rec, t)) is not None and hit[0] <= t1:
        out.append(hit)
        t = hit[0] + 1e-6
    return out


def _dtcs_until(rec: fm.Recorded, t0: float, t1: float) -> set[tuple[int, int]]:
    """Every (SPN, FMI) in the gateway's DM1s between t0 and t1."""
    return {code for _, codes in _dm1s_between(rec, t0, t1) for code in codes}


def _timeout_of_same_sensor(fault: Fault) -> tuple[int, int] | None:
    """The SENSOR_TIMEOUT DTC of the sensor an innovation / checksum / counter fault is about, if any."""
    if fault.source not in CYLINDERS:
        return None
    t = fault_for(FaultKind.TIMEOUT, fault.source)
    return (t.spn, t.fmi)


def _state_changes(rec: fm.Recorded, until_s: float) -> list[tuple[float, str]]:
    """(time, state) at each change of GatewayState in the status frames before until_s: why it was not moving."""
    out: list[tuple[float, str]] = []
    for t, i, d, _ in rec.frames:
        if i == ID_STATUS and t < until_s:
            state = DB.db.get_message_by_frame_id(i).decode(d, decode_choices=True)["GatewayState"]
            if not out or out[-1][1] != str(state):
                out.append((t, str(state)))
    return out


@contextmanager
def _session(channel: str, sim_faults: tuple[str, ...] = (),
             rec: Monitor | None = None) -> Iterator[tuple[Monitor, subprocess.Popen, subprocess.Popen]]:
    """A recorder, the gateway (up: its first status seen), then the sim; both stopped however the case ends."""
    rec = rec if rec is not None else Monitor(channel, None, rcvbuf=RECORDER_RCVBUF)
    gw = _gateway(channel)
    try:
        _wait_for_gateway(rec, gw)
        sim = _sim(channel, sim_faults)
        try:
            yield rec, gw, sim
        finally:
            _stop(sim)
    finally:
        _stop(gw)


def _summary(sim: subprocess.Popen) -> dict:
    """The JSON summary an ended sim printed on stdout."""
    lines = [ln for ln in sim.stdout.read().splitlines() if ln.startswith("{")]
    assert lines, f"the sim (exit {sim.returncode}) printed no summary: {sim.stderr.read()[-2000:]}"
    return json.loads(lines[-1])


def _stop(p: subprocess.Popen, sig: int = signal.SIGTERM) -> tuple[int, str, str]:
    if p.poll() is None:
        p.send_signal(sig)
    try:
        out, err = p.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
    return p.returncode, out, err


def _row_dict(row: fm.Row) -> dict:
    d = row.as_dict()
    d["dm1"] = [list(x) for x in d["dm1"]]
    return d


@pytest.fixture(scope="module", autouse=True)
def _write_results():
    yield
    if RESULTS:
        OUT.parent.mkdir(parents=True, exist_ok=True)
        order = [c.key for c in fm.cases()]
        rows = [RESULTS[k] for k in order if k in RESULTS]
        note = ("Real time, separate processes: `gateway run` and `python -m sim --scenario approach` on vcan0, "
                f"fault {FAULT_AFTER_FORWARD_S:g} s after the operator's push for {WINDOW_S:g} s; frames recorded "
                "with kernel "
                "timestamps. Recovery by the operator is not exercised here (python -m sim's ApproachOperator never "
                "acknowledges a fault); enable release and stick deflected at start-up need a scripted operator "
                "and are covered on the virtual bus only.")
        OUT.write_text(json.dumps({"note": note, "rows": rows}, indent=1, default=str), encoding="utf-8")


@pytest.mark.parametrize("key", VCAN_CASES)
def test_vcan_fault(vcan_channel, key):
    case = next(c for c in fm.cases() if c.key == key)
    with _session(vcan_channel, tuple(_shift(f) for f in case.sim_faults)) as (rec_bus, _, sim):
        sim.wait(timeout=SIM_DURATION_S + 20)
        summary = _summary(sim)
    frames = rec_bus.close()
    t0 = _sim_t0(frames)
    rec = _recorded(frames, t0)
    forward = summary.get("fault_clock_anchor_s")
    assert forward is not None, f"{key}: the operator never pushed forward: {summary}"
    rec.fault_t_s = fault_t = forward + FAULT_AFTER_FORWARD_S
    row = fm.measure(case, rec)
    row.how = " + ".join(_shift(f) for f in case.sim_faults)
    row.recovery = ("not exercised on vcan (operator does not acknowledge); "
                    + ("stayed in FAULT (FailSafe set) to the end" if row.ready_s is None else
                       f"left FAULT at {row.ready_s:.2f} s"))
    moving = [t for t, vs in fm.valve_cycles(rec) if fault_t - 0.1 <= t < fault_t
              and any(v is not None and v.spool_permille != 0 for v in vs)]
    row.extra["moving_before_fault"] = len(moving)
    RESULTS[key] = _row_dict(row)
    assert moving, (f"{key}: the CGD was not moving in the 100 ms before the fault; before it: gateway states "
                    f"{_state_changes(rec, fault_t)}, DM1s {_dm1s_between(rec, 0.0, fault_t)}, operator push at "
                    f"{forward:.3f} s, sim {summary.get('late_steps')} late steps")
    assert row.neutral_ms is not None, f"{key}: no neutral valve frame set after the fault"
    assert row.non_neutral == 0
    # In real time a reading rejected by the gate does not refresh the sensor's age, so after a jump or a burst
    # the sensor timeout (50 ms) races the fifth rejection (40 ms + bus jitter): the first DM1 may carry the
    # timeout of the same sensor alone, and the expected DTC must then follow within DTC_FOLLOW_S.
    later = _dtcs_until(rec, fault_t, fault_t + DTC_FOLLOW_S)
    for f in case.expect:
        first = (f.spn, f.fmi) in [tuple(d) for d in row.dm1]
        raced = _timeout_of_same_sensor(f) in [tuple(d) for d in row.dm1] and (f.spn, f.fmi) in later
        assert first or raced, (key, row.dm1_names, sorted(later))
    bound = (case.detect_s if case.detect_s is not None else case.detect_max_s) * 1e3
    row.extra["bound_ms"] = bound
    assert row.neutral_ms <= bound + 2 * 10.0 + 10.0, f"{key}: {row.neutral_ms} ms (real-time jitter allowed: 30 ms)"


def test_vcan_flood(vcan_channel, tmp_path):
    case = next(c for c in fm.cases() if c.key == "flood")
    # On the guest's one vCPU a Python reader of the flood would take the CPU from the processes under test: this
    # process records the gateway's and the sim's frames (kernel filters), candump (C) the flood's.
    rec_bus = Monitor(vcan_channel, source_addresses=(GATEWAY_SA, *SIM_SAS), rcvbuf=RECORDER_RCVBUF)
    dump_path = tmp_path / "flood.log"
    with open(dump_path, "wb") as out:
        dump = subprocess.Popen([need("candump"), "-L", "-r", str(RECORDER_RCVBUF),       # a stalled guest
                                 f"{vcan_channel},{fm.FLOOD_ID:08X}:1FFFFFFF"], stdout=out)  # must not drop any
    per_s = fm.BUS_BITRATE / fm.frame_bits(8)
    n = round(WINDOW_S * per_s)
    try:
        with _session(vcan_channel, rec=rec_bus) as (_, _, sim):
            _wait_for_motion(rec_bus)
            time.sleep(1.0)
            # cangen (C) paces the flood at the 250 kbit/s full-load rate; a Python sender would starve the sim
            subprocess.run([need("cangen"), vcan_channel, "-e", "-I", f"{fm.FLOOD_ID:08X}", "-L", "8", "-D",
                            "0000000000000000", "-g", f"{1e3 / per_s:.3f}", "-n", str(n)], check=True, timeout=30,
                           capture_output=True)
            sim.wait(timeout=SIM_DURATION_S + 20)
    finally:
        _stop(dump)
    frames = rec_bus.close()
    t0 = _sim_t0(frames)
    rec = _recorded(frames, t0)
    flood_t = [round(r.t - t0, 4) for r in read_candump(dump_path) if r.fid == fm.FLOOD_ID]
    assert len(flood_t) == n, f"candump saw {len(flood_t)} of the {n} flood frames"
    rec.frames = sorted(rec.frames + [(t, fm.FLOOD_ID, bytes(8), "x") for t in flood_t], key=lambda f: f[0])
    rec.fault_t_s = flood_t[0]
    t_end = flood_t[-1]
    cycles = fm.valve_cycles(rec)
    window = [t for t, _ in cycles if rec.fault_t_s <= t <= t_end]
    gaps = [b - a for a, b in zip(window, window[1:])]
    # the sim ends after SIM_DURATION_S and the gateway then rightly times out its inputs (whether its DM1 says so
    # before the test stops it is a race): only DTCs before the sim's last frame are the flood's
    sim_end = max(t for t, _, _, sender in rec.frames if sender == "sim")
    dm1 = fm.dm1_after(rec, rec.fault_t_s)
    dm1 = dm1 if dm1 is not None and dm1[0] <= sim_end else None
    row = fm.Row(case.key, case.fault, f"third process: id {fm.FLOOD_ID:#010x} DLC 8 at 250 kbit/s equivalent "
                 f"({per_s:.0f} frames/s) for {WINDOW_S:g} s", rec.fault_t_s, None, None,
                 [] if dm1 is None else dm1[1], [], "", case.detect, None, None)
    row.recovery = (f"no fault, no stop: {len(flood_t)} unknown frames on the bus; a valve frame set every cycle "
                    f"({len(window)} cycles, longest gap {max(gaps) * 1e3:.1f} ms)")
    row.extra.update(flood_frames=len(flood_t), sent=n, max_gap_s=max(gaps))
    RESULTS["flood"] = _row_dict(row)
    assert dm1 is None, dm1
    assert max(gaps) < 0.05


def test_vcan_gateway_killed(vcan_channel):
    case = next(c for c in fm.cases() if c.key == "gateway_killed")
    with _session(vcan_channel) as (rec_bus, gw, sim):
        _wait_for_motion(rec_bus)
        time.sleep(1.0)
        gw.send_signal(signal.SIGKILL)
        gw.wait(timeout=5)
        sim.wait(timeout=SIM_DURATION_S + 20)
        _, sim_out, _ = _stop(sim)
    frames = rec_bus.close()
    t0 = _sim_t0(frames)
    rec = _recorded(frames, t0)
    cycles = fm.valve_cycles(rec)
    last_t, last_vs = cycles[-1]
    # rods standing still: every sensor reading within 0.2 mm of the previous one for 50 ms
    rods: dict[int, list[tuple[float, float]]] = {}
    for t, i, d, s in rec.frames:
        v = DB.decode(i, d) if s == "sim" else None
        if isinstance(v, SensorFrame):
            rods.setdefault(int(v.cylinder), []).append((t, v.rod_m))
    def still_from(series):
        after = [(t, r) for t, r in series if t >= last_t]
        for k in range(1, len(after)):
            if all(abs(after[j][1] - after[j - 1][1]) < 0.0002 for j in range(k, min(k + 5, len(after)))):
                return after[k - 1][0]
        return None
    stops = [still_from(rods[c]) for c in sorted(rods)]
    summary = json.loads(sim_out.strip().splitlines()[-1]) if sim_out.strip() else {}
    moving = [v.spool_permille for v in last_vs if v is not None]
    stop_t = max(stops) if None not in stops else None
    neutral_ms = None if stop_t is None else round((stop_t - last_t) * 1e3, 1)
    row = fm.Row(case.key, case.fault, "SIGKILL of `gateway run` while moving", last_t, neutral_ms, 0, [], [],
                 f"valve controller timed out by itself (sim summary valve_timeouts = {summary.get('valve_timeouts')}); "
                 "rods still in the sensor frames", "setpoint timeout 100 ms + rod velocity lag", None, None)
    row.extra.update(spools_at_kill=moving, valve_timeouts=summary.get("valve_timeouts"))
    RESULTS["gateway_killed"] = _row_dict(row)
    assert any(moving), "not moving when killed"
    assert summary.get("valve_timeouts") and all(n >= 1 for n in summary["valve_timeouts"])
    assert neutral_ms is not None and neutral_ms < 400


def test_vcan_bad_config(vcan_channel, tmp_path):
    case = next(c for c in fm.cases() if c.key == "bad_config")
    bad = tmp_path / "bad.toml"
    bad.write_text(fm.BAD_CONFIG, encoding="utf-8")
    rec_bus = Monitor(vcan_channel, None, rcvbuf=RECORDER_RCVBUF)
    gw = _gateway(vcan_channel, "--config", str(bad))
    gw.wait(timeout=20)
    rc, _, err = _stop(gw)
    time.sleep(0.5)
    frames = rec_bus.close()
    line = err.strip().splitlines()[-1].replace(str(bad), "bad.toml") if err.strip() else ""
    row = fm.Row(case.key, case.fault, case.how, None, None, len(frames), [], [],
                 f"refused at start: exit {rc}, {len(frames)} frames on vcan0; stderr: `{line}`", case.detect, None, None)
    RESULTS["bad_config"] = _row_dict(row)
    assert rc == 2
    assert "safety.sensor_timeout_periods" in err
    assert frames == []
