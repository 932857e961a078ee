"""DBC-driven black-box test of the running gateway with cantools.tester.Tester on python-can's virtual bus.

Set-up (``harness`` fixture):

* The device under test is the gateway as `gateway run` runs it: ``runtime.run_realtime(core, bus, ...)`` in a
  thread, on ``can.Bus(interface="virtual", channel=<unique>, ignore_config=True)``.
* The Tester is ``cantools.tester.Tester("GATEWAY", db, bus)`` on a second bus instance of the same channel,
  with ``db = cantools.database.load_file(DBC_PATH)``. "GATEWAY" is the gateway's node in the DBC (BU_:
  JOYSTICK POSSENS GATEWAY VALVECTRL), so the Tester plays every other node: it sends the messages the
  DBC gives to JOYSTICK and POSSENS and expects those GATEWAY sends.

What works, and why (the cantools traps):

* BJM1 goes out through the Tester's own periodic sending: ``Tester.start()`` starts a python-can cyclic task
  for every non-DUT message with a GenMsgCycleTime (BJM1: 20 ms). Setting signals with
  ``tester.messages["BJM1"].update(...)`` changes the data of the running task. BJM1 has no counter or CRC,
  so a constant payload is a valid joystick. Its initial signal values (all 0) are *not* a valid neutral
  stick (position 0 needs XNeutralStatus = YNeutralStatus = 1), so the fixture sets them before start().
* The sensor messages (CylBoomPosition, ...) need a rolling counter that steps by 1 and a CRC-8 over the
  PGN and bytes 0..6 in every frame. A cyclic task repeats one payload (the gateway would see a counter
  repeat, then a counter fault), and the Tester cannot compute the CRC. So the fixture ``disable()``s the
  three sensor messages before ``start()`` (no cyclic task for them) and a small sender thread calls
  ``tester.send(name, signals)`` every 10 ms with the next Counter and the Crc computed here: the signals
  are encoded through the same DBC message (scaling, no padding, as the Tester does) with Crc 0 and
  ``gateway.codec.frame_crc`` is taken over the result. So the sensors are DBC-driven too, only the
  checksum is ours.
* ``Tester.stop()`` only stops the cyclic tasks: its ``can.Notifier`` thread keeps reading the bus, so the
  fixture stops ``tester._notifier`` itself before shutting the buses down.
* Nothing else may call ``recv()`` on the Tester's bus: the Notifier would lose those frames. Timing is
  taken in the Tester's ``on_message`` callback instead.
* The DBC's BA_ "DBName" makes cantools define a bus ("lp19_gateway") and put every message on it, so the
  Tester needs that bus name (``db.buses[0].name``); with the default None it refuses to start.
* ``decode_choices=False``: expect() compares raw numbers (GatewayState 2, not "READY").

Real time by nature: the whole module runs about 2 s of bus time.
"""

from __future__ import annotations

import statistics
import threading
import time
import uuid

import can
import cantools
import cantools.tester
import pytest

from dbc import DBC_PATH
from gateway import runtime
from gateway.codec import SENSOR_MESSAGES, frame_crc
from gateway.config import GatewayConfig
from gateway.core import GatewayCore
from gateway.j1939 import parse_id
from gateway.safety import State
from sim.machine import extensions_at

VALVES = ("ValveBoomSetpoint", "ValveArmSetpoint", "ValveStandSetpoint")
NEUTRAL_STICK = {"XNeutralStatus": 1, "XLeftNegativeStatus": 0, "XRightPositiveStatus": 0, "XPosition": 0,
                 "YNeutralStatus": 1, "YBackNegativeStatus": 0, "YForwardPositiveStatus": 0, "YPosition": 0,
                 "XDetentStatus": 3, "YDetentStatus": 3, "Button1": 0}
PUSHED_STICK = dict(NEUTRAL_STICK, YNeutralStatus=0, YForwardPositiveStatus=1, YPosition=100.0)
"""Y full forward (100 % = raw 1000): the CGD toward the tree."""
ENABLE = {"Button1": 1}


