"""The twin view's figures (issue 16): update rate, bus-frame-to-page delay, viewer CPU, and the gateway beside it.

  live     the viewer follows python-can's virtual bus in this process while a sender thread puts a bench log on
           it at its own pace (msg.timestamp = time.time() at send); N headless Chromium pages watch it. Reports
           the pages' update rate and the delay from a frame's bus timestamp to the page having drawn it:
           GatewayStatus frames (each new one, 10 Hz) and the newest frame of every update.
  cpu      `gateway twin --replay LOG` as its own process with N pages: its CPU (utime+stime from /proc) over
           the run, as % of one core.
  beside   benchmarks/latency.py virtual --cycles C --rt 40 alone, then again with the `cpu` viewer and its pages
           running beside it: the gateway's own figures side by side.

    .venv/bin/python benchmarks/twin_view.py all --seconds 20 --pages 2 [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from gateway.config import GatewayConfig  # noqa: E402
from gateway.kinematics import load_machine  # noqa: E402
from gateway.replay import read_log  # noqa: E402
from gateway.twin_view.app import Viewer  # noqa: E402
from gateway.twin_view.sources import LiveSource  # noqa: E402
from verification import browser  # noqa: E402


def bench_log(tmp: Path) -> Path:
    """A full approach-standard bench session's log (24 s)."""
    from verification.bench import run_session

    path = tmp / "bench_approach-standard.log"
    run_session("approach-standard", log_path=path)
    return path


def pct(values: list[float]) -> dict[str, float]:
    """p50/p90/p99/max of a list (ms)."""
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {}
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def send_log(bus: can.BusABC, frames: list, stop: threading.Event) -> None:
    """Put the log's frames on the bus at their own pace, looping."""
    while not stop.is_set():
        t0_log, t0 = frames[0][0], time.monotonic()
        for t, aid, data, ext, _ in frames:
            due = t0 + (t - t0_log)
            while not stop.is_set() and time.monotonic() < due:
                time.sleep(min(0.002, max(0.0, due - time.monotonic())))
            if stop.is_set():
                return
            bus.send(can.Message(arbitration_id=aid, data=data, is_extended_id=ext))


def pages(url: str, n: int) -> list[Any]:
    """n headless Chromium pages on url, each connected."""
    out = []
    for _ in range(n):
        d = browser.chromium(1400, 900)
        d.get(url)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not d.execute_script("return window.twin && twin.received > 0"):
            time.sleep(0.05)
        out.append(d)
    return out


def mode_live(log: Path, seconds: float, n_pages: int) -> dict[str, Any]:
    """Viewer on a virtual bus fed in real time; the pages' rate and delays."""
    frames = read_log(str(log))
    channel = f"twin-bench-{os.getpid()}"
    rx = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    tx = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    v = Viewer(load_machine(), GatewayConfig(), lambda hub: LiveSource(rx, hub, channel), port=0).start()
    stop = threading.Event()
    sender = threading.Thread(target=send_log, args=(tx, frames, stop), daemon=True)
    sender.start()
    drivers = pages(v.url, n_pages)
    try:
        for d in drivers:
            d.execute_script("twin.frameDelaysMs.length = 0; twin.statusDelaysMs.length = 0; "
                             "twin.mark = twin.received;")
        t0 = time.monotonic()
        time.sleep(seconds)
        span = time.monotonic() - t0
        res = [d.execute_script("return {n: twin.received - twin.mark, f: twin.frameDelaysMs, s: twin.statusDelaysMs}")
               for d in drivers]
    finally:
        stop.set()
        for d in drivers:
            d.quit()
        v.stop()
        rx.shutdown()
        tx.shutdown()
    return {"seconds": span, "pages": n_pages, "updates_per_s": [r["n"] / span for r in res],
            "status_frame_to_page_ms": pct([x for r in res for x in r["s"]]),
            "newest_frame_to_page_ms": pct([x for r in res for x in r["f"]]),
            "publish_ms": pct([x * 1e3 for x in v.hub.publish_s])}


