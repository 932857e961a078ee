"""One test per fault, through GatewayCore.step with real frames on a simulated clock and the CGD moving.

Every case starts the same way (tests/gateway_helpers.Rig): boot at neutral -> READY, enable -> ACTIVE,
joystick full forward for 1 s so the CGD is moving and the rods (and their sensor frames) change. Then the
case's fault is injected into the frames the gateway receives, and the test checks, with numbers:

* detection: the first FAULT cycle is exactly the first cycle in which the condition is visible to the
  gateway in its inputs (``detectable``), and the cycle before was still ACTIVE with the CGD driven. For a
  bad frame that is the very step that receives it (frame faults are immediate). For a timeout it is the
  first step where the age of the last good frame exceeds the limit: nothing is wrong before that, so
  "within one cycle" means "in the cycle the age first exceeds 60 ms (joystick) / 50 ms (sensor)".
  Counted faults (checksum, counter) and the innovation gate fire on the 5th bad frame in a row: that
  frame's step. The valve frames of the detection step already command 0 with FailSafe set.
* the DM1 the gateway sends in that step (single frame, or TP.CM BAM + TP.DT when there are two DTCs),
  reassembled and parsed with gateway.j1939, carries exactly the Fault enum's SPN/FMI, amber and red lamps.
* the latch (gateway/safety.py module docstring: FAULT -> READY -> ACTIVE, "neutral seen with the fault
  gone, enable pressed to acknowledge, then pressed again"): enable presses while the cause persists do
  nothing; after the cause is gone the gateway stays in FAULT while the stick is deflected and while it is
  only released; the first enable rising edge at neutral gives READY in the step that receives it; a second
  press gives ACTIVE; only then do non-zero spools come back.
* no valve frame with a non-zero SpoolCommand from the detection step until that recovery.

Where 5 bad sensor frames in a row coincide with the 50 ms sensor timeout (5 missed 10 ms frames), whether
the timeout DTC comes in the same step depends on the float rounding of now - last_accepted; the test
computes it with the gateway's own arithmetic (``not age <= limit``) instead of guessing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import pytest

from gateway import safety
from gateway.codec import JoystickFrame, RejectReason, SensorFrame
from gateway.core import STROKE_TOLERANCE_M
from gateway.kinematics import modes
from gateway.plausibility import TwinConfig
from gateway.safety import EventKind, Fault, Source, State
from sim.operators import JoystickCommand

from gateway_helpers import (
    ENABLE, ENABLED, NEUTRAL, PUSH, Cycle, Rig, bad_crc, counters_frames, dm1_messages, is_joystick,
    is_sensor, map_frames, resealed_sensor, seal, sensor_fields, valve_frames, valve_spools,
)

BOOM, ARM, STAND = 0, 1, 2
DEFLECTED_NO_ENABLE = JoystickCommand(0.0, 1.0, {})
LIMITS = safety.Limits()
AGREE_S = TwinConfig().agree_s


def _exceeds(age_s: float, limit_s: float) -> bool:
    """The supervisor's own staleness test (safety._stale): not age <= limit."""
    return not age_s <= limit_s


@dataclass
class Injection:
    """What a case did to the rig: when it started, how to see the condition, what to expect, how to undo it."""

    t0: float
    detectable: Callable[[Cycle], bool]
    faults: frozenset[Fault]
    extra: Callable[[Cycle], frozenset[Fault]] = lambda c: frozenset()
    undo: Callable[[], None] = lambda: None
    enable_at_neutral_while_present: bool = True
    """False where resting at neutral itself removes the cause (innovation: the filter is reset at neutral)."""


def _last_received(rig: Rig, pred: Callable) -> float:
    """Time of the last cycle whose received frames included one matching pred."""
    return max(c.t for c in rig.history if any(pred(f) for f in c.received))


def _tamper(rig: Rig, pred, fn) -> None:
    rig.tamper = map_frames(pred, fn)


