"""The AVC valve profile at the codec's boundaries (issue 18): the Auxiliary Valve Command bytes for a flow on each
section and direction, the ends of its range, its resolution, what a valve controller's frame decodes to and
every rejection, and the settings that choose the profile. Each test builds its own GatewayDatabase (the profile
is chosen when it is built).
"""

from __future__ import annotations

import pytest

from gateway.codec import GatewayDatabase, Rejected, RejectReason, ValveFrame, ValveState
from gateway.j1939 import parse_id
from gateway.protocol import CylinderIndex

AVC_NAMES = ("AuxValveCommand0", "AuxValveCommand1", "AuxValveCommand2")
PROTECTED_NAMES = ("ValveBoomSetpoint", "ValveArmSetpoint", "ValveStandSetpoint")


def avc_bytes(flow_raw: int, state: int, failsafe_mode: int = 0) -> bytes:
    """An AVC payload by hand (ISO 11783-7): flow byte, reserved 0xFF, state in bits 16-19, bits 20-21 reserved
    (1), fail-safe mode in bits 22-23, bytes 3..7 reserved 0xFF."""
    return bytes((flow_raw, 0xFF, state | 0x30 | failsafe_mode << 6, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF))


# --- what the gateway sends --------------------------------------------------------------------------------------

@pytest.mark.parametrize("section", [0, 1, 2])
@pytest.mark.parametrize("spool, state, flow_raw", [
    (1000, ValveState.EXTEND, 250),          # full flow: 100 % = 250 bits of 0.4 %
    (-1000, ValveState.RETRACT, 250),
    (4, ValveState.EXTEND, 1),               # the smallest flow: one bit
    (-4, ValveState.RETRACT, 1),
    (400, ValveState.EXTEND, 100),
    (-400, ValveState.RETRACT, 100),
    (0, ValveState.BLOCK, 0),
    (0, ValveState.EXTEND, 0),
    (0, ValveState.RETRACT, 0),
])
def test_an_avc_frame_carries_the_flow_magnitude_and_the_direction_on_each_section(section, spool, state, flow_raw):
    db = GatewayDatabase(valve_profile="avc")
    f = db.encode_valve(section, spool, state, False, 9)
    assert f.arbitration_id == db.ids[AVC_NAMES[section]] == db.valve_ids[section]
    assert parse_id(f.arbitration_id) == (3, 0xFE30 + section, 0x2A, 0xFF)
    assert f.data == avc_bytes(flow_raw, int(state))                  # fail-safe mode 0: block when commands stop
    assert db.decode(f.arbitration_id, f.data) == ValveFrame(CylinderIndex(section), spool, state, False, -1)


def test_the_avc_fail_safe_request_is_block_with_no_flow():
    db = GatewayDatabase(valve_profile="avc")
    f = db.encode_valve(2, 0, ValveState.BLOCK, True, 0)
    assert f.data == avc_bytes(0, 0)
    assert db.decode(*f) == ValveFrame(CylinderIndex.STAND, 0, ValveState.BLOCK, False, -1)


@pytest.mark.parametrize("spool", [2, -6, 998, 1])
def test_a_spool_between_two_avc_flow_steps_is_refused(spool):
    db = GatewayDatabase(valve_profile="avc")
    state = ValveState.EXTEND if spool > 0 else ValveState.RETRACT
    with pytest.raises(ValueError, match=rf"^SpoolCommand {spool} is not a multiple of the AVC's 4 per mille$"):
        db.encode_valve(0, spool, state, False, 0)


def test_an_avc_spool_is_rounded_to_per_mille_before_the_step_check():
    db = GatewayDatabase(valve_profile="avc")
    assert db.encode_valve(1, 399.6, ValveState.EXTEND, False, 0).data == avc_bytes(100, 1)
    assert db.encode_valve(1, -8.4, ValveState.RETRACT, False, 0).data == avc_bytes(2, 2)


def test_the_avc_profile_checks_the_other_arguments_as_the_protected_one():
    db = GatewayDatabase(valve_profile="avc")
    with pytest.raises(ValueError, match=r"^SpoolCommand = 1004 outside -1000\.\.1000$"):
        db.encode_valve(0, 1004, ValveState.EXTEND, False, 0)
    with pytest.raises(ValueError, match=r"^ValveState BLOCK with SpoolCommand 400 \(needs 0\)$"):
        db.encode_valve(0, 400, ValveState.BLOCK, False, 0)
    with pytest.raises(ValueError, match=r"^Counter = 16 outside 0\.\.15$"):
        db.encode_valve(0, 0, ValveState.BLOCK, False, 16)


def test_the_resolution_on_the_wire_is_4_per_mille_in_avc_and_1_in_protected():
    assert GatewayDatabase(valve_profile="avc").spool_step_permille == 4
    assert GatewayDatabase(valve_profile="protected").spool_step_permille == 1
    assert GatewayDatabase().spool_step_permille == 1


def test_the_profile_chooses_which_messages_carry_the_setpoints():
    avc, protected = GatewayDatabase(valve_profile="avc"), GatewayDatabase()
    assert (avc.valve_profile, protected.valve_profile) == ("avc", "protected")
    assert avc.valve_ids == tuple(avc.ids[n] for n in AVC_NAMES)
    assert protected.valve_ids == tuple(protected.ids[n] for n in PROTECTED_NAMES)
    assert [parse_id(i).pgn for i in avc.valve_ids] == [0xFE30, 0xFE31, 0xFE32]
    assert [parse_id(i).pgn for i in protected.valve_ids] == [0xFF40, 0xFF41, 0xFF42]
    f = protected.encode_valve(0, 500, ValveState.EXTEND, False, 3)         # protected: counter and CRC
    assert f.arbitration_id == protected.valve_ids[0]
    assert protected.decode(*f) == ValveFrame(CylinderIndex.BOOM, 500, ValveState.EXTEND, False, 3)


