"""Codec: round trips, every reject reason from a real frame, CRC vectors, counters, DM1/BAM bytes, fuzzed decode."""

from __future__ import annotations

import dataclasses
import math
import random
import statistics
import timeit

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway import j1939
from gateway.codec import (
    ActiveMode,
    CounterCheck,
    CounterResult,
    CylinderIndex,
    Dtc,
    Frame,
    GatewayDatabase,
    JoystickFrame,
    Lamps,
    OtherFrame,
    Recommendation,
    RawLayout,
    Rejected,
    RejectReason,
    SensorFrame,
    SensorStatus,
    SpeedMode,
    UnfavourableFlag,
    ValveFrame,
    ValveState,
    crc8_j1850,
    frame_crc,
)
from gateway.safety import State

DB = GatewayDatabase()
BJM1_ID = 0x0CFDD613


def sealed(pgn: int, data7: bytes) -> bytes:
    """A sensor/valve payload with the right CRC in byte 7."""
    return data7 + bytes((frame_crc(pgn, data7),))


# ---- CRC ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize(
    "data, crc",
    [  # SAE J1850 CRC-8 check value and the AUTOSAR CRC library test vectors
        (b"123456789", 0x4B),
        (bytes.fromhex("00000000"), 0x59),
        (bytes.fromhex("F20183"), 0x37),
        (bytes.fromhex("0FAA0055"), 0x79),
        (bytes.fromhex("00FF5511"), 0xB8),
        (bytes.fromhex("332255AABBCCDDEEFF"), 0xCB),
        (bytes.fromhex("926B55"), 0x8C),
        (bytes.fromhex("FFFFFFFF"), 0x74),
        (b"", 0x00),
    ],
)
def test_crc8_j1850_vectors(data, crc):
    assert crc8_j1850(data) == crc


def test_frame_crc_covers_pgn_then_bytes_0_to_6():
    data = bytes.fromhex("6239FCFFFFFFF5")
    assert frame_crc(0xFF11, data) == crc8_j1850(bytes([0x11, 0xFF, 0x00]) + data)
    assert frame_crc(0xFF11, data) != frame_crc(0xFF12, data)
    frame = DB.encode_sensor(CylinderIndex.ARM, 0.7345, SensorStatus.OK, 5)
    assert frame.data == data + bytes((frame_crc(0xFF11, data),))


# ---- round trips -------------------------------------------------------------------------------------------

def test_joystick_round_trip_and_bytes():
    frame = DB.encode_joystick(0.5, -0.25, {1: 1, 12: 1})
    assert frame == Frame(BJM1_ID, bytes.fromhex("107d843eff400001"))
    got = DB.decode(*frame)
    assert isinstance(got, JoystickFrame)
    assert got.valid and got.reason is None and not got.neutral
    assert (got.x, got.y, got.x_raw, got.y_raw) == (0.5, -0.25, 500, 250)
    assert got.pressed(1) and got.pressed(12) and not got.pressed(2)
    assert got.buttons == (1,) + (0,) * 10 + (1,)
    with pytest.raises(ValueError):
        got.pressed(13)


def test_joystick_neutral_and_full_deflection():
    neutral = DB.decode(*DB.encode_joystick(0.0, 0.0))
    assert neutral.valid and neutral.neutral and (neutral.x, neutral.y) == (0.0, 0.0)
    full = DB.decode(*DB.encode_joystick(-1.0, 1.0, (1, 0, 3, 3, 0, 0, 0, 0, 0, 0, 0, 2)))
    assert (full.x, full.y, full.x_raw, full.y_raw) == (-1.0, 1.0, 1000, 1000)
    assert full.buttons[2] == 3 and full.buttons[11] == 2 and not full.pressed(12)


def test_sensor_round_trip():
    for cylinder, rod_m in ((CylinderIndex.BOOM, 0.0), (CylinderIndex.ARM, 0.7345), (CylinderIndex.STAND, 1.5)):
        frame = DB.encode_sensor(cylinder, rod_m, SensorStatus.DEGRADED, 9)
        assert frame.arbitration_id == 0x0CFF1030 + 0x101 * cylinder
        got = DB.decode(*frame)
        assert got == SensorFrame(cylinder, pytest.approx(rod_m, abs=1e-9), SensorStatus.DEGRADED, 9)


def test_sensor_resolution_is_0_05_mm():
    got = DB.decode(*DB.encode_sensor(CylinderIndex.BOOM, 0.123456, SensorStatus.OK, 0))
    assert got.rod_m == pytest.approx(0.12345, abs=1e-9)


