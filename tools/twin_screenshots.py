"""Regenerate the twin view's README screenshots (docs/img/twin_approach.png, docs/img/twin_fault.png).

Records the bench's approach-standard session and an approach with the boom sensor dropping out mid-motion,
plays each in the viewer, pauses it at the moment to show, and has headless Chromium take the picture.

    .venv/bin/python tools/twin_screenshots.py [--out docs/img]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from gateway.config import GatewayConfig  # noqa: E402
from gateway.kinematics import load_machine  # noqa: E402
from gateway.replay import read_log  # noqa: E402
from gateway.twin_view.app import Viewer  # noqa: E402
from gateway.twin_view.sources import ReplayPlayer  # noqa: E402
from verification import browser  # noqa: E402
from verification.bench import run_session  # noqa: E402
from verification.twin_logs import record_log  # noqa: E402


def shoot(log: Path, start_s: float, pause_s: float, out: Path, name: str) -> None:
    """Play log from start_s, pause at pause_s (log time), and save the page as out."""
    frames = read_log(str(log))
    v = Viewer(load_machine(), GatewayConfig(),
               lambda hub: ReplayPlayer(frames, hub, name, start_s=start_s), port=0).start()
    d = browser.chromium(1440, 900)
    try:
        d.get(v.url)
        while v.source.status()["t_s"] < pause_s:
            time.sleep(0.01)
        v.source.pause()
        time.sleep(0.5)
        d.save_screenshot(str(out))
        print(f"{out}: at {v.source.status()['t_s']:.2f} s of {name}")
    finally:
        d.quit()
        v.stop()


def main() -> int:
    """Record the two logs, take the two pictures."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=str(ROOT / "docs" / "img"))
    out = Path(p.parse_args().out)
    with tempfile.TemporaryDirectory() as tmp:
        bench = Path(tmp) / "bench_approach-standard.log"
        run_session("approach-standard", log_path=bench)
        shoot(bench, 6.0, 11.4, out / "twin_approach.png", bench.name)
        fault = record_log(Path(tmp) / "boom_dropout.log", faults=["drop:boom:5:5.6"], duration_s=9.0)
        t = fault["faults_first_s"]["SENSOR_TIMEOUT_BOOM"]
        shoot(Path(tmp) / "boom_dropout.log", t - 4.0, t + 0.3, out / "twin_fault.png", "boom_dropout.log")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
