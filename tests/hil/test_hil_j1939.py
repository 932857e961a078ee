"""HIL: the gateway as a J1939 node, with the guest kernel's own J1939 stack (CAN_J1939 sockets) as the peer.

The peer is not our code: the kernel builds the Request frames, answers the gateway's RTS with CTS and
EndOfMsgAck, and reassembles its BAM and RTS/CTS transfers (each request from a fresh socket, so nothing queued
before it passes for its answer); the contested claims are sent by kernel J1939 sockets bound with their NAMEs
at 0x2A. What is checked: the address claim before any other frame, each Request answered or NACKed,
DM2 / DM3 / DM11 acknowledged, a contest won (the gateway defends, the machine keeps moving) and lost (Cannot
Claim, then silence from 0x2A, the valves neutral by their own timeout).
"""

from __future__ import annotations

import signal
import socket
import time

import pytest

from gateway.j1939 import parse_dm1
from gateway.safety import Fault
from helpers import (
    GATEWAY_SA, finish, moving, read_candump, sim_summary, start_pair, valve_sets,
)

pytestmark = pytest.mark.hil

SOL_CAN_J1939 = getattr(socket, "SOL_CAN_J1939", 107)
PEER_SA = 0xF9
"""The peer's address: an off-board diagnostic tool."""
PGN_REQUEST, PGN_ACK, PGN_CLAIM = 0xEA00, 0xE800, 0xEE00
PGN_SOFT, PGN_CI, PGN_DM1, PGN_DM2, PGN_DM3, PGN_DM11 = 0xFEDA, 0xFEEB, 0xFECA, 0xFECB, 0xFECC, 0xFED3
LOWER_NAME = 0x2000000000000001
"""Identity 1, function 0, industry group 2: below the gateway's 0x2000800000001939 (function 128): it wins 0x2A."""
HIGHER_NAME = 0x7FFFFFFFFFFFFFFF
"""Above the gateway's NAME: the gateway defends 0x2A."""


def _peer(channel: str) -> socket.socket:
    s = socket.socket(socket.PF_CAN, socket.SOCK_DGRAM, socket.CAN_J1939)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    s.bind((channel, socket.J1939_NO_NAME, socket.J1939_NO_PGN, PEER_SA))
    return s


def _ask(channel: str, pgn: int, da: int, want: int, timeout_s: float = 5.0) -> tuple[bytes, int, float]:
    """Send a Request for pgn to da from a fresh peer socket (nothing queued before the request); the first message
    of PGN `want` from the gateway after it: (data, source, seconds)."""
    with _peer(channel) as s:
        s.settimeout(0.2)
        t0 = time.monotonic()
        s.sendto(pgn.to_bytes(3, "little"), (channel, socket.J1939_NO_NAME, PGN_REQUEST, da))
        while time.monotonic() - t0 < timeout_s:
            try:
                data, addr = s.recvfrom(4096)
            except socket.timeout:
                continue
            if addr[2] == want and addr[3] in (GATEWAY_SA, 0xFE):
                if want != PGN_ACK or int.from_bytes(data[5:8], "little") == pgn:
                    return data, addr[3], time.monotonic() - t0
    raise AssertionError(f"no PGN {want:#06x} from the gateway within {timeout_s} s after a request for {pgn:#06x}")


def _dtcs(payload: bytes) -> list[tuple[int, int, int]]:
    return [(d.spn, d.fmi, d.occurrence) for d in parse_dm1(payload)[1]]


def _requests(ch: str, sim, res: dict) -> None:
    """Each request in turn, the answers in res; between them the sim is stopped 0.3 s (SIGSTOP: its sensors and
    joystick time out) and let go again, so DM1, DM11, DM2 and DM3 have something to show and clear."""
    res["soft"], _, res["soft_rts_cts_s"] = _ask(ch, PGN_SOFT, GATEWAY_SA, PGN_SOFT)
    res["ci"], _, res["ci_bam_s"] = _ask(ch, PGN_CI, 0xFF, PGN_CI)
    res["claim"], _, res["claim_s"] = _ask(ch, PGN_CLAIM, 0xFF, PGN_CLAIM)
    res["dm2_before"] = _dtcs(_ask(ch, PGN_DM2, GATEWAY_SA, PGN_DM2)[0])
    sim.signal(signal.SIGSTOP)
    time.sleep(0.3)
    sim.signal(signal.SIGCONT)
    time.sleep(0.5)                                   # the timeouts' causes are gone, the faults latched
    res["dm1_fault"] = _dtcs(_ask(ch, PGN_DM1, GATEWAY_SA, PGN_DM1)[0])
    res["dm11_control"] = _ask(ch, PGN_DM11, GATEWAY_SA, PGN_ACK)[0][0]
    time.sleep(0.1)
    res["dm1_after_dm11"] = _dtcs(_ask(ch, PGN_DM1, GATEWAY_SA, PGN_DM1)[0])
    res["dm2_after_dm11"] = _dtcs(_ask(ch, PGN_DM2, GATEWAY_SA, PGN_DM2)[0])
    res["dm3_control"] = _ask(ch, PGN_DM3, GATEWAY_SA, PGN_ACK)[0][0]
    res["dm2_after_dm3"] = _dtcs(_ask(ch, PGN_DM2, GATEWAY_SA, PGN_DM2)[0])
    res["nack_control"] = _ask(ch, 0xFEE5, GATEWAY_SA, PGN_ACK)[0][0]