def test_valve_round_trip_and_bytes():
    frame = DB.encode_valve(CylinderIndex.STAND, -300.4, ValveState.RETRACT, False, 15)
    assert frame.arbitration_id == 0x0CFF422A
    assert frame.data[:7] == bytes.fromhex("d4fee2ffffffff")  # -300 LE, state 2 + fail-safe 0, counter 15, pad 1s
    assert frame.data[7] == frame_crc(0xFF42, frame.data[:7])
    assert DB.decode(*frame) == ValveFrame(CylinderIndex.STAND, -300, ValveState.RETRACT, False, 15)
    failsafe = DB.decode(*DB.encode_valve(CylinderIndex.BOOM, 0, ValveState.BLOCK, True, 0))
    assert failsafe == ValveFrame(CylinderIndex.BOOM, 0, ValveState.BLOCK, True, 0)


def test_status_round_trip():
    frame = DB.encode_status(
        State.ACTIVE, ActiveMode.COORDINATED, SpeedMode.DIVERTER, 0.755, 5.123, -1.2,
        {UnfavourableFlag.MAX_REACH, UnfavourableFlag.PUMP_FLOW}, Recommendation.APPROACHING_MAX_REACH,
    )
    assert frame.arbitration_id == 0x18FF502A
    assert frame.data == bytes([0x43, 151, 0x03, 0x14, 0x50, 0xFB, 0b0010_0100, 2])
    got = DB.decode(*frame)
    assert isinstance(got, OtherFrame) and got.message_name == "GatewayStatus"
    assert got.signals["SpeedCapFactor"] == pytest.approx(0.755)
    assert (got.signals["CgdX"], got.signals["CgdY"]) == (5123, -1200)
    assert got.signals["UnfavMaxReach"] == 1 and got.signals["UnfavRodAccel"] == 0
    unknown = DB.encode_status(State.INIT, ActiveMode.MANUAL, SpeedMode.STANDARD, 0.0, None, None)
    assert unknown.data[2:6] == bytes([0x00, 0x80, 0x00, 0x80])


def test_counters_saturate_at_250():
    frame = DB.encode_counters({RejectReason.UNKNOWN_ID: 1000, RejectReason.BAD_CHECKSUM: 3,
                                RejectReason.INCONSISTENT: 250})
    assert frame == Frame(0x18FF512A, bytes([250, 0, 0, 3, 0, 0, 0, 250]))
    with pytest.raises(ValueError, match="WrongLengthCount"):
        DB.encode_counters({RejectReason.WRONG_LENGTH: -1})


def test_source_addresses_are_configurable():
    db = GatewayDatabase(joystick_sa=0x20, sensor_sas=(0x40, 0x41, 0x42), gateway_sa=0x2B)
    assert db.ids["BJM1"] == 0x0CFDD620 and db.ids["ValveArmSetpoint"] == 0x0CFF412B
    assert isinstance(db.decode(0x0CFDD620, DB.encode_joystick(0.1, 0).data), JoystickFrame)
    assert db.decode(*DB.encode_joystick(0.1, 0)).reason is RejectReason.OTHER_SOURCE
    sensor = db.encode_sensor(CylinderIndex.ARM, 0.5, SensorStatus.OK, 1)
    assert sensor.arbitration_id == 0x0CFF1141 and isinstance(db.decode(*sensor), SensorFrame)
    assert db.encode_dm1(Lamps(), [])[0].arbitration_id == 0x18FECA2B
    with pytest.raises(ValueError, match="joystick_sa"):
        GatewayDatabase(joystick_sa=0xFF)


# ---- every reject reason from a real frame -----------------------------------------------------------------

def test_unknown_id():
    engine_speed = DB.decode(0x0CF00400, bytes(8))  # EEC1 from the engine
    assert engine_speed == Rejected(RejectReason.UNKNOWN_ID, None, "id 0x0cf00400")
    assert DB.decode(0x123, bytes(8), is_extended=False).reason is RejectReason.UNKNOWN_ID
    assert DB.decode(BJM1_ID & 0x7FF, bytes(8), is_extended=False).reason is RejectReason.UNKNOWN_ID



