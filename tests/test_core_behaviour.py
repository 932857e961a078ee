"""What one gateway cycle sends and decides (issue 18), through GatewayCore.step without the simulated machine:
the frames of every cycle and their periods, what the valves get in each state, which fault a given input
raises, the reject counters, the final clamp, the AVC profile's resolution, and the journal lines.

The inputs come from gateway_helpers.Bench, built with the gateway's own GatewayDatabase: three healthy sensors
every 10 ms at a pose that moves as the sent valve frames ask (the twin's own rod models) and the BJM1 every
20 ms. Each test builds its own core (building it is part of what is checked).
"""

from __future__ import annotations

import dataclasses
import logging
import math

import pytest

from gateway.codec import COUNTER_SIGNALS, ActiveMode, Rejected, RejectReason, SensorStatus, ValveState
from gateway.config import GatewayConfig, parse_config
from gateway import plausibility as pl
from gateway.j1939 import parse_id, read_dm1s
from gateway.safety import Fault, State

from gateway_helpers import CYCLE_S, ENABLE, MODE, STAND_EXTEND, STAND_RETRACT, Bench, adopt_converged

def frame_bytes(frame) -> tuple[int, bytes, bool]:
    return frame.arbitration_id, frame.data, True


# --- what every cycle sends ----------------------------------------------------------------------------------------

def test_every_cycle_sends_one_valve_frame_per_section_with_a_counter_rolling_over_16(machine):
    b = Bench(machine)
    counters = []
    for _ in range(20):
        v = b.valves(b.cycle())
        assert [int(f.section) for f in v] == [0, 1, 2]
        assert {(f.spool_permille, f.state, f.failsafe) for f in v} == {(0, ValveState.BLOCK, False)}
        assert len({f.counter for f in v}) == 1
        counters.append(v[0].counter)
    assert counters == [k % 16 for k in range(20)]


def test_status_every_100_ms_counters_and_dm1_every_second(machine):
    b = Bench(machine)
    b.run(2.05)
    times = {name: [t for t, f in b.sent_since(0.0) if f.arbitration_id == b.db.ids[name]]
             for name in ("GatewayStatus", "GatewayCounters", "DM1")}
    assert times["GatewayStatus"] == pytest.approx([round(0.1 * k, 9) for k in range(21)])
    assert times["GatewayCounters"] == pytest.approx([0.0, 1.0, 2.0])
    assert times["DM1"] == pytest.approx([0.0, 1.0, 2.0])


def test_a_periodic_frame_is_due_at_its_time_despite_float_sums(machine):
    """0.31 + 0.1 is 0.41000000000000003: the status is still sent in the cycle at 0.41 s."""
    b = Bench(machine)
    for t in (0.0, 0.31, 0.41, 0.5, 0.51):
        b.k = round(t / CYCLE_S)
        out = b.cycle()
        assert len(b.named(out, "GatewayStatus")) == (t != 0.5), t


def test_the_first_cycle_claims_the_address_and_the_cycle_frames_follow(machine):
    b = Bench(machine)
    out = b.cycle()
    assert parse_id(out[0].arbitration_id)[1:] == (0xEE00, 0x2A, 0xFF)            # Address Claimed, to all
    names = [next((n for n, i in b.db.ids.items() if i == f.arbitration_id), None) for f in out[1:]]
    assert names == ["ValveBoomSetpoint", "ValveArmSetpoint", "ValveStandSetpoint", "GatewayStatus",
                     "GatewayCounters", "DM1"]


def test_the_status_reports_state_mode_speed_mode_and_the_cgd(machine):
    b = Bench(machine)
    b.sensors_on = [False, False, False]
    s = b.signals(b.named(b.cycle(), "GatewayStatus")[0])
    assert (s["CgdX"], s["CgdY"]) == (-32768, -32768)                    # no pose before the sensors
    assert s["GatewayState"] == int(State.INIT) and s["SpeedMode"] == 0 and s["ActiveMode"] == 0
    b = Bench(machine, reach_m=6.0)
    b.run(0.11)
    s = b.signals(b.named(b.history[-1][1], "GatewayStatus")[0])
    assert s["GatewayState"] == int(State.READY)
    assert s["CgdX"] == pytest.approx(6000, abs=3) and s["CgdY"] == pytest.approx(-560, abs=3)
    assert s["SpeedCapFactor"] == 0.0
    d = Bench(machine, parse_config({"speed_mode": "diverter"}, "g.toml"))
    assert d.signals(d.named(d.cycle(), "GatewayStatus")[0])["SpeedMode"] == 1


def test_a_fault_puts_the_valves_in_block_with_the_fail_safe_bit_and_sends_the_dm1_at_once(machine):
    b = Bench(machine)
    b.to_ready()
    b.sensors_on[1] = False                                               # the arm sensor goes silent
    faulted = None
    for _ in range(10):
        out = b.cycle()
        if b.state is State.FAULT:
            faulted = out
            break
    assert faulted is not None and b.faults == {Fault.SENSOR_TIMEOUT_ARM}
    assert {(f.spool_permille, f.state, f.failsafe) for f in b.valves(faulted)} == {(0, ValveState.BLOCK, True)}
    dm1 = read_dm1s([(b.t, f) for f in faulted], 0x2A)
    assert len(dm1) == 1 and [(d.spn, d.fmi) for d in dm1[0].dtcs] == [(Fault.SENSOR_TIMEOUT_ARM.spn,
                                                                          Fault.SENSOR_TIMEOUT_ARM.fmi)]
    assert b.core.report.spool_permille == (0.0, 0.0, 0.0) and b.core.report.recommendation != 0


def test_neutral_frames_are_block_with_the_fail_safe_bit(machine):
    b = Bench(machine)
    b.cycle()
    frames = b.core.neutral_frames()
    v = [b.db.decode(*frame_bytes(f)[:2]) for f in frames]
    assert [(int(f.section), f.spool_permille, f.state, f.failsafe, f.counter) for f in v] == \
        [(i, 0, ValveState.BLOCK, True, 1) for i in range(3)]
    assert b.valves(b.cycle())[0].counter == 2                           # the counter goes on from there


# --- ACTIVE: the coordinator's spools go out ---------------------------------------------------------------------

def test_pushing_the_stick_in_active_sends_the_coordinators_spools_and_letting_go_of_enable_stops(machine):
    b = Bench(machine)
    b.to_active()
    assert {f.spool_permille for f in b.valves(b.history[-1][1])} == {0}   # at neutral: nothing moves
    out = b.run(0.2, y=1.0)
    v = b.valves(out)
    r = b.core.report
    assert r.state is State.ACTIVE and r.mode is ActiveMode.COORDINATED
    assert [f.spool_permille for f in v] == [round(s) for s in r.spool_permille]
    assert v[0].spool_permille < 0 and v[1].spool_permille < 0            # boom and arm retract: the CGD goes out
    assert [f.state for f in v[:2]] == [ValveState.RETRACT, ValveState.RETRACT]
    assert not any(f.failsafe for f in v)
    assert r.cgd_velocity_m_s[0] > 0 and r.speed_cap > 0 and r.pose is not None and r.pose.valid
    b.run(0.1)
    s = b.last_status()
    assert s["GatewayState"] == int(State.ACTIVE) and s["SpeedCapFactor"] > 0
    b.stick(buttons={})                                                  # enable released
    out = b.run(0.02)
    assert b.state is State.READY
    assert {f.spool_permille for f in b.valves(out)} == {0}
    assert b.core.report.cgd_velocity_m_s == (0.0, 0.0) and b.core.report.speed_cap == 0.0
    assert b.core.report.caps == {} and b.core.commanded_rods == (0.0, 0.0, 0.0)


def test_the_stand_buttons_drive_the_stand_in_manual_mode(machine):
    b = Bench(machine)
    b.to_ready()
    b.run(0.04, buttons={MODE: 1})
    b.run(0.04, buttons={})
    assert b.core.mode is ActiveMode.MANUAL
    b.run(0.04, buttons={ENABLE: 1})
    assert b.state is State.ACTIVE
    v = b.valves(b.run(0.2, buttons={ENABLE: 1, STAND_EXTEND: 1}))
    assert v[2].spool_permille > 0 and v[2].state is ValveState.EXTEND and v[0].spool_permille == 0
    v = b.valves(b.run(0.4, buttons={ENABLE: 1, STAND_RETRACT: 1}))
    assert v[2].spool_permille < 0 and v[2].state is ValveState.RETRACT
    b.run(0.1)
    assert b.last_status()["ActiveMode"] == 1


@pytest.mark.parametrize("speed_mode, pump_l_min", [("standard", 300.0), ("diverter", None)])
def test_manual_mode_shares_the_pump_of_its_speed_mode(machine, speed_mode, pump_l_min):
    """Manual mode, all three levers full for 0.3 s: in the standard speed mode the pump's 300 L/min is shared (the
    sent spools' flows add up to it, PUMP_FLOW in the status flags); with the diverter (520 L/min) the same levers
    ask for less than the pump gives: no share, larger spools."""
    from gateway.kinematics import modes
    from gateway.valve import machine_valves

    b = Bench(machine, parse_config({"speed_mode": speed_mode}, "g.toml"))
    b.to_ready()
    b.run(0.04, buttons={MODE: 1})
    b.run(0.04, buttons={})
    b.run(0.04, buttons={ENABLE: 1})
    spools = [f.spool_permille for f in b.valves(b.run(0.3, buttons={ENABLE: 1, STAND_EXTEND: 1}, x=-1.0, y=1.0))]
    flows = [abs(v.flow_l_min(float(s))) for v, s in zip(machine_valves(machine), spools)]
    assert b.state is State.ACTIVE and not b.faults
    if pump_l_min is not None:
        assert sum(flows) == pytest.approx(pump_l_min, rel=0.01)
        assert b.core.report.flags & int(modes.Mode.PUMP_FLOW)
    else:
        assert 310.0 < sum(flows) < 520.0 and not b.core.report.flags & int(modes.Mode.PUMP_FLOW)