def _frame_case(rig: Rig, pred, fn, fault: Fault) -> Injection:
    """A fault carried by one bad frame: detectable in the step that receives the first tampered frame."""
    t0 = rig.t
    _tamper(rig, pred, fn)
    seen = {"t": None}

    def detectable(c: Cycle) -> bool:
        if seen["t"] is None and any(pred(f) for f in c.received):
            seen["t"] = c.t
        return seen["t"] is not None

    return Injection(t0, detectable, frozenset({fault}))


def _counted_case(rig: Rig, cylinder: int, fn, fault: Fault, *, counts_as_accepted: bool) -> Injection:
    """A counted sensor fault: detectable on the 5th bad frame in a row (integrity_fault_threshold)."""
    t0 = rig.t
    last_good = _last_received(rig, lambda f: is_sensor(rig.db, f, cylinder))
    _tamper(rig, lambda f: is_sensor(rig.db, f, cylinder), fn)
    n = {"bad": 0}

    def detectable(c: Cycle) -> bool:
        n["bad"] += sum(1 for f in c.received if is_sensor(rig.db, f, cylinder))
        return n["bad"] >= LIMITS.integrity_fault_threshold

    def extra(c: Cycle) -> frozenset[Fault]:
        if counts_as_accepted or not _exceeds(c.t - last_good, LIMITS.sensor_timeout_s):
            return frozenset()
        return frozenset({safety.fault_for(safety.FaultKind.TIMEOUT, safety.CYLINDERS[cylinder])})

    return Injection(t0, detectable, frozenset({fault}), extra)


# ---- the cases ---------------------------------------------------------------------------------------------

def joystick_timeout(rig: Rig) -> Injection:
    """BJM1 stops (every frame dropped): 3 missed 20 ms periods -> age > 60 ms."""
    t_last = _last_received(rig, lambda f: is_joystick(rig.db, f))
    t0 = rig.t
    _tamper(rig, lambda f: is_joystick(rig.db, f), lambda t, f: None)
    return Injection(t0, lambda c: _exceeds(c.t - t_last, LIMITS.joystick_timeout_s),
                     frozenset({Fault.JOYSTICK_TIMEOUT}))


def _joystick_raw(rig: Rig, y_raw: int):
    frame = rig.db.encode_joystick(0.0, 1.0, {ENABLE: 1}, y_raw_override=y_raw)
    return lambda t, f: (frame.arbitration_id, frame.data, True)


def joystick_error(rig: Rig) -> Injection:
    """YPosition 1022 (error), stick still pushed and enable held."""
    return _frame_case(rig, lambda f: is_joystick(rig.db, f), _joystick_raw(rig, 1022), Fault.JOYSTICK_ERROR)


def joystick_not_available(rig: Rig) -> Injection:
    """YPosition 1023 (not available)."""
    return _frame_case(rig, lambda f: is_joystick(rig.db, f), _joystick_raw(rig, 1023),
                       Fault.JOYSTICK_NOT_AVAILABLE)


def joystick_out_of_range(rig: Rig) -> Injection:
    """YPosition 1010: above full deflection (1000), below the 1022/1023 codes."""
    return _frame_case(rig, lambda f: is_joystick(rig.db, f), _joystick_raw(rig, 1010),
                       Fault.OUT_OF_RANGE_JOYSTICK)


def joystick_wrong_length(rig: Rig) -> Injection:
    """BJM1 with the right id and 7 bytes."""
    return _frame_case(rig, lambda f: is_joystick(rig.db, f), lambda t, f: (f[0], f[1][:7], f[2]),
                       Fault.WRONG_LENGTH_JOYSTICK)


def _sensor_timeout(cylinder: int) -> Callable[[Rig], Injection]:
    def case(rig: Rig) -> Injection:
        """Every frame of one sensor dropped: age of the last accepted measurement > 50 ms."""
        t_last = _last_received(rig, lambda f: is_sensor(rig.db, f, cylinder))
        t0 = rig.t
        _tamper(rig, lambda f: is_sensor(rig.db, f, cylinder), lambda t, f: None)
        fault = safety.fault_for(safety.FaultKind.TIMEOUT, safety.CYLINDERS[cylinder])
        return Injection(t0, lambda c: _exceeds(c.t - t_last, LIMITS.sensor_timeout_s), frozenset({fault}))
    return case