@pytest.mark.parametrize("priority", [0, 3, 6, 7])
def test_a_message_is_matched_by_its_pgn_whatever_its_priority(priority):
    """J1939-21: the priority is the sender's; a BJM1 at priority 6 (a joystick's own setting) is still BJM1."""
    data = DB.encode_joystick(0.3, -0.5).data
    got = DB.decode((BJM1_ID & ~(7 << 26)) | (priority << 26), data)
    assert isinstance(got, JoystickFrame) and got.valid and (got.x, got.y) == pytest.approx((0.3, -0.5))
    sensor = DB.encode_sensor(CylinderIndex.ARM, 0.5, SensorStatus.OK, 3)
    assert isinstance(DB.decode((sensor.arbitration_id & ~(7 << 26)) | (priority << 26), sensor.data), SensorFrame)


def test_other_source():
    got = DB.decode(0x0CFDD614, DB.encode_joystick(0.3, 0).data)
    assert got.reason is RejectReason.OTHER_SOURCE and got.message_name == "BJM1"
    boom = DB.encode_sensor(CylinderIndex.BOOM, 0.2, SensorStatus.OK, 0)
    assert DB.decode(0x0CFF1031, boom.data).reason is RejectReason.OTHER_SOURCE


def test_wrong_length():
    joy = DB.encode_joystick(0.3, 0)
    assert DB.decode(BJM1_ID, joy.data[:7]).reason is RejectReason.WRONG_LENGTH
    sensor = DB.encode_sensor(CylinderIndex.ARM, 0.2, SensorStatus.OK, 0)
    got = DB.decode(sensor.arbitration_id, sensor.data + bytes(4))
    assert got == Rejected(RejectReason.WRONG_LENGTH, "CylArmPosition", "length 12, expected 8")
    assert DB.decode(sensor.arbitration_id, b"").reason is RejectReason.WRONG_LENGTH


def test_bad_checksum():
    sensor = DB.encode_sensor(CylinderIndex.ARM, 0.2, SensorStatus.OK, 0)
    flipped = bytearray(sensor.data)
    flipped[0] ^= 0x01
    assert DB.decode(sensor.arbitration_id, bytes(flipped)).reason is RejectReason.BAD_CHECKSUM
    boom = DB.encode_sensor(CylinderIndex.BOOM, 0.2, SensorStatus.OK, 0)
    assert DB.decode(0x0CFF1131, boom.data).reason is RejectReason.BAD_CHECKSUM  # boom payload on the arm id
    valve = DB.encode_valve(CylinderIndex.ARM, 100, ValveState.EXTEND, False, 0)
    assert DB.decode(valve.arbitration_id, valve.data[:7] + b"\x00").reason is RejectReason.BAD_CHECKSUM


def test_bad_counter_from_real_frames():
    check = CounterCheck()
    results = []
    for counter in (14, 15, 0, 0, 3):
        got = DB.decode(*DB.encode_sensor(CylinderIndex.BOOM, 0.5, SensorStatus.OK, counter))
        results.append(check.check(got.counter))
    assert results == [CounterResult.FIRST, CounterResult.OK, CounterResult.OK, CounterResult.REPEAT,
                       CounterResult.JUMP]
    assert RejectReason.BAD_COUNTER == 4  # the caller counts REPEAT/JUMP under this reason


def test_out_of_range():
    spool_1500 = (1500).to_bytes(2, "little", signed=True) + bytes([0xE1, 0xFF, 0xFF, 0xFF, 0xF0])
    got = DB.decode(0x0CFF402A, sealed(0xFF40, spool_1500))
    assert got.reason is RejectReason.OUT_OF_RANGE and "SpoolCommand" in got.detail
    state_5 = (0).to_bytes(2, "little") + bytes([0xE5, 0xFF, 0xFF, 0xFF, 0xF0])
    assert DB.decode(0x0CFF402A, sealed(0xFF40, state_5)).reason is RejectReason.OUT_OF_RANGE
    rod_over = (30001).to_bytes(2, "little") + bytes([0xFC, 0xFF, 0xFF, 0xFF, 0xF0])  # 1500.05 mm
    got = DB.decode(0x0CFF1232, sealed(0xFF12, rod_over))
    assert got.reason is RejectReason.OUT_OF_RANGE and "RodExtension" in got.detail
    rod_max = (30000).to_bytes(2, "little") + bytes([0xFC, 0xFF, 0xFF, 0xFF, 0xF0])
    assert DB.decode(0x0CFF1232, sealed(0xFF12, rod_max)).rod_m == pytest.approx(1.5)
    joy = DB.decode(*DB.encode_joystick(0.5, 0, x_raw_override=1010))
    assert not joy.valid and joy.reason is RejectReason.OUT_OF_RANGE and (joy.x, joy.y) == (0.0, 0.0)