def test_the_avc_profile_sends_the_spools_at_its_4_per_mille_resolution(machine):
    cfg = parse_config({"valves": {"profile": "avc"}}, "g.toml")
    b = Bench(machine, cfg)
    b.to_active()
    seen = set()
    for _ in range(30):
        out = b.cycle()
        b.stick(y=0.37 + 0.01 * (b.k % 7))
        v = b.valves(out)
        assert [f.arbitration_id for f in out if f.arbitration_id in b.db.valve_ids] == list(b.db.valve_ids)
        for f, s in zip(v, b.core.report.spool_permille):
            assert f.spool_permille % 4 == 0 and f.spool_permille == 4 * round(s / 4)
            seen.add(f.spool_permille)
    assert len(seen) > 3


# --- which fault a given input raises --------------------------------------------------------------------------

def test_a_silent_joystick_is_a_joystick_timeout(machine):
    b = Bench(machine)
    b.to_active()
    b.joystick_on = False
    b.run(0.1)
    assert b.state is State.FAULT and Fault.JOYSTICK_TIMEOUT in b.faults


@pytest.mark.parametrize("raw, fault", [(1022, Fault.JOYSTICK_ERROR), (1023, Fault.JOYSTICK_NOT_AVAILABLE)])
def test_a_joystick_position_of_1022_or_1023_is_its_error_or_not_available(machine, raw, fault):
    b = Bench(machine)
    b.to_active()
    bad = frame_bytes(b.db.encode_joystick(0.0, 0.0, {ENABLE: 1}, y_raw_override=raw))
    b.cycle(extra=[bad])
    assert b.state is State.FAULT and fault in b.faults


@pytest.mark.parametrize("state, fault", [(2, Fault.JOYSTICK_ERROR), (3, Fault.JOYSTICK_NOT_AVAILABLE)])
def test_an_enable_button_in_error_or_not_available_is_a_joystick_fault(machine, state, fault):
    b = Bench(machine)
    b.to_active()
    b.cycle(extra=[frame_bytes(b.db.encode_joystick(0.0, 0.0, {ENABLE: state}))])
    assert b.state is State.FAULT and fault in b.faults


def test_an_inconsistent_joystick_frame_is_a_joystick_error_and_counted(machine):
    b = Bench(machine)
    b.to_active()
    bad = frame_bytes(b.db.encode_joystick(0.0, 0.0, {ENABLE: 1}, y_raw_override=500))   # neutral status, 500
    b.cycle(extra=[bad])
    assert b.state is State.FAULT and Fault.JOYSTICK_ERROR in b.faults
    assert b.core.counters[RejectReason.INCONSISTENT] == 1


def test_a_joystick_position_above_full_is_out_of_range_not_an_error(machine):
    b = Bench(machine)
    b.to_active()
    bad = frame_bytes(b.db.encode_joystick(0.0, 1.0, {ENABLE: 1}, y_raw_override=1010))
    for _ in range(5):
        b.cycle(extra=[bad])
    assert b.core.counters[RejectReason.OUT_OF_RANGE] == 5
    assert Fault.OUT_OF_RANGE_JOYSTICK in b.faults and Fault.JOYSTICK_ERROR not in b.faults


def test_the_joysticks_own_dm1_with_an_active_dtc_is_a_joystick_error_until_it_clears(machine):
    b = Bench(machine)
    b.to_active()
    dm1_id = (6 << 26) | (0xFECA << 8) | b.db.joystick_sa
    active = bytes((0x04, 0xFF, 0x64, 0x00, 0x02, 0x01, 0xFF, 0xFF))        # SPN 100 FMI 2, count 1
    b.cycle(extra=[(dm1_id, active, True)])
    assert b.state is State.FAULT and Fault.JOYSTICK_ERROR in b.faults and b.core.joystick_dtcs_active
    b.cycle(extra=[(dm1_id, bytes((0, 0xFF, 0, 0, 0, 0, 0xFF, 0xFF)), True)])
    assert not b.core.joystick_dtcs_active
    assert b.core.counters[RejectReason.UNKNOWN_ID] == 0                 # the joystick's DM1 is not foreign


@pytest.mark.parametrize("cylinder, fault", [(0, Fault.SENSOR_TIMEOUT_BOOM), (2, Fault.SENSOR_TIMEOUT_STAND)])
def test_a_silent_sensor_is_its_timeout(machine, cylinder, fault):
    b = Bench(machine)
    b.to_active()
    b.sensors_on[cylinder] = False
    b.run(0.1)
    assert b.state is State.FAULT and b.faults == {fault}


def test_five_bad_checksums_in_a_row_are_a_checksum_fault_and_each_one_is_counted(machine):
    b = Bench(machine)
    b.to_active()
    for n in range(1, 6):
        frames = b.inputs()
        frames[1] = (frames[1][0], frames[1][1][:7] + bytes((frames[1][1][7] ^ 0xFF,)), True)
        b.cycle(replace=frames)
        assert b.core.counters[RejectReason.BAD_CHECKSUM] == n
        assert (Fault.CHECKSUM_ARM in b.faults) == (n == 5), n
    assert b.state is State.FAULT


def test_a_repeated_or_skipping_sensor_counter_is_counted(machine):
    b = Bench(machine)
    b.to_ready()
    frames = b.inputs()
    b.cycle(replace=frames)
    b.cycle(replace=frames)                                              # the same counters again
    assert b.core.counters[RejectReason.BAD_COUNTER] == 3
    b.counter = (b.counter + 5) % 16
    b.cycle(replace=b.inputs())                                          # counters skip 5: a jump
    assert b.core.counters[RejectReason.BAD_COUNTER] == 6


def test_five_repeated_counters_are_a_counter_fault(machine):
    b = Bench(machine)
    b.to_active()
    frames = b.inputs()
    for _ in range(6):
        b.cycle(replace=[frames[0]] + b.inputs()[1:])
    assert Fault.COUNTER_BOOM in b.faults and b.state is State.FAULT


def test_a_rod_reading_outside_its_stroke_is_a_fault_within_tolerance_it_is_not(machine):
    stroke = machine.cylinders[0].stroke_m
    for rod, fault in ((stroke + 0.004, False), (stroke + 0.006, True), (0.0, False)):
        b = Bench(machine)
        b.rods[0] = rod                                                  # read so from the first frame on
        b.run(0.1)
        assert (Fault.ROD_OUT_OF_STROKE_BOOM in b.faults) == fault, rod
        assert (b.state is State.FAULT) == fault


def test_a_sensor_status_error_is_not_available_and_counted(machine):
    b = Bench(machine)
    b.to_active()
    for _ in range(5):
        frames = b.inputs()
        frames[2] = frame_bytes(b.db.encode_sensor(2, b.rods[2], SensorStatus.ERROR, (b.counter - 1) % 16))
        b.cycle(replace=frames)
    assert b.core.counters[RejectReason.NOT_AVAILABLE] == 5
    assert Fault.SENSOR_NOT_AVAILABLE_STAND in b.faults


def test_a_sensor_frame_of_the_wrong_length_is_counted_and_faults(machine):
    b = Bench(machine)
    b.to_active()
    for _ in range(5):
        frames = b.inputs()
        frames[0] = (frames[0][0], frames[0][1][:6], True)
        b.cycle(replace=frames)
    assert b.core.counters[RejectReason.WRONG_LENGTH] == 5
    assert Fault.WRONG_LENGTH_BOOM in b.faults


def test_a_non_finite_clock_is_not_finite_and_sends_neutral_with_the_fail_safe_bit(machine):
    b = Bench(machine)
    b.to_active()
    b.run(0.1, y=1.0)
    out = b.cycle(t=math.nan)
    assert b.state is State.FAULT and b.faults == {Fault.NOT_FINITE}      # a bad time stamp times out nothing
    assert [(f.spool_permille, f.state, f.failsafe) for f in b.valves(out)] == [(0, ValveState.BLOCK, True)] * 3
    assert len(out) == 3
    r = b.core.report
    assert r.spool_permille == (0.0, 0.0, 0.0) and r.pose is None and r.cgd_velocity_m_s == (0.0, 0.0)
    assert b.core.commanded_rods == (0.0, 0.0, 0.0)


def test_a_non_finite_clock_in_the_first_cycle_is_not_finite_alone(machine):
    """The very first cycle with a NaN time (no earlier inputs to judge it with): NOT_FINITE alone, nothing sent
    (the address is not claimed yet), and 0.2 s of good cycles after it add no other fault."""
    b = Bench(machine)
    out = b.cycle(t=math.nan)
    assert out == [] and b.state is State.FAULT and b.faults == {Fault.NOT_FINITE}
    assert b.core.report.spool_permille == (0.0, 0.0, 0.0) and b.core.report.pose is None
    b.run(0.2)
    assert b.faults == {Fault.NOT_FINITE}


def test_a_non_finite_clock_does_not_count_the_last_cycles_events_again(machine):
    """Four bad arm checksums in a row (a fifth would be CHECKSUM_ARM), then a cycle with a NaN time: NOT_FINITE
    alone, the bad time stamp repeats no frame's event."""
    b = Bench(machine)
    b.to_active()
    for _ in range(4):
        frames = b.inputs()
        frames[1] = (frames[1][0], frames[1][1][:7] + bytes((frames[1][1][7] ^ 0xFF,)), True)
        b.cycle(replace=frames)
    b.cycle(t=math.nan)
    assert b.faults == {Fault.NOT_FINITE} and b.core.counters[RejectReason.BAD_CHECKSUM] == 4


def test_the_rejected_frames_kept_are_the_last_256(machine):
    """core.rejected_log keeps the last REJECTED_KEPT (256) rejections with their times, not more."""
    from gateway.core import REJECTED_KEPT

    b = Bench(machine)
    for _ in range(REJECTED_KEPT + 20):
        frames = b.inputs()
        frames[1] = (frames[1][0], frames[1][1][:7] + bytes((frames[1][1][7] ^ 0xFF,)), True)
        b.cycle(replace=frames)
    assert REJECTED_KEPT == 256 and len(b.core.rejected_log) == 256
    assert b.core.counters[RejectReason.BAD_CHECKSUM] == 276
    assert b.core.rejected_log[0][0] == pytest.approx(0.2) and b.core.rejected_log[-1][0] == pytest.approx(2.75)


