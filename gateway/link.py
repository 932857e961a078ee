"""The CAN link's bring-up check: the kernel's real bit rate, sample point and controller state against the config.

On SocketCAN the bit rate is the kernel's (set by systemd-networkd or `ip link`), not python-can's argument, so
a gateway configured for 250 kbit/s on a 500 kbit/s link would open the bus and never see a valid frame (or
drive the controller error-passive). `gateway run` reads `ip -details -json link show dev CH` once at start:
a different bit rate is a bad configuration (exit 2), a controller bus-off or stopped is transient (exit 75,
systemd restarts the unit), error-warning/passive is reported and the gateway runs. The parser and the verdict
are pure; only read_link runs a command.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import dataclass

from .errors import BusUnavailable, InputError

RUNNING_STATES = ("ERROR-ACTIVE",)
"""Controller states in which the link is fully usable."""
DEGRADED_STATES = ("ERROR-WARNING", "ERROR-PASSIVE")
"""The controller sees errors but still sends and receives: reported, not refused (the supervisor's timeouts
catch a link that stops carrying frames)."""
DOWN_STATES = ("BUS-OFF", "STOPPED", "SLEEPING")
"""No frames flow: transient from the gateway's side (a restart_ms or an operator brings it back)."""


@dataclass(frozen=True)
class LinkState:
    """What the kernel says of one CAN interface; None where it does not say (a vcan has no bit timing)."""

    channel: str
    kind: str
    """The link type's info_kind: "can" for a controller, "vcan" for a virtual one."""
    bitrate: int | None
    sample_point: float | None
    state: str | None
    """The controller state (ERROR-ACTIVE, ERROR-WARNING, ERROR-PASSIVE, BUS-OFF, STOPPED, SLEEPING)."""


def parse_ip_details(text: str, channel: str) -> LinkState:
    """LinkState from `ip -details -json link show dev CHANNEL` output; InputError naming what was missing."""
    where = f"ip -details -json link show dev {channel}"
    try:
        links = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(where, None, f"not JSON: {exc}") from None
    link = next((d for d in links if isinstance(d, dict) and d.get("ifname") == channel), None) \
        if isinstance(links, list) else None
    if link is None:
        raise InputError(where, "ifname", f"no interface {channel!r} in the output")
    info = link.get("linkinfo") or {}
    data = info.get("info_data") or {}
    timing = data.get("bittiming") or {}
    bitrate = timing.get("bitrate")
    sample = timing.get("sample_point")
    try:
        sample_point = None if sample is None else float(sample)
    except (TypeError, ValueError):
        raise InputError(where, "bittiming.sample_point", f"not a number: {sample!r}") from None
    return LinkState(channel, str(info.get("info_kind") or link.get("link_type") or "?"),
                     None if bitrate is None else int(bitrate), sample_point, data.get("state"))


def check(link: LinkState, bitrate: int | None) -> str | None:
    """Raise for a link the gateway must not run on; return a warning text for a degraded one, else None.

    A different bit rate is InputError (exit 2: the config or the network file is wrong); a controller that
    carries no frames is BusUnavailable (exit 75: try again). A link without bit timing (vcan) passes.
    """
    where = f"CAN link {link.channel}"
    if bitrate is not None and link.bitrate is not None and link.bitrate != bitrate:
        raise InputError("bus", "bitrate", f"{where} runs at {link.bitrate} bit/s, the config says {bitrate} "
                                           f"bit/s: fix bus.bitrate or the link's network file")
    if link.state in DOWN_STATES:
        raise BusUnavailable("bus", None, f"{where} is {link.state}: no frames can flow")
    if link.state in DEGRADED_STATES:
        return f"{where} is {link.state}: the controller sees bus errors (wiring, termination, bit rate of a peer)"
    return None


def read_link(channel: str, *, timeout_s: float = 2.0) -> LinkState | None:
    """The kernel's view of the interface, or None where `ip` is not installed or cannot say."""
    ip = shutil.which("ip")
    if ip is None:
        return None
    try:
        out = subprocess.run([ip, "-details", "-json", "link", "show", "dev", channel], capture_output=True,
                             text=True, timeout=timeout_s, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        return None
    return parse_ip_details(out.stdout, channel)