def test_not_available():
    assert DB.decode(*DB.encode_sensor(CylinderIndex.ARM, None, SensorStatus.OK, 0)).reason is RejectReason.NOT_AVAILABLE
    for status in (SensorStatus.ERROR, SensorStatus.NOT_AVAILABLE):
        got = DB.decode(*DB.encode_sensor(CylinderIndex.ARM, 0.4, status, 0))
        assert got.reason is RejectReason.NOT_AVAILABLE and status.name in got.detail
    for raw in (1022, 1023):
        joy = DB.decode(*DB.encode_joystick(0.0, 0.4, y_raw_override=raw))
        assert not joy.valid and joy.reason is RejectReason.NOT_AVAILABLE and str(raw) in joy.detail
        assert (joy.x, joy.y, joy.y_raw) == (0.0, 0.0, raw) and not joy.neutral
    x_status_error = bytearray(DB.encode_joystick(0.4, 0).data)
    x_status_error[0] = (x_status_error[0] & ~0x30) | 0x20  # positive status 10 = error
    joy = DB.decode(BJM1_ID, bytes(x_status_error))
    assert not joy.valid and joy.reason is RejectReason.NOT_AVAILABLE


def test_inconsistent():
    deflected_but_neutral = bytearray(DB.encode_joystick(0.5, 0).data)
    deflected_but_neutral[0] = (deflected_but_neutral[0] & ~0x3F) | 0x01  # neutral 01, no side, position 500
    joy = DB.decode(BJM1_ID, bytes(deflected_but_neutral))
    assert not joy.valid and joy.reason is RejectReason.INCONSISTENT and joy.x == 0.0
    positive_and_neutral = bytearray(DB.encode_joystick(0.5, 0).data)
    positive_and_neutral[0] |= 0x01  # neutral 01 while positive 01 at position 500
    assert DB.decode(BJM1_ID, bytes(positive_and_neutral)).reason is RejectReason.INCONSISTENT
    both_sides = bytearray(DB.encode_joystick(0, -0.5).data)
    both_sides[2] |= 0x10  # forward positive as well as back negative
    assert DB.decode(BJM1_ID, bytes(both_sides)).reason is RejectReason.INCONSISTENT
    centre_not_neutral = bytearray(DB.encode_joystick(0, 0).data)
    centre_not_neutral[0] &= ~0x03
    assert DB.decode(BJM1_ID, bytes(centre_not_neutral)).reason is RejectReason.INCONSISTENT
    extend_negative = (-200).to_bytes(2, "little", signed=True) + bytes([0xE1, 0xFF, 0xFF, 0xFF, 0xF0])
    got = DB.decode(0x0CFF412A, sealed(0xFF41, extend_negative))
    assert got.reason is RejectReason.INCONSISTENT and got.message_name == "ValveArmSetpoint"
    failsafe_moving = (100).to_bytes(2, "little", signed=True) + bytes([0xF1, 0xFF, 0xFF, 0xFF, 0xF0])
    assert DB.decode(0x0CFF412A, sealed(0xFF41, failsafe_moving)).reason is RejectReason.INCONSISTENT


# ---- encoder validation ------------------------------------------------------------------------------------