def test_kernel_j1939_peer_gets_every_request_answered(bench, figures):
    dump = bench.candump(filters=",0000002A:000000FF,000000FE:000000FF,000000F9:000000FF,0000F900:0000FF00")
    bench.wait_recording(dump)
    gw, sim = start_pair(bench, "approach", sim_duration_s=60.0)
    bench.monitor.wait_for("the valves to move", moving, 25.0, bench)
    bench.stop_monitor()
    ch = bench.channel
    res: dict = {}
    try:
        _requests(ch, sim, res)
    except AssertionError as exc:
        finish(bench, sim, gw, dump)
        talk = [r.line for r in read_candump(dump.out_path)
                if r.fid & 0xFF == PEER_SA or (r.fid >> 8) & 0xFF == PEER_SA or (r.fid >> 16) & 0xFF in (0xE8, 0xEC, 0xEB)]
        raise AssertionError(f"{exc}\nframes from/to the peer and transport frames:\n" + "\n".join(talk[-60:])
                             + f"\n{bench.describe()}") from None
    time.sleep(0.5)
    finish(bench, sim, gw, dump)
    recs = read_candump(dump.out_path)
    soft, ci, claim = res.pop("soft"), res.pop("ci"), res.pop("claim")
    fields = soft[1:].decode("ascii").split("*")
    res.update(soft=fields[:soft[0]], ci=ci.decode("ascii"))
    figures(res)
    first = next(r for r in recs if r.fid & 0xFF == GATEWAY_SA)
    assert first.fid == 0x18EEFF2A, f"the gateway's first frame is not its address claim: {first.line}"
    assert first.data == claim, "the claim at start and the answer carry different NAMEs"
    assert sum(r.fid == 0x18EEFF2A for r in recs) == 2, "one claim at start, one answer: no other claim"
    assert soft[0] == 2 and fields[0].startswith("lp19-gateway ") and fields[1].startswith("DBC "), res
    assert ci.startswith(b"LP19*operator-assist gateway*"), res
    stalled = {(spn, fmi) for spn, fmi, _ in res["dm1_fault"]}
    assert (Fault.JOYSTICK_TIMEOUT.spn, Fault.JOYSTICK_TIMEOUT.fmi) in stalled, f"the stall raised no timeout: {res}"
    assert res["dm11_control"] == 0 and res["dm1_after_dm11"] == [], f"DM11 did not clear what was gone: {res}"
    assert stalled <= {(spn, fmi) for spn, fmi, _ in res["dm2_after_dm11"]}, f"DM2 lacks the cleared DTCs: {res}"
    assert all(n >= 1 for _, _, n in res["dm2_after_dm11"]), res
    assert res["dm3_control"] == 0 and res["dm2_after_dm3"] == [], f"DM3 did not clear DM2: {res}"
    assert res["nack_control"] == 1, res
    assert valve_sets(recs) and any(any(v) for _, v in valve_sets(recs)), "the machine did not move meanwhile"


def _claim(channel: str, name: int, sa: int) -> None:
    """Address Claimed for sa with this NAME, sent by a kernel J1939 socket bound with it (the kernel's own stack)."""
    with socket.socket(socket.PF_CAN, socket.SOCK_DGRAM, socket.CAN_J1939) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        s.bind((channel, name, socket.J1939_NO_PGN, sa))
        s.sendto(name.to_bytes(8, "little"), (channel, socket.J1939_NO_NAME, socket.J1939_PGN_ADDRESS_CLAIMED, 0xFF))


def test_contested_address_is_defended_against_a_higher_name_and_lost_to_a_lower_one(bench, figures):
    dump = bench.candump(filters=",0000002A:000000FF,000000FE:000000FF")
    gw, sim = start_pair(bench, "approach", sim_duration_s=60.0)
    bench.monitor.wait_for("the valves to move", moving, 25.0, bench)
    bench.stop_monitor()
    t_high = time.time()
    _claim(bench.channel, HIGHER_NAME, GATEWAY_SA)
    time.sleep(1.0)
    t_low = time.time()
    _claim(bench.channel, LOWER_NAME, GATEWAY_SA)
    time.sleep(1.5)
    finish(bench, sim, gw, dump)
    recs = read_candump(dump.out_path)
    summary = sim_summary(sim)
    defended = [r for r in recs if r.fid == 0x18EEFF2A and r.t > t_high]
    cannot = [r for r in recs if r.fid == 0x18EEFFFE and r.t > t_low]
    moving_between = [v for t, v in valve_sets(recs) if t_high < t < t_low and any(v)]
    after_lost = [r for r in recs if r.fid & 0xFF == GATEWAY_SA and cannot and r.t > cannot[0].t]
    res = {"defended_after_s": round(defended[0].t - t_high, 3) if defended else None,
           "cannot_claim_after_s": round(cannot[0].t - t_low, 3) if cannot else None,
           "moving_sets_between": len(moving_between), "frames_from_0x2a_after_lost": len(after_lost),
           "valve_timeouts": summary.get("valve_timeouts")}
    figures(res)
    assert defended and defended[0].t - t_high < 0.5, res
    assert len(moving_between) > 50, f"the machine stopped although the gateway won the contest: {res}"
    assert cannot and cannot[0].t - t_low < 0.5, res
    assert not after_lost, f"the gateway kept sending from 0x2A after it lost the address: {res}"
    assert "lost to NAME" in gw.stderr(), gw.describe()
    assert all(n >= 1 for n in summary["valve_timeouts"]), f"a valve section did not time out to neutral: {res}"
