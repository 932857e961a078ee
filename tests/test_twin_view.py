"""`gateway twin`, the live web view (issue 16): the model, the server's rules, the CLI, and a real browser.

The browser tests drive Debian's headless Chromium through selenium (verification.browser) during the replay
of a bench log and of a log with a fault injected mid-approach; they skip with the reason when no Chromium is
installed (.ci/run installs it as root).
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from gateway.config import GatewayConfig
from gateway.coordinator import pose_from_rods
from gateway.kinematics import load_machine
from gateway.replay import read_log
from gateway.safety import Fault
from gateway.twin_view.app import Viewer
from gateway.twin_view.hub import Hub
from gateway.twin_view.model import TwinModel, linkage, next_line, rod_rates, scene, workspace_outline
from gateway.twin_view.sources import BenchTap, LiveSource, ReplayPlayer
from verification import browser

ROOT = Path(__file__).resolve().parent.parent
FAULT = "drop:boom:5:5.6"
"""The boom sensor goes silent 5 s after the operator's push (mid-approach): SENSOR_TIMEOUT_BOOM."""


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A bench session's log (approach-standard, as `gateway bench` writes it) and one with a boom sensor dropout."""
    from verification.bench import run_session
    from verification.twin_logs import record_log

    d = tmp_path_factory.mktemp("twin")
    bench = d / "bench_approach-standard.log"
    run_session("approach-standard", log_path=bench, max_duration_s=14.0)
    fault = record_log(d / "fault.log", faults=[FAULT], duration_s=9.0)
    return {"bench": bench, "fault": d / "fault.log", "fault_t_s": fault["faults_first_s"]["SENSOR_TIMEOUT_BOOM"],
            "bench_frames": read_log(str(bench)), "fault_frames": read_log(str(d / "fault.log"))}


def _replay_viewer(frames: list, *, start_s: float = 0.0, paused: bool = False, speed: float = 1.0,
                   bind: str = "127.0.0.1", token: str | None = None, rate_hz: float = 20.0) -> Viewer:
    """A started viewer playing frames on a free port."""
    return Viewer(load_machine(), GatewayConfig(),
                  lambda hub: ReplayPlayer(frames, hub, "test.log", speed=speed, start_s=start_s, paused=paused),
                  bind=bind, port=0, token=token, rate_hz=rate_hz).start()


def _get(url: str, headers: dict[str, str] | None = None, data: bytes | None = None,
         method: str | None = None) -> tuple[int, dict[str, str], bytes]:
    """(status, headers, body) of one request; 4xx/5xx answers too."""
    req = urllib.request.Request(url, data=data, headers=headers or {}, method=method)
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def _base(v: Viewer) -> str:
    """http://127.0.0.1:PORT (whatever the bind)."""
    return f"http://127.0.0.1:{v.server.port}"


# ---------------------------------------------------------------------------------------------------- the model

def test_linkage_closes_every_cylinder_and_puts_the_cgd_where_the_forward_map_does(machine: Any) -> None:
    """The drawing is the kinematics: each cylinder spans retracted + extension, A is pose_from_rods' CGD."""
    for ext in ((0.1, 0.2, 0.3), (0.5, 0.7, 0.9), (1.0, 1.3, 1.2), (0.37, 0.47, 1.02)):
        lk = linkage(machine, ext)
        assert lk is not None
        for c, cyl, e in zip(lk["cylinders"], machine.cylinders, ext):
            length = math.dist(c["base"], c["rod_end"])
            assert length == pytest.approx(cyl.retracted_m + e, abs=2e-4)
        pose = pose_from_rods(machine, ext, (0.0, 0.0, 0.0))
        assert lk["a"] == pytest.approx([pose.x_m, pose.y_m], abs=1e-4)
    assert linkage(machine, (50.0, 0.0, 0.0)) is None


