"""Smoke tests of the HIL bench: real SocketCAN between separate OS processes.

Run inside the bench guest (``deploy/hil/run-in-guest -- .venv/bin/python -m
pytest -m hil tests/hil -q``) or on a Linux host with vcan0 up.  This file is
also the peer program: ``python test_guest_smoke.py reader|writer CHANNEL N``.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import threading
import time

import pytest

pytestmark = pytest.mark.hil

N_FRAMES = 1000
RCVBUF = 8 * 1024 * 1024  # a burst faster than the reader overflows the default
PEER_TIMEOUT = 60.0


# --------------------------------------------------------------------------- peer program
def _frame(i: int):
    """Frame number i: alternating 11/29-bit ids, payload = sequence number + pattern."""
    import can

    ext = bool(i % 2)
    arb = (0x18FF0000 | (i & 0xFFFF)) if ext else (0x100 + (i % 0x600))
    data = i.to_bytes(4, "big") + bytes([(i * 7) & 0xFF, 0xA5, 0x5A, len(str(i))])
    return can.Message(arbitration_id=arb, is_extended_id=ext, data=data)


def _open_bus(channel: str, rcvbuf: bool = False):
    import can

    bus = can.Bus(interface="socketcan", channel=channel, ignore_config=True)
    if rcvbuf:
        sock = bus.socket
        try:  # root: past net.core.rmem_max
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUFFORCE, RCVBUF)
        except (OSError, AttributeError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
    return bus


def _reader(channel: str, n: int) -> int:
    bus = _open_bus(channel, rcvbuf=True)
    rcvbuf = bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    print("READY", flush=True)
    got, bad, t_first, t_last = 0, [], None, None
    deadline = time.monotonic() + PEER_TIMEOUT
    try:
        while got < n and time.monotonic() < deadline:
            msg = bus.recv(timeout=1.0)
            if msg is None:
                continue
            now = time.perf_counter()
            t_first = t_first if t_first is not None else now
            t_last = now
            want = _frame(got)
            if (msg.arbitration_id, msg.is_extended_id, bytes(msg.data)) != (
                want.arbitration_id,
                want.is_extended_id,
                bytes(want.data),
            ):
                bad.append(got)
            got += 1
    finally:
        bus.shutdown()
    span = (t_last - t_first) if got > 1 else 0.0
    print(json.dumps({"got": got, "bad": bad[:10], "n_bad": len(bad), "span": span, "rcvbuf": rcvbuf}))
    return 0 if got == n and not bad else 1


def _writer(channel: str, n: int) -> int:
    import can

    bus = _open_bus(channel)
    t0 = time.perf_counter()
    try:
        for i in range(n):
            msg = _frame(i)
            for _ in range(1000):
                try:
                    bus.send(msg, timeout=1.0)
                    break
                except can.CanOperationError:  # ENOBUFS: the tx queue is full
                    time.sleep(0.001)
            else:
                print(f"could not send frame {i}", file=sys.stderr)
                return 1
    finally:
        bus.shutdown()
    print(json.dumps({"sent": n, "span": time.perf_counter() - t0}))
    return 0


def _peer(role: str, channel: str, n: int, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, __file__, role, channel, str(n)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


# --------------------------------------------------------------------------- tests
def test_two_processes_exchange_1000_frames(vcan_channel, capsys):
    reader, writer = _peer("reader", vcan_channel, N_FRAMES), None
    try:
        ready = reader.stdout.readline().strip()
        assert ready == "READY", f"reader did not start: {ready!r} {reader.stderr.read()}"
        writer = _peer("writer", vcan_channel, N_FRAMES)
        w_out, w_err = writer.communicate(timeout=PEER_TIMEOUT)
        r_out, r_err = reader.communicate(timeout=PEER_TIMEOUT)
    finally:
        for p in (reader, writer):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    assert writer.returncode == 0, f"writer failed: {w_out} {w_err}"
    result = json.loads(r_out.strip().splitlines()[-1])
    assert reader.returncode == 0, f"reader: {result} {r_err}"
    assert result["got"] == N_FRAMES and result["n_bad"] == 0, result
    sent = json.loads(w_out.strip().splitlines()[-1])
    tx_rate = N_FRAMES / sent["span"] if sent["span"] > 0 else float("inf")
    rx_rate = (N_FRAMES - 1) / result["span"] if result["span"] > 0 else float("inf")
    with capsys.disabled():
        print(
            f"\n[hil] {N_FRAMES} frames between two processes on {vcan_channel}, none lost: "
            f"{rx_rate:,.0f} frames/s received ({tx_rate:,.0f} frames/s sent; "
            f"reader SO_RCVBUF={result['rcvbuf']})"
        )


def _need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.fail(f"{tool} not found on PATH (can-utils; run-in-guest provides it)")
    return path


def test_can_utils_candump_and_cansend(vcan_channel):
    import can

    candump, cansend, cangen = _need("candump"), _need("cansend"), _need("cangen")

    # cansend -> python-can
    with _open_bus(vcan_channel, rcvbuf=True) as bus:
        subprocess.run([cansend, vcan_channel, "123#DEADBEEF"], check=True, timeout=10)
        subprocess.run([cansend, vcan_channel, "1ABCDEF0#0102"], check=True, timeout=10)
        subprocess.run([cangen, vcan_channel, "-n", "5", "-g", "0", "-I", "7A0"], check=True, timeout=10)
        got = [bus.recv(timeout=5.0) for _ in range(7)]
    assert None not in got, got
    assert (got[0].arbitration_id, got[0].is_extended_id, bytes(got[0].data)) == (0x123, False, b"\xde\xad\xbe\xef")
    assert (got[1].arbitration_id, got[1].is_extended_id, bytes(got[1].data)) == (0x1ABCDEF0, True, b"\x01\x02")
    assert all(m.arbitration_id == 0x7A0 for m in got[2:]), got[2:]

    # python-can / cansend -> candump
    dump = subprocess.Popen([candump, "-L", vcan_channel], stdout=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(dump.stdout.readline, "")), daemon=True)
    reader.start()
    try:
        with _open_bus(vcan_channel) as bus:
            # candump gives no readiness signal: send a marker until it shows up
            deadline = time.monotonic() + 10
            while not lines and time.monotonic() < deadline:
                bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\x00"))
                time.sleep(0.05)
            assert lines, "candump printed nothing"
            bus.send(can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x11\x22\x33"))
        subprocess.run([cansend, vcan_channel, "456#CAFE"], check=True, timeout=10)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not any("456#CAFE" in ln for ln in lines):
            time.sleep(0.05)
    finally:
        dump.terminate()
        dump.wait(timeout=10)
    text = "".join(lines)
    assert f"{vcan_channel} 321#112233" in text, text
    assert f"{vcan_channel} 456#CAFE" in text, text


if __name__ == "__main__":
    role, chan, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
    sys.exit({"reader": _reader, "writer": _writer}[role](chan, count))