def _without_twin(rig: Rig) -> None:
    """Switch the twin's check off (an infinite floor: never an alarm, always agreeing), to test a rule alone."""
    rig.core.twin_cfg = replace(rig.core.twin_cfg, floor_m=math.inf)


def sensor_step(rig: Rig) -> Injection:
    """The boom reading steps by 20 mm and stays there: the twin sees 20 mm the valves did not command, in the
    first stepped frame (before the NIS gate's 5 rejections). The readings then never agree with the twin's
    position, so the presses at neutral while the step is present do nothing (the filter's reset on the
    stepped reading no longer removes the cause)."""
    return _frame_case(rig, lambda f: is_sensor(rig.db, f, BOOM),
                       lambda t, f: resealed_sensor(rig.db, f, BOOM, add_m=0.020), Fault.NOT_RESPONDING_BOOM)


def sensor_innovation(rig: Rig) -> Injection:
    """The boom reading jumps by 20 mm and stays there: 5 NIS-gate rejections in a row latch the fault (the twin
    switched off: it would catch the step first, see sensor_step).

    The gateway rests the filter at neutral in FAULT (re-initialised on the current reading), which without the
    twin removes this cause by itself, so the 'enable while present' presses are made with the stick deflected.
    """
    _without_twin(rig)
    inj = _counted_case(rig, BOOM, lambda t, f: resealed_sensor(rig.db, f, BOOM, add_m=0.020),
                        Fault.SENSOR_INNOVATION_BOOM, counts_as_accepted=False)
    return replace(inj, enable_at_neutral_while_present=False)


def sensor_out_of_stroke(rig: Rig) -> Injection:
    """The boom reading drifts away smoothly (2 m/s^2 on the reading, capped at +0.25 m): the filter tracks it
    (no gate rejection) until the estimate is more than 5 mm beyond the 1120 mm stroke. The drift runs against
    the boom's command, which the twin would catch first; it is switched off here to test this rule alone
    (tests/test_plausibility.py tests the twin)."""
    _without_twin(rig)
    t0 = rig.t
    stroke = rig.machine.cylinders[BOOM].stroke_m
    _tamper(rig, lambda f: is_sensor(rig.db, f, BOOM),
            lambda t, f: resealed_sensor(rig.db, f, BOOM, add_m=min(0.25, (t - t0) ** 2)))

    def detectable(c: Cycle) -> bool:
        return c.report.pose is not None and c.report.pose.extension_m[BOOM] > stroke + STROKE_TOLERANCE_M

    return Injection(t0, detectable, frozenset({Fault.ROD_OUT_OF_STROKE_BOOM}))


def sensor_checksum(rig: Rig) -> Injection:
    """Every boom frame with a broken CRC: error counter +1 per frame, fault at 5."""
    return _counted_case(rig, BOOM, lambda t, f: bad_crc(f), Fault.CHECKSUM_BOOM, counts_as_accepted=False)


def sensor_counter_repeat(rig: Rig) -> Injection:
    """The boom counter stuck at the last good value (a replayed frame is not used)."""
    last = [f for c in rig.history for f in c.received if is_sensor(rig.db, f, BOOM)][-1]
    held = rig.db.decode(*last).counter
    return _counted_case(rig, BOOM, lambda t, f: resealed_sensor(rig.db, f, BOOM, counter=held),
                         Fault.COUNTER_BOOM, counts_as_accepted=False)


def sensor_counter_jump(rig: Rig) -> Injection:
    """The arm counter steps by 2 every frame (one frame 'lost' each time; the value is still used)."""
    n = {"k": 0}

    def fn(t, f):
        n["k"] += 1
        c = rig.db.decode(*f).counter
        return resealed_sensor(rig.db, f, ARM, counter=(c + n["k"]) % 16)

    return _counted_case(rig, ARM, fn, Fault.COUNTER_ARM, counts_as_accepted=True)