def _inside(p: tuple[float, float], poly: list[list[float]]) -> bool:
    """Ray casting point-in-polygon."""
    x, y = p
    inside = False
    for (x1, y1), (x2, y2) in zip(poly, poly[1:] + poly[:1]):
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def test_workspace_holds_the_approach_line_and_the_scene_its_limits(machine: Any) -> None:
    """The drawn workspace covers the 3.8-8.0 m approach and not beyond; the scene is JSON with the limits."""
    poly = workspace_outline(machine)
    a = machine.approach
    for x in (a.min_reach_m, 6.0, a.max_reach_m - 0.01):
        assert _inside((x, a.height_m), poly)
    assert not _inside((a.max_reach_m + 1.5, a.height_m), poly)
    sc = scene(machine)
    assert sc["reach_m"] == [3.8, 8.0] and sc["px_per_m"] > 0
    assert sc["x_min_m"] < 0 < a.max_reach_m < sc["x_max_m"]
    json.dumps(sc, allow_nan=False)


def test_rod_rates_of_a_quadratic_are_exact() -> None:
    """The plots' rod velocity and acceleration fit recovers a quadratic's exactly; too few readings give none."""
    samples = [(t / 100, 0.2 + 0.1 * (t / 100) + 0.5 * 0.3 * (t / 100) ** 2) for t in range(100)]
    v, a = rod_rates(samples, samples[-1][0])
    assert v == pytest.approx(0.1 + 0.3 * 0.99, abs=1e-9)
    assert a == pytest.approx(0.3, abs=1e-9)
    assert rod_rates(samples[:3], samples[2][0]) == (None, None)


def test_held_line_starts_from_rest_keeps_within_the_relatch_angle_and_drops_at_rest() -> None:
    """The reconstructed held line follows the coordinator's rules: start, keep, re-latch, drop at rest."""
    line = next_line(None, (1.0, 0.0), (4.0, -0.56), 0.0, 0.05)
    assert (line.x0_m, line.y0_m, line.ux, line.uy) == (4.0, -0.56, 1.0, 0.0)
    assert next_line(line, (1.0, 0.03), (4.5, -0.55), 0.3, 0.05) is line
    turned = next_line(line, (0.0, 1.0), (5.0, -0.55), 0.3, 0.05)
    assert turned is not line and turned.uy == 1.0 and turned.x0_m == 5.0
    assert next_line(turned, (0.0, 0.0), (5.0, -0.5), 0.2, 0.05) is turned
    assert next_line(turned, (0.0, 0.0), (5.0, -0.5), 0.0, 0.05) is None


def test_model_follows_a_bench_log(logs: dict[str, Any], machine: Any) -> None:
    """A bench log gives the state, pose, trail and a horizontal held line; bus time going back restarts."""
    m = TwinModel(machine)
    lines = []
    for t, i, d, ext, _ in logs["bench_frames"]:
        m.feed(t, i, d, ext, wall_s=1000.0 + t)
        if 3.0 < t < 8.0 and m.line is not None:
            lines.append(m.line)
    s = m.snapshot()
    for key in ("state", "mode", "cgd_x_m", "cgd_y_m", "extension_m", "flags", "speed_cap", "active_faults"):
        assert key in s
    assert s["state"] == "ACTIVE" and s["mode"] == "COORDINATED" and s["speed_mode"] == "STANDARD"
    assert len(s["extension_m"]) == 3 and all(e is not None for e in s["extension_m"])
    assert s["pose_disagreement_m"] < 0.005
    assert s["active_faults"] == []
    assert lines, "the approach holds a line"
    assert all(abs(ln.uy) < 1e-9 and ln.y0_m == pytest.approx(machine.approach.height_m, abs=0.01) for ln in lines)
    assert len(s["trail"]) > 10
    json.dumps(s, allow_nan=False)
    # a new recording (bus time back to 0) starts the history again
    t, i, d, ext, _ = logs["bench_frames"][0]
    m.feed(t, i, d, ext)
    assert m.frames == 1 and not m.trail


