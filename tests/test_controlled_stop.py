"""Letting the stick go at full speed is a controlled stop (issue 12), on the lock-step rig (gateway + simulated
machine with its model mismatch: gains 0.94 / 1.05 / 0.97, deadband 90 vs 80 per mille, 60 ms lag)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from gateway.config import GatewayConfig
from gateway.kinematics import load_machine
from gateway.kinematics.motion import stop_from
from gateway.safety import State
from gateway.valve import machine_valves
from sim.operators import JoystickCommand

from gateway_helpers import ENABLE, ENABLED, NEUTRAL, Rig, valve_spools

M = load_machine()
REACTION_S = 0.15
"""Between the operator's release and the rods following the gateway's deceleration: up to one joystick period
(20 ms) and one cycle (10 ms), then twice the valve's lag (60 ms on the simulated machine: a rod lags the setpoint
by one time constant, and its tail takes another); the stated figures add REACTION_S (and speed x REACTION_S) to
the S-curve's."""
CORRECTION_PERMILLE = 40.0
"""The path hold's and attitude hold's last correction, dropped when the CGD is at rest: under 40 per mille of
spool beyond the deadband (36 seen), about 10 mm/s of rod; an abrupt stop from full speed steps 300..800."""
CRUISE_STEP_PERMILLE = 15.0
"""At steady full speed a spool moves at most this per cycle (3..9 per mille seen): the path and attitude holds
correct without chattering the valves (a sideways-speed feedback tried once stepped them by 30..127)."""
STOPPED_M_S = 0.005
"""Slower than this the CGD counts as stopped (the valve lag's exponential tail goes on below it)."""
CASES = [((0.0, 1.0), (4.2, -0.56)), ((0.0, -1.0), (7.6, -0.56)), ((1.0, 0.0), (6.0, -1.2)),
         ((-1.0, 0.0), (6.0, 0.6)), ((0.71, 0.71), (4.5, -1.2)), ((-0.6, 0.8), (4.5, -0.2))]


def _flow_part(spools: tuple[int, ...]) -> list[float]:
    """Each spool's run beyond the gateway's deadband (what sets the flow), signed."""
    return [math.copysign(max(abs(s) - v.deadband_permille, 0.0), s) for s, v in zip(spools, machine_valves(M))]


@pytest.mark.parametrize("mode", ["standard", "diverter"])
@pytest.mark.parametrize("stick, start", CASES)
def test_letting_go_at_full_speed_stops_within_the_stated_distance_without_a_spool_step(mode, stick, start):
    cfg = dataclasses.replace(GatewayConfig(), speed_mode=mode)
    c = cfg.coordination
    rig = Rig(M, config=cfg, start_reach_m=start[0], start_height_m=start[1])
    rig.run(0.5, NEUTRAL)
    rig.run(0.3, ENABLED)
    rig.run(1.0, JoystickCommand(stick[0], stick[1], {ENABLE: 1}))
    cruise = [_flow_part(valve_spools(rig.db, cyc.sent)) for cyc in rig.steps(1.0)]
    begin = rig.node.pose
    rig.run(0.2)
    before = rig.node.pose
    rig.run(0.01)
    p = rig.node.pose
    x0, y0 = p.cgd_x_m, p.cgd_y_m
    v0 = math.hypot(x0 - before.cgd_x_m, y0 - before.cgd_y_m) / 0.01
    ux, uy = x0 - begin.cgd_x_m, y0 - begin.cgd_y_m                    # the line held at full speed
    ux, uy = ux / math.hypot(ux, uy), uy / math.hypot(ux, uy)
    speed = c.speed_diverter_m_s if cfg.diverter else c.speed_standard_m_s
    assert v0 >= 0.85 * speed, v0                                        # a stop from (near) full speed
    flows = [_flow_part(valve_spools(rig.db, rig.last.sent))]
    along, side = [], []
    for cyc in rig.steps(2.0, ENABLED):
        q = rig.node.pose
        along.append((q.cgd_x_m - x0) * ux + (q.cgd_y_m - y0) * uy)
        side.append((q.cgd_y_m - y0) * ux - (q.cgd_x_m - x0) * uy)
        flows.append(_flow_part(valve_spools(rig.db, cyc.sent)))
    assert rig.state == State.ACTIVE
    stop_s, stop_m = stop_from(v0, c.stop_accel_m_s2, c.stop_jerk_m_s3)
    assert along[-1] <= stop_m + v0 * REACTION_S, (along[-1], stop_m)
    moving = [k for k in range(1, len(along)) if abs(along[k] - along[k - 1]) > STOPPED_M_S * 0.01]
    assert (moving[-1] + 1) * 0.01 <= stop_s + REACTION_S
    assert all(b >= a - 1e-4 for a, b in zip(along, along[1:]))          # no reversal, no swing back
    assert max(abs(s) for s in side) <= 0.005                            # no sideways swing off its line
    release = flows[0]
    for prev, cur in zip(flows, flows[1:]):
        for i in range(3):
            bound = abs(release[i]) * c.stop_accel_m_s2 * 0.01 / v0 * 1.5 + CORRECTION_PERMILLE
            assert abs(cur[i] - prev[i]) <= bound, (i, prev, cur, release)
    assert flows[-1] == [0.0, 0.0, 0.0]
    chatter = max(abs(b - a) for prev, cur in zip(cruise, cruise[1:]) for a, b in zip(prev, cur))
    assert chatter <= CRUISE_STEP_PERMILLE, chatter                       # no chatter while cruising