def sensor_out_of_range(rig: Rig) -> Injection:
    """Stand RodExtension raw 31000 = 1550 mm, beyond the DBC's 0..1500 mm, in a correctly sealed frame."""
    return _frame_case(rig, lambda f: is_sensor(rig.db, f, STAND),
                       lambda t, f: resealed_sensor(rig.db, f, STAND, raw_rod=31000), Fault.OUT_OF_RANGE_STAND)


def sensor_not_available(rig: Rig) -> Injection:
    """Boom RodExtension raw 0xFFFF (not available)."""
    return _frame_case(rig, lambda f: is_sensor(rig.db, f, BOOM),
                       lambda t, f: resealed_sensor(rig.db, f, BOOM, raw_rod=0xFFFF), Fault.SENSOR_NOT_AVAILABLE_BOOM)


def sensor_wrong_length(rig: Rig) -> Injection:
    """CylArmPosition with the right id and 6 bytes."""
    return _frame_case(rig, lambda f: is_sensor(rig.db, f, ARM), lambda t, f: (f[0], f[1][:6], f[2]),
                       Fault.WRONG_LENGTH_ARM)


class _NanCoordinator:
    """Delegates to the real coordinator but returns NaN in the boom spool (no frame can carry a NaN)."""

    def __init__(self, real) -> None:
        self.real = real

    def coordinated(self, *args, **kw):
        state, out = self.real.coordinated(*args, **kw)
        return state, replace(out, spool_permille=(math.nan,) + tuple(out.spool_permille[1:]))

    def manual(self, *args, **kw):
        return self.real.manual(*args, **kw)

    def with_valves(self, valves):
        return _NanCoordinator(self.real.with_valves(valves))


def command_nan(rig: Rig) -> Injection:
    """NaN in the coordinator's output, forced by wrapping the coordinator: NOT_FINITE in that step.

    The coordinator only runs in ACTIVE, so the cause cannot be 'present' in FAULT; the enable presses
    while present are therefore not meaningful here (test_nan_command_persisting_refaults_at_once covers
    re-enabling with the NaN still there).
    """
    t0 = rig.t
    real = rig.core.coordinator
    rig.core.coordinator = _NanCoordinator(real)

    def undo() -> None:
        rig.core.coordinator = real

    return Injection(t0, lambda c: True, frozenset({Fault.NOT_FINITE}), undo=undo,
                     enable_at_neutral_while_present=False)


def sensor_nan(rig: Rig) -> Injection:
    """A NaN arm reading, forced by wrapping GatewayDatabase.decode: treated as out of range, same step."""
    t0 = rig.t
    real = rig.core.db.decode

    def decode(arbitration_id, data, is_extended=True):
        d = real(arbitration_id, data, is_extended)
        return replace(d, rod_m=math.nan) if isinstance(d, SensorFrame) and int(d.cylinder) == ARM else d

    rig.core.db.decode = decode  # type: ignore[method-assign]

    def undo() -> None:
        del rig.core.db.decode

    return Injection(t0, lambda c: True, frozenset({Fault.OUT_OF_RANGE_ARM}), undo=undo)


CASES: dict[str, Callable[[Rig], Injection]] = {
    "joystick-timeout": joystick_timeout,
    "joystick-error-1022": joystick_error,
    "joystick-not-available-1023": joystick_not_available,
    "joystick-out-of-range": joystick_out_of_range,
    "joystick-wrong-length": joystick_wrong_length,
    "sensor-timeout-boom": _sensor_timeout(BOOM),
    "sensor-timeout-stand": _sensor_timeout(STAND),
    "sensor-step-20mm": sensor_step,
    "sensor-innovation-20mm": sensor_innovation,
    "sensor-out-of-stroke": sensor_out_of_stroke,
    "sensor-checksum": sensor_checksum,
    "sensor-counter-repeat": sensor_counter_repeat,
    "sensor-counter-jump": sensor_counter_jump,
    "sensor-out-of-dbc-range": sensor_out_of_range,
    "sensor-not-available": sensor_not_available,
    "sensor-wrong-length": sensor_wrong_length,
    "nan-in-command": command_nan,
    "nan-in-sensor-reading": sensor_nan,
}


# ---- the generic fault test ----------------------------------------------------------------------------------

