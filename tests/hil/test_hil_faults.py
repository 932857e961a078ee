"""HIL: malformed frames injected with cansend/cangen mid-motion; the gateway goes neutral within one cycle.

Each case is its own session: `gateway run` + `python -m sim --scenario approach` on vcan0, candump
recording everything.  Once the valves move (seen by a python-can reader), a can-utils peer injects the
frame(s); candump's kernel timestamps then give the time from the injected frame to the first valve
setpoints with SpoolCommand 0 (and FailSafe) and to the first DM1 carrying the fault's SPN/FMI.

Single bad frames (wrong length, out-of-range value, joystick 1022/1023) fault at once.  Checksum and
counter errors are counted (up/down counter, threshold 5, gateway/safety.py), so those cases send a burst of
8 frames with `cangen -n 8 -g 0` and the time is also given from the 5th (the threshold) frame.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import pytest

from helpers import (
    ID_BJM1, ID_BOOM, ID_VALVES, GATEWAY_IDS, Monitor, dm1_dtcs_after, failsafe, finish, moving, need,
    read_candump, run_tool, start_pair, valve_sets,
)

pytestmark = pytest.mark.hil

THRESHOLD = 5
"""gateway.safety.Limits.integrity_fault_threshold: bad frames that raise a checksum/counter fault."""
BURST = 8
"""More than the threshold: a good sensor frame that lands inside the burst counts one down."""


@dataclass(frozen=True)
class Case:
    name: str
    fid: int
    fault: str
    """gateway.safety.Fault member the DM1 must carry."""
    burst: bool = False


CASES = [
    Case("wrong_length", ID_BOOM, "WRONG_LENGTH_BOOM"),
    Case("bad_checksum", ID_BOOM, "CHECKSUM_BOOM", burst=True),
    Case("replayed_counter", ID_BOOM, "COUNTER_BOOM", burst=True),
    Case("out_of_range_rod", ID_BOOM, "OUT_OF_RANGE_BOOM"),
    Case("out_of_range_joystick", ID_BJM1, "OUT_OF_RANGE_JOYSTICK"),
    Case("joystick_error_1022", ID_BJM1, "JOYSTICK_ERROR"),
    Case("joystick_not_available_1023", ID_BJM1, "JOYSTICK_NOT_AVAILABLE"),
]


def _payload(case: Case, live_boom: bytes) -> bytes:
    """The injected data, checked against the gateway's own decoder so the case injects what it says."""
    from gateway.codec import GatewayDatabase, Rejected, RejectReason, frame_crc

    db = GatewayDatabase()
    if case.name == "wrong_length":
        data = live_boom[:7]
        want = RejectReason.WRONG_LENGTH
    elif case.name == "bad_checksum":
        data = live_boom[:7] + bytes([live_boom[7] ^ 0x5A])
        want = RejectReason.BAD_CHECKSUM
    elif case.name == "replayed_counter":
        return live_boom  # a real frame from the bus, sent again: its counter repeats
    elif case.name == "out_of_range_rod":
        d = bytearray(live_boom)
        d[0:2] = (40000).to_bytes(2, "little")  # 2000 mm, the range is 0..1500 mm
        d[7] = frame_crc(0xFF10, bytes(d))
        data, want = bytes(d), RejectReason.OUT_OF_RANGE
    else:
        raw = {"out_of_range_joystick": 1010, "joystick_error_1022": 1022, "joystick_not_available_1023": 1023}
        data = db.encode_joystick(0.0, 0.0, buttons={1: 1}, x_raw_override=raw[case.name],
                                  y_raw_override=raw[case.name]).data
        decoded = db.decode(case.fid, data)
        assert not decoded.valid, decoded
        return data
    decoded = db.decode(case.fid, data)
    assert isinstance(decoded, Rejected) and decoded.reason is want, decoded
    return data


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_injected_frame_goes_neutral_within_one_cycle(case, bench, figures):
    from gateway.safety import Fault

    fault = Fault[case.fault]
    dump = bench.candump()
    bench.monitor = Monitor(bench.channel, ids=(*GATEWAY_IDS, ID_BOOM))
    gw, sim = start_pair(bench, "approach", sim_duration_s=60.0)
    bench.monitor.wait_for("the valves to move", moving, 25.0, bench)
    time.sleep(1.0)  # well into the motion
    live = [d for _, fid, d in bench.monitor.snapshot() if fid == ID_BOOM][-1]
    bench.stop_monitor()
    data = _payload(case, live)
    t_cmd = time.time()
    frame = f"{case.fid:08X}#{data.hex().upper()}"
    if case.burst:
        run_tool([need("cangen"), bench.channel, "-e", "-I", f"{case.fid:08X}", "-L", str(len(data)),
                  "-D", data.hex().upper(), "-n", str(BURST), "-g", "0"])
    else:
        run_tool([need("cansend"), bench.channel, frame])
    time.sleep(0.6)  # the DM1, and a BAM if the DM1 needs one (TP.DT 50 ms apart)
    finish(bench, sim, gw, dump)

    recs = read_candump(dump.out_path)
    injected = [r for r in recs if r.t >= t_cmd - 0.05 and r.fid == case.fid and r.data == data]
    diag = f"case {case.name}: injected {frame}\n{bench.describe()}"
    assert injected, f"candump did not see the injected frame\n{diag}"
    t_inj = injected[0].t
    trigger = injected[THRESHOLD - 1] if case.burst else injected[0]
    sets = valve_sets(recs)
    before = [s for s in sets if s[0] < t_inj]
    assert before and any(before[-1][1]), f"the valves were not moving when the frame was injected: " \
                                          f"{before[-3:]}\n{diag}"
    after = [s for s in sets if s[0] >= trigger.t]
    first_neutral = next((i for i, s in enumerate(after) if s[1] == (0, 0, 0)), None)
    assert first_neutral is not None, f"no neutral setpoints after the injection: {after[:5]}\n{diag}"
    t_neutral = after[first_neutral][0]
    neutral_frames = [r for r in recs if r.fid in ID_VALVES and r.t >= t_neutral][:3]
    dm1s = dm1_dtcs_after(recs, trigger.t)
    hit = next(((t, d) for t, d in dm1s if (fault.spn, fault.fmi) in d), None)
    res = {
        "fault": f"{fault.name} SPN {fault.spn} FMI {fault.fmi}", "injected": frame,
        "frames_injected": len(injected),
        "moving_setpoint_sets_after_trigger": first_neutral,
        "to_neutral_ms": round((t_neutral - trigger.t) * 1000, 2),
        "to_neutral_from_first_injected_ms": round((t_neutral - t_inj) * 1000, 2),
        "to_dm1_ms": None if hit is None else round((hit[0] - trigger.t) * 1000, 2),
        "dm1_dtcs": None if hit is None else hit[1], "first_dm1_after": dm1s[:1],
    }
    figures(res, key=f"fault:{case.name}")
    diag = f"{json.dumps(res)}\n{diag}"
    # within one cycle: the cycle that had already read its inputs may still send its moving command; the next
    # one sends neutral
    assert first_neutral <= 1, f"moving setpoints kept going after the bad frame\n{diag}"
    assert all(failsafe(r.data) for r in neutral_frames), f"neutral without FailSafe: {neutral_frames}\n{diag}"
    assert hit is not None, f"no DM1 with SPN {fault.spn} FMI {fault.fmi} after the injection\n{diag}"
    assert dm1s[0][0] == hit[0], f"the first DM1 after the fault does not carry it: {dm1s[:2]}\n{diag}"