def test_model_shows_the_fault_with_text_recovery_and_first_time(logs: dict[str, Any], machine: Any) -> None:
    """A fault in the log shows with safety's text and recovery, stamped with the frame that carried it."""
    m = TwinModel(machine)
    seen = None
    for t, i, d, ext, _ in logs["fault_frames"]:
        m.feed(t, i, d, ext, wall_s=1000.0 + t)
        if seen is None and m.dm1 is not None and m.dm1.dtcs:
            seen = t
        if seen is not None and t >= seen + 0.15:
            break
    s = m.snapshot()
    assert s["state"] == "FAULT" and s["recommendation"] == "FAULT"
    names = [f["name"] for f in s["active_faults"]]
    assert "SENSOR_TIMEOUT_BOOM" in names
    f = s["active_faults"][names.index("SENSOR_TIMEOUT_BOOM")]
    assert f["text"] == Fault.SENSOR_TIMEOUT_BOOM.text and (f["spn"], f["fmi"]) == (520201, 9)
    assert "frames received again" in f["recovery"]
    assert seen == pytest.approx(logs["fault_t_s"], abs=0.02)    # DM1 on change: the cycle the fault was raised
    assert f["since_t_s"] == pytest.approx(seen) and f["since_wall_s"] == pytest.approx(1000.0 + seen)


# ----------------------------------------------------------------------------------------------- the server

def test_state_scene_history_and_stream_over_http(logs: dict[str, Any]) -> None:
    """/api/state, /api/scene, /api/history, the page and its assets, and >= 10 events/s on /api/events."""
    v = _replay_viewer(logs["bench_frames"], start_s=6.0)
    try:
        time.sleep(0.6)
        code, headers, body = _get(_base(v) + "/api/state")
        assert code == 200 and headers["Content-Type"] == "application/json"
        s = json.loads(body)
        assert s["state"] == "ACTIVE" and s["source"]["kind"] == "replay" and s["seq"] >= 5
        assert json.loads(_get(_base(v) + "/api/scene")[2])["reach_m"] == [3.8, 8.0]
        assert len(json.loads(_get(_base(v) + "/api/history")[2])["samples"]) > 50
        code, headers, page = _get(_base(v) + "/")
        assert code == 200 and b"static/twin.js" in page and b"http" not in page.replace(b"http://www.w3.org", b"")
        assert "default-src 'self'" in headers["Content-Security-Policy"]
        for asset in ("/static/twin.js", "/static/twin.css"):
            assert _get(_base(v) + asset)[0] == 200
        with urllib.request.urlopen(_base(v) + "/api/events", timeout=5) as r:
            assert r.headers["Content-Type"] == "text/event-stream"
            t0, events = time.monotonic(), []
            while time.monotonic() - t0 < 1.0:
                line = r.readline()
                if line.startswith(b"data: "):
                    events.append(json.loads(line[6:]))
        assert len(events) >= 11, "at least 10 updates a second, plus the first"
        seqs = [e["seq"] for e in events]
        assert seqs == sorted(seqs)
    finally:
        v.stop()