def test_a_clock_that_steps_back_is_a_clock_fault_and_counted(machine):
    b = Bench(machine)
    b.to_active()
    t = b.t - 0.5
    out = b.cycle(t=t)
    assert Fault.CLOCK in b.faults and b.state is State.FAULT and b.core.clock_steps_back == 1
    # re-anchored on the new time base: status, counters and DM1 at once, then on their periods from there
    assert all(b.named(out, n) for n in ("GatewayStatus", "GatewayCounters", "TP_CM_BAM"))   # 2 DTCs: a BAM
    sent = [bool(b.named(b.cycle(t=t + 0.01 * k), "GatewayStatus")) for k in range(1, 11)]
    assert sent == [False] * 9 + [True]


def test_a_config_the_machine_cannot_run_is_a_config_fault_from_the_first_cycle(machine, caplog):
    cfg = GatewayConfig()
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, joystick_timeout_periods=3000))
    with caplog.at_level(logging.ERROR, logger="gateway"):
        b = Bench(machine, cfg)
    assert "safety.joystick_timeout_periods: 3000 is outside 2..5" in str(b.core.config_problem)
    assert [r.getMessage() for r in caplog.records if "CONFIG" in r.getMessage()] == [
        f"{b.core.config_problem}: CONFIG fault, no motion"]
    b.run(0.1, buttons={ENABLE: 1})
    assert Fault.CONFIG in b.faults and b.state is not State.ACTIVE


# --- the counters -------------------------------------------------------------------------------------------------

def test_every_rejected_frame_is_counted_by_reason_and_the_counters_frame_carries_them(machine):
    b = Bench(machine)
    b.run(0.5)
    db = b.db
    extra = [
        (0x18FF9999, bytes(8), True),                                     # foreign id
        (0x123, bytes(8), False),                                        # 11-bit
        ((db.ids["CylBoomPosition"] & ~0xFF) | 0x55, b.inputs()[0][1], True),   # the boom's PGN from SA 0x55
    ]
    b.cycle(extra=extra)
    c = b.core.counters
    assert (c[RejectReason.UNKNOWN_ID], c[RejectReason.OTHER_SOURCE]) == (2, 1)
    # a valve setpoint from the gateway's own address (its echo) decodes and is counted as not its input
    echo = db.encode_valve(0, 0, ValveState.BLOCK, False, 3)
    b.cycle(extra=[frame_bytes(echo)])
    assert c[RejectReason.OTHER_SOURCE] == 2
    b.run(0.6)
    s = b.signals(b.named([f for _, f in b.sent_since(1.0)], "GatewayCounters")[0])
    assert s[COUNTER_SIGNALS[RejectReason.UNKNOWN_ID]] == 2 and s[COUNTER_SIGNALS[RejectReason.OTHER_SOURCE]] == 2
    assert isinstance(b.core.rejected_log[-1][1], Rejected)


def test_frames_received_counts_every_frame(machine):
    b = Bench(machine)
    b.cycle()                                                            # 3 sensors + BJM1
    b.cycle(extra=[(0x18FF9999, bytes(8), True)])                       # 3 sensors + 1 foreign
    assert b.core.frames_received == 8


# --- the final clamp --------------------------------------------------------------------------------------------

def test_the_final_clamp_limits_to_full_spool_and_never_drives_a_rod_into_its_end_stop(machine):
    b = Bench(machine)
    b.run(0.05)
    pose = b.core.report.pose
    assert b.core._clamp(pose, (1500.0, -1500.0, 400.0)) == (1000.0, -1000.0, 400.0)
    assert b.core._clamp(None, (1500.0, -2000.0, -3.0)) == (1000.0, -1000.0, -3.0)
    end = dataclasses.replace(pose, extension_m=(machine.cylinders[0].stroke_m, 0.0, 0.3))
    assert b.core._clamp(end, (200.0, -200.0, 200.0)) == (0.0, 0.0, 200.0)     # into the stops: none
    assert b.core._clamp(end, (-200.0, 200.0, -200.0)) == (-200.0, 200.0, -200.0)  # out of them: free


# --- the journal -----------------------------------------------------------------------------------------------

def test_a_rejected_frame_is_logged_once_per_second_per_reason_with_its_count(machine, caplog):
    b = Bench(machine)
    b.run(0.5)
    bad = b.inputs()
    bad = [(bad[0][0], bad[0][1][:7] + bytes((bad[0][1][7] ^ 0xFF,)), True)]
    with caplog.at_level(logging.WARNING, logger="gateway"):
        for _ in range(3):                                               # at 0.50, 0.51, 0.52 s
            b.cycle(extra=bad)
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("rejected frame")]
    assert lines == [f"rejected frame {bad[0][0]:#010x} (CylBoomPosition): BAD_CHECKSUM: "
                     f"{b.db.decode(bad[0][0], bad[0][1]).detail}; 1 BAD_CHECKSUM so far"]
    b.k = 150                                                            # exactly a second after the first
    with caplog.at_level(logging.WARNING, logger="gateway"):
        caplog.clear()
        b.cycle(extra=bad)
    assert [r.getMessage().endswith("; 4 BAD_CHECKSUM so far") for r in caplog.records
            if r.getMessage().startswith("rejected frame")] == [True]


def test_a_foreign_id_is_logged_once_at_debug(machine, caplog):
    b = Bench(machine)
    with caplog.at_level(logging.DEBUG, logger="gateway"):
        for _ in range(3):
            b.cycle(extra=[(0x18FF9999, bytes(8), True)])
    lines = [r for r in caplog.records if "foreign frame" in r.getMessage()]
    assert [(r.levelno, r.getMessage()) for r in lines] == [
        (logging.DEBUG, "foreign frame 0x18ff9999 (not for the gateway); 1 UNKNOWN_ID so far")]


def test_a_clock_step_back_is_logged_with_how_far(machine, caplog):
    b = Bench(machine)
    b.run(0.2)
    with caplog.at_level(logging.ERROR, logger="gateway"):
        b.cycle(t=0.05)
    assert [r.getMessage() for r in caplog.records if "clock went back" in r.getMessage()] == [
        "clock went back 0.140000 s (t=0.050000 s after 0.190000 s): CLOCK fault"]


def test_the_state_line_names_the_state_and_the_faults_with_their_spn_and_fmi(machine, caplog):
    b = Bench(machine)
    b.to_active()
    b.sensors_on[0] = False
    with caplog.at_level(logging.INFO, logger="gateway"):
        b.run(0.1)
    f = Fault.SENSOR_TIMEOUT_BOOM
    lines = [(r.levelno, r.getMessage()) for r in caplog.records if " state " in r.getMessage()]
    assert lines and lines[-1][0] == logging.WARNING
    assert lines[-1][1].endswith(f"state FAULT, faults: {f.name} (SPN {f.spn} FMI {f.fmi})")


# --- requests: the answers, their acknowledgements and their journal lines -----------------------------------------

TOOL_SA = 0xF9
"""A service tool's address (249: off-board diagnostic tool)."""


def request(pgn: int, da: int = 0x2A, sa: int = TOOL_SA) -> tuple[int, bytes, bool]:
    from gateway import addressing
    return frame_bytes(addressing.request_frame(pgn, sa, da))


def acks(out) -> list:
    from gateway import answers
    return [(parse_id(f.arbitration_id), answers.parse_ack(f.data)) for f in out
            if parse_id(f.arbitration_id).pgn == answers.PGN_ACK]


def latched_joystick_timeout(b: Bench) -> None:
    """ACTIVE, the BJM1 silent 0.1 s (JOYSTICK_TIMEOUT), then back at neutral: latched, its cause gone."""
    b.to_active()
    b.joystick_on = False
    b.run(0.1)
    b.joystick_on = True
    b.run(0.1, buttons={})
    assert b.state is State.FAULT and b.faults == {Fault.JOYSTICK_TIMEOUT}


def test_dm3_asked_directly_is_acknowledged_and_logged_asked_globally_it_is_not_acknowledged(machine, caplog):
    from gateway import answers
    from gateway.j1939 import J1939Id
    b = Bench(machine)
    b.run(0.3)
    with caplog.at_level(logging.WARNING, logger="gateway"):
        out = b.cycle(extra=[request(answers.PGN_DM3)])
    assert acks(out) == [(J1939Id(6, answers.PGN_ACK, 0x2A, 0xFF), (answers.AckControl.ACK, TOOL_SA, answers.PGN_DM3))]
    assert [r.getMessage() for r in caplog.records if "DM3" in r.getMessage()] == [
        "t=0.300 s DM3 from 0xf9: previously active DTCs cleared"]
    assert acks(b.cycle(extra=[request(answers.PGN_DM3, da=0xFF)])) == []
    assert acks(b.cycle(extra=[request(answers.PGN_DM11, da=0xFF)])) == []


def test_dm11_says_what_it_cleared_what_is_still_present_and_that_the_state_stays(machine, caplog):
    from gateway import answers
    b = Bench(machine)
    latched_joystick_timeout(b)
    t = b.t
    with caplog.at_level(logging.WARNING, logger="gateway"):
        out = b.cycle(extra=[request(answers.PGN_DM11)])
    assert [a for _, a in acks(out)] == [(answers.AckControl.ACK, TOOL_SA, answers.PGN_DM11)]
    assert [r.getMessage() for r in caplog.records if "DM11" in r.getMessage()] == [
        f"t={t:.3f} s DM11 from 0xf9: cleared JOYSTICK_TIMEOUT (still present: none; state FAULT stays until the "
        f"operator's neutral -> enable)"]
    b.sensors_on = [False, True, False]                                  # two causes present now
    b.run(0.1)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="gateway"):
        b.cycle(extra=[request(answers.PGN_DM11)])
    lines = [r.getMessage() for r in caplog.records if "DM11" in r.getMessage()]
    assert len(lines) == 1 and lines[0].endswith(
        "cleared nothing (still present: SENSOR_TIMEOUT_BOOM, SENSOR_TIMEOUT_STAND; state FAULT stays until the "
        "operator's neutral -> enable)")


@pytest.mark.parametrize("which", ["DM1", "DM2"])
def test_dm1_and_dm2_asked_for_come_in_one_8_byte_frame(machine, which):
    from gateway import answers
    from gateway.j1939 import PGN_DM1
    pgn = PGN_DM1 if which == "DM1" else answers.PGN_DM2
    b = Bench(machine)
    b.run(0.3)
    out = b.cycle(extra=[request(pgn)])
    got = [f for f in out if parse_id(f.arbitration_id).pgn == pgn]
    assert [parse_id(f.arbitration_id) for f in got] == [(answers.ACK_PRIORITY, pgn, 0x2A, 0xFF)]
    assert got[0].data == bytes((0, 0xFF, 0, 0, 0, 0, 0xFF, 0xFF))       # no DTC, lamps off