@pytest.mark.parametrize(
    "call, signal",
    [
        (lambda: DB.encode_valve(0, 1001, ValveState.EXTEND, False, 0), "SpoolCommand"),
        (lambda: DB.encode_valve(0, math.nan, ValveState.EXTEND, False, 0), "SpoolCommand"),
        (lambda: DB.encode_valve(0, 10, ValveState.RETRACT, False, 0), "RETRACT"),
        (lambda: DB.encode_valve(0, 0, ValveState.FLOAT, True, 0), "FailSafe"),
        (lambda: DB.encode_valve(0, 0, ValveState.BLOCK, False, 16), "Counter"),
        (lambda: DB.encode_valve(3, 0, ValveState.BLOCK, False, 0), "section"),
        (lambda: DB.encode_sensor(0, 1.6, SensorStatus.OK, 0), "RodExtension"),
        (lambda: DB.encode_sensor(0, -0.001, SensorStatus.OK, 0), "RodExtension"),
        (lambda: DB.encode_sensor(0, 0.5, 4, 0), "SensorStatus"),
        (lambda: DB.encode_joystick(1.2, 0), "x"),
        (lambda: DB.encode_joystick(0, 0, x_raw_override=1024), "XPosition"),
        (lambda: DB.encode_joystick(0, 0, {13: 1}), "button number"),
        (lambda: DB.encode_status(5, 0, 0, 0.5, 0, 0), "GatewayState"),
        (lambda: DB.encode_status(0, 0, 0, 1.2, 0, 0), "SpeedCapFactor"),
        (lambda: DB.encode_status(0, 0, 0, 0.5, 40.0, 0), "CgdX"),
        (lambda: DB.encode_dm1(Lamps(), [(0x80000, 1, 1)]), "spn"),
        (lambda: DB.encode_dm1(Lamps(), [(100, 32, 1)]), "fmi"),
        (lambda: DB.encode_dm1(Lamps(), [(100, 3, 127)]), "occurrence"),
        (lambda: Lamps(mil=4), "mil"),
    ],
)
def test_encoders_name_the_bad_signal(call, signal):
    with pytest.raises(ValueError, match=signal):
        call()


# ---- rolling counter ---------------------------------------------------------------------------------------

def test_counter_check_cases():
    check = CounterCheck()
    assert check.check(7) is CounterResult.FIRST
    assert check.check(8) is CounterResult.OK
    assert check.check(8) is CounterResult.REPEAT
    assert check.check(10) is CounterResult.JUMP  # one frame lost
    assert check.check(11) is CounterResult.OK  # resynchronised after the jump
    assert check.check(9) is CounterResult.JUMP  # backwards
    check.last = 15
    assert check.check(0) is CounterResult.OK  # wrap
    check.reset()
    assert check.check(4) is CounterResult.FIRST
    with pytest.raises(ValueError):
        check.check(16)


# ---- DM1 and transport protocol ----------------------------------------------------------------------------

def test_dm1_single_frame_bytes():
    frames = DB.encode_dm1(Lamps(amber_warning=1), [(523000, 2, 1)])  # SPN 0x7FAF8
    assert frames == [Frame(0x18FECA2A, bytes([0x04, 0xFF, 0xF8, 0xFA, 0xE2, 0x01, 0xFF, 0xFF]))]
    signals = DB.decode(*frames[0]).signals
    assert signals["AmberWarningLampStatus"] == 1 and signals["Dtc1Fmi"] == 2
    assert signals["Dtc1SpnLow"] | (signals["Dtc1SpnHigh"] << 16) == 523000
    assert signals["Dtc1OccurrenceCount"] == 1 and signals["Dtc1SpnConversionMethod"] == 0


def test_dm1_no_fault_and_all_lamps():
    assert DB.encode_dm1(Lamps(), []) == [Frame(0x18FECA2A, bytes.fromhex("00ff00000000ffff"))]
    lamps = Lamps(mil=1, red_stop=1, amber_warning=0, protect=1, flash_mil=0, flash_red_stop=1)
    frame = DB.encode_dm1(lamps, [])[0]
    assert frame.data[:2] == bytes([0b01_01_00_01, 0b00_01_11_11])
    assert j1939.parse_dm1(frame.data) == (lamps, [])


def test_dm1_two_dtcs_bam_bytes():
    frames = DB.encode_dm1(Lamps(amber_warning=1), [(523000, 2, 1), (0x7FFFF, 31, 126)])
    assert frames == [
        Frame(0x1CECFF2A, bytes([0x20, 10, 0, 2, 0xFF, 0xCA, 0xFE, 0x00])),
        Frame(0x1CEBFF2A, bytes([1, 0x04, 0xFF, 0xF8, 0xFA, 0xE2, 0x01, 0xFF])),
        Frame(0x1CEBFF2A, bytes([2, 0xFF, 0xFF, 0x7E, 0xFF, 0xFF, 0xFF, 0xFF])),
    ]
    cm = DB.decode(*frames[0])
    assert cm.signals == {"ControlByte": 32, "TotalMessageSize": 10, "TotalPackets": 2, "PacketedPgn": 0xFECA}
    assert DB.decode(*frames[2]).signals["SequenceNumber"] == 2


