"""HIL: the closed-loop approach with the gateway and the simulated machine as separate processes on vcan0.

One session (module fixture): candump records the bus, `gateway run` logs its own frames, `python -m sim
--scenario approach` drives the joystick and the machine and writes its trace.  Then:

* the approach checks of the virtual-bus bench: the CGD reaches 8.0 m within 10 mm and never beyond, the
  vertical deviation stays small, the approach time is within 10 % of the S-curve prediction;
* `cantools decode` reads candump's record back, and the gateway's Tx frames in its own log match the bus
  frame for frame (id + data, in order);
* the periods of the loop-sent valve setpoints and of the BCM-sent status/counters/DM1 hold.
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from helpers import (
    CYCLE_S, DBC, GATEWAY_IDS, ID_BJM1, ID_COUNTERS, ID_DM1, ID_STATUS, ID_TP_CM, ID_TP_DT, ID_VALVES, PYTHON,
    Bench, Spinner, Timer, finish, gateway_loop_figures, idle_rate, periods_ms, read_candump, read_gateway_log,
    sim_summary, start_pair, valve_sets, wait_stderr,
)

pytestmark = pytest.mark.hil

MAX_REACH_M = 8.0
ARRIVE_TOL_M = 0.010
VERTICAL_DEV_MAX_M = 0.020
"""The virtual-bus bench gives 6.9 mm; 20 mm leaves room for the real-time jitter of two processes."""
APPROACH_TOL = 0.10
SESSION_TIMEOUT_S = 90.0
BCM_TOL_MS = 0.5
BCM_MIN_SHARE = 0.99
"""At least this share of the BCM-sent periods within BCM_TOL_MS of nominal."""


@pytest.fixture(scope="module")
def approach(vcan_channel, tmp_path_factory):
    """Run the session once; yield what the tests look at."""
    workdir = tmp_path_factory.mktemp("approach")
    bench = Bench(workdir, vcan_channel)
    timer = Timer()
    try:
        dump = bench.candump()
        idle = idle_rate(workdir)
        gw, sim = start_pair(bench, "approach", sim_duration_s=60.0)
        bench.stop_monitor()
        wait_stderr(sim, "op=forward", SESSION_TIMEOUT_S, bench)
        spinner = Spinner(workdir)
        wait_stderr(sim, "op=done", SESSION_TIMEOUT_S, bench)
        free = spinner.stop() / idle
        finish(bench, sim, gw)
        finish(bench, dump)
        assert gw.popen.returncode == 0, f"gateway exited {gw.popen.returncode}\n{bench.describe()}"
        assert sim.popen.returncode == 0, f"sim exited {sim.popen.returncode}\n{bench.describe()}"
        tx, rx = read_gateway_log(workdir / "gateway.log")
        yield {
            "bench": bench, "workdir": workdir, "wall_s": timer.elapsed(),
            "summary": sim_summary(sim), "trace": dict(np.load(workdir / "sim.npz")),
            "loop": gateway_loop_figures(gw), "dump": read_candump(dump.out_path), "tx": tx, "rx": rx,
            "dump_path": dump.out_path, "vcpu_free": free, "gateway_stderr": gw.stderr(),
        }
    finally:
        bench.close()


def test_approach_reaches_max_reach_on_time(approach, figures):
    from verification.bench import predicted_approach_s
    from gateway.config import GatewayConfig
    from gateway.kinematics import load_machine

    machine = load_machine()
    summary, tr = approach["summary"], approach["trace"]
    t, x, y = tr["t_s"], tr["cgd_x_m"], tr["cgd_y_m"]
    start = summary["phase_times"].get("forward")
    arrive_idx = np.flatnonzero(x >= MAX_REACH_M - ARRIVE_TOL_M)
    predicted = predicted_approach_s(machine, GatewayConfig())
    peak = float(np.max(x))
    result = {
        "predicted_s": round(predicted, 3), "peak_reach_m": round(peak, 4),
        "session_wall_s": approach["wall_s"], "gateway_loop": approach["loop"],
        "sim_late_steps": summary["late_steps"], "sim_missed_sensor_ticks": summary["stats"]["missed_sensor_ticks"],
        "sim_valve_timeouts": summary["valve_timeouts"], "final_gateway_state": summary["gateway_state"],
        "bench_vcpu_share": round(1.0 - approach["vcpu_free"], 3),
    }
    diag = f"{json.dumps(result)}\n{approach['bench'].describe()}"
    assert start is not None, f"the operator never pushed forward\n{diag}"
    assert arrive_idx.size, f"the CGD never reached {MAX_REACH_M - ARRIVE_TOL_M} m (peak {peak:.4f} m)\n{diag}"
    t_arrive = float(t[arrive_idx[0]])
    seg = (t >= start) & (t <= t_arrive)
    dev = y[seg] - machine.approach.height_m
    result.update(approach_time_s=round(t_arrive - start, 3),
                  approach_vs_predicted=round((t_arrive - start) / predicted, 4),
                  vertical_dev_max_m=round(float(np.max(np.abs(dev))), 4),
                  vertical_dev_rms_m=round(float(np.sqrt(np.mean(dev * dev))), 4))
    figures(result)
    diag = f"{json.dumps(result)}\n{approach['bench'].describe()}"
    assert peak <= MAX_REACH_M, f"the CGD went beyond {MAX_REACH_M} m: {peak:.4f} m\n{diag}"
    assert result["vertical_dev_max_m"] <= VERTICAL_DEV_MAX_M, f"vertical deviation too large\n{diag}"
    assert abs(result["approach_vs_predicted"] - 1.0) <= APPROACH_TOL, f"approach time off the S-curve\n{diag}"
    assert summary["valve_timeouts"] == [0, 0, 0], f"the sim's valves timed out in a normal run\n{diag}"
    assert summary["operator_phase"] == "done", diag


def _cantools_decode(lines: list[str]) -> list[tuple[str, str]]:
    """Pipe candump lines through `python -m cantools decode --single-line DBC`: [(frame, decoded)]."""
    try:
        r = subprocess.run([PYTHON, "-m", "cantools", "decode", "--single-line", str(DBC)], input="\n".join(lines),
                           capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired:
        raise AssertionError("cantools decode did not finish in 300 s") from None
    assert r.returncode == 0, f"cantools decode exited {r.returncode}: {r.stderr[-2000:]}"
    out = []
    for line in r.stdout.splitlines():
        frame, sep, decoded = line.partition(" :: ")
        if sep:
            out.append((frame.strip(), decoded.strip()))
    return out


def test_candump_and_cantools_match_gateway_log(approach, figures):
    dump, tx = approach["dump"], approach["tx"]
    gw_ids = set(GATEWAY_IDS)
    bus_tx = [r for r in dump if r.ext and r.fid in gw_ids]
    decoded = _cantools_decode([r.line for r in bus_tx])
    assert len(decoded) == len(bus_tx), f"cantools decoded {len(decoded)} of {len(bus_tx)} lines"
    unknown = [d for d in decoded if d[1].startswith("Unknown")]
    assert not unknown, f"frames the DBC does not know: {unknown[:5]}"
    names = {}
    for (frame, text), r in zip(decoded, bus_tx):
        ident, _, data = frame.split()[2].partition("#")
        assert (int(ident, 16), bytes.fromhex(data)) == (r.fid, r.data), (frame, r)
        names[text.split("(")[0]] = names.get(text.split("(")[0], 0) + 1

    # the last frames are the shutdown's neutral frames (gateway/cli.py sends them after the loop and logs them)
    tail = bus_tx[-3:]
    assert [r.fid for r in tail] == list(ID_VALVES) and all(int.from_bytes(r.data[:2], "little") == 0
                                                           for r in tail), tail
    mismatches = {}
    per_id = {}
    for fid in sorted(gw_ids):
        logged = [r.data for r in tx if r.fid == fid]
        seen = [r.data for r in bus_tx if r.fid == fid]
        per_id[f"{fid:08X}"] = {"log": len(logged), "bus": len(seen)}
        # the last BCM frame may be sent after the loop's last drain (its echo is never read): at most one
        extra = len(seen) - len(logged)
        if logged != seen[:len(logged)] or not 0 <= extra <= (1 if fid in (ID_STATUS, ID_COUNTERS, ID_DM1) else 0):
            first = next((i for i, (a, b) in enumerate(zip(logged, seen)) if a != b), min(len(logged), len(seen)))
            mismatches[f"{fid:08X}"] = {"log": len(logged), "bus": len(seen), "first_difference": first}
    loop_ids = set(ID_VALVES) | {ID_TP_CM, ID_TP_DT}
    order_log = [(r.fid, r.data) for r in tx if r.fid in loop_ids]
    order_bus = [(r.fid, r.data) for r in bus_tx if r.fid in loop_ids]
    figures({"frames_on_bus_from_gateway": len(bus_tx), "frames_in_gateway_log_tx": len(tx),
             "frames_in_gateway_log_rx": len(approach["rx"]), "cantools_decoded": names, "per_id": per_id,
             "loop_sent_global_order_equal": order_log == order_bus, "mismatches": mismatches})
    assert not mismatches, f"gateway log and candump differ: {mismatches}"
    assert order_log == order_bus, "the loop-sent frames are in a different order on the bus than in the log"


def _longest_gaps(dump: list, gw: list, n: int = 3) -> list[dict[str, float]]:
    """The longest gaps between the gateway's boom setpoints (ms), and when each began, in seconds from the
    sim's first joystick frame (negative: before the sim was up): a stall there is start-up, not motion."""
    sim_t0 = next((r.t for r in dump if r.fid == ID_BJM1), gw[0].t)
    ts = [r.t for r in gw if r.fid == ID_VALVES[0]]
    gaps = sorted(((b - a, a) for a, b in zip(ts, ts[1:])), reverse=True)[:n]
    return [{"gap_ms": round(g * 1e3, 1), "at_s": round(a - sim_t0, 2)} for g, a in gaps]