def _press_sequence(rig: Rig, base: JoystickCommand, presses: int = 2) -> list[Cycle]:
    """Release / press enable `presses` times (60 ms each, 3 joystick frames) on top of `base`'s axes."""
    cycles = []
    for _ in range(presses):
        cycles += rig.run(0.06, replace(base, buttons={}))
        cycles += rig.run(0.06, replace(base, buttons={ENABLE: 1}))
    return cycles


def _first_cycle_receiving(rig: Rig, cycles: list[Cycle], enable: bool) -> Cycle:
    """The first of cycles that received a valid BJM1 with enable pressed (or released)."""
    for c in cycles:
        for f in c.received:
            if is_joystick(rig.db, f):
                d = rig.db.decode(*f)
                if isinstance(d, JoystickFrame) and d.pressed(ENABLE) == enable:
                    return c
    raise AssertionError("no such joystick frame")


@pytest.mark.parametrize("name", list(CASES))
def test_fault_stops_reports_and_latches(machine, name):
    rig = Rig(machine)
    rig.to_moving()
    inj = CASES[name](rig)

    # -- detection: the first FAULT step is the first step the condition is visible in --------------------
    cycles: list[Cycle] = []
    detect = None
    for _ in range(100):
        c = rig.cycle()
        cycles.append(c)
        if inj.detectable(c):
            detect = c
            break
        assert c.report.state == State.ACTIVE, (c.t, c.report.active_faults)
        assert any(valve_spools(rig.db, c.sent)), f"CGD not driven at {c.t:.2f} s before detection"
    assert detect is not None, "condition never became visible"
    delay_ms = (detect.t - inj.t0) * 1e3
    expected = inj.faults | inj.extra(detect)
    assert detect.report.state == State.FAULT, (name, detect.t, detect.report.active_faults)
    assert detect.report.active_faults == expected
    vf = valve_frames(rig.db, detect.sent)
    assert [v.spool_permille for v in vf] == [0, 0, 0] and all(v.failsafe for v in vf)
    print(f"{name}: FAULT {delay_ms:.0f} ms after the injection, in the step the condition became visible; "
          f"DTCs {sorted((f.spn, f.fmi) for f in expected)}")

    # -- DM1 in that very step ----------------------------------------------------------------------------
    rig.run(0.15)  # lets a BAM's TP.DT packets (50 ms apart) go out
    dm1 = [d for d in dm1_messages(rig.sent_since(detect.t)) if d.started_s == detect.t]
    assert len(dm1) == 1, dm1
    assert dm1[0].codes == {(f.spn, f.fmi) for f in expected}
    assert dm1[0].via_bam == (len(expected) > 1)
    assert all(d.occurrence == 1 for d in dm1[0].dtcs)
    assert dm1[0].lamps.amber_warning == 1 and dm1[0].lamps.red_stop == 1

    # -- enable while the cause persists does nothing ----------------------------------------------------
    base = NEUTRAL if inj.enable_at_neutral_while_present else DEFLECTED_NO_ENABLE
    if name != "nan-in-command":
        for c in _press_sequence(rig, base):
            assert c.report.state == State.FAULT, (c.t, c.report.state)

    # -- cause removed: still FAULT while deflected, and at neutral until enable -------------------------
    rig.tamper = None
    inj.undo()
    # the cause is gone once the readings have agreed with the twin for agree_s (gateway.plausibility)
    for c in (rig.run(0.1 + AGREE_S, PUSH) + _press_sequence(rig, DEFLECTED_NO_ENABLE, 1)
              + rig.run(0.2, NEUTRAL)):
        assert c.report.state == State.FAULT, (c.t, c.report.state, c.report.active_faults)
    assert rig.last.report.active_faults, "faults must stay latched until acknowledged"
    assert rig.last.report.recommendation == int(modes.Recommendation.PRESS_ENABLE)

    ack = rig.run(0.1, ENABLED)
    edge = _first_cycle_receiving(rig, ack, enable=True)
    assert [c.report.state for c in ack if c.t < edge.t] == [State.FAULT] * sum(c.t < edge.t for c in ack)
    assert all(c.report.state == State.READY for c in ack if c.t >= edge.t)
    assert not edge.report.active_faults
    for c in rig.run(0.1, NEUTRAL):
        assert c.report.state == State.READY
    press = rig.run(0.1, ENABLED)
    edge2 = _first_cycle_receiving(rig, press, enable=True)
    assert edge2.report.state == State.ACTIVE

    # -- no non-zero spool from detection until ACTIVE again; then motion resumes -------------------------
    stopped = [s for t, s in rig.spools_since(detect.t) if t <= edge2.t]
    assert stopped and all(s == (0, 0, 0) for s in stopped)
    rig.run_until(lambda c: any(valve_spools(rig.db, c.sent)), 0.5, PUSH)
    dm1_after = dm1_messages(rig.sent_since(edge.t))
    assert dm1_after and dm1_after[0].codes == set() and dm1_after[0].lamps.amber_warning == 0