def test_dm1_bam_round_trip_many_dtcs():
    dtcs = [Dtc(1000 + i, i % 32, i) for i in range(5)]
    frames = DB.encode_dm1(Lamps(red_stop=1), dtcs)
    assert frames[0].data[1:4] == bytes([22, 0, 4])  # 2 + 5*4 = 22 bytes in 4 packets
    assert [f.data[0] for f in frames[1:]] == [1, 2, 3, 4]
    assert frames[-1].data[2:] == b"\xff" * 6  # 22 = 3*7 + 1: one data byte, six pad bytes
    pgn, payload = j1939.reassemble_bam(frames)
    assert pgn == j1939.PGN_DM1
    assert j1939.parse_dm1(payload) == (Lamps(red_stop=1), dtcs)
    with pytest.raises(ValueError):
        j1939.reassemble_bam(frames[:-1])


def test_read_dm1s_single_frames_bams_and_what_is_not_a_dm1():
    one = DB.encode_dm1(Lamps(amber_warning=1), [(523000, 2, 1)])
    two = DB.encode_dm1(Lamps(amber_warning=1), [(523000, 2, 1), (520201, 9, 1)])
    foreign = [Frame(f.arbitration_id & ~0xFF | 0x13, f.data) for f in one]  # the same DM1 from another node
    timed = [(0.0, one[0]), (0.1, foreign[0]), (0.2, two[0]), (0.25, two[1]), (0.3, two[2]),
             (0.4, two[0]), (0.45, two[1]), (0.5, two[0]), (0.55, two[1]), (0.6, two[2])]
    got = j1939.read_dm1s(timed, 0x2A)
    # the second BAM is interrupted by a third TP.CM: not received; the third completes at its last packet
    assert [(m.t_s, m.started_s, m.via_bam, m.codes) for m in got] == [
        (0.0, 0.0, False, {(523000, 2)}),
        (0.3, 0.2, True, {(523000, 2), (520201, 9)}),
        (0.6, 0.5, True, {(523000, 2), (520201, 9)}),
    ]
    lost = [(0.0, two[0]), (0.1, two[2]), (0.2, two[2])]  # packet 1 lost, packet 2 twice: does not reassemble
    assert j1939.read_dm1s(lost, 0x2A) == []
    assert [m.codes for m in j1939.read_dm1s(timed[:2], None)] == [{(523000, 2)}, {(523000, 2)}]


def test_bam_limits_and_ids():
    with pytest.raises(ValueError):
        j1939.bam_frames(j1939.PGN_DM1, bytes(8), 0x2A)
    assert len(j1939.bam_frames(j1939.PGN_DM1, bytes(1785), 0x2A)) == 256
    with pytest.raises(ValueError):
        DB.encode_dm1(Lamps(), [(1, 1, 1)] * 446)
    assert j1939.make_id(7, j1939.PGN_TP_CM, 0x2A) == 0x1CECFF2A
    assert j1939.parse_id(0x1CEBFF2A) == j1939.J1939Id(7, 0xEB00, 0x2A, 0xFF)
    assert j1939.parse_id(0x0CFDD613) == j1939.J1939Id(3, 0xFDD6, 0x13, 0xFF)
    assert Frame(0x18FECA2A, bytes(8)).to_message().is_extended_id


# ---- fuzz --------------------------------------------------------------------------------------------------

DECODED_TYPES = (JoystickFrame, SensorFrame, ValveFrame, OtherFrame, Rejected)


@settings(max_examples=1500, deadline=None)
@given(
    arbitration_id=st.integers(min_value=-(2 ** 31), max_value=2 ** 33),
    data=st.binary(min_size=0, max_size=64),
    is_extended=st.booleans(),
)
def test_decode_never_raises_on_random_frames(arbitration_id, data, is_extended):
    assert isinstance(DB.decode(arbitration_id, data, is_extended), DECODED_TYPES)


@settings(max_examples=1500, deadline=None)
@given(
    base=st.sampled_from(sorted(DB.ids.values())),
    sa=st.one_of(st.none(), st.integers(0, 255)),
    data=st.one_of(st.binary(min_size=8, max_size=8), st.binary(max_size=64)),
)
def test_decode_never_raises_on_known_ids(base, sa, data):
    arbitration_id = base if sa is None else (base & ~0xFF) | sa
    got = DB.decode(arbitration_id, data)
    assert isinstance(got, DECODED_TYPES)
    if isinstance(got, JoystickFrame):
        assert -1.0 <= got.x <= 1.0 and -1.0 <= got.y <= 1.0
        assert got.valid or (got.x, got.y) == (0.0, 0.0)
        assert got.valid == (got.reason is None)
    if isinstance(got, SensorFrame):
        assert 0.0 <= got.rod_m <= 1.5 and got.status in (SensorStatus.OK, SensorStatus.DEGRADED)