def test_periods_hold(approach, figures):
    """Valve setpoints (sent by the loop) every 10 ms; status/counters/DM1 (kernel BCM) at exact periods."""
    dump = approach["dump"]
    gw = [r for r in dump if r.ext and r.fid in ID_VALVES]
    t0, t1 = gw[0].t + 1.0, gw[-1].t - 0.5  # steady state: not the start-up, not the shutdown
    valve = periods_ms(dump, ID_VALVES[0], t0, t1)
    status = periods_ms(dump, ID_STATUS, t0, t1)
    counters = periods_ms(dump, ID_COUNTERS, t0, t1)
    dm1 = periods_ms(dump, ID_DM1, t0, t1)
    sets = [s for s in valve_sets(dump) if t0 <= s[0] <= t1]
    span = sets[-1][0] - sets[0][0]
    res = {"valve_boom_ms": valve, "status_ms_bcm": status, "counters_ms_bcm": counters, "dm1_ms_bcm": dm1,
           "valve_sets_per_s": round((len(sets) - 1) / span, 2), "gateway_loop": approach["loop"],
           "longest_setpoint_gaps": _longest_gaps(dump, gw),
           "bus_frames_per_s": round(len(dump) / (dump[-1].t - dump[0].t), 1)}
    # The kernel's timer holds the period to a few µs; a loop-sent frame (sd 0.3-1 ms) would miss this often.
    # The share, not the max: now and then the one-vCPU guest as a whole stalls for tens of ms (seen once: a
    # 131 ms status period), which delays the guest kernel's timer too; the BCM keeps its phase after it.
    nominal = {"status": (ID_STATUS, status, 100.0), "counters": (ID_COUNTERS, counters, 1000.0)}
    for name, (fid, _, period) in nominal.items():
        ts = [r.t for r in dump if r.fid == fid and t0 <= r.t <= t1]
        res[f"{name}_within_{BCM_TOL_MS:g}ms"] = round(
            sum(abs((b - a) * 1000.0 - period) <= BCM_TOL_MS for a, b in zip(ts, ts[1:])) / (len(ts) - 1), 4)
    figures(res)
    assert abs(valve["mean"] - CYCLE_S * 1000) <= 0.5, res
    for name, (_, p, period) in nominal.items():
        assert abs(p["mean"] - period) <= 0.5, (name, res)
        share = res[f"{name}_within_{BCM_TOL_MS:g}ms"]
        assert share >= BCM_MIN_SHARE, (f"{name}: only {share:.1%} of the kernel-timed periods within "
                                        f"{BCM_TOL_MS} ms of {period} ms", res)


def test_gateway_run_checked_the_link_on_socketcan(approach, vcan_channel):
    """The bring-up check (gateway.link) ran on the real SocketCAN interface: a vcan has no bit timing, or the
    guest has no `ip` to ask; either way it said so and went on."""
    err = approach["gateway_stderr"]
    assert f"CAN link {vcan_channel}:" in err, err[-2000:]
    assert "without bit timing" in err or "not checked" in err, err[-2000:]