def test_an_unknown_profile_is_refused_with_the_ones_there_are():
    with pytest.raises(ValueError, match=r"^valve_profile 'isobus' is not one of protected, avc$"):
        GatewayDatabase(valve_profile="isobus")
    with pytest.raises(ValueError, match=r"^valve_profile 'AVC' is not one of protected, avc$"):
        GatewayDatabase(valve_profile="AVC")


# --- what a received AVC frame decodes to ------------------------------------------------------------------------

@pytest.mark.parametrize("section", [0, 1, 2])
def test_a_received_avc_frame_is_the_section_it_drives(section):
    db = GatewayDatabase(valve_profile="avc")
    can_id = db.ids[AVC_NAMES[section]]
    for flow_raw, state, spool in ((250, 1, 1000), (250, 2, -1000), (1, 2, -4), (37, 1, 148), (0, 0, 0),
                                   (0, 3, 0)):
        assert db.decode(can_id, avc_bytes(flow_raw, state)) == \
            ValveFrame(CylinderIndex(section), spool, ValveState(state), False, -1)
    # a fail-safe mode of float (1) is the valve's own setting: the command is the same
    assert db.decode(can_id, avc_bytes(100, 1, 1)) == ValveFrame(CylinderIndex(section), 400, ValveState.EXTEND,
                                                                  False, -1)


def test_an_avc_frame_decodes_the_same_in_the_protected_profile():
    db = GatewayDatabase()
    assert db.decode(db.ids["AuxValveCommand1"], avc_bytes(50, 2)) == \
        ValveFrame(CylinderIndex.ARM, -200, ValveState.RETRACT, False, -1)


@pytest.mark.parametrize("flow_raw, state, detail", [
    (100, 0, "ValveState BLOCK with SpoolCommand 400 (needs 0)"),
    (1, 3, "ValveState FLOAT with SpoolCommand 4 (needs 0)"),
])
def test_an_avc_frame_with_flow_and_no_direction_is_inconsistent(flow_raw, state, detail):
    db = GatewayDatabase(valve_profile="avc")
    assert db.decode(db.ids["AuxValveCommand2"], avc_bytes(flow_raw, state)) == \
        Rejected(RejectReason.INCONSISTENT, "AuxValveCommand2", detail)


@pytest.mark.parametrize("flow_raw, state, detail", [
    (251, 1, "PortFlowCommand raw 251 outside 0..250"),
    (255, 2, "PortFlowCommand raw 255 outside 0..250"),
    (10, 4, "ValveState raw 4 outside 0..3"),
])
def test_an_avc_frame_outside_the_dbc_range_is_rejected(flow_raw, state, detail):
    db = GatewayDatabase(valve_profile="avc")
    data = bytearray(avc_bytes(flow_raw, 0))
    data[2] = (data[2] & 0xF0) | state
    assert db.decode(db.ids["AuxValveCommand0"], bytes(data)) == Rejected(RejectReason.OUT_OF_RANGE,
                                                                            "AuxValveCommand0", detail)


def test_an_avc_frame_from_another_address_or_of_another_length_is_rejected():
    db = GatewayDatabase(valve_profile="avc")
    can_id = db.ids["AuxValveCommand0"]
    got = db.decode((can_id & ~0xFF) | 0x2B, avc_bytes(10, 1))
    assert isinstance(got, Rejected) and got.reason is RejectReason.OTHER_SOURCE
    got = db.decode(can_id, avc_bytes(10, 1)[:7])
    assert isinstance(got, Rejected) and got.reason is RejectReason.WRONG_LENGTH


# --- the joystick's neutral band, set with the profile from the config --------------------------------------------

@pytest.mark.parametrize("band", [0, 30, 100])
def test_a_neutral_stick_may_read_up_to_its_neutral_band(band):
    db = GatewayDatabase(joystick_neutral_band_raw=band)
    assert db.joystick_neutral_band_raw == band
    at = db.decode(*db.encode_joystick(0.0, 0.0, x_raw_override=band, y_raw_override=band))
    assert at.valid and at.neutral and (at.x, at.y) == (0.0, 0.0)
    over = db.decode(*db.encode_joystick(0.0, 0.0, x_raw_override=band + 1))
    assert not over.valid and over.reason is RejectReason.INCONSISTENT
    assert over.detail == f"X position {band + 1} with status n1 -0 +0 (neutral band {band})"


@pytest.mark.parametrize("band", [-1, 101, True])
def test_a_neutral_band_outside_0_to_100_is_refused(band):
    with pytest.raises(ValueError, match=rf"^joystick_neutral_band_raw = {band!r} outside 0\.\.100$"):
        GatewayDatabase(joystick_neutral_band_raw=band)


# --- the rod range the config checks a calibration against -------------------------------------------------------

@pytest.mark.parametrize("cylinder", [0, 1, 2])
def test_the_rod_range_is_the_dbc_range_in_metres(cylinder):
    db = GatewayDatabase(valve_profile="avc")
    assert db.rod_range_m(cylinder) == (0.0, pytest.approx(1.5))
    lo, hi = db.rod_range_m(cylinder)
    assert not isinstance(db.decode(*db.encode_sensor(cylinder, hi, 0, 0)), Rejected)
    with pytest.raises(ValueError, match="^RodExtension = "):
        db.encode_sensor(cylinder, hi + 0.001, 0, 0)