def test_bad_requests_get_4xx_and_no_traceback(logs: dict[str, Any]) -> None:
    """Unknown paths, methods, hosts, bodies and request lines get a 4xx with a JSON reason."""
    v = _replay_viewer(logs["bench_frames"], paused=True)
    base = _base(v)
    try:
        assert _get(base + "/nope")[0] == 404
        assert _get(base + "/../../etc/passwd")[0] == 404
        assert _get(base + "/api/state", method="PUT", data=b"x")[0] == 405
        assert _get(base + "/api/state", method="DELETE")[0] == 405
        assert _get(base + "/api/state", headers={"Host": "evil.example:80"})[0] == 403
        js = {"Content-Type": "application/json"}
        assert _get(base + "/api/replay", data=b"{not json", headers=js)[0] == 400
        assert _get(base + "/api/replay", data=b"[1]", headers=js)[0] == 400
        assert _get(base + "/api/replay", data=b'{"action": "fly"}', headers=js)[0] == 400
        assert _get(base + "/api/replay", data=b'{"action": "seek", "t_s": 999}', headers=js)[0] == 400
        assert _get(base + "/api/replay", data=b'{"action": "speed", "speed": "fast"}', headers=js)[0] == 400
        assert _get(base + "/api/replay", data=b'{"action": "pause"}',
                    headers={"Content-Type": "text/plain"})[0] == 415
        assert _get(base + "/api/replay", data=b"x" * 5000, headers=js)[0] == 413
        assert _get(base + "/api/replay", data=b'{"action": "pause"}',
                    headers={**js, "Origin": "http://evil.example"})[0] == 403
        code, _, body = _get(base + "/api/replay", data=b'{"action": "seek", "t_s": 3.5}', headers=js)
        assert code == 200 and json.loads(body)["t_s"] == pytest.approx(3.5, abs=0.01)
        with socket.create_connection(("127.0.0.1", v.server.port), timeout=5) as s:
            s.sendall(b"\x00\x01garbage\r\n\r\n")
            answer = s.recv(4096)
        assert answer.startswith(b"HTTP/1.0 400") and b"Traceback" not in answer
    finally:
        v.stop()


def test_a_live_bus_has_no_playback_to_control() -> None:
    """Following a bus, /api/replay is 409: nothing a request sends can reach the bus."""
    import can

    bus = can.Bus(interface="virtual", channel="twin-test-live", ignore_config=True)
    v = Viewer(load_machine(), GatewayConfig(), lambda hub: LiveSource(bus, hub, "virtual twin-test-live"),
               port=0).start()
    try:
        code, _, body = _get(_base(v) + "/api/replay", data=b'{"action": "pause"}',
                             headers={"Content-Type": "application/json"})
        assert code == 409 and b"live bus" in body
    finally:
        v.stop()
        bus.shutdown()


def test_live_bus_frames_reach_the_state(logs: dict[str, Any]) -> None:
    """Frames put on a python-can bus reach /api/state through the read-only bus reader."""
    import can

    channel = "twin-test-live-frames"
    rx = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    tx = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    v = Viewer(load_machine(), GatewayConfig(), lambda hub: LiveSource(rx, hub, f"virtual {channel}"), port=0).start()
    try:
        for t, i, d, ext, _ in logs["bench_frames"][:3000]:
            tx.send(can.Message(arbitration_id=i, data=d, is_extended_id=ext))
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and v.source.frames < 3000:
            time.sleep(0.05)
        time.sleep(0.2)
        s = json.loads(_get(_base(v) + "/api/state")[2])
        assert v.source.frames == 3000 and s["source"]["kind"] == "live"
        assert s["state"] == "ACTIVE" and s["cgd_x_m"] is not None
    finally:
        v.stop()
        rx.shutdown()
        tx.shutdown()


def test_a_non_local_bind_needs_the_token_for_everything(logs: dict[str, Any]) -> None:
    """A non-loopback bind refuses to start without a token, and refuses every request without it."""
    with pytest.raises(ValueError, match="token is required"):
        _replay_viewer(logs["bench_frames"], bind="0.0.0.0")
    v = _replay_viewer(logs["bench_frames"], bind="0.0.0.0", token="s3cret-token-for-tests")
    base = _base(v)
    try:
        for path in ("/", "/api/state", "/api/events", "/api/scene", "/static/twin.js", "/nope"):
            assert _get(base + path)[0] == 401, path
            assert _get(base + path + "?token=wrong-token")[0] == 403, path
        code, headers, _ = _get(base + "/?token=s3cret-token-for-tests")
        assert code == 200 and "HttpOnly" in headers["Set-Cookie"]
        assert _get(base + "/api/state", headers={"Authorization": "Bearer s3cret-token-for-tests"})[0] == 200
        assert _get(base + "/static/twin.js", headers={"Cookie": headers["Set-Cookie"].split(";")[0]})[0] == 200
        assert v.url.endswith("?token=s3cret-token-for-tests")
    finally:
        v.stop()