# ---- counted faults: the up/down counter in numbers --------------------------------------------------------

def _crc_pattern(rig: Rig, pattern: str) -> list[tuple[Cycle, int]]:
    """Boom frames bad ('x') or good ('.') in the given order, one per 10 ms cycle; with the error count after each."""
    seq = iter(pattern)
    rig.tamper = map_frames(lambda f: is_sensor(rig.db, f, BOOM),
                            lambda t, f: bad_crc(f) if next(seq, ".") == "x" else f)
    out = []
    for _ in pattern:
        c = rig.cycle()
        out.append((c, rig.core.supervisor.error_counts[(Source.BOOM, EventKind.BAD_CHECKSUM)]))
    rig.tamper = None
    return out


def test_checksum_four_in_a_row_no_fault_five_in_a_row_fault(machine):
    rig = Rig(machine)
    rig.to_moving()
    rejected0 = rig.core.counters[RejectReason.BAD_CHECKSUM]

    # 4 bad in a row, then good ones: up to 4, back to 0 within 5 good frames, never a fault
    run = _crc_pattern(rig, "xxxx.....")
    assert [n for _, n in run[:4]] == [1, 2, 3, 4]
    assert max(n for _, n in run) == 4 and run[-1][1] == 0
    assert all(c.report.state == State.ACTIVE and any(valve_spools(rig.db, c.sent)) for c, _ in run)

    # 4 bad frames interleaved with good ones: below the threshold, no fault
    run = _crc_pattern(rig, "x.x.x.x." + "." * 8)
    assert max(n for _, n in run) == 1 and run[-1][1] == 0
    assert all(c.report.state == State.ACTIVE for c, _ in run)

    # one bad frame in three, for 0.6 s: the count never builds up
    run = _crc_pattern(rig, "x.." * 20)
    assert max(n for _, n in run) == 1
    assert all(c.report.state == State.ACTIVE and not c.report.active_faults for c, _ in run)
    assert rig.core.counters[RejectReason.BAD_CHECKSUM] - rejected0 == 4 + 4 + 20

    # 5 in a row: FAULT on the 5th, in that step, spools 0
    run = _crc_pattern(rig, "xxxxx")
    assert [n for _, n in run] == [1, 2, 3, 4, 5]
    assert [c.report.state for c, _ in run] == [State.ACTIVE] * 4 + [State.FAULT]
    assert Fault.CHECKSUM_BOOM in run[-1][0].report.active_faults
    assert valve_spools(rig.db, run[-1][0].sent) == (0, 0, 0)
    assert rig.core.counters[RejectReason.BAD_CHECKSUM] - rejected0 == 4 + 4 + 20 + 5


def test_checksum_count_goes_down_on_every_good_frame(machine):
    rig = Rig(machine)
    rig.to_moving()
    run = _crc_pattern(rig, "xxxx....")
    assert [n for _, n in run] == [1, 2, 3, 4, 3, 2, 1, 0]
    run = _crc_pattern(rig, "x." * 8)
    assert [n for _, n in run] == [1, 0] * 8
    assert all(c.report.state == State.ACTIVE and not c.report.active_faults for c, _ in run)


# ---- NaN ---------------------------------------------------------------------------------------------------

