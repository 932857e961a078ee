"""The CAN link's bring-up check (gateway.link): iproute2's JSON as a real controller and a vcan give it."""

from __future__ import annotations

import json

import pytest

from gateway import link
from gateway.errors import BusUnavailable, InputError


def ip_json(state: str | None = "ERROR-ACTIVE", bitrate: int | None = 250_000, kind: str = "can",
            sample_point: object = "0.875") -> str:
    """`ip -details -json link show dev can0` as iproute2 prints it for an mcp251x / a vcan."""
    data: dict = {}
    if kind == "can":
        data = {"ctrlmode": ["BERR-REPORTING"], "state": state, "berr_counter": {"tx": 0, "rx": 0},
                "restart_ms": 100, "bittiming": {"bitrate": bitrate, "sample_point": sample_point, "tq": 250,
                                                 "prop_seg": 6, "phase_seg1": 7, "phase_seg2": 2, "sjw": 1},
                "clock": 8000000}
    return json.dumps([{"ifindex": 3, "ifname": "can0", "flags": ["NOARP", "UP", "LOWER_UP", "ECHO"], "mtu": 16,
                        "qdisc": "pfifo_fast", "operstate": "UP", "link_type": "can", "txqlen": 10,
                        "linkinfo": {"info_kind": kind, **({"info_data": data} if data else {})}}])


def test_a_controller_link_is_read_with_its_rate_sample_point_and_state():
    s = link.parse_ip_details(ip_json(), "can0")
    assert (s.kind, s.bitrate, s.sample_point, s.state) == ("can", 250_000, 0.875, "ERROR-ACTIVE")
    assert link.check(s, 250_000) is None


def test_a_sample_point_printed_as_a_number_is_read_too():
    assert link.parse_ip_details(ip_json(sample_point=0.8), "can0").sample_point == 0.8


def test_a_different_bit_rate_is_a_configuration_error_naming_both():
    s = link.parse_ip_details(ip_json(bitrate=500_000), "can0")
    with pytest.raises(InputError) as e:
        link.check(s, 250_000)
    assert not isinstance(e.value, BusUnavailable) and e.value.exit_code == 2
    assert "500000" in str(e.value) and "250000" in str(e.value) and "bitrate" in str(e.value)


@pytest.mark.parametrize("state", ["BUS-OFF", "STOPPED"])
def test_a_link_that_carries_no_frames_is_transient(state):
    with pytest.raises(BusUnavailable) as e:
        link.check(link.parse_ip_details(ip_json(state=state), "can0"), 250_000)
    assert e.value.exit_code == 75 and state in str(e.value)


@pytest.mark.parametrize("state", ["ERROR-WARNING", "ERROR-PASSIVE"])
def test_a_degraded_link_is_reported_and_run(state):
    warning = link.check(link.parse_ip_details(ip_json(state=state), "can0"), 250_000)
    assert warning is not None and state in warning


def test_a_vcan_has_no_bit_timing_and_passes():
    s = link.parse_ip_details(ip_json(kind="vcan"), "can0")
    assert (s.kind, s.bitrate, s.state) == ("vcan", None, None)
    assert link.check(s, 250_000) is None


@pytest.mark.parametrize("text, field", [("not json", None), ("[]", "ifname"), ('[{"ifname": "can1"}]', "ifname"),
                                         (ip_json(sample_point="fast"), "bittiming.sample_point")])
def test_bad_output_names_the_command_and_field(text, field):
    with pytest.raises(InputError) as e:
        link.parse_ip_details(text, "can0")
    assert "ip -details -json link show dev can0" in str(e.value)
    assert field is None or field in str(e.value)


def test_read_link_without_ip_says_nothing(monkeypatch):
    monkeypatch.setattr(link.shutil, "which", lambda name: None)
    assert link.read_link("can0") is None