def test_a_slow_client_never_stalls_the_reader_or_the_other_pages(logs: dict[str, Any]) -> None:
    """A stream that never reads neither slows the player nor the other pages' 10 updates a second."""
    v = _replay_viewer(logs["bench_frames"], start_s=1.0)
    try:
        slow = socket.socket()
        slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
        slow.connect(("127.0.0.1", v.server.port))
        slow.sendall(f"GET /api/events HTTP/1.0\r\nHost: 127.0.0.1:{v.server.port}\r\n\r\n".encode())
        time.sleep(0.3)                                     # it never reads
        t_before, wall = v.source.status()["t_s"], time.monotonic()
        with urllib.request.urlopen(_base(v) + "/api/events", timeout=5) as r:
            n, t0 = 0, time.monotonic()
            while time.monotonic() - t0 < 4.0:
                if r.readline().startswith(b"data: "):
                    n += 1
        played = v.source.status()["t_s"] - t_before
        assert played == pytest.approx(time.monotonic() - wall, abs=0.3), "the player kept its pace"
        assert n >= 4.0 * 10, "the other page kept getting >= 10 updates a second"
        assert v.hub.subscribers >= 1
        slow.close()
    finally:
        v.stop()


def test_the_bench_tap_feeds_the_view(logs: dict[str, Any], machine: Any) -> None:
    """The bench's tap (gateway bench --twin) puts every gateway frame into the view."""
    from verification.bench import run_session

    v = Viewer(machine, GatewayConfig(), BenchTap, port=0).start()
    try:
        run_session("approach-standard", max_duration_s=3.0, tap=v.source)
        time.sleep(0.2)
        s = json.loads(_get(_base(v) + "/api/state")[2])
        assert v.source.frames > 500 and s["source"]["kind"] == "bench" and s["state"] is not None
    finally:
        v.stop()


def test_the_hub_drops_a_full_queue_oldest_first() -> None:
    """A subscriber that falls behind loses its oldest events, counted, and keeps the newest."""
    hub = Hub(TwinModel(load_machine()))
    sub = hub.subscribe()
    for _ in range(100):
        hub.publish()
    events = sub.take(0.0)
    assert len(events) == 64 and sub.dropped == 101 - 64
    assert events[-1] == hub._event(hub.latest)


# ---------------------------------------------------------------------------------------------------- the CLI

