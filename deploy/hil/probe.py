"""Bench health probe, run inside the HIL guest: can this guest hold the bench's 10 ms loops?

    python3 deploy/hil/probe.py [--channel vcan0] [--json]

Standard library only (it runs before the venv matters). It measures what the HIL bench depends on:

* ``syscall_us``: one guest syscall (``getppid``), the cost of every hand-over between UML's kernel process and
  the host process of a guest program;
* ``timer_late_p99_ms`` / ``timer_late_max_ms``: how late a 5 ms periodic deadline wakes a SCHED_FIFO guest
  process (as the gateway runs) while a SCHED_OTHER guest process computes without syscalls beside it (the
  host set-up where UML's kernel process cannot take the CPU back from it shows here as a stall);
* ``frames_per_s`` / ``rtt_p99_ms``: frames per second between two guest processes on the vcan interface,
  ping-pong (each frame one send, one receive wake-up), and the round trip's p99;
* ``bcm_within_0.5ms`` / ``bcm_dev_p99_ms``: the kernel broadcast manager's cyclic frame (how the gateway sends
  its status) every 5 ms, by kernel timestamps: the share of periods within 0.5 ms, and the p99 error.

``health()`` judges the figures against thresholds taken from the bench's own timing (module constants). The
exit code is 0 when the probe ran (healthy or not: the caller judges), 1 when it could not run.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import sys
import time

PERIOD_S = 0.005
TIMER_CYCLES = 300
"""1.5 s of 5 ms deadlines: long enough to cross a host RT-throttling window (0.95 s of every 1 s)."""
PINGS = 1000
SYSCALLS = 20000

TIMER_LATE_P99_LIMIT_MS = 2.0
"""A fifth of the gateway's 10 ms cycle: the rest is the gateway's processing (p99 1.7 ms on this bench,
docs/performance.md) and the sim's step, so the loop keeps its period without overruns."""
TIMER_LATE_MAX_LIMIT_MS = 30.0
"""Half the 60 ms joystick timeout (3 missed 20 ms BJM1 periods): a stall this long alone trips a timeout."""
FRAMES_PER_S_LIMIT = 2000.0
"""Three times the approach's bus load (640 frames/s: setpoints, status, sensors, joystick) between processes."""

BCM_SHARE_LIMIT = 0.99
"""What the HIL test asks of the status frame (>= 99 % of the periods within 0.5 ms; 100 ms period there)."""

_CAN_FMT = "=IB3x8s"


def measure_syscall_us(n: int = SYSCALLS) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        os.getppid()
    return (time.perf_counter() - t0) / n * 1e6


def _fifo(priority: int) -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (OSError, AttributeError):
        return False