def proc_cpu_s(pid: int) -> float:
    """utime + stime of a process, seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def browser_cpu_s() -> float:
    """utime + stime of the Chromium processes this benchmark started (its descendants named chrom*), seconds."""
    parent: dict[int, int] = {}
    name: dict[int, str] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                text = (d / "stat").read_text()
            except OSError:
                continue
            name[int(d.name)] = text[text.index("(") + 1:text.rindex(")")]
            parent[int(d.name)] = int(text.rsplit(")", 1)[1].split()[1])
    me, total = os.getpid(), 0.0
    for pid in parent:
        p, hops = pid, 0
        while p not in (0, 1, me) and hops < 64:
            p, hops = parent.get(p, 0), hops + 1
        if p == me and "chrom" in name[pid]:
            try:
                total += proc_cpu_s(pid)
            except (OSError, ValueError):
                pass
    return total


def start_viewer_process(log: Path, port: int) -> subprocess.Popen:
    """`gateway twin --replay LOG` looping through the log (it is restarted from the page when it ends)."""
    return subprocess.Popen([sys.executable, "-m", "gateway", "twin", "--replay", str(log), "--port", str(port)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mode_cpu(log: Path, seconds: float, n_pages: int, beside: Any = None) -> dict[str, Any]:
    """The viewer as its own process with n pages: its CPU over `seconds` (or while beside() runs)."""
    port = free_port()
    p = start_viewer_process(log, port)
    url = f"http://127.0.0.1:{port}/"
    try:
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            try:
                import urllib.request

                urllib.request.urlopen(url + "api/state", timeout=1).read()
                break
            except OSError:
                time.sleep(0.1)
        drivers = pages(url, n_pages)
        c0, b0, t0 = proc_cpu_s(p.pid), browser_cpu_s(), time.monotonic()
        extra = beside() if beside is not None else time.sleep(seconds)
        cpu, span = proc_cpu_s(p.pid) - c0, time.monotonic() - t0
        pages_cpu = browser_cpu_s() - b0
        rates = [d.execute_script("return twin.received") for d in drivers]
        for d in drivers:
            d.quit()
    finally:
        p.terminate()
        p.wait(10)
    return {"seconds": span, "pages": n_pages, "viewer_cpu_s": cpu, "viewer_pct_core": 100.0 * cpu / span,
            "pages_pct_core": 100.0 * pages_cpu / span, "page_updates_total": rates, "beside": extra}


def latency_run(cycles: int, rt: int) -> dict[str, Any]:
    """benchmarks/latency.py virtual --cycles --rt, its JSON figures."""
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        out = f.name
    r = subprocess.run([sys.executable, "benchmarks/latency.py", "virtual", "--cycles", str(cycles), "--rt", str(rt),
                        "--json", out], cwd=ROOT, capture_output=True, text=True, timeout=900)
    text = r.stdout + r.stderr
    try:
        doc = json.loads(Path(out).read_text())
    except (OSError, ValueError):
        doc = {}
    return {"returncode": r.returncode, "text": text, "json": doc}


def summary_lines(text: str) -> str:
    """The latency table's interesting lines."""
    keep = re.compile(r"processing|end-to-end|cycle period|jitter|core.step|busy|CPU/cycle|cycles in")
    return "\n".join(line for line in text.splitlines() if keep.search(line))


def loadavg() -> str:
    """The 1/5/15-minute load averages."""
    return Path("/proc/loadavg").read_text().split(" 1")[0].strip() if Path("/proc/loadavg").exists() else "-"


def main() -> int:
    """Run the chosen measurements and print them."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=("live", "cpu", "beside", "all"))
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--pages", type=int, default=2)
    p.add_argument("--cycles", type=int, default=2000)
    p.add_argument("--rt", type=int, default=40)
    p.add_argument("--log", help="a frame log to use (default: record the approach-standard bench session)")
    p.add_argument("--json", metavar="FILE")
    a = p.parse_args()
    why = browser.missing()
    if why:
        print(f"twin_view benchmark: {why}", file=sys.stderr)
        return 2
    out: dict[str, Any] = {"loadavg_start": loadavg(), "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(a.log) if a.log else bench_log(Path(tmp))
        if a.mode in ("live", "all"):
            out["live"] = r = mode_live(log, a.seconds, a.pages)
            print(f"live (virtual bus, {a.pages} pages, {r['seconds']:.1f} s): updates/s per page "
                  f"{', '.join(f'{x:.1f}' for x in r['updates_per_s'])}")
            print(f"  GatewayStatus frame -> page drawn, ms: {r['status_frame_to_page_ms']}")
            print(f"  newest frame -> page drawn, ms:        {r['newest_frame_to_page_ms']}")
            print(f"  publish (snapshot + JSON), ms:         {r['publish_ms']}")
        if a.mode in ("cpu", "all"):
            out["cpu"] = r = mode_cpu(log, a.seconds, a.pages)
            print(f"viewer process (replay, {a.pages} pages, {r['seconds']:.1f} s): CPU {r['viewer_cpu_s']:.2f} s = "
                  f"{r['viewer_pct_core']:.1f} % of one core; the Chromium pages {r['pages_pct_core']:.1f} %")
        if a.mode in ("beside", "all"):
            alone = latency_run(a.cycles, a.rt)
            with_viewer = mode_cpu(log, a.seconds, a.pages, beside=lambda: latency_run(a.cycles, a.rt))
            out["beside"] = {"alone": alone["json"], "with_viewer": with_viewer["beside"]["json"],
                             "viewer_pct_core": with_viewer["viewer_pct_core"]}
            print("latency.py virtual, alone:\n" + summary_lines(alone["text"]))
            beside_text = summary_lines(with_viewer["beside"]["text"])
            print(f"latency.py virtual, with the viewer beside it ({a.pages} pages; viewer "
                  f"{with_viewer['viewer_pct_core']:.1f} %, pages {with_viewer['pages_pct_core']:.1f} % of a "
                  f"core):\n" + beside_text)
    out["loadavg_end"] = loadavg()
    print(f"load average start {out['loadavg_start']}, end {out['loadavg_end']} ({out['cpus']} CPUs)")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