def test_global_requests_for_a_long_answer_wait_for_the_bam_and_beyond_four_are_dropped(machine):
    from gateway import answers
    b = Bench(machine)
    b.run(0.3)
    b.cycle(extra=[request(answers.PGN_SOFT, da=0xFF)] * 4)             # one BAM starts, three wait
    assert b.core.requests_dropped == 0
    b.cycle(extra=[request(answers.PGN_CI, da=0xFF)] * 3)               # one more waits, two are dropped
    assert b.core.requests_dropped == 2


def test_a_second_destination_specific_long_request_during_rts_cts_cannot_be_answered(machine):
    from gateway import answers
    from gateway.j1939 import J1939Id
    b = Bench(machine)
    b.run(0.3)
    b.cycle(extra=[request(answers.PGN_SOFT)])                          # RTS to the tool: a session opens
    assert b.core.tp_session is not None
    out = b.cycle(extra=[request(answers.PGN_CI, sa=0xF8)])
    assert acks(out) == [(J1939Id(6, answers.PGN_ACK, 0x2A, 0xFF), (answers.AckControl.CANNOT_RESPOND, 0xF8,
                                                                     answers.PGN_CI))]


# --- the joystick's own DM1, and network frames that are not the gateway's ----------------------------------------

JS_SA = 0x13


def js_dm1(data: bytes) -> tuple[int, bytes, bool]:
    return (6 << 26) | (0xFECA << 8) | JS_SA, data, True


def js_bam(payload: bytes) -> list[tuple[int, bytes, bool]]:
    from gateway.j1939 import bam_frames
    return [frame_bytes(f) for f in bam_frames(0xFECA, payload, JS_SA)]


def not_rejected(b: Bench) -> bool:
    return sum(b.core.counters.values()) == 0


def test_the_joysticks_dm1_is_logged_on_change_only_at_error_then_at_info(machine, caplog):
    b = Bench(machine)
    b.run(0.3)
    two = bytes((0x04, 0xFF, 0x64, 0x00, 0x02, 0x01, 0x65, 0x00, 0x03, 0x01))   # SPN 100 FMI 2, SPN 101 FMI 3
    with caplog.at_level(logging.INFO, logger="gateway"):
        b.cycle(extra=[js_dm1(two[:6])])                                 # a 6-byte DM1 (one DTC, no padding)
        b.cycle(extra=[js_dm1(two[:6] + b"\xff\xff")])                   # the same again: no new line
        b.cycle(extra=[js_dm1(bytes((0, 0xFF, 0, 0, 0, 0, 0xFF, 0xFF)))])
    lines = [(r.levelno, r.getMessage()) for r in caplog.records if "joystick's DM1" in r.getMessage()]
    assert lines == [(logging.ERROR, "t=0.300 s the joystick's DM1 reports SPN 100 FMI 2: JOYSTICK_ERROR"),
                     (logging.INFO, "t=0.320 s the joystick's DM1 reports no active DTC any more")]
    assert not_rejected(b)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="gateway"):
        for f in js_bam(two):                                            # two DTCs: by BAM, one packet a cycle
            b.cycle(extra=[f])
    assert b.core.joystick_dtcs_active and Fault.JOYSTICK_ERROR in b.faults
    assert [r.getMessage() for r in caplog.records if "joystick's DM1" in r.getMessage()] == [
        f"t={b.t - 0.01:.3f} s the joystick's DM1 reports SPN 100 FMI 2, SPN 101 FMI 3: JOYSTICK_ERROR"]
    assert not_rejected(b)                                               # every BAM frame was the gateway's


def test_a_dm1_from_the_joystick_shorter_than_6_bytes_is_not_its_dm1(machine):
    b = Bench(machine)
    b.run(0.3)
    b.cycle(extra=[js_dm1(bytes((0x04, 0xFF, 0x64, 0x00, 0x02)))])
    assert not b.core.joystick_dtcs_active
    assert b.core.counters[RejectReason.WRONG_LENGTH] + b.core.counters[RejectReason.OTHER_SOURCE] == 1


def test_transport_frames_from_the_joystick_outside_a_bam_are_not_taken_for_one(machine):
    from gateway.j1939 import PGN_TP_CM, PGN_TP_DT, make_id
    b = Bench(machine)
    b.run(0.3)
    b.cycle(extra=[(make_id(7, PGN_TP_DT, JS_SA, 0xFF), bytes((1,)) + bytes(7), True)])   # a stray TP.DT: dropped
    assert not_rejected(b)
    rts = (make_id(7, PGN_TP_CM, JS_SA, 0x2A), bytes((16, 20, 0, 3, 0xFF, 0xCA, 0xFE, 0)), True)
    b.cycle(extra=[rts])                                                 # an RTS to the gateway: not a BAM
    assert b.core.counters[RejectReason.UNKNOWN_ID] == 1 and not b.core.joystick_dtcs_active


def test_a_request_for_another_node_is_foreign_traffic(machine):
    from gateway import answers
    b = Bench(machine)
    b.run(0.3)
    b.cycle(extra=[request(answers.PGN_SOFT, da=0x33)])
    assert b.core.counters[RejectReason.UNKNOWN_ID] == 1
    b.cycle(extra=[request(answers.PGN_SOFT, da=0xFF)])                 # global: the gateway's to answer
    assert b.core.counters[RejectReason.UNKNOWN_ID] == 1


def test_a_cts_for_the_gateways_rts_is_consumed_and_its_packets_follow(machine):
    from gateway import answers
    from gateway.j1939 import PGN_TP_CM, PGN_TP_DT, make_id
    b = Bench(machine)
    b.run(0.3)
    out = b.cycle(extra=[request(answers.PGN_SOFT)])
    rts = [f for f in out if parse_id(f.arbitration_id)[1:] == (PGN_TP_CM, 0x2A, TOOL_SA)]
    assert len(rts) == 1 and rts[0].data[0] == 16
    cts = (make_id(7, PGN_TP_CM, TOOL_SA, 0x2A), bytes((17, 2, 1, 0xFF, 0xFF)) + answers.PGN_SOFT.to_bytes(3, "little"),
           True)
    from gateway import addressing as ad
    higher = ad.Name(identity_number=0x1FFFFF, function=255, industry_group=7)
    out = b.cycle(extra=[frame_bytes(ad.claim_frame(higher, 0x2A)), cts])   # a contest and the CTS in one cycle
    assert [f.data[0] for f in out if parse_id(f.arbitration_id)[1:] == (PGN_TP_DT, 0x2A, TOOL_SA)] == [1, 2]
    assert ad.claim_frame(b.core.name, 0x2A) in out                      # both answered
    assert not_rejected(b)


def test_two_address_claims_in_one_cycle_are_both_answered(machine):
    from gateway import addressing as ad
    b = Bench(machine)
    b.run(0.3)
    higher = ad.Name(identity_number=0x1FFFFF, function=255, industry_group=7)
    out = b.cycle(extra=[frame_bytes(ad.claim_frame(higher, 0x2A)), frame_bytes(ad.claim_frame(higher, 0x2A))])
    mine = ad.claim_frame(b.core.name, 0x2A)
    assert out.count(mine) == 2 and b.core.claim.on_preferred


# --- the clock: re-anchoring, the BAM gap, the NaN cycle's report ----------------------------------------------

def two_dtcs(b: Bench) -> None:
    b.to_active()
    b.sensors_on = [False, True, False]
    for _ in range(10):
        b.cycle()
        if len(b.faults) == 2:
            return
    raise AssertionError(b.faults)


def test_a_dm1_with_two_dtcs_goes_by_bam_one_packet_every_bam_gap(machine):
    from gateway.j1939 import PGN_TP_CM, PGN_TP_DT
    b = Bench(machine)
    two_dtcs(b)
    t0 = [t for t, f in b.sent_since(0.0) if parse_id(f.arbitration_id).pgn == PGN_TP_CM][-1]
    b.run(0.2)
    dts = [t for t, f in b.sent_since(t0) if parse_id(f.arbitration_id).pgn == PGN_TP_DT]
    assert dts == pytest.approx([t0 + 0.05, t0 + 0.10])


def test_a_global_request_for_soft_goes_by_bam_one_packet_every_bam_gap(machine):
    from gateway import answers
    from gateway.j1939 import PGN_TP_CM, PGN_TP_DT
    b = Bench(machine)
    b.run(0.3)
    t0 = b.t
    out = b.cycle(extra=[request(answers.PGN_SOFT, da=0xFF)])
    cm = [f for f in out if parse_id(f.arbitration_id).pgn == PGN_TP_CM]
    assert len(cm) == 1 and cm[0].data[0] == 32
    n = cm[0].data[3]
    b.run(0.05 * n + 0.05)
    dts = [(t, f.data[0]) for t, f in b.sent_since(t0) if parse_id(f.arbitration_id).pgn == PGN_TP_DT]
    assert [s for _, s in dts] == list(range(1, n + 1))
    assert [t for t, _ in dts] == pytest.approx([t0 + 0.05 * k for k in range(1, n + 1)])


def test_a_clock_step_back_keeps_the_bam_gap_on_the_new_time_base(machine):
    from gateway.j1939 import PGN_TP_CM, PGN_TP_DT
    b = Bench(machine)
    two_dtcs(b)
    b.run(0.7)                                                           # the next DM1 BAM at its period
    t_cm = [t for t, f in b.sent_since(0.0) if parse_id(f.arbitration_id).pgn == PGN_TP_CM][-1]
    while b.t < t_cm + 0.02:
        b.cycle()
    back = b.t - 0.3
    b.cycle(t=back)                                                      # the CLOCK cycle sends a new DM1 BAM
    for k in range(1, 12):
        b.cycle(t=back + 0.01 * k)
    sent = [(t, f) for t, out in b.history[-12:] for f in out]
    dts = [t for t, f in sent if parse_id(f.arbitration_id).pgn == PGN_TP_DT]
    assert dts and min(dts) >= back + 0.05 - 1e-9                        # none at once, none 20 s later
    assert max(dts) <= back + 0.11
    assert b.core.clock_steps_back == 1
    b.cycle(t=back)
    assert b.core.clock_steps_back == 2


