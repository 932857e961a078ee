"""The fault matrix on the vcan bench: `gateway run` and `python -m sim` as separate processes on SocketCAN.

Not part of `make test` yet (marker hil_matrix): its start-up timing in the one-vCPU guest is not settled (the
CGD is often not moving yet when the fault is injected). Run it by hand:

    deploy/hil/run-in-guest -- .venv/bin/python -m pytest -m hil_matrix tests/hil/test_hil_fault_matrix.py -q
    .venv/bin/python -m gateway.faultmatrix --merge-vcan out/fault_matrix_vcan.json

Each case starts `gateway run --interface socketcan --channel vcan0`, then `python -m sim --scenario approach
--fault ...` with the fault at SIM_FAULT_AT_S of the sim's clock (the CGD is moving by then), and records every
frame in this process (python-can socketcan, kernel timestamps, large receive buffer). The figures are measured
from the frames with the same code as the virtual bus (gateway.faultmatrix.measure). The fault's first frame is
taken on the sim's clock: the sim's first frame on the bus is its t = 0.

Not on vcan: the operator's recovery (python -m sim plays the ApproachOperator, which never acknowledges a
fault), enable released and stick deflected at start-up (they need a scripted operator on the joystick).
The gateway-killed case is a real SIGKILL; time to neutral there is from the last setpoint frame to the rods
standing still in the sensor frames (the sim's valve timeout 100 ms plus the rods' velocity lag), and the sim's
own summary reports the setpoint timeouts.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from gateway import faultmatrix as fm
from gateway.codec import GatewayDatabase, SensorFrame

pytestmark = [pytest.mark.hil, pytest.mark.hil_matrix]

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "out" / "fault_matrix_vcan.json"
SIM_FAULT_AT_S = 3.0
WINDOW_S = 0.3
SIM_DURATION_S = 5.0
GATEWAY_SA = 0x2A
DB = GatewayDatabase()
VCAN_CASES = ("joystick_timeout", "joystick_1022", "joystick_1023", "sensor_timeout", "sensor_stuck", "sensor_jump",
              "sensor_noise", "checksum", "counter_repeat", "counter_skip", "out_of_range_sensor",
              "out_of_range_joystick", "wrong_length")
RESULTS: dict[str, dict] = {}


class Recorder:
    """Every frame on the channel, in a thread, with its kernel timestamp."""

    def __init__(self, channel: str) -> None:
        import can

        self.bus = can.Bus(interface="socketcan", channel=channel, ignore_config=True)
        self.bus.socket.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), 16 * 1024 * 1024)
        self.frames: list[tuple[float, int, bytes]] = []
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            m = self.bus.recv(timeout=0.05)
            if m is not None and m.is_extended_id and not m.is_error_frame:
                self.frames.append((m.timestamp, m.arbitration_id, bytes(m.data)))

    def close(self) -> list[tuple[float, int, bytes]]:
        self._stop = True
        self._thread.join(2.0)
        self.bus.shutdown()
        return self.frames


def _gateway(channel: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "gateway", "run", "--interface", "socketcan", "--channel", channel,
                             "--quiet", *extra], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _sim(channel: str, faults: tuple[str, ...]) -> subprocess.Popen:
    args = [sys.executable, "-m", "sim", "--interface", "socketcan", "--channel", channel, "--scenario", "approach",
            "--duration", str(SIM_DURATION_S)]
    for f in faults:
        args += ["--fault", f]
    return subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _shift(spec: str) -> str:
    """The virtual case's fault spec moved to SIM_FAULT_AT_S on the sim's clock."""
    kind, target, _, _, *rest = spec.split(":")
    return ":".join([kind, target, f"{SIM_FAULT_AT_S:g}", f"{SIM_FAULT_AT_S + WINDOW_S:g}", *rest])


def _recorded(frames: list[tuple[float, int, bytes]], t0: float) -> fm.Recorded:
    rec = fm.Recorded()
    rec.frames = [(round(t - t0, 4), i, d, "gw" if (i & 0xFF) == GATEWAY_SA else "sim") for t, i, d in frames]
    return rec


def _sim_t0(frames: list[tuple[float, int, bytes]]) -> float:
    return next(t for t, i, _ in frames if (i & 0xFF) != GATEWAY_SA)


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
                f"fault at {SIM_FAULT_AT_S:g} s of the sim's clock for {WINDOW_S:g} s; frames recorded with kernel "
                "timestamps. Recovery by the operator is not exercised here (python -m sim's ApproachOperator never "
                "acknowledges a fault); enable release and stick deflected at start-up need a scripted operator "
                "and are covered on the virtual bus only.")
        OUT.write_text(json.dumps({"note": note, "rows": rows}, indent=1, default=str), encoding="utf-8")


@pytest.mark.parametrize("key", VCAN_CASES)
def test_vcan_fault(vcan_channel, key):
    case = next(c for c in fm.cases() if c.key == key)
    rec_bus = Recorder(vcan_channel)
    gw = _gateway(vcan_channel)
    time.sleep(1.0)
    sim = _sim(vcan_channel, tuple(_shift(f) for f in case.sim_faults))
    try:
        sim.wait(timeout=SIM_DURATION_S + 20)
    finally:
        _stop(sim)
        _stop(gw)
    frames = rec_bus.close()
    t0 = _sim_t0(frames)
    rec = _recorded(frames, t0)
    rec.fault_t_s = SIM_FAULT_AT_S
    row = fm.measure(case, rec)
    row.recovery = ("not exercised on vcan (operator does not acknowledge); "
                    + ("stayed in FAULT (FailSafe set) to the end" if row.ready_s is None else
                       f"left FAULT at {row.ready_s:.2f} s"))
    moving = [t for t, vs in fm.valve_cycles(rec) if SIM_FAULT_AT_S - 0.1 <= t < SIM_FAULT_AT_S
              and any(v is not None and v.spool_permille != 0 for v in vs)]
    row.extra["moving_before_fault"] = len(moving)
    RESULTS[key] = _row_dict(row)
    assert moving, f"{key}: the CGD was not moving in the 100 ms before the fault (bench too slow?)"
    assert row.neutral_ms is not None, f"{key}: no neutral valve frame set after the fault"
    assert row.non_neutral == 0
    for f in case.expect:
        assert (f.spn, f.fmi) in [tuple(d) for d in row.dm1], (key, row.dm1_names)
    bound = (case.detect_s if case.detect_s is not None else case.detect_max_s) * 1e3
    row.extra["bound_ms"] = bound
    assert row.neutral_ms <= bound + 2 * 10.0 + 10.0, f"{key}: {row.neutral_ms} ms (real-time jitter allowed: 30 ms)"


def test_vcan_flood(vcan_channel):
    import can

    case = next(c for c in fm.cases() if c.key == "flood")
    rec_bus = Recorder(vcan_channel)
    gw = _gateway(vcan_channel)
    time.sleep(1.0)
    sim = _sim(vcan_channel, ())
    flood = can.Bus(interface="socketcan", channel=vcan_channel, ignore_config=True)
    sent = 0
    try:
        time.sleep(SIM_FAULT_AT_S)
        start = time.monotonic()
        per_s = fm.BUS_BITRATE / fm.frame_bits(8)
        while (el := time.monotonic() - start) < WINDOW_S:
            while sent < el * per_s:
                try:
                    flood.send(can.Message(arbitration_id=fm.FLOOD_ID, data=bytes(8), is_extended_id=True), timeout=0.01)
                    sent += 1
                except can.CanError:
                    break
            time.sleep(0.0005)
        sim.wait(timeout=SIM_DURATION_S + 20)
    finally:
        flood.shutdown()
        _stop(sim)
        _stop(gw)
    frames = rec_bus.close()
    t0 = _sim_t0(frames)
    rec = _recorded(frames, t0)
    for k, (t, i, d, s) in enumerate(rec.frames):
        if i == fm.FLOOD_ID:
            rec.frames[k] = (t, i, d, "x")
    flood_t = [t for t, i, _, _ in rec.frames if i == fm.FLOOD_ID]
    rec.fault_t_s = flood_t[0]
    t_end = flood_t[-1]
    cycles = fm.valve_cycles(rec)
    window = [t for t, _ in cycles if rec.fault_t_s <= t <= t_end]
    gaps = [b - a for a, b in zip(window, window[1:])]
    dm1 = fm.dm1_after(rec, rec.fault_t_s)
    row = fm.Row(case.key, case.fault, f"third process: id {fm.FLOOD_ID:#010x} DLC 8 at 250 kbit/s equivalent "
                 f"({per_s:.0f} frames/s) for {WINDOW_S:g} s", rec.fault_t_s, None, None,
                 [] if dm1 is None else dm1[1], [], "", case.detect, None, None)
    row.recovery = (f"no fault, no stop: {len(flood_t)} unknown frames on the bus; a valve frame set every cycle "
                    f"({len(window)} cycles, longest gap {max(gaps) * 1e3:.1f} ms)")
    row.extra.update(flood_frames=len(flood_t), sent=sent, max_gap_s=max(gaps))
    RESULTS["flood"] = _row_dict(row)
    assert dm1 is None, dm1
    assert max(gaps) < 0.05


def test_vcan_gateway_killed(vcan_channel):
    case = next(c for c in fm.cases() if c.key == "gateway_killed")
    rec_bus = Recorder(vcan_channel)
    gw = _gateway(vcan_channel)
    time.sleep(1.0)
    sim = _sim(vcan_channel, ())
    try:
        time.sleep(SIM_FAULT_AT_S)
        gw.send_signal(signal.SIGKILL)
        gw.wait(timeout=5)
        sim_rc, sim_out, _ = _stop(sim) if sim.wait(timeout=SIM_DURATION_S + 20) is None else _stop(sim)
    finally:
        _stop(sim)
        _stop(gw)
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
    rec_bus = Recorder(vcan_channel)
    gw = _gateway(vcan_channel, "--config", str(bad))
    rc, _, err = _stop(gw) if gw.wait(timeout=20) is not None else _stop(gw)
    time.sleep(0.5)
    frames = rec_bus.close()
    line = err.strip().splitlines()[-1].replace(str(bad), "bad.toml") if err.strip() else ""
    row = fm.Row(case.key, case.fault, case.how, None, None, len(frames), [], [],
                 f"refused at start: exit {rc}, {len(frames)} frames on vcan0; stderr: `{line}`", case.detect, None, None)
    RESULTS["bad_config"] = _row_dict(row)
    assert rc == 2
    assert "safety.sensor_timeout_s" in err
    assert frames == []
