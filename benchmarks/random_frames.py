"""Seeded random-frame run through the real cycle: decode -> safety -> coordinate -> encode (issue 5).

    .venv/bin/python benchmarks/random_frames.py --frames 1000000 --seed 1

Drives GatewayCore.step (the same pure step the runner, the bench and the tests call) with a mixture of

* healthy traffic: the three rod sensors every cycle (correct CRC, rolling counters, positions from a plant
  that integrates the gateway's own valve setpoints through the valve characteristic) and BJM1 every second
  cycle with enable held and random deflections, so the gateway spends a good share of cycles ACTIVE and
  moving (coordinated and manual);
* perturbed valid-looking frames: bad CRCs, replayed or skipped counters, rod jumps and readings at/over the
  stroke, sensor status error / not available, joystick 1022/1023/garbage positions, button errors;
* fully random frames: DBC ids with random source address and priority, random 29-bit and 11-bit ids,
  standard-frame flags, lengths 0..8 and 9..64 (CAN FD-ish), random payloads;
* random timing: cycle gaps 0..200 ms, repeated timestamps, and episodes that drop the joystick or a sensor.

After a fault the scripted operator releases, returns to neutral and presses enable twice (the recovery the
supervisor demands), so the run keeps going through FAULT -> READY -> ACTIVE.

Reports exceptions raised by step() (must be 0), frames/s and cycles/s, the share of cycles ACTIVE and with
non-zero spools, and a cheap independent check of every cycle's setpoints: a non-zero spool with the last
BJM1 invalid, older than the joystick timeout or without enable, or a sensor not received valid within the
sensor timeout, is counted as a violation (must be 0).
"""

from __future__ import annotations

import argparse
import json
import logging
import random
import sys
import time
import traceback
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gateway.codec import (  # noqa: E402
    SENSOR_MESSAGES, GatewayDatabase, JoystickFrame, SensorFrame, SensorStatus,
)
from gateway.config import GatewayConfig  # noqa: E402
from gateway.core import GatewayCore  # noqa: E402
from gateway.kinematics import load_machine  # noqa: E402
from gateway.safety import State  # noqa: E402
from gateway.valve import machine_valves, velocity_for_flow_m_s  # noqa: E402

Frame3 = tuple[int, bytes, bool]