def _cli(*args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    """Run `python -m gateway ...`."""
    return subprocess.run([sys.executable, "-m", "gateway", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


def test_twin_help_states_the_default_port_and_bench_has_twin() -> None:
    """--help states the default port; gateway bench has --twin [PORT]."""
    r = _cli("twin", "--help")
    assert r.returncode == 0 and "default 8019" in r.stdout and "--replay" in r.stdout and "--token" in r.stdout
    r = _cli("bench", "--help")
    assert "--twin [PORT]" in r.stdout and "8019" in r.stdout


def test_twin_refuses_a_missing_log_in_one_line(tmp_path: Path) -> None:
    """A missing or unreadable log is one stderr line and exit 2."""
    r = _cli("twin", "--replay", str(tmp_path / "none.log"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no such file" in r.stderr
    bad = tmp_path / "bad.log"
    bad.write_text("this is not a log\n")
    r = _cli("twin", "--replay", str(bad))
    assert r.returncode == 2 and "Traceback" not in r.stderr


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_the_player_reads_every_log_format(logs: dict[str, Any], tmp_path: Path, suffix: str) -> None:
    """The player reads what gateway.replay reads: a candump log copied to ASC or BLF plays the same frames."""
    import can

    path = tmp_path / f"copy{suffix}"
    with can.Logger(str(path)) as out:
        for t, i, d, ext, rx in logs["bench_frames"][:2000]:
            out.on_message_received(can.Message(timestamp=t, arbitration_id=i, data=d, is_extended_id=ext,
                                                is_rx=rx))
    hub = Hub(TwinModel(load_machine()))
    player = ReplayPlayer.from_file(str(path), hub)
    assert len(player.frames) == 2000 and player.status()["log"] == path.name
    player.seek(player.status()["duration_s"])
    assert hub.model.frames == 2000 and hub.model.snapshot()["state"] is not None


def test_twin_on_a_non_local_bind_prints_a_generated_token(logs: dict[str, Any]) -> None:
    """A non-local bind without --token generates one and prints it with the URL."""
    r = _cli("twin", "--replay", str(logs["bench"]), "--bind", "0.0.0.0", "--port", "0", "--duration", "1")
    assert r.returncode == 0, r.stderr
    assert "access token" in r.stderr and "?token=" in r.stderr


def test_gateway_run_does_not_import_the_viewer() -> None:
    """Building the parser and the run path imports nothing of gateway.twin_view."""
    code = ("import sys; from gateway import cli; cli.build_parser(); import gateway.runtime, gateway.core; "
            "print(sorted(m for m in sys.modules if m.startswith('gateway.twin_view')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.stdout.strip() == "[]", r.stdout + r.stderr


# ------------------------------------------------------------------------------------------- in a real browser

needs_browser = pytest.mark.skipif(browser.missing() is not None, reason=f"no headless Chromium: {browser.missing()}")


@pytest.fixture
def chrome() -> Any:
    """A fresh headless Chromium (quit after the test)."""
    d = browser.chromium()
    yield d
    d.quit()


def _wait(pred: Any, timeout_s: float = 5.0, step_s: float = 0.02) -> Any:
    """Poll pred() until it is truthy (returned) or fail."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(step_s)
    raise AssertionError(f"not within {timeout_s} s: {pred}")


def _control(v: Viewer, **body: Any) -> dict[str, Any]:
    """POST /api/replay."""
    code, _, out = _get(_base(v) + "/api/replay", data=json.dumps(body).encode(),
                        headers={"Content-Type": "application/json"})
    assert code == 200, out
    return json.loads(out)


DRAWN = """
const svg = document.getElementById('crane'), est = document.getElementById('cgd-est'),
      raw = document.getElementById('cgd-sensor');
const k = +svg.dataset.pxPerM, x0 = +svg.dataset.xMinM, y1 = +svg.dataset.yMaxM;
return {seq: +svg.dataset.seq, k: k, visible: est.getAttribute('visibility'),
        x: +est.getAttribute('cx') / k + x0, y: y1 - +est.getAttribute('cy') / k,
        rx: +raw.getAttribute('cx') / k + x0, ry: y1 - +raw.getAttribute('cy') / k,
        received: twin.received};
"""


@needs_browser
def test_browser_draws_the_cgd_where_the_api_says(logs: dict[str, Any], chrome: Any) -> None:
    """In Chromium, the drawn CGD (estimate and sensors) equals /api/state within 1 px; >= 10 updates/s."""
    v = _replay_viewer(logs["bench_frames"], start_s=4.0)
    try:
        chrome.get(v.url)
        _wait(lambda: chrome.execute_script("return window.twin && twin.received > 3"))
        for pause_at in (6.0, 8.5):
            _wait(lambda: v.source.status()["t_s"] >= pause_at, 6.0)
            _control(v, action="pause")
            time.sleep(0.15)
            api = json.loads(_get(_base(v) + "/api/state")[2])
            drawn = _wait(lambda: (d := chrome.execute_script(DRAWN))["seq"] == api["seq"] and d)
            px = 1.0 / drawn["k"]
            assert drawn["visible"] == "visible"
            assert abs(drawn["x"] - api["cgd_x_m"]) <= px and abs(drawn["y"] - api["cgd_y_m"]) <= px
            assert abs(drawn["rx"] - api["sensor_cgd_x_m"]) <= px and abs(drawn["ry"] - api["sensor_cgd_y_m"]) <= px
            text = chrome.find_element("id", "state").text
            assert text == api["state"] == "ACTIVE"
            _control(v, action="play")
        n0 = chrome.execute_script("return twin.received")
        time.sleep(1.0)
        assert chrome.execute_script("return twin.received") - n0 >= 10, "at least 10 updates a second"
    finally:
        v.stop()


@needs_browser
def test_browser_shows_a_fault_with_its_text_within_200_ms(logs: dict[str, Any], chrome: Any) -> None:
    """In Chromium, the log's fault shows with its text and recovery within 200 ms of its frame."""
    start = logs["fault_t_s"] - 1.0
    v = _replay_viewer(logs["fault_frames"], start_s=start, paused=True)
    try:
        chrome.get(v.url)
        _wait(lambda: chrome.execute_script("return window.twin && twin.received > 0"))
        delays = []
        for _ in range(2):              # a loaded host gets one rerun of the fault, as the HIL stage does
            _control(v, action="play")
            li = _wait(lambda: chrome.find_elements("css selector", "#faults li.fault"), 4.0)[0]
            api = json.loads(_get(_base(v) + "/api/state")[2])
            fault = next(f for f in api["active_faults"] if f["name"] == "SENSOR_TIMEOUT_BOOM")
            delays.append(int(li.get_attribute("data-shown-at")) - fault["since_wall_s"] * 1000)
            if delays[-1] <= 200:
                break
            _control(v, action="pause")
            _control(v, action="seek", t_s=start)
            _wait(lambda: not chrome.find_elements("css selector", "#faults li.fault"))
        assert delays[-1] <= 200, f"fault on the page within 200 ms of its frame: {delays} ms"
        assert Fault.SENSOR_TIMEOUT_BOOM.text in li.text and "recovers when" in li.text
        assert chrome.find_element("id", "state").text == "FAULT"
        assert "Fault" in chrome.find_element("id", "recommendation").text
    finally:
        v.stop()


@needs_browser
def test_two_pages_receive_the_same_stream(logs: dict[str, Any], chrome: Any) -> None:
    """Two Chromium pages get the same events, in the same order, and draw the same last state."""
    v = _replay_viewer(logs["bench_frames"], start_s=3.0, paused=True)
    other = browser.chromium()
    try:
        for d in (chrome, other):
            d.get(v.url)
            _wait(lambda: d.execute_script("return window.twin && twin.received > 0"))
        _control(v, action="play")
        time.sleep(1.5)
        _control(v, action="pause")
        time.sleep(0.3)
        last = json.loads(_get(_base(v) + "/api/state")[2])["seq"]
        got = [_wait(lambda: (s := d.execute_script("return twin.seqs"))[-1] == last and s) for d in (chrome, other)]
        common = max(got[0][0], got[1][0])
        a, b = ([s for s in g if s >= common] for g in got)
        assert a == b and len(a) >= 15
        same = [d.execute_script("return JSON.stringify([twin.last.cgd_x_m, twin.last.linkage, twin.last.trail])")
                for d in (chrome, other)]
        assert same[0] == same[1]
    finally:
        other.quit()
        v.stop()


@needs_browser
def test_browser_without_the_token_gets_neither_page_nor_stream(logs: dict[str, Any], chrome: Any) -> None:
    """Without the token on a non-local bind, Chromium gets neither the page nor the event stream."""
    v = _replay_viewer(logs["bench_frames"], bind="0.0.0.0", token="tok-for-browser-test")
    try:
        chrome.get(_base(v) + "/")
        assert "access token required" in chrome.find_element("tag name", "body").text
        assert chrome.execute_script("return typeof window.twin") == "undefined"
        status = chrome.execute_script("return fetch('/api/events').then(r => r.status)")
        assert status == 401
        opened = chrome.execute_script("""
            return new Promise((done) => { const es = new EventSource('/api/events');
              es.onopen = () => { es.close(); done('open'); };
              es.onerror = () => { es.close(); done('refused'); }; });""")
        assert opened == "refused"
        chrome.get(v.url)
        _wait(lambda: chrome.execute_script("return window.twin && twin.received > 2"))
    finally:
        v.stop()