class SensorSender(threading.Thread):
    """Sends the three sensor messages every 10 ms through the Tester, with a rolling counter and the CRC."""

    def __init__(self, tester: cantools.tester.Tester, db, rods_mm: tuple[float, float, float]) -> None:
        super().__init__(daemon=True)
        self.tester, self.db, self.rods_mm = tester, db, rods_mm
        self.stop_event = threading.Event()
        self.sent = 0

    def signals(self, name: str, rod_mm: float, counter: int) -> dict[str, float]:
        msg = self.db.get_message_by_name(name)
        sig = {"RodExtension": rod_mm, "SensorStatus": 0, "Counter": counter, "Crc": 0}
        data = msg.encode(sig, scaling=True, padding=False, strict=True)
        return dict(sig, Crc=frame_crc(parse_id(msg.frame_id).pgn, data))

    def run(self) -> None:
        counter = 0
        next_t = time.monotonic()
        while not self.stop_event.is_set():
            for name, rod in zip(SENSOR_MESSAGES, self.rods_mm):
                self.tester.send(name, self.signals(name, rod, counter))
                self.sent += 1
            counter = (counter + 1) % 16
            next_t += 0.010
            pause = next_t - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            else:
                next_t = time.monotonic()


class Harness:
    """The running gateway, the Tester and the sensor sender; ``log`` holds (monotonic time, name, signals)."""

    def __init__(self, machine) -> None:
        self.channel = f"lp19-tester-{uuid.uuid4().hex[:8]}"
        self.gw_bus = can.Bus(interface="virtual", channel=self.channel, ignore_config=True)
        self.tester_bus = can.Bus(interface="virtual", channel=self.channel, ignore_config=True)
        self.db = cantools.database.load_file(str(DBC_PATH))
        self.log: list[tuple[float, str, dict]] = []
        bus_name = self.db.buses[0].name  # "lp19_gateway", from BA_ "DBName"
        self.tester = cantools.tester.Tester("GATEWAY", self.db, self.tester_bus, bus_name, decode_choices=False,
                                             on_message=lambda m: self.log.append((time.monotonic(), m.name,
                                                                                  dict(m.signals))))
        for name in SENSOR_MESSAGES:
            self.tester.disable(name)
        self.tester.messages["BJM1"].update(NEUTRAL_STICK)
        self.core = GatewayCore(GatewayConfig(), machine)
        self.stop = threading.Event()
        self.closed = False
        self.stats: runtime.LoopStats | None = None
        self.gateway = threading.Thread(target=self._run_gateway, daemon=True)
        start = machine.approach.min_reach_m
        rods = extensions_at(machine, start, machine.approach.height_m)
        self.sensors = SensorSender(self.tester, self.db, tuple(r * 1e3 for r in rods))  # type: ignore[arg-type]

    def _run_gateway(self) -> None:
        self.stats = runtime.run_realtime(self.core, self.gw_bus, duration_s=10.0, should_stop=self.stop.is_set)

    def stick(self, **signals) -> None:
        self.tester.messages["BJM1"].update(signals)

    def start(self, stick: dict) -> None:
        self.tester.messages["BJM1"].update(stick)
        self.gateway.start()
        self.tester.start()
        self.sensors.start()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.sensors.stop_event.set()
        self.sensors.join(1.0)
        self.tester.stop()
        self.tester._notifier.stop()  # Tester.stop() leaves its Notifier thread reading the bus
        self.stop.set()
        self.gateway.join(2.0)
        self.tester_bus.shutdown()
        self.gw_bus.shutdown()

    def expect_where(self, name: str, pred, timeout: float) -> dict:
        """Tester.expect() for a condition other than equality: the first `name` frame for which pred holds."""
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            m = self.tester.expect(name, None, timeout=left)
            if m is not None and pred(m):
                return m
        raise AssertionError(f"no {name} satisfying the condition within {timeout} s")

    def times(self, name: str, since: float = 0.0, until: float = float("inf")) -> list[float]:
        return [t for t, n, _ in self.log if n == name and since <= t <= until]


@pytest.fixture
def harness(machine):
    h = Harness(machine)
    yield h
    h.close()


