"""HIL: the gateway process dies (SIGKILL) or hangs (SIGSTOP) mid-motion; the valves go neutral by themselves.

deploy/VALVE_CONTRACT.md rule 1: a valve section with no valid setpoint for 100 ms goes neutral.  The
simulated valve controller implements it; these tests measure, on its trace, the time from the kill (or the
stop) and from the last setpoint on the bus to its valves running neutral, and show that nothing the
gateway left in the kernel (BCM tasks) keeps a command going: on SIGKILL the BCM socket closes with the
process; on SIGSTOP the valve setpoints stop at once (they are not BCM tasks) and the BCM-sent status
stops after its lease (runtime.BCM_LEASE_PERIODS frames).
"""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest

from helpers import (
    GATEWAY_IDS, ID_BJM1, ID_STATUS, ID_VALVES, finish, moving, read_candump, sim_summary, start_pair, valve_sets,
)

pytestmark = pytest.mark.hil

VALVE_TIMEOUT_S = 0.100
TRACE_ROW_S = 0.010
SIM_STEP_SLACK_S = 0.010
MOTION_S = 2.0
"""How long after the valves start moving the gateway is killed: well into the motion."""


def _sim_to_realtime(recs, summary) -> float:
    """Offset (s) from the sim's clock to CLOCK_REALTIME: the operator's 'forward' phase starts in the same sim
    step that sends the first BJM1 with the Y axis forward, whose kernel timestamp candump has."""
    from gateway.codec import GatewayDatabase, JoystickFrame

    db = GatewayDatabase()
    for r in recs:
        if r.fid == ID_BJM1:
            d = db.decode(r.fid, r.data)
            if isinstance(d, JoystickFrame) and d.valid and d.y > 0:
                return r.t - summary["phase_times"]["forward"]
    raise AssertionError("no BJM1 frame with the Y axis forward on the bus")


def _session(bench, how: int):
    from gateway.runtime import BCM_LEASE_PERIODS

    dump = bench.candump()
    gw, sim = start_pair(bench, "approach", sim_duration_s=60.0)
    bench.monitor.wait_for("the valves to move", moving, 25.0, bench)
    bench.stop_monitor()
    time.sleep(MOTION_S)
    t_sig = time.time()
    os.kill(gw.pid, how)
    time.sleep(1.0)
    if how == signal.SIGSTOP:
        os.kill(gw.pid, signal.SIGKILL)  # never SIGCONT: it would resume with a stale command
    gw.wait(10)
    finish(bench, sim, dump)
    recs = read_candump(dump.out_path)
    summary = sim_summary(sim)
    tr = np.load(bench.workdir / "sim.npz")
    offset = _sim_to_realtime(recs, summary)
    t_rt = tr["t_s"] + offset
    spools = tr["spool_permille"].reshape(-1, 3)
    vel = tr["velocity_m_s"].reshape(-1, 3)
    sets = valve_sets(recs)
    last_set = [s for s in sets if s[0] <= t_sig + 1.0][-1]
    moving_before = [s for s in sets if s[0] < t_sig][-1]
    after = np.flatnonzero(t_rt > t_sig)
    assert after.size, f"the sim's trace ends before the signal\n{bench.describe()}"
    i_run = [i for i in after if np.any(spools[i] != 0)]
    i_neutral = next((i for i in after if not np.any(spools[i] != 0) and t_rt[i] > last_set[0]), None)
    i_still = next((i for i in after if np.all(np.abs(vel[i]) < 0.001) and t_rt[i] > last_set[0]), None)
    gw_after = [r for r in recs if r.fid in GATEWAY_IDS and r.t > t_sig]
    status_after = [r for r in gw_after if r.fid == ID_STATUS]
    valves_after = [r for r in gw_after if r.fid in ID_VALVES]
    res = {
        "moving_command_before_signal": moving_before[1],
        "last_setpoint_after_signal_ms": round((last_set[0] - t_sig) * 1000, 2),
        "valve_frames_after_signal": len(valves_after),
        "status_frames_after_signal": len(status_after),
        "status_after_signal_ms": [round((r.t - t_sig) * 1000, 1) for r in status_after],
        "gateway_frames_after_signal": len(gw_after),
        "sim_valve_timeouts": summary["valve_timeouts"],
        "sim_clock_offset_check_ms": None,
    }
    if i_neutral is not None:
        res["to_neutral_from_signal_ms"] = round((t_rt[i_neutral] - t_sig) * 1000, 1)
        res["to_neutral_from_last_setpoint_ms"] = round((t_rt[i_neutral] - last_set[0]) * 1000, 1)
        res["sim_still_running_spool_rows_after_last_setpoint"] = len([i for i in i_run if t_rt[i] > last_set[0]])
    if i_still is not None:
        res["rods_stopped_from_signal_ms"] = round((t_rt[i_still] - t_sig) * 1000, 1)
    diag = f"{json.dumps(res, default=str)}\n{bench.describe()}"
    assert any(moving_before[1]), f"the gateway was not commanding motion when signalled\n{diag}"
    assert i_neutral is not None, f"the sim's valves never went neutral after the signal\n{diag}"
    assert all(n >= 1 for n in summary["valve_timeouts"]), f"a section did not time out by itself\n{diag}"
    t_from_last = t_rt[i_neutral] - last_set[0]
    assert VALVE_TIMEOUT_S - TRACE_ROW_S <= t_from_last <= VALVE_TIMEOUT_S + TRACE_ROW_S + SIM_STEP_SLACK_S + 0.02, \
        f"neutral {t_from_last * 1000:.1f} ms after the last setpoint, not by the 100 ms timeout\n{diag}"
    # one cycle in flight at most once the process is stopped or gone
    assert last_set[0] - t_sig <= 0.050, f"setpoints kept coming after the signal\n{diag}"
    return res, BCM_LEASE_PERIODS


def test_sigkill_mid_motion_valves_time_out(bench, figures):
    res, _ = _session(bench, signal.SIGKILL)
    figures(res, key="kill:SIGKILL")
    assert res["status_frames_after_signal"] <= 1, f"BCM kept sending after the process died: {res}"


def test_sigstop_mid_motion_bcm_lease_runs_out(bench, figures):
    """A hung-but-alive gateway: its BCM status tasks must not announce a stale state for ever."""
    res, lease = _session(bench, signal.SIGSTOP)
    figures(res, key="hang:SIGSTOP")
    assert res["valve_frames_after_signal"] <= 3, f"valve setpoints after the process stopped: {res}"
    assert res["status_frames_after_signal"] <= lease, f"status frames beyond the BCM lease of {lease}: {res}"