def test_the_report_of_a_non_finite_clock_cycle_is_a_stop(machine):
    from gateway.kinematics.modes import Recommendation
    b = Bench(machine)
    b.to_active()
    b.run(0.2, y=1.0)
    b.cycle(t=math.nan)
    r = b.core.report
    assert math.isnan(r.now_s) and r.mode is ActiveMode.COORDINATED
    assert (r.speed_cap, r.flags, r.recommendation, r.caps) == (0.0, 0, int(Recommendation.FAULT), {})
    # and the gateway recovers from it as from any fault: neutral, then the enable; then it moves again
    b.run(0.8, y=0.0, buttons={})
    b.run(0.1, buttons={ENABLE: 1})
    assert b.state is State.READY and not b.faults
    b.run(0.04, buttons={})
    b.run(0.04, buttons={ENABLE: 1})
    assert b.state is State.ACTIVE
    assert any(f.spool_permille for f in b.valves(b.run(0.2, y=1.0)))


def test_neutral_frames_roll_the_counter_over_16(machine):
    b = Bench(machine)
    for _ in range(15):
        b.cycle()
    assert [f.counter for f in b.valves(b.core.neutral_frames())] == [15] * 3
    assert b.valves(b.cycle())[0].counter == 0


def test_the_receive_filters_are_all_extended_ids(machine):
    b = Bench(machine)
    f = b.core.receive_filters()
    assert f and all(set(x) == {"can_id", "can_mask", "extended"} and x["extended"] is True for x in f)


def test_calibrated_sensor_offsets_are_subtracted_from_every_reading(machine):
    from gateway.calibration import Calibration
    plain = Bench(machine)
    plain.run(0.1)
    cal = Bench(machine, GatewayConfig(calibration=Calibration(sensor_offsets_m=(0.02, 0.0, -0.01))))
    cal.run(0.1)
    assert cal.core.last_sensor[0][0] == pytest.approx(plain.core.last_sensor[0][0] - 0.02, abs=1e-9)
    assert cal.core.last_sensor[2][0] == pytest.approx(plain.core.last_sensor[2][0] + 0.01, abs=1e-9)
    assert cal.core.report.pose.x_m != pytest.approx(plain.core.report.pose.x_m, abs=1e-4)


def test_the_clamp_passes_a_small_spool_away_from_an_end_stop(machine):
    b = Bench(machine)
    b.run(0.05)
    end = dataclasses.replace(b.core.report.pose, extension_m=(0.0, machine.cylinders[1].stroke_m, 0.3))
    assert b.core._clamp(end, (0.5, -0.5, 0.0)) == (0.5, -0.5, 0.0)
    assert b.core._clamp(end, (-0.5, 0.5, 0.0)) == (0.0, 0.0, 0.0)


# --- a second talker at an input's address: the journal line names what was seen ----------------------------------

def talker_lines(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.getMessage().startswith("another node sends as")]


def test_a_second_joystick_pushing_between_the_real_frames_is_named_with_its_excursions(machine, caplog):
    b = Bench(machine)
    b.to_active()
    push = frame_bytes(b.db.encode_joystick(0.0, 1.0, {ENABLE: 1}))     # full forward every 40 ms, in between
    with caplog.at_level(logging.WARNING, logger="gateway"):
        for _ in range(60):
            b.cycle(extra=[push] if b.k % 4 == 1 else [])
    assert Fault.SECOND_TALKER_JOYSTICK in b.faults
    assert talker_lines(caplog) == ["another node sends as the joystick: 7 BJM1 frames in the last 1 s that flip out "
                                    "and back within one frame (one sender: at most 6)"]


def test_a_second_boom_sensor_is_named_by_its_rate_or_its_interleaved_counters(machine, caplog):
    b = Bench(machine)
    b.to_active()
    with caplog.at_level(logging.WARNING, logger="gateway"):
        for _ in range(60):
            copy = frame_bytes(b.db.encode_sensor(0, b.rods[0], SensorStatus.OK, (b.counter + 8) % 16))
            b.cycle(extra=[copy] if b.k % 3 == 1 else [])
    assert talker_lines(caplog) == ["another node sends as the boom sensor: 38 CylBoomPosition frames in 270 ms, one "
                                    "sender sends at most 37 (rate)"]
    caplog.clear()
    b = Bench(machine)
    b.to_active()
    own = 0
    with caplog.at_level(logging.WARNING, logger="gateway"):
        for _ in range(80):                                               # every other boom frame is the other's
            frames = b.inputs()
            if b.k % 2 == 1:
                frames[0] = frame_bytes(b.db.encode_sensor(0, b.rods[0], SensorStatus.OK, own))
                own = (own + 1) % 16
            b.cycle(replace=frames)
    assert Fault.SECOND_TALKER_BOOM in b.faults
    assert talker_lines(caplog) == ["another node sends as the boom sensor: 13 CylBoomPosition frames in the last 1 s "
                                    "whose counters interleave (one sender: at most 12)"]


def test_a_joystick_error_or_not_available_frame_is_counted_by_its_reason(machine):
    b = Bench(machine)
    b.run(0.3)
    na = frame_bytes(b.db.encode_joystick(0.0, 0.0, x_raw_override=1023))
    err = frame_bytes(b.db.encode_joystick(0.0, 0.0, x_raw_override=1022))
    incons = frame_bytes(b.db.encode_joystick(0.0, 0.0, x_raw_override=400))
    b.cycle(extra=[na, na])
    b.cycle(extra=[err, incons])
    c = b.core.counters
    assert (c[RejectReason.NOT_AVAILABLE], c[RejectReason.INCONSISTENT]) == (3, 1)      # 1022 and 1023 both n/a


def test_a_rod_exactly_at_the_stroke_tolerance_is_in_stroke(machine):
    from gateway.core import STROKE_TOLERANCE_M
    b = Bench(machine)
    b.run(0.05)
    est = b.core.estimators[0]
    stroke = machine.cylinders[0].stroke_m
    for rod, ok in ((stroke + STROKE_TOLERANCE_M, True), (-STROKE_TOLERANCE_M, True),
                    (stroke + STROKE_TOLERANCE_M + 1e-6, False), (-STROKE_TOLERANCE_M - 1e-6, False)):
        est.reset(rod, b.t)
        assert b.core._inputs(b.t, [], True, True, True).sensors[0].in_stroke is ok, rod


def test_a_non_finite_pose_or_spool_is_not_finite(machine):
    from gateway import coordinator as co
    from gateway.core import _all_finite
    b = Bench(machine)
    b.run(0.05)
    pose = b.core.report.pose
    good = co.Command(0.0, 0.0)
    assert _all_finite(good, pose, None)
    assert not _all_finite(co.Command(math.nan, 0.0), pose, None)
    assert not _all_finite(co.Command(math.nan, 0.0), None, None)
    bad_pose = dataclasses.replace(pose, x_m=math.inf)
    assert not _all_finite(good, bad_pose, None)
    assert not _all_finite(co.Command(0.0, math.nan), bad_pose, None)
    b.to_active()
    _, out, ok = b.core._candidate(b.core.report.pose, co.Command(0.0, 1.0), CYCLE_S)
    assert ok and out is not None and _all_finite(co.Command(0.0, 1.0), b.core.report.pose, out)
    assert not _all_finite(co.Command(math.nan, 1.0), b.core.report.pose, out)
    assert not _all_finite(co.Command(0.0, 1.0), b.core.report.pose,
                           dataclasses.replace(out, spool_permille=(math.nan, 0.0, 0.0)))


def test_a_second_joystick_flipping_only_a_button_is_a_second_talker(machine):
    b = Bench(machine)
    b.to_ready()
    enable = frame_bytes(b.db.encode_joystick(0.0, 0.0, {ENABLE: 1}))   # the stick at neutral: only the button differs
    for _ in range(60):
        frames = b.inputs()
        if b.k % 4 == 2:                                                 # every other BJM1 is the other node's:
            frames[3] = enable                                           # the rate is one sender's
        b.cycle(replace=frames)
    assert Fault.SECOND_TALKER_JOYSTICK in b.faults


def test_a_sensor_frame_flagged_as_a_standard_frame_is_not_the_sensor(machine):
    b = Bench(machine)
    b.run(0.3)
    for _ in range(10):
        frames = b.inputs()
        frames[1] = (frames[1][0], frames[1][1], False)                  # the arm's id and data, 11-bit flag
        b.cycle(replace=frames)
    assert b.core.counters[RejectReason.UNKNOWN_ID] == 10
    assert Fault.SENSOR_TIMEOUT_ARM in b.faults


def test_while_it_claims_a_self_configurable_address_the_gateway_sends_no_neutral_frames(machine):
    from gateway.config import AddressConfig
    b = Bench(machine, GatewayConfig(addresses=dataclasses.replace(AddressConfig(), gateway_sa=0x90)))
    b.cycle()
    assert b.core.claim.on_preferred and not b.core.claim.may_send
    assert b.core.neutral_frames() == []
    b.run(0.3)
    assert b.core.claim.may_send and len(b.core.neutral_frames()) == 3


# --- the twin, the pose, the advisories, the input NAMEs -------------------------------------------------------

def test_a_rod_creeping_3_mm_s_with_every_valve_closed_is_not_responding(machine):
    b = Bench(machine)
    b.to_ready()
    for _ in range(50):
        b.rods[2] += 0.003 * CYCLE_S
        b.cycle()
    assert Fault.NOT_RESPONDING_STAND in b.faults and b.state is State.FAULT