def test_gateway_through_cantools_tester(harness):
    h = harness
    h.start(PUSHED_STICK)  # stick deflected at power-on (enable released)
    t_boot = time.monotonic()

    # not ACTIVE: setpoints at 0, gateway waiting for the stick to come back to neutral
    assert h.tester.expect("ValveBoomSetpoint", {"SpoolCommand": 0, "ValveState": 0}, timeout=1.0) is not None
    assert h.tester.expect("GatewayStatus", {"GatewayState": State.WAIT_NEUTRAL}, timeout=1.0) is not None
    time.sleep(0.2)
    assert h.tester.expect("GatewayStatus", {"GatewayState": State.WAIT_NEUTRAL}, timeout=0.3) is not None

    # neutral -> READY
    t_neutral = time.monotonic()  # taken before the change: the gateway may answer before this thread resumes
    h.stick(**NEUTRAL_STICK)
    assert h.tester.expect("GatewayStatus", {"GatewayState": State.READY}, timeout=0.5) is not None

    # enable press -> ACTIVE; still 0 at neutral
    t_enable = time.monotonic()
    h.stick(**ENABLE)
    assert h.tester.expect("GatewayStatus", {"GatewayState": State.ACTIVE}, timeout=0.5) is not None
    h.tester.flush_input()
    assert h.tester.expect("ValveArmSetpoint", {"SpoolCommand": 0}, timeout=0.2) is not None

    # pushed -> non-zero spools, boom and arm retracting as the CGD goes out (coordinated mode)
    t_push = time.monotonic()
    h.stick(**dict(PUSHED_STICK, **ENABLE))
    boom = h.expect_where("ValveBoomSetpoint", lambda m: m["SpoolCommand"] != 0, timeout=0.5)
    arm = h.expect_where("ValveArmSetpoint", lambda m: m["SpoolCommand"] != 0, timeout=0.5)
    assert boom["SpoolCommand"] < 0 and boom["ValveState"] == 2 and boom["FailSafe"] == 0  # 2 = Retract
    assert arm["SpoolCommand"] < 0 and arm["ValveState"] == 2
    status = h.tester.expect("GatewayStatus", {"GatewayState": State.ACTIVE}, timeout=0.3)
    assert status is not None and status["SpeedCapFactor"] > 0.0
    time.sleep(0.1)
    t_end = time.monotonic()
    h.close()

    # every valve setpoint before the push was 0 (not ACTIVE, or ACTIVE at neutral)
    before = [s for t, n, s in h.log if n in VALVES and t < t_push]
    assert len(before) > 3 * 25 and all(s["SpoolCommand"] == 0 for s in before)
    # and before the enable press never ACTIVE
    assert all(s["GatewayState"] in (State.INIT, State.WAIT_NEUTRAL, State.READY)
               for t, n, s in h.log if n == "GatewayStatus" and t < t_enable)
    assert all(s["GatewayState"] in (State.INIT, State.WAIT_NEUTRAL)
               for t, n, s in h.log if n == "GatewayStatus" and t < t_neutral)

    # setpoints every ~10 ms, status every ~100 ms
    ts = h.times("ValveBoomSetpoint", t_boot, t_end)
    gaps = [b - a for a, b in zip(ts, ts[1:])]
    print(f"\nValveBoomSetpoint: {len(ts)} frames, median gap {statistics.median(gaps) * 1e3:.2f} ms, "
          f"mean {statistics.mean(gaps) * 1e3:.2f} ms, max {max(gaps) * 1e3:.1f} ms")
    assert 0.008 <= statistics.median(gaps) <= 0.012
    assert 0.008 <= statistics.mean(gaps) <= 0.015
    st = h.times("GatewayStatus", t_boot, t_end)
    assert 0.08 <= statistics.mean(b - a for a, b in zip(st, st[1:])) <= 0.12
    assert len(h.times("ValveArmSetpoint", t_boot, t_end)) == pytest.approx(len(ts), abs=2)

    # a clean run: nothing rejected, no fault
    assert sum(h.core.counters.values()) == 0, h.core.counters
    assert not h.core.report.active_faults
    assert h.stats is not None and h.stats.frames_in >= h.sensors.sent