def test_nan_command_persisting_refaults_at_once(machine):
    """With the NaN still coming out of the coordinator, re-enabling ends in FAULT in the first coordinated step."""
    rig = Rig(machine)
    rig.to_moving()
    command_nan(rig)
    rig.run_until(lambda c: c.report.state == State.FAULT, 0.02)
    t_fault = rig.t
    for _ in range(3):
        rig.run(0.1, NEUTRAL)
        rig.run(0.1, ENABLED)
        rig.run(0.06, NEUTRAL)
        rig.run(0.1, ENABLED)
        rig.run(0.1, PUSH)
    states = [c.report.state for c in rig.history if c.t >= t_fault]
    assert State.READY in states and State.FAULT in states
    assert all(s == (0, 0, 0) for _, s in rig.spools_since(t_fault))
    assert Fault.NOT_FINITE in rig.last.report.active_faults


def _nan_joystick_axis(rig: Rig) -> None:
    real = rig.core.db.decode

    def decode(arbitration_id, data, is_extended=True):
        d = real(arbitration_id, data, is_extended)
        return replace(d, y=math.nan) if isinstance(d, JoystickFrame) else d

    rig.core.db.decode = decode  # type: ignore[method-assign]


def test_nan_joystick_axis_is_not_finite_and_stops(machine):
    rig = Rig(machine)
    rig.to_moving()
    _nan_joystick_axis(rig)
    joystick_id = rig.db.ids["BJM1"]
    for _ in range(3):
        c = rig.cycle()
        if any(i == joystick_id for i, _, _ in c.received):
            break
    assert c.report.state == State.FAULT and Fault.NOT_FINITE in c.report.active_faults
    assert valve_spools(rig.db, c.sent) == (0, 0, 0)


# ---- frames to ignore -----------------------------------------------------------------------------------------

def test_unknown_ids_and_other_sources_are_ignored_and_counted(machine):
    """Junk on the bus while moving: never a fault, every frame counted, GatewayCounters reports the counts."""
    rig = Rig(machine)
    rig.to_moving()
    db = rig.db
    before = dict(rig.core.counters)
    foreign_stick = db.encode_joystick(0.0, 0.0, {ENABLE: 1}, y_raw_override=1022)  # an error, from SA 0x14
    junk = [
        (0x18FEF100, bytes(8), True),                                   # CCVS from an engine: unknown PGN
        (0x123, bytes(8), False),                                       # 11-bit id
        (0x18FF9930, bytes(3), True),                                   # unknown proprietary PGN, short
        ((foreign_stick.arbitration_id & ~0xFF) | 0x14, foreign_stick.data, True),
        seal(db, "CylBoomPosition", {"RodExtension": 0, "SensorStatus": 0, "Counter": 0}, sa=0x40),
        (db.ids["CylArmPosition"] & ~0xFF | 0x41, bytes(5), True),     # wrong length AND other source
    ]
    assert all(v == 0 for v in before.values())
    t0 = rig.t
    junk_at: list[float] = []
    for i in range(200):  # 2 s, junk every other cycle
        extra = junk if i % 2 == 0 else []
        c = rig.cycle(extra=extra)
        if extra:
            junk_at.append(c.t)
        assert c.report.state == State.ACTIVE and not c.report.active_faults
        assert any(valve_spools(db, c.sent))
    n = len(junk_at)
    assert rig.core.counters[RejectReason.UNKNOWN_ID] == 3 * n
    assert rig.core.counters[RejectReason.OTHER_SOURCE] == 3 * n
    assert all(v == 0 for r, v in rig.core.counters.items()
               if r not in (RejectReason.UNKNOWN_ID, RejectReason.OTHER_SOURCE))
    frames = counters_frames(db, rig.sent_since(t0))
    assert len(frames) == 2, "GatewayCounters is sent every second"
    (t1, first), (t2, second) = frames
    k1 = sum(1 for t in junk_at if t <= t1 + 1e-9)
    assert 0 < 3 * k1 < 250
    assert first["UnknownIdCount"] == 3 * k1 and first["OtherSourceCount"] == 3 * k1
    assert first["WrongLengthCount"] == first["BadChecksumCount"] == first["OutOfRangeCount"] == 0
    k2 = sum(1 for t in junk_at if t <= t2 + 1e-9)
    assert 3 * k2 > 250
    assert second["UnknownIdCount"] == 250 and second["OtherSourceCount"] == 250, "saturates at 250"