class RandomFrameRun:
    """One seeded run; call run(n_frames) and read the counters."""

    def __init__(self, seed: int, garbage_rate: float = 1.2, perturb_rate: float = 0.1) -> None:
        self.rng = random.Random(seed)
        self.machine = load_machine()
        self.config = GatewayConfig()
        self.db = GatewayDatabase()
        self.valves = machine_valves(self.machine)
        self.strokes = [c.stroke_m for c in self.machine.cylinders]
        self.dbc_ids = sorted(self.db.ids.values())
        self.garbage_rate = garbage_rate
        self.perturb_rate = perturb_rate
        self.inputs = {self.db.ids["BJM1"]} | {self.db.ids[n] for n in SENSOR_MESSAGES}
        self.storm_left = 0
        self.calm_left = 0
        self.storm_cycles = 0
        self.frames = 0
        self.cycles = 0
        self.exceptions: Counter[str] = Counter()
        self.first_traceback: str | None = None
        self.states: Counter[str] = Counter()
        self.moving_cycles = 0
        self.violations = 0
        self.cores = 0
        self._new_core()

    # ---- the world -------------------------------------------------------------------------------------

    def _new_core(self) -> None:
        self.core = GatewayCore(self.config, self.machine)
        self.cores += 1
        self.t = 0.0
        r = self.rng
        self.rods = [self.strokes[i] * r.uniform(0.15, 0.85) for i in range(3)]
        self.counters = [r.randrange(16) for _ in range(3)]
        self.spools = (0.0, 0.0, 0.0)
        self.stick = (0.0, 0.0)
        self.stick_left = 0
        self.script: list[dict] = [{"enable": 0}] * 3 + [{"enable": 1}]
        self.dropout = {"joystick": 0, "sensor": 0, "sensor_i": 0}
        self.manual_wanted = r.random() < 0.3
        if self.manual_wanted:
            self.script = [{"enable": 0}] * 2 + [{"enable": 0, "toggle": 1}, {"enable": 0}, {"enable": 1}]
        # oracle
        self.js_at: float | None = None
        self.js_ok = False
        self.sensor_at: list[float | None] = [None, None, None]
        self.sensor_counter: list[int | None] = [None, None, None]

    def _gap(self) -> float:
        r = self.rng.random()
        if r < 0.90:
            return 0.010
        if r < 0.94:
            return 0.0
        if r < 0.97:
            return self.rng.choice((0.005, 0.015, 0.020))
        return self.rng.uniform(0.0, 0.2)

    def _advance_plant(self, dt: float) -> None:
        for i, (cyl, valve) in enumerate(zip(self.machine.cylinders, self.valves)):
            v = velocity_for_flow_m_s(cyl, valve.flow_l_min(round(self.spools[i])))
            self.rods[i] = min(max(self.rods[i] + v * dt, 0.0), self.strokes[i])

    def _random_frame(self, storm: bool) -> Frame3:
        """A random frame; outside a storm never on the exact id of a gateway input (BJM1, rod sensors)."""
        r = self.rng
        k = r.random()
        if k < 0.5:
            base = r.choice(self.dbc_ids)
            m = r.random()
            if m < 0.4 and (storm or base not in self.inputs):
                arb = base
            elif m < 0.4:
                arb = (base & ~0xFF) | ((base + r.randrange(1, 256)) & 0xFF)
            elif m < 0.8:
                arb = (base & ~0xFF) | r.randrange(256)
            else:
                arb = (base & 0x03FFFFFF) | (r.randrange(8) << 26)
        elif k < 0.8:
            arb = r.randrange(1 << 29)
        elif k < 0.95:
            arb = r.randrange(1 << 11)
        else:
            arb = r.randrange(1 << 32)
        n = r.choice((8, 8, 8, 8, r.randrange(9), r.randrange(9, 65)))
        return (arb, r.randbytes(n), r.random() < 0.92)

    def _sensor_frame(self, i: int, perturb: bool) -> Frame3:
        r = self.rng
        counter = self.counters[i]
        self.counters[i] = (counter + 1) % 16
        rod: float | None = self.rods[i]
        status = SensorStatus.OK
        corrupt = False
        if perturb:
            kind = r.randrange(7)
            if kind == 0:
                counter = (counter - 1) % 16                       # replay
            elif kind == 1:
                self.counters[i] = (self.counters[i] + r.randrange(2, 15)) % 16   # skip
            elif kind == 2:
                rod = self.rods[i] + r.uniform(-0.3, 0.3)           # jump
            elif kind == 3:
                rod = r.choice((0.0, self.strokes[i], self.strokes[i] + 0.003, 1.5, r.uniform(0.0, 1.5)))
            elif kind == 4:
                status = SensorStatus(r.randrange(1, 4))
            elif kind == 5:
                rod = None
            else:
                corrupt = True
        if rod is not None:
            rod = min(max(rod, 0.0), 1.5)
        f = self.db.encode_sensor(i, rod, status, counter)
        data = f.data
        if corrupt:
            b = bytearray(data)
            b[r.randrange(8)] ^= 1 << r.randrange(8)
            data = bytes(b)
        return (f.arbitration_id, bytes(data), True)

    def _joystick_frame(self, buttons: dict[int, int], perturb: bool) -> Frame3:
        r = self.rng
        x, y = self.stick
        xo = yo = None
        if perturb:
            kind = r.randrange(4)
            if kind == 0:
                xo = r.choice((1022, 1023))
            elif kind == 1:
                yo = r.randrange(1024)
            elif kind == 2:
                buttons = dict(buttons) | {r.randrange(1, 13): r.choice((2, 3))}
            else:
                x, y = r.uniform(-1, 1), r.uniform(-1, 1)
        f = self.db.encode_joystick(x, y, buttons, xo, yo)
        return (f.arbitration_id, bytes(f.data), True)

    def _operator(self) -> dict[int, int]:
        """Scripted operator: follows the recovery script, else holds enable with a random stick."""
        b = self.config.buttons
        state = self.core.report.state if self.core.report is not None else State.INIT
        r = self.rng
        if not self.script and state in (State.FAULT, State.READY, State.WAIT_NEUTRAL):
            self.script = [{"enable": 0}] * r.randrange(2, 5) + [{"enable": 1}, {"enable": 0}, {"enable": 1}]
        if self.script:
            step = self.script.pop(0)
            self.stick = (0.0, 0.0)
            return {b.enable: step.get("enable", 0), b.mode_toggle: step.get("toggle", 0)}
        if self.stick_left <= 0:
            self.stick_left = r.randrange(5, 150)
            c = r.random()
            if c < 0.2:
                self.stick = (0.0, 0.0)
            elif c < 0.5:
                self.stick = (r.choice((-1.0, 0.0, 1.0)), r.choice((-1.0, 0.0, 1.0)))
            else:
                self.stick = (round(r.uniform(-1, 1), 3), round(r.uniform(-1, 1), 3))
            self.stand = (int(r.random() < 0.15), int(r.random() < 0.15))
            if r.random() < 0.02:
                self.script = [{"enable": 0}]   # dead-man release now and then
        self.stick_left -= 1
        ext, ret = getattr(self, "stand", (0, 0))
        return {b.enable: 1, b.stand_extend: ext, b.stand_retract: ret}

    # ---- one cycle --------------------------------------------------------------------------------------

    def _phase(self) -> bool:
        """Alternate calm phases (50..1000 cycles) and storms (5..100 cycles); True during a storm."""
        r = self.rng
        if self.storm_left > 0:
            self.storm_left -= 1
            self.storm_cycles += 1
            return True
        if self.calm_left > 0:
            self.calm_left -= 1
            return False
        self.calm_left = r.randrange(50, 1000)
        self.storm_left = r.randrange(5, 100)
        return False

    def _cycle(self) -> None:
        r = self.rng
        storm = self._phase()
        perturb = self.perturb_rate if storm else 0.0
        gap = (self._gap() if storm else 0.010) if self.cycles else 0.0
        self._advance_plant(gap)
        self.t += gap
        frames: list[Frame3] = []
        if storm and r.random() < 0.02:
            self.dropout["sensor"], self.dropout["sensor_i"] = r.randrange(3, 20), r.randrange(3)
        if storm and r.random() < 0.02:
            self.dropout["joystick"] = r.randrange(3, 20)
        for i in range(3):
            if self.dropout["sensor"] > 0 and self.dropout["sensor_i"] == i:
                continue
            frames.append(self._sensor_frame(i, r.random() < perturb))
        self.dropout["sensor"] -= 1
        buttons = self._operator()
        if self.dropout["joystick"] <= 0 and (self.cycles % 2 == 0 or r.random() < 0.1):
            frames.append(self._joystick_frame(buttons, r.random() < perturb))
        self.dropout["joystick"] -= 1
        n_garbage = 0
        while r.random() < self.garbage_rate / (1.0 + self.garbage_rate):
            n_garbage += 1
        for _ in range(n_garbage):
            frames.insert(r.randrange(len(frames) + 1), self._random_frame(storm))
        self._observe(frames)
        try:
            self.core.step(self.t, frames)
        except Exception as exc:  # noqa: BLE001 - counting them is the point
            self.exceptions[type(exc).__name__] += 1
            if self.first_traceback is None:
                self.first_traceback = traceback.format_exc()
            self._new_core()
            return
        finally:
            self.frames += len(frames)
            self.cycles += 1
        rep = self.core.report
        self.states[rep.state.name] += 1
        self.spools = rep.spool_permille
        if any(round(s) != 0 for s in self.spools):
            self.moving_cycles += 1
            self._judge()

    def _observe(self, frames: list[Frame3]) -> None:
        """Independent record of what was received (the benchmark's oracle)."""
        for arb, data, ext in frames:
            d = self.db.decode(arb, data, ext)
            if isinstance(d, JoystickFrame):
                self.js_at = self.t
                self.js_ok = d.valid and d.pressed(self.config.buttons.enable)
            elif isinstance(d, SensorFrame):
                i = int(d.cylinder)
                if d.counter != self.sensor_counter[i]:
                    self.sensor_at[i] = self.t
                self.sensor_counter[i] = d.counter

    def _judge(self) -> None:
        lim = self.config.safety
        ok = (self.js_ok and self.js_at is not None and self.t - self.js_at <= lim.joystick_timeout_s + 1e-9
              and all(a is not None and self.t - a <= lim.sensor_timeout_s + 1e-9 for a in self.sensor_at))
        self.violations += not ok

    def run(self, n_frames: int, progress: bool = False) -> float:
        t0 = time.perf_counter()
        next_report = 100_000
        while self.frames < n_frames:
            self._cycle()
            if self.cycles % 20_000 == 0 and self.rng.random() < 0.5:
                self._new_core()   # a fresh boot now and then (INIT, start-up timeouts)
            if progress and self.frames >= next_report:
                next_report += 100_000
                print(f"  {self.frames:>9,} frames, {time.perf_counter() - t0:6.1f} s", file=sys.stderr)
        return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=1_000_000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--garbage-rate", type=float, default=1.2, help="mean random frames per cycle")
    p.add_argument("--perturb-rate", type=float, default=0.1,
                   help="share of sensor/joystick frames perturbed during a storm")
    p.add_argument("--json", type=Path, help="also write the figures to this file")
    p.add_argument("--progress", action="store_true")
    p.add_argument("--log", action="store_true", help="keep the gateway's own log (state changes, rejected frames)")
    a = p.parse_args(argv)
    if not a.log:
        logging.disable(logging.CRITICAL)
    run = RandomFrameRun(a.seed, a.garbage_rate, a.perturb_rate)
    cpu0 = time.process_time()
    wall = run.run(a.frames, a.progress)
    cpu = time.process_time() - cpu0
    n_exc = sum(run.exceptions.values())
    figures = {
        "frames": run.frames, "cycles": run.cycles, "seed": a.seed, "boots": run.cores,
        "exceptions": n_exc, "exception_types": dict(run.exceptions), "violations": run.violations,
        "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
        "frames_per_s": round(run.frames / wall), "cycles_per_s": round(run.cycles / wall),
        "frames_per_cpu_s": round(run.frames / cpu), "cycles_per_cpu_s": round(run.cycles / cpu),
        "state_share": {k: round(v / run.cycles, 4) for k, v in sorted(run.states.items())},
        "moving_share": round(run.moving_cycles / run.cycles, 4),
        "frames_per_cycle": round(run.frames / run.cycles, 2),
        "storm_share": round(run.storm_cycles / run.cycles, 4),
    }
    print(f"random-frame run, seed {a.seed}: {run.frames:,} frames in {run.cycles:,} cycles "
          f"({figures['frames_per_cycle']} frames/cycle, {run.cores} boots, {figures['storm_share']:.0%} of cycles in storms)")
    print(f"  exceptions:        {n_exc} {dict(run.exceptions) if n_exc else ''}")
    print(f"  oracle violations: {run.violations}")
    print(f"  time:              {wall:.1f} s wall, {cpu:.1f} s CPU")
    print(f"  throughput:        {figures['frames_per_s']:,} frames/s, {figures['cycles_per_s']:,} cycles/s (wall); "
          f"{figures['frames_per_cpu_s']:,} frames/s, {figures['cycles_per_cpu_s']:,} cycles/s (CPU)")
    print("  states:            " + ", ".join(f"{k} {v:.1%}" for k, v in figures["state_share"].items()))
    print(f"  non-zero spools:   {figures['moving_share']:.1%} of cycles")
    if run.first_traceback:
        print("first exception:\n" + run.first_traceback, file=sys.stderr)
    if a.json:
        a.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 1 if n_exc or run.violations else 0


if __name__ == "__main__":
    raise SystemExit(main())