@settings(max_examples=300, deadline=None)
@given(
    section=st.sampled_from(list(CylinderIndex)),
    spool=st.integers(-1000, 1000),
    counter=st.integers(0, 15),
)
def test_valve_round_trip_property(section, spool, counter):
    state = ValveState.EXTEND if spool > 0 else ValveState.RETRACT if spool < 0 else ValveState.BLOCK
    got = DB.decode(*DB.encode_valve(section, spool, state, False, counter))
    assert got == ValveFrame(section, spool, state, False, counter)


@settings(max_examples=300, deadline=None)
@given(x=st.floats(-1, 1), y=st.floats(-1, 1))
def test_joystick_round_trip_property(x, y):
    got = DB.decode(*DB.encode_joystick(x, y))
    assert got.valid
    assert got.x == pytest.approx(x, abs=0.0005) and got.y == pytest.approx(y, abs=0.0005)


# ---- RawLayout (the per-frame fast path) against cantools --------------------------------------------------

class CantoolsLayout:
    """RawLayout's interface done by cantools per frame: the reference the fast path must equal."""

    def __init__(self, message) -> None:
        self.message = message

    def decode(self, payload: bytes) -> dict[str, int]:
        return dict(self.message.decode(payload, decode_choices=False, scaling=False))

    def encode(self, raw) -> bytes:
        return bytes(self.message.encode(raw, scaling=False, padding=True, strict=False))


def cantools_database() -> GatewayDatabase:
    """A GatewayDatabase whose every message is packed and unpacked by cantools instead of its RawLayout."""
    ref = GatewayDatabase()
    ref._by_name = {name: dataclasses.replace(e, layout=CantoolsLayout(e.message)) for name, e in ref._by_name.items()}
    ref._by_key = {key: ref._by_name[e.message.name] for key, e in ref._by_key.items()}
    return ref


REF = cantools_database()


def _raw_value(rng: random.Random, sig) -> int:
    """A raw value anywhere in the signal's bits, biased to its DBC limits, their neighbours and the ends."""
    lo, hi = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed else (0, (1 << sig.length) - 1)
    picks = [lo, hi, rng.randint(lo, hi)]
    for limit in (sig.minimum, sig.maximum):
        if limit is not None:
            r = round((limit - sig.offset) / sig.scale)
            picks += [r - 1, r, r + 1, r]
    if sig.name in ("XPosition", "YPosition"):
        picks += [0, 1000, 1001, 1022, 1023]
    return max(lo, min(hi, rng.choice(picks)))


@pytest.mark.parametrize("message", DB.db.messages, ids=lambda m: m.name)
def test_raw_layout_equals_cantools_encode_and_decode(message):
    layout, rng = RawLayout.of(message), random.Random(message.frame_id)
    for _ in range(2000):
        raw = {sig.name: _raw_value(rng, sig) for sig in message.signals}
        data = layout.encode(raw)
        assert data == bytes(message.encode(raw, scaling=False, padding=True, strict=False))
        assert layout.decode(data) == message.decode(data, decode_choices=False, scaling=False)
        payload = rng.randbytes(message.length)
        assert layout.decode(payload) == message.decode(payload, decode_choices=False, scaling=False)


def test_raw_layout_refuses_what_it_cannot_pack():
    import cantools

    big = cantools.database.can.Message(0x1, "Big", 8, [cantools.database.can.Signal("S", 7, 8, "big_endian")])
    with pytest.raises(ValueError, match="Big.S"):
        RawLayout.of(big)


def _random_frame(rng: random.Random) -> tuple[int, bytes, bool]:
    """A frame to a known id: mostly DBC-shaped raw values (right or wrong CRC), sometimes noise or bad ids."""
    message = rng.choice(REF.db.messages)
    arbitration_id = REF.ids[message.name]
    roll = rng.random()
    if roll < 0.02:
        return rng.randrange(1 << 29), rng.randbytes(8), rng.random() < 0.5
    if roll < 0.05:
        arbitration_id = (arbitration_id & ~0xFF) | rng.randrange(256)
    if roll < 0.1:
        return arbitration_id, rng.randbytes(rng.choice((0, 7, 8, 9, 64))), True
    raw = {sig.name: _raw_value(rng, sig) for sig in message.signals}
    data = bytearray(message.encode(raw, scaling=False, padding=rng.random() < 0.8, strict=False))
    if "Crc" in raw and rng.random() < 0.8:
        data[7] = frame_crc(j1939.parse_id(message.frame_id).pgn, bytes(data))
    return arbitration_id, bytes(data), True