def measure_timer(cycles: int = TIMER_CYCLES, period_s: float = PERIOD_S) -> dict[str, float]:
    """Lateness of absolute periodic deadlines in a SCHED_FIFO process beside a computing SCHED_OTHER one."""
    spinner = os.fork()
    if spinner == 0:
        deadline = time.monotonic() + cycles * period_s + 1.0
        x = 0
        while True:
            for _ in range(200_000):
                x += 1
            if time.monotonic() > deadline:
                os._exit(0)
    late: list[float] = []
    rt = _fifo(40)
    try:
        t_next = time.monotonic() + period_s
        for _ in range(cycles):
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            late.append(max(0.0, time.monotonic() - t_next) * 1e3)
            t_next += period_s
    finally:
        os.kill(spinner, 9)
        os.waitpid(spinner, 0)
        if rt:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    late.sort()
    return {"timer_late_p50_ms": late[len(late) // 2], "timer_late_p99_ms": late[int(len(late) * 0.99) - 1],
            "timer_late_max_ms": late[-1], "timer_fifo": float(rt)}


def _can_socket(channel: str) -> socket.socket:
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.bind((channel,))
    s.settimeout(5.0)
    return s


def measure_pingpong(channel: str, n: int = PINGS) -> dict[str, float]:
    """n round trips between this process and a forked echo process on the CAN interface."""
    ping_id, pong_id = 0x18FFF001 | socket.CAN_EFF_FLAG, 0x18FFF002 | socket.CAN_EFF_FLAG
    a, b = _can_socket(channel), _can_socket(channel)
    exact = 0x1FFFFFFF | socket.CAN_EFF_FLAG
    a.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, struct.pack("=II", pong_id, exact))
    b.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, struct.pack("=II", ping_id, exact))
    echo = os.fork()
    if echo == 0:
        a.close()
        try:
            for _ in range(n):
                frame = b.recv(16)
                b.send(struct.pack(_CAN_FMT, pong_id, 8, frame[8:16]))
        finally:
            os._exit(0)
    b.close()
    rtt = []
    try:
        t_all = time.perf_counter()
        for i in range(n):
            t0 = time.perf_counter()
            a.send(struct.pack(_CAN_FMT, ping_id, 8, i.to_bytes(8, "little")))
            a.recv(16)
            rtt.append((time.perf_counter() - t0) * 1e3)
        span = time.perf_counter() - t_all
    finally:
        a.close()
        os.waitpid(echo, 0)
    rtt.sort()
    return {"frames_per_s": 2 * n / span, "rtt_p50_ms": rtt[n // 2], "rtt_p99_ms": rtt[int(n * 0.99) - 1]}


SO_TIMESTAMPNS = 35
"""Linux: kernel receive time of each frame as ancillary data (struct timespec)."""
BCM_PERIOD_S = 0.005
BCM_FRAMES = 300
BCM_TOL_MS = 0.5
"""test_hil_approach asks >= 99 % of the kernel-timed (BCM) status periods within 0.5 ms of nominal."""


def measure_bcm(channel: str, n: int = BCM_FRAMES, period_s: float = BCM_PERIOD_S) -> dict[str, float]:
    """The kernel broadcast manager's timer as the gateway's status frames use it: a cyclic frame every period_s,
    received with kernel timestamps (the receiving process's own wake-ups do not enter), while a SCHED_OTHER guest
    process computes beside it."""
    can_id = 0x18FFF003 | socket.CAN_EFF_FLAG
    rx = _can_socket(channel)
    exact = 0x1FFFFFFF | socket.CAN_EFF_FLAG
    rx.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, struct.pack("=II", can_id, exact))
    rx.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    bcm = socket.socket(socket.AF_CAN, socket.SOCK_DGRAM, socket.CAN_BCM)
    bcm.connect((channel,))
    usec = round(period_s * 1e6)
    head = struct.pack("@3I4l2I0q", 1, 0x0001 | 0x0002, 0, 0, 0, usec // 1_000_000, usec % 1_000_000, can_id, 1)
    spinner = os.fork()
    if spinner == 0:
        deadline = time.monotonic() + n * period_s + 2.0
        while time.monotonic() < deadline:
            for _ in range(200_000):
                pass
        os._exit(0)
    stamps: list[float] = []
    try:
        bcm.send(head + struct.pack(_CAN_FMT, can_id, 8, bytes(8)))  # TX_SETUP, SETTIMER | STARTTIMER
        while len(stamps) < n + 1:
            _, anc, _, _ = rx.recvmsg(16, 64)
            for level, kind, data in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, nsec = struct.unpack("@2l", data[:16])
                    stamps.append(sec + nsec * 1e-9)
    finally:
        bcm.close()
        rx.close()
        os.kill(spinner, 9)
        os.waitpid(spinner, 0)
    dev = sorted(abs((b - a) - period_s) * 1e3 for a, b in zip(stamps, stamps[1:]))
    return {"bcm_within_0.5ms": sum(d <= BCM_TOL_MS for d in dev) / len(dev),
            "bcm_dev_p99_ms": dev[int(len(dev) * 0.99) - 1]}


def health(fig: dict[str, float]) -> list[str]:
    """What is too slow for the bench, each with its figure and limit; [] when the guest can hold the bench."""
    bad = []
    if fig["timer_late_p99_ms"] > TIMER_LATE_P99_LIMIT_MS:
        bad.append(f"timer lateness p99 {fig['timer_late_p99_ms']:.2f} ms > {TIMER_LATE_P99_LIMIT_MS} ms")
    if fig["timer_late_max_ms"] > TIMER_LATE_MAX_LIMIT_MS:
        bad.append(f"timer lateness max {fig['timer_late_max_ms']:.1f} ms > {TIMER_LATE_MAX_LIMIT_MS} ms")
    if fig["bcm_within_0.5ms"] < BCM_SHARE_LIMIT:
        bad.append(f"kernel-timed frames: {fig['bcm_within_0.5ms']:.1%} of periods within {BCM_TOL_MS} ms "
                   f"< {BCM_SHARE_LIMIT:.1%}")
    if fig["frames_per_s"] < FRAMES_PER_S_LIMIT:
        bad.append(f"{fig['frames_per_s']:.0f} frames/s between processes < {FRAMES_PER_S_LIMIT:.0f}")
    return bad


def score(fig: dict[str, float]) -> float:
    """Lower is better: the latencies one bench cycle adds up (a timer wake-up and a gateway-sim round trip), and
    the kernel timer's p99 error (the periodic frames' period)."""
    return fig["timer_late_p99_ms"] + fig["rtt_p99_ms"] + fig["bcm_dev_p99_ms"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--json", action="store_true", help="one JSON line instead of text")
    args = ap.parse_args(argv)
    try:
        fig = {"syscall_us": measure_syscall_us(), **measure_timer(), **measure_pingpong(args.channel),
               **measure_bcm(args.channel)}
    except OSError as exc:
        print(f"probe: cannot measure: {exc}", file=sys.stderr)
        return 1
    fig = {k: round(v, 3) for k, v in fig.items()}
    fig["too_slow"] = "; ".join(health(fig))
    fig["score"] = round(score(fig), 3)
    if args.json:
        print(json.dumps(fig))
    else:
        print(" ".join(f"{k}={v}" for k, v in fig.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