# ---- start-up --------------------------------------------------------------------------------------------------

def test_boot_with_stick_deflected_waits_for_neutral_then_enable(machine):
    rig = Rig(machine)
    boot = rig.run(1.0, PUSH)  # pushed and enable held from power-on
    states = [c.report.state for c in boot]
    assert set(states) <= {State.INIT, State.WAIT_NEUTRAL}
    assert states[-1] == State.WAIT_NEUTRAL
    assert all(valve_spools(rig.db, c.sent) == (0, 0, 0) for c in boot)
    assert rig.node.machine.velocity_m_s == (0.0, 0.0, 0.0)
    assert rig.last.report.recommendation == int(modes.Recommendation.RELEASE_TO_NEUTRAL)

    # enable released but still deflected: still waiting; then neutral: READY, yet nothing moves
    for c in rig.run(0.2, DEFLECTED_NO_ENABLE):
        assert c.report.state == State.WAIT_NEUTRAL
    rest = rig.run(0.2, NEUTRAL)
    assert rest[-1].report.state == State.READY
    # deflecting again without enable: no motion in READY
    for c in rig.run(0.3, DEFLECTED_NO_ENABLE) + rig.run(0.06, NEUTRAL):
        assert c.report.state == State.READY and valve_spools(rig.db, c.sent) == (0, 0, 0)
    press = rig.run(0.1, ENABLED)
    assert _first_cycle_receiving(rig, press, enable=True).report.state == State.ACTIVE
    rig.run_until(lambda c: any(valve_spools(rig.db, c.sent)), 0.5, PUSH)
    assert not rig.last.report.active_faults


@pytest.mark.parametrize("raw, fault", [(1022, Fault.JOYSTICK_ERROR), (1023, Fault.JOYSTICK_NOT_AVAILABLE)])
def test_a_bad_joystick_frame_followed_by_a_good_one_in_the_same_cycle_still_faults(machine, raw, fault):
    """Every BJM1 of a cycle is checked for 1022/1023, not only the latest one the cycle keeps."""
    rig = Rig(machine)
    rig.to_moving()
    bad = rig.db.encode_joystick(0.0, 1.0, {ENABLE: 1}, y_raw_override=raw)
    good = rig.db.encode_joystick(0.0, 1.0, {ENABLE: 1})
    c = rig.cycle([(bad.arbitration_id, bad.data, True), (good.arbitration_id, good.data, True)])
    assert c.report.state == State.FAULT and fault in c.report.active_faults
    assert valve_spools(rig.db, c.sent) == (0, 0, 0)


def test_frozen_sensor_while_moving_is_caught(machine):
    """A boom reading frozen mid-motion: the filter may follow it as a deceleration, but the rod no longer follows
    its command, so NOT_RESPONDING (or the innovation gate) stops the machine within half a second."""
    rig = Rig(machine)
    rig.to_moving()
    frozen: dict[str, int] = {}

    def freeze(t, f):
        raw = frozen.setdefault("rod", sensor_fields(rig.db, f[1], "CylBoomPosition")["RodExtension"])
        return resealed_sensor(rig.db, f, BOOM, raw_rod=raw)

    t0 = rig.t
    rig.tamper = map_frames(lambda f: is_sensor(rig.db, f, BOOM), freeze)
    cycles = rig.run(0.6)
    faulted = [c for c in cycles if c.report.state == State.FAULT]
    assert faulted, "a frozen boom sensor during motion must fault"
    first = faulted[0]
    assert first.t - t0 <= 0.5
    assert first.report.active_faults & {Fault.NOT_RESPONDING_BOOM, Fault.SENSOR_INNOVATION_BOOM}
    assert valve_spools(rig.db, first.sent) == (0, 0, 0)