def test_decode_equals_the_cantools_decode_for_every_outcome():
    """Every result, rejection reason and detail text of decode are those of the cantools-backed database."""
    rng = random.Random(5)
    outcomes = set()
    for _ in range(30000):
        frame = _random_frame(rng)
        got, want = DB.decode(*frame), REF.decode(*frame)
        assert got == want, frame
        outcomes.add(want.reason if isinstance(want, Rejected) else type(want).__name__)
        if isinstance(want, JoystickFrame) and want.reason is not None:
            outcomes.add(("BJM1", want.reason))
    decodable = set(RejectReason) - {RejectReason.BAD_COUNTER}
    assert decodable <= outcomes, decodable - outcomes
    assert {"JoystickFrame", "SensorFrame", "ValveFrame", "OtherFrame"} <= outcomes
    assert {("BJM1", r) for r in (RejectReason.OUT_OF_RANGE, RejectReason.NOT_AVAILABLE,
                                  RejectReason.INCONSISTENT)} <= outcomes


def _same_outcome(call):
    """call(db) on the fast and the cantools-backed database: equal frames, or the same ValueError text."""
    results = []
    for db in (DB, REF):
        try:
            results.append(call(db))
        except ValueError as exc:
            results.append(("ValueError", str(exc)))
    assert results[0] == results[1]
    return results[0]


def test_encoders_equal_the_cantools_encoders():
    """Every encoder gives cantools' bytes, CRC and counter included, and refuses exactly what it refused."""
    rng = random.Random(11)
    refused = 0
    for _ in range(3000):
        section, state, failsafe = rng.randint(0, 2), rng.choice(list(ValveState)), rng.random() < 0.2
        spool = rng.choice([rng.uniform(-1000.4, 1000.4), rng.randint(-1001, 1001), 0, math.nan])
        counter = rng.choice([rng.randint(0, 15), rng.randint(0, 15), -1, 16])
        got = _same_outcome(lambda db: db.encode_valve(section, spool, state, failsafe, counter))
        refused += got[0] == "ValueError"
        rod, status = rng.choice([None, rng.uniform(-0.01, 1.51), 0.0, 1.5]), rng.choice(list(SensorStatus))
        _same_outcome(lambda db: db.encode_sensor(section, rod, status, counter))
        x, y = rng.uniform(-1.01, 1.01), rng.uniform(-1.01, 1.01)
        buttons = [rng.randint(0, 3) for _ in range(12)]
        x_override, y_override = rng.choice([None, 0, 1022, 1023]), rng.choice([None, 1000, 1023])
        _same_outcome(lambda db: db.encode_joystick(x, y, buttons, x_override, y_override))
        status_args = (rng.choice(list(State)), rng.choice(list(ActiveMode)), rng.choice(list(SpeedMode)),
                       rng.uniform(-0.01, 1.01), rng.choice([None, rng.uniform(-32.1, 32.1)]),
                       rng.choice([None, rng.uniform(-32.1, 32.1)]), rng.randint(0, 255),
                       rng.choice(list(Recommendation)))
        _same_outcome(lambda db: db.encode_status(*status_args))
        counts = {r: rng.randint(0, 300) for r in RejectReason}
        _same_outcome(lambda db: db.encode_counters(counts))
    assert 0 < refused < 3000


# ---- timing ------------------------------------------------------------------------------------------------

def _us(fn, number: int = 300) -> float:
    return statistics.median(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def test_codec_speed_per_frame(capsys):
    sensor = DB.encode_sensor(CylinderIndex.ARM, 0.5, SensorStatus.OK, 1)
    joy = DB.encode_joystick(0.5, 0.1)
    times = {
        "decode sensor": _us(lambda: DB.decode(*sensor)),
        "decode BJM1": _us(lambda: DB.decode(*joy)),
        "encode_valve": _us(lambda: DB.encode_valve(0, 420, ValveState.EXTEND, False, 3)),
    }
    with capsys.disabled():
        print("\n" + ", ".join(f"{k} {v:.1f} us" for k, v in times.items()))
    # 7 frames in and 3 out every 10 ms must stay far below the period, even on a slow CI machine
    assert all(t < 500 for t in times.values()), times