@pytest.mark.parametrize("lever", [-0.07, 0.07])
def test_a_slow_boom_lagging_the_model_is_judged_by_its_own_sides_deadband_speed(machine, lever):
    """Manual mode, the boom lever at 7 % (about 9 mm/s retracting, 5 mm/s extending), the boom rod 5.5 mm/s behind
    the model for 6 s (a section whose deadband is wider than the file's). The twin allows the deadband tolerance's
    speed of the side the spool opens: 12 ‰ of 250 L/min over 920 ‰ through the annulus retracting (6.0 mm/s),
    the piston extending (3.5 mm/s). Retracting, the lag is within it: no fault; extending, it is not:
    NOT_RESPONDING_BOOM."""
    boom = machine.cylinders[0]
    q = machine.hydraulics.valve_flow_l_min * 12.0 / (1000.0 - machine.hydraulics.valve_deadband_permille)
    assert q / 60000.0 / boom.annulus_area_m2 == pytest.approx(0.0060, abs=5e-5)
    assert q / 60000.0 / boom.piston_area_m2 == pytest.approx(0.0035, abs=5e-5)
    b = Bench(machine)
    b.to_ready()
    b.run(0.04, buttons={MODE: 1})
    b.run(0.04, buttons={})
    b.run(0.04, buttons={ENABLE: 1})
    b.stick(y=lever, buttons={ENABLE: 1})
    start, t0, spools = b.rods[0], b.t, set()
    for _ in range(600):
        spools.add(b.valves(b.cycle())[0].spool_permille)
        b.rods[0] -= math.copysign(0.0055 * CYCLE_S, lever)            # 5.5 mm/s behind the model
        if b.state is not State.ACTIVE:
            break
    if lever < 0:
        assert b.state is State.ACTIVE and not b.faults
        assert (b.rods[0] - start) / (b.t - t0) == pytest.approx(-0.0092, abs=0.001)
        assert -115 < min(spools) < -95                                   # open beyond the 80 ‰ deadband
    else:
        assert Fault.NOT_RESPONDING_BOOM in b.faults and b.state is State.FAULT


def test_a_non_finite_calibrated_offset_refuses_that_sensors_readings(machine, caplog):
    """A calibration built in code with a NaN boom offset: CONFIG, and every boom reading (finite on the bus, NaN
    once the offset is subtracted) is refused as OUT_OF_RANGE_BOOM, so the boom is never seen (SENSOR_TIMEOUT_BOOM)
    and no pose is formed; the arm's and the stand's readings are used. The journal's state lines list the faults
    with their SPN and FMI, comma-separated; the cycle report carries its cycle's time."""
    from gateway.calibration import Calibration

    with caplog.at_level(logging.INFO, logger="gateway"):
        b = Bench(machine, GatewayConfig(calibration=Calibration(sensor_offsets_m=(math.nan, 0.0, 0.0))))
        b.run(0.3)
    assert b.faults == {Fault.CONFIG, Fault.OUT_OF_RANGE_BOOM, Fault.SENSOR_TIMEOUT_BOOM}
    assert [r.getMessage() for r in caplog.records if " state " in r.getMessage()] == [
        "t=0.000 s state FAULT, faults: CONFIG (SPN 520302 FMI 13)",
        "t=0.010 s state FAULT, faults: SENSOR_TIMEOUT_BOOM (SPN 520201 FMI 9), OUT_OF_RANGE_BOOM (SPN 520241 FMI 2), "
        "CONFIG (SPN 520302 FMI 13)"]
    assert b.core.report.now_s == pytest.approx(0.29)
    assert b.core.report.pose is None and b.last_status()["CgdX"] == -32768
    assert [e.initialised for e in b.core.estimators] == [False, True, True]


def test_the_software_identification_names_the_package_and_the_dbc_with_its_version_and_digest(machine):
    """SOFT (asked globally: a BAM): two fields, the package and its version, and the DBC the frames follow: its
    file name, its VERSION ("1.0") and the first 16 hex digits of its sha256."""
    import hashlib

    from gateway import __version__, answers
    from gateway.j1939 import PGN_TP_CM, PGN_TP_DT, reassemble_bam

    b = Bench(machine)
    b.run(0.3)
    t0 = b.t
    b.cycle(extra=[request(answers.PGN_SOFT, da=0xFF)])
    b.run(1.0)
    bam = [f for _, f in b.sent_since(t0) if parse_id(f.arbitration_id).pgn in (PGN_TP_CM, PGN_TP_DT)]
    pgn, payload = reassemble_bam(bam)
    with open(b.db.dbc_path, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()[:16]
    assert pgn == answers.PGN_SOFT
    assert answers.parse_software_id(payload) == [f"lp19-gateway {__version__}",
                                                  f"DBC {b.db.dbc_path.name} 1.0 sha256 {digest}"]


def test_the_coordinator_takes_learned_valves_once_at_each_rest_after_learning(machine):
    """learned_version (what `gateway run` writes the learned file on) counts the times the coordinator took the
    learners' valves: not while moving, once at the rest after each motion learned from (0, 1, 1, 2); with
    [adaptation] enabled = false never."""
    from gateway.adaptation import AdaptConfig

    for enabled in (True, False):
        b = Bench(machine, GatewayConfig(adaptation=AdaptConfig(enabled=enabled)))
        b.to_active()
        seen = []
        for y in (0.5, -0.5):
            b.run(1.5, y=y)
            seen.append(b.core.learned_version)
            b.run(0.5, y=0.0)
            seen.append(b.core.learned_version)
        assert b.state is State.ACTIVE and not b.faults
        assert seen == ([0, 1, 1, 2] if enabled else [0, 0, 0, 0])


LATE_GAPS = [0.010, 0.028, 0.043, 0.003, 0.010, 0.021, 0.006, 0.009]
"""Cycle gaps of a loaded real-time host (3-43 ms), as in test_adaptation's late cycles."""


def _twin_margin(machine, gaps: list[float], stamped: bool, learned: bool = False) -> float:
    """Coordinated motion at full stick for 1.5 s with the gateway's cycles `gaps` apart and the rods (the twin's own
    models, integrated in 1 ms steps) sampled by their sensors on their own 10 ms clock: the largest residual ratio
    of the twin (1 alarms) after the first 0.2 s. stamped: each frame carries its receive time (the sample's).
    learned: the learned check's ratio instead, armed from learners converged on the machine file's valves."""
    b = Bench(machine)
    if learned:
        adopt_converged(b.core)
    b.to_active()
    _twin_margin.core = b.core
    core, lag = b.core, b.core.twin_cfg.lag_s
    cap = machine.hydraulics.pump_capacity_l_min(core.config.diverter)
    t, x, v, spools = round(b.t - CYCLE_S, 9), list(b.rods), list(b.v), [0, 0, 0]
    sample, sent_t, counter, ratios = None, t, b.counter, []
    d = math.exp(-0.001 / lag)
    for n in range(150):
        for _ in range(round(gaps[n % len(gaps)] / 0.001)):
            for i, target in enumerate(pl.target_velocities(core.rod_models, spools, cap)):
                x[i] += target * 0.001 + (v[i] - target) * lag * (1.0 - d)
                v[i] = target + (v[i] - target) * d
            t = round(t + 0.001, 9)
            if round(t * 1000) % 10 == 0:
                sample, counter = (list(x), t, counter), (counter + 1) % 16
        frames = []
        if sample is not None and sample[1] > sent_t:
            sent_t = sample[1]
            for i in range(3):
                f = b.db.encode_sensor(i, sample[0][i], SensorStatus.OK, sample[2])
                frames.append((f.arbitration_id, f.data, True) + ((sample[1],) if stamped else ()))
        if n % 2 == 0:
            f = b.db.encode_joystick(0.0, 1.0, {ENABLE: 1})
            frames.append((f.arbitration_id, f.data, True))
        spools = [f.spool_permille for f in b.valves(core.step(t, frames))]
        assert core.report.state is State.ACTIVE, core.report.active_faults
        ratios.append(max(verdict.ratio for verdict in (core.learned_verdicts if learned else core.twin_verdicts)))
    assert max(spools, key=abs) != 0
    return max(ratios[20:])


def _learned_error(core) -> tuple[float, float]:
    """The learners' worst gain and deadband error against the machine file's valve (which the Bench's rods follow)."""
    sides = [s for ln in core.learners for s in ln.sides]
    return max(abs(s.gain - 1.0) for s in sides), max(abs(s.deadband_permille - 80.0) for s in sides)


def test_readings_stamped_with_their_receive_time_are_matched_by_the_twin_at_that_time(machine):
    """On a loaded host (cycles 3-43 ms apart) with the sensors on their own 10 ms clock, frames that carry their
    receive time keep the twin's residual under 3 % of its allowance (about 1 %; matched at the cycle's time
    instead it is 14 %, at the cycle's start 63 %). On a steady 10 ms clock without receive times each reading is
    matched at its cycle's time: under 3 % too (as if received at the cycle's start: 9 %). The valve learners match
    the readings the same way: with the late cycles they learn the rods' valve (the machine file's, which the rods
    follow here) to 0.2 % and 0.5 ‰ (0.12 %, 0.32 ‰; matched at the cycle's time 0.31 %, 1.0 ‰)."""
    assert _twin_margin(machine, LATE_GAPS, stamped=True) < 0.03
    assert min(ln.updates for ln in _twin_margin.core.learners) >= 10
    gain_error, deadband_error = _learned_error(_twin_margin.core)
    assert gain_error < 0.002 and deadband_error < 0.5
    assert _twin_margin(machine, [CYCLE_S], stamped=False) < 0.03


def test_the_learned_check_matches_readings_at_their_receive_time_too(machine):
    """The same late cycles with the learned check armed (learners converged on the valves the rods follow): with
    the frames' receive times its ratio stays under 0.05 of its alarm (0.02); matched at the cycle's time instead,
    the learned spread's tighter allowance shows the timing error: above 0.2 (0.36)."""
    assert _twin_margin(machine, LATE_GAPS, stamped=True, learned=True) < 0.05
    assert _twin_margin(machine, LATE_GAPS, stamped=False, learned=True) > 0.2


def test_nothing_is_learned_once_the_enable_is_released(machine):
    """The learners learn while ACTIVE (also from the rods' slowing after the stick is let go); the enable released
    in motion (READY) ends it: after the window its cycle closes, the slowing rods' windows (their lag's tail lasts
    about a second) teach nothing, and the coordinator has taken the valves learned before once."""
    b = Bench(machine)
    b.to_active()
    b.run(1.5, y=0.5)
    b.run(0.1, buttons={})                      # the window the release cycle closes may still be learned
    assert b.state is State.READY and not b.faults and b.core.learned_version == 1
    learned = [ln.updates for ln in b.core.learners]
    assert min(learned) > 5
    b.run(1.0)
    assert [ln.updates for ln in b.core.learners] == learned and b.core.learned_version == 1


def test_a_silent_sensor_is_extrapolated_for_the_configured_timeout(machine):
    """sensor_timeout_periods = 8 (80 ms at the sensors' 10 ms), in a config built in code (parse_config sets the
    filter's timeout itself): a silent arm sensor's rod keeps its velocity in the pose the coordinator plans with
    for all of those 80 ms (the estimators take the supervisor's timeout, not their own 50 ms default), then
    SENSOR_TIMEOUT_ARM."""
    from gateway.safety import Limits

    b = Bench(machine, GatewayConfig(safety=Limits(sensor_timeout_periods=8)))
    b.to_active()
    b.run(0.3, y=0.5)
    before = b.core.report.pose.rod_velocity_m_s[1]
    b.sensors_on[1] = False
    b.run(0.07)
    assert b.state is State.ACTIVE and not b.faults
    assert abs(before) > 0.01 and b.core.report.pose.rod_velocity_m_s[1] == pytest.approx(before, rel=0.1)
    b.run(0.02)
    assert b.faults == {Fault.SENSOR_TIMEOUT_ARM}


def test_the_state_lines_count_exactly_the_changes_they_did_not_log():
    """The state journal's budget (a burst of 5, then one line a second): a change every 10 ms for 2.5 s gives
    lines at 0-40 ms, then at 1.01 s and 2.01 s (the budget refills by 0.01 a cycle; its float sum reaches 1 one
    cycle after the second) counting the 96 and 99 changes before them not logged; 48 are left when the changes
    stop, and the line 0.51 s into the quiet spell (the next whole token) shows the state as it is, with the 47
    changes before it not logged (the state it shows is the 48th)."""
    from gateway.core import _StateLog

    log = _StateLog()
    lines = [(k, log.due(round(k * 0.01, 9), True)) for k in range(250)]
    assert [(k, n) for k, n in lines if n is not None] == [(0, 0), (1, 0), (2, 0), (3, 0), (4, 0), (101, 96),
                                                           (201, 99)]
    assert log.skipped == 48
    quiet = [(k, log.due(round(2.5 + k * 0.01, 9), False)) for k in range(200)]
    assert [(k, n) for k, n in quiet if n is not None] == [(51, 47)]


def test_a_sensor_fault_at_rest_gives_the_coordinator_that_rods_starting_valve_at_once(machine):
    """Learned and taken at rest (the coordinator's boom and arm valves no longer the machine file's exactly), then
    the arm sensor goes silent: SENSOR_TIMEOUT_ARM resets the arm's learner, and the coordinator takes the arm's
    starting valve (the machine file's) in that cycle, with nothing else learned to wait for; the boom keeps its
    learned valve."""
    from gateway.valve import machine_valves

    nominal = machine_valves(machine)[1]
    spools = range(-1000, 1001, 25)

    def flows(v):
        return [v.flow_l_min(float(s)) for s in spools]

    b = Bench(machine)
    b.to_active()
    b.run(1.5, y=0.5)
    b.run(0.5, y=0.0)
    valves = b.core.coordinator.valves
    assert b.core.learned_version == 1 and flows(valves[1]) != flows(nominal) and flows(valves[0]) != flows(nominal)
    b.sensors_on[1] = False
    b.run(0.1)
    assert b.faults == {Fault.SENSOR_TIMEOUT_ARM} and b.core.learned_version == 2
    assert flows(b.core.coordinator.valves[1]) == flows(nominal)
    assert flows(b.core.coordinator.valves[0]) == flows(valves[0])


def test_a_sensor_fault_before_anything_was_learned_still_hands_the_coordinator_the_starting_valve(machine):
    """Nothing learned yet (every learner's `updates` 0) but the arm's learner holds a reading: the arm sensor going
    silent resets that learner and the coordinator takes the arm's starting valve once (learned_version 0 -> 1), and
    not again in the cycles the fault stays latched."""
    b = Bench(machine)
    b.to_active()
    b.run(0.2)
    assert [ln.updates for ln in b.core.learners] == [0, 0, 0] and b.core.learners[1].reading_m is not None
    assert b.core.learned_version == 0
    b.sensors_on[1] = False
    b.run(0.1)
    assert b.faults == {Fault.SENSOR_TIMEOUT_ARM} and b.core.learned_version == 1
    assert b.core.learners[1].reading_m is None
    b.run(0.5)
    assert b.core.learned_version == 1


def test_a_window_that_closes_in_the_cycle_a_check_alarms_teaches_nothing(machine):
    """At rest after a line the arm's learner still learns from its valve's lag tail, a window every 0.1 s. A 30 mm
    step of the arm's reading trips the twin (NOT_RESPONDING_ARM) in the cycle it arrives; stepped in each of 12
    consecutive cycles, at least one of them closes a window that the learner learns from without the step, and
    in none does the learner learn in that cycle (the step's window is the fault's, not the valve's)."""
    closes = 0
    for offset in range(12):
        learned = []
        for step_m in (0.0, 0.03):
            b = Bench(machine)
            b.to_active()
            b.run(1.0, y=0.5)
            b.run(0.6 + offset * CYCLE_S, y=0.0)
            before = b.core.learners[1].updates
            b.rods[1] += step_m
            b.cycle()
            learned.append(b.core.learners[1].updates - before)
        assert Fault.NOT_RESPONDING_ARM in b.faults and learned[1] == 0
        closes += learned[0]
    assert closes >= 1


def test_a_fault_of_one_rod_leaves_the_other_rods_learners_following_their_valves(machine):
    """The boom's sensor goes silent while every rod moves: in FAULT the valves close, and the arm's and the stand's
    learners (after the boom's in the loop) follow their closed valves' lag to rest and keep their readings' windows
    (frozen, they would start the next motion with the lag of the last)."""
    b = Bench(machine)
    b.to_active()
    b.run(1.0, x=0.4, y=0.6)
    arm = b.core.learners[1]
    assert max(arm.lagged) > 0.05
    b.sensors_on[0] = False
    b.run(0.1)
    assert b.state is State.FAULT and Fault.SENSOR_TIMEOUT_BOOM in b.faults
    b.run(0.6)
    assert max(arm.lagged) < 1e-4
    assert arm.reading_m == pytest.approx(b.rods[1], abs=1e-4) and arm.window_start_s > b.t - 0.15


def test_a_claim_request_in_the_cycle_the_address_is_lost_gets_its_own_cannot_claim(machine):
    """Not arbitrary-address capable: a lower NAME claims 0x2a and, in the same cycle, a tool asks everyone for
    their claims. The gateway sends Cannot Claim twice that cycle: once for the loss, once as the answer."""
    from gateway import addressing as ad
    b = Bench(machine)
    b.to_active()
    lower = ad.Name(identity_number=1, function=10)
    out = b.cycle(extra=[frame_bytes(ad.claim_frame(lower, 0x2A)), request(ad.PGN_ADDRESS_CLAIMED, da=0xFF)])
    claims = [f for f in out if parse_id(f.arbitration_id).pgn == ad.PGN_ADDRESS_CLAIMED]
    assert [f.arbitration_id & 0xFF for f in claims] == [ad.NULL_ADDRESS, ad.NULL_ADDRESS]
    assert all(f.data == b.core.name.to_bytes() for f in claims)
    assert not b.valves(out)


def test_rods_the_geometry_cannot_place_are_a_compute_fault(machine):
    b = Bench(machine)
    b.rods[1] = machine.cylinders[1].stroke_m                            # the arm out at its end, the boom low
    b.run(0.05)
    assert b.core.report.pose is not None and not b.core.report.pose.valid
    assert Fault.COMPUTE in b.faults and b.state is State.FAULT


def test_an_advisory_goes_into_the_dm1_and_does_not_stop_the_machine(machine):
    b = Bench(machine)
    b.to_active()
    b.core.advisories.add(Fault.LOG_FAILED)
    out = b.run(0.2, y=1.0)
    assert b.state is State.ACTIVE and not b.faults                     # an advisory, not an active fault
    assert any(f.spool_permille for f in b.valves(out))
    dm1 = read_dm1s(b.sent_since(b.t - 0.2), 0x2A)
    assert [(d.spn, d.fmi) for d in dm1[-1].dtcs] == [(Fault.LOG_FAILED.spn, Fault.LOG_FAILED.fmi)]


def test_an_input_that_does_not_claim_its_name_is_logged_once(machine, caplog):
    from gateway import addressing as ad
    from gateway.config import AddressConfig
    joystick = ad.Name(identity_number=0x1234, function=0x81)
    cfg = GatewayConfig(addresses=dataclasses.replace(AddressConfig(), joystick_name=f"{joystick.value:#018x}"))
    b = Bench(machine, cfg)
    with caplog.at_level(logging.ERROR, logger="gateway"):
        b.run(2.0)
    assert b.faults == {Fault.NAME_JOYSTICK}
    assert [r.getMessage() for r in caplog.records if "NAME_" in r.getMessage()] == [
        "t=1.250 s NAME 0x2000810000001234 did not claim address 0x13 within 1.25 s of the request: NAME_JOYSTICK"]


# --- the address: moved for diagnostics, and the journal lines of the claim -----------------------------------------

def test_an_address_lost_to_a_lower_name_moves_the_gateway_to_diagnostics_only(machine, caplog):
    from gateway import addressing as ad
    from gateway.answers import NetworkConfig
    cfg = GatewayConfig(j1939=dataclasses.replace(NetworkConfig(), arbitrary_address_capable=1))
    with caplog.at_level(logging.INFO, logger="gateway"):
        b = Bench(machine, cfg)
        b.to_active()
        lower = ad.Name(identity_number=1, function=10)
        b.cycle(extra=[frame_bytes(ad.claim_frame(lower, 0x2A))])
        t_lost = b.t - 0.01
        b.run(0.6)
    claim_lines = [(r.levelno, r.getMessage()) for r in caplog.records if "J1939 address" in r.getMessage()]
    moved = ("J1939 address 0x2a lost to NAME 0x20000a0000000001; now at 0x80 for diagnostics only (no valve "
             "setpoints)")
    assert claim_lines == [(logging.INFO, "t=0.000 s J1939 address 0x2a: address claimed"),
                           (logging.ERROR, f"t={t_lost:.3f} s {moved}"),
                           (logging.ERROR, f"t={t_lost + 0.25:.3f} s {moved}")]   # claimed there after 250 ms
    assert b.state is State.FAULT and Fault.ADDRESS_LOST in b.faults
    late = [f for _, f in b.sent_since(t_lost + 0.26)]
    assert late and not [f for f in late if f.arbitration_id & 0xFF != 0x80]     # everything from 0x80 ...
    pgns = {parse_id(f.arbitration_id).pgn for f in late}
    assert not pgns & {parse_id(i).pgn for i in b.db.valve_ids}                   # ... and no valve setpoint
    assert parse_id(b.db.ids["GatewayStatus"]).pgn in pgns
    status = [f for f in late if parse_id(f.arbitration_id).pgn == parse_id(b.db.ids["GatewayStatus"]).pgn]
    assert {b.signals(f._replace(arbitration_id=b.db.ids["GatewayStatus"]))["GatewayState"]
            for f in status} == {int(State.FAULT)}                              # the status as it was, moved


def test_a_waiting_broadcast_answer_starts_with_the_cycles_own_frames(machine):
    from gateway import answers
    from gateway.j1939 import PGN_TP_CM
    b = Bench(machine)
    b.run(0.3)
    b.cycle(extra=[request(answers.PGN_SOFT, da=0xFF), request(answers.PGN_CI, da=0xFF)])
    starts = 0
    for _ in range(150):
        out = b.cycle()
        assert len(b.valves(out)) == 3
        starts += sum(1 for f in out if parse_id(f.arbitration_id).pgn == PGN_TP_CM and f.data[0] == 32)
    assert starts >= 1                                                   # the CI's BAM began in one of these


def test_a_clock_step_back_during_a_broadcast_answer_sends_the_rest_at_the_bam_gap(machine):
    from gateway import answers
    from gateway.j1939 import PGN_TP_DT
    b = Bench(machine)
    b.run(0.3)
    b.cycle(extra=[request(answers.PGN_SOFT, da=0xFF)])                 # a BAM of ten packets
    b.run(0.11)                                                          # packets 1 and 2 out
    assert b.k % 2 == 0                                                  # a cycle with a BJM1: only CLOCK is raised
    back = b.t - 0.3
    got = []
    for k in range(30):
        out = b.core.step(round(back + 0.01 * k, 9), b.inputs())
        b.k += 1
        got += [(k, f.data[0]) for f in out if parse_id(f.arbitration_id).pgn == PGN_TP_DT]
    assert b.faults == {Fault.CLOCK}
    assert got[:6] == [(0, 3), (5, 4), (10, 5), (15, 6), (20, 7), (25, 8)]   # at once, then every 50 ms


def test_a_repeated_timestamp_is_not_a_clock_fault(machine):
    b = Bench(machine)
    b.to_active()
    b.cycle(t=b.t - 0.01)                                                # the same time as the last cycle
    assert Fault.CLOCK not in b.faults and b.state is State.ACTIVE


def test_a_coordinator_that_fails_is_a_compute_fault(machine):
    b = Bench(machine)
    b.to_active()

    class Failing:
        def coordinated(self, *args):
            raise ZeroDivisionError("test")
        manual = coordinated

    b.core.coordinator = Failing()
    out = b.cycle()
    assert Fault.COMPUTE in b.faults and {f.spool_permille for f in b.valves(out)} == {0}


def test_the_report_carries_the_commanded_rod_velocities_while_moving(machine):
    b = Bench(machine)
    b.to_active()
    b.run(0.2, y=1.0)
    assert b.core.commanded_rods[0] < 0 and b.core.commanded_rods[1] < 0


def test_no_unfavourable_flag_is_reported_while_not_active(machine):
    b = Bench(machine)
    b.run(0.2)
    assert b.core.report.flags == 0
    s = b.last_status()
    from gateway.codec import UNFAV_SIGNALS
    assert [s[n] for n in UNFAV_SIGNALS] == [0] * len(UNFAV_SIGNALS)


def test_a_state_line_without_faults_is_info_and_says_none(machine, caplog):
    b = Bench(machine)
    with caplog.at_level(logging.INFO, logger="gateway"):
        b.run(0.05)
    lines = [(r.levelno, r.getMessage()) for r in caplog.records if " state " in r.getMessage()]
    assert lines[-1] == (logging.INFO, "t=0.010 s state READY, faults: none")


def test_dm11_names_every_fault_it_cleared(machine, caplog):
    from gateway import answers
    b = Bench(machine)
    b.to_active()
    b.sensors_on = [False, True, False]
    b.run(0.1)
    b.sensors_on = [True, True, True]
    b.run(0.7, buttons={})                                               # causes gone, the rods agree with the twin
    with caplog.at_level(logging.WARNING, logger="gateway"):
        b.cycle(extra=[request(answers.PGN_DM11)])
    lines = [r.getMessage() for r in caplog.records if "DM11" in r.getMessage()]
    assert len(lines) == 1 and "cleared SENSOR_TIMEOUT_BOOM, SENSOR_TIMEOUT_STAND (still present: none;" in lines[0]


# --- the status frame's fields, the DM1's BAM against the others, the state log's burst -----------------------------

def test_the_status_carries_the_recommendation_and_the_unfavourable_flags(machine):
    from gateway.codec import UNFAV_SIGNALS
    b = Bench(machine)
    b.to_active()
    b.joystick_on = False
    b.run(0.1)                                                           # JOYSTICK_TIMEOUT
    b.run(0.1)
    s = b.last_status()
    assert s["Recommendation"] == b.core.report.recommendation != 0
    b = Bench(machine, reach_m=machine.approach.max_reach_m - 0.2)
    b.to_active()
    flagged = 0
    for _ in range(60):
        b.cycle()
        b.stick(y=1.0)                                                    # out, into the reach limit
        f = b.core.report.flags
        st = [fr for fr in b.history[-1][1] if fr.arbitration_id == b.db.ids["GatewayStatus"]]
        if st and f:
            sig = b.signals(st[0])
            assert sum(sig[n] << i for i, n in enumerate(UNFAV_SIGNALS)) == f
            flagged += 1
    assert flagged


def test_a_dm1_that_shrinks_to_one_frame_ends_the_last_dm1s_bam(machine):
    from gateway import answers
    from gateway.j1939 import PGN_TP_CM, PGN_TP_DT
    b = Bench(machine)
    two_dtcs(b)
    b.sensors_on = [True, True, False]                                    # the boom's cause goes, the stand's stays
    b.run(0.7)
    while True:                                                           # wait for the next DM1 BAM to begin
        out = b.cycle()
        if any(parse_id(f.arbitration_id).pgn == PGN_TP_CM for f in out):
            break
    t = b.t
    b.cycle(extra=[request(answers.PGN_DM11)])                            # clears the boom's: one DTC left
    b.cycle()
    assert b.faults == {Fault.SENSOR_TIMEOUT_STAND}
    b.run(0.2)
    assert not [f for _, f in b.sent_since(t) if parse_id(f.arbitration_id).pgn == PGN_TP_DT]


def test_a_dm1_bam_interrupting_a_broadcast_answer_sends_the_answer_again_after(machine):
    from gateway import answers
    from gateway.j1939 import PGN_TP_CM
    b = Bench(machine)
    b.to_active()
    b.cycle(extra=[request(answers.PGN_SOFT, da=0xFF)])
    b.run(0.06)
    b.sensors_on = [False, True, False]                                   # a DM1 with two DTCs: its own BAM
    b.run(1.5)
    cms = [(t, f) for t, f in b.sent_since(0.0) if parse_id(f.arbitration_id).pgn == PGN_TP_CM]
    soft = [t for t, f in cms if int.from_bytes(f.data[5:8], "little") == answers.PGN_SOFT]
    assert len(soft) == 2                                                 # begun, interrupted, begun again
    n = next(f for t, f in cms if t == soft[1]).data[3]
    dts = [f.data[0] for t, f in b.sent_since(soft[1] + 0.001) if parse_id(f.arbitration_id).pgn == 0xEB00]
    assert dts[:n] == list(range(1, n + 1))


def test_a_calibration_gives_the_coordinator_its_valves(machine):
    from gateway.calibration import Calibration, Side, calibrated_valves
    cal = Calibration(valves=((Side(0.9, 90.0), Side(0.9, 90.0)),) * 3)
    b = Bench(machine, GatewayConfig(calibration=cal))
    assert b.core.coordinator.valves == calibrated_valves(machine, cal)
    assert b.core.coordinator.valves != Bench(machine).core.coordinator.valves


def test_a_first_joystick_dm1_without_a_dtc_is_not_logged(machine, caplog):
    b = Bench(machine)
    b.run(0.1)
    with caplog.at_level(logging.INFO, logger="gateway"):
        b.cycle(extra=[js_dm1(bytes((0, 0xFF, 0, 0, 0, 0, 0xFF, 0xFF)))])
    assert not [r for r in caplog.records if "joystick's DM1" in r.getMessage()]


def test_the_state_log_allows_a_burst_of_five_lines(machine):
    from gateway.core import _StateLog
    log = _StateLog()
    assert [log.due(0.0, True) for _ in range(6)] == [0, 0, 0, 0, 0, None]
    assert log.due(1.0, True) == 1                                       # a second later: one, naming the skipped


def test_a_hold_cts_pauses_the_rts_cts_answer_and_the_next_cts_resumes_it(machine):
    from gateway import answers
    from gateway.j1939 import PGN_TP_CM, PGN_TP_DT, make_id
    b = Bench(machine)
    b.run(0.3)
    b.cycle(extra=[request(answers.PGN_SOFT)])
    pgn = answers.PGN_SOFT.to_bytes(3, "little")
    hold = (make_id(7, PGN_TP_CM, TOOL_SA, 0x2A), bytes((17, 0, 0xFF, 0xFF, 0xFF)) + pgn, True)
    out = b.cycle(extra=[hold])
    assert not [f for f in out if parse_id(f.arbitration_id).pgn == PGN_TP_DT] and b.core.tp_session is not None
    cts = (make_id(7, PGN_TP_CM, TOOL_SA, 0x2A), bytes((17, 2, 1, 0xFF, 0xFF)) + pgn, True)
    out = b.cycle(extra=[cts])
    assert [f.data[0] for f in out if parse_id(f.arbitration_id).pgn == PGN_TP_DT] == [1, 2]
