"""Closed loop: the gateway and the simulated LP-19 on python-can's virtual bus (verification.bench.run_session).

Lock-step clock: each session is 16-28 s of machine time in about 2-4 s of wall time; the three sessions run
once per module (fixture ``sessions``) and every test reads their results. The figures are printed
(``pytest -s``) so a run documents the approach times, the S-curve prediction and the deviations.
"""

from __future__ import annotations

import numpy as np
import pytest

from verification.bench import ARRIVE_TOL_M, SessionResult, predicted_approach_s, run_session
from gateway.config import GatewayConfig
from gateway.safety import State

APPROACHES = ("approach-standard", "approach-diverter")
MANUAL = "manual-standard"


@pytest.fixture(scope="module")
def sessions(machine) -> dict[str, SessionResult]:
    out = {name: run_session(name, machine=machine) for name in (*APPROACHES, MANUAL)}
    print()
    for r in out.values():
        t = "-" if r.approach_time_s is None else f"{r.approach_time_s:.2f} s"
        p = "-" if r.predicted_time_s is None else f"{r.predicted_time_s:.2f} s"
        print(f"{r.name:18s} approach {t:>8s}  predicted {p:>8s}  dev max {r.vertical_dev_max_m * 1e3:6.1f} mm  "
              f"rms {r.vertical_dev_rms_m * 1e3:5.1f} mm  peak reach {r.peak_reach_m:.4f} m  "
              f"reach cap from {r.reach_cap_from_m} m  gw rx/tx {r.frames_gateway_rx}/{r.frames_gateway_tx}  "
              f"sim rx/tx {r.frames_sim_rx}/{r.frames_sim_tx}")
    return out


@pytest.mark.parametrize("name", APPROACHES)
def test_reaches_max_reach_without_overshoot(sessions, machine, name):
    r = sessions[name]
    target = machine.approach.max_reach_m
    assert target == 8.0
    assert target - ARRIVE_TOL_M <= r.peak_reach_m <= target
    # from arriving within 10 mm to the peak the CGD only creeps up to the limit: no bounce (< 0.1 mm back)
    x = r.trace["cgd_x_m"]
    arrive, peak = int(np.argmax(x >= target - ARRIVE_TOL_M)), int(np.argmax(x))
    assert arrive < peak
    assert np.all(np.diff(x[arrive:peak + 1]) > -1e-4)


@pytest.mark.parametrize("name", APPROACHES)
def test_vertical_deviation_well_below_manual_baseline(sessions, name):
    r, manual = sessions[name], sessions[MANUAL]
    print(f"\n{name}: vertical deviation max {r.vertical_dev_max_m * 1e3:.1f} mm "
          f"(rms {r.vertical_dev_rms_m * 1e3:.1f} mm); manual baseline max {manual.vertical_dev_max_m * 1e3:.1f} mm "
          f"(rms {manual.vertical_dev_rms_m * 1e3:.1f} mm)")
    assert manual.vertical_dev_max_m > 0.05, "the manual baseline should show the usual up-and-down"
    assert r.vertical_dev_max_m < 0.25 * manual.vertical_dev_max_m
    assert r.vertical_dev_rms_m < 0.25 * manual.vertical_dev_rms_m


@pytest.mark.parametrize("name, speed_m_s", [("approach-standard", 0.39), ("approach-diverter", 0.67)])
def test_approach_time_matches_the_s_curve_prediction(sessions, machine, name, speed_m_s):
    r = sessions[name]
    config = GatewayConfig(speed_mode="diverter" if "diverter" in name else "standard")
    assert r.predicted_time_s == pytest.approx(predicted_approach_s(machine, config))
    print(f"\n{name}: approach {r.approach_time_s:.2f} s, predicted {r.predicted_time_s:.2f} s "
          f"({(r.approach_time_s / r.predicted_time_s - 1) * 100:+.1f} %)")
    assert r.approach_time_s == pytest.approx(r.predicted_time_s, rel=0.10)
    # the S-curve over 4.2 m cannot be faster than cruising the whole way at the mode's speed
    assert r.approach_time_s > (machine.approach.max_reach_m - machine.approach.min_reach_m) / speed_m_s


def test_coordinated_approach_is_faster_than_manual(sessions):
    manual = sessions[MANUAL].approach_time_s
    assert manual is not None
    for name in APPROACHES:
        assert sessions[name].approach_time_s < manual


@pytest.mark.parametrize("name", (*APPROACHES, MANUAL))
def test_clean_run_has_no_fault_and_no_rejected_frame(sessions, name):
    r = sessions[name]
    assert r.faults == []
    assert r.rejected == {}
    states = r.trace["gw_state"]
    assert int(State.FAULT) not in set(states.tolist())
    assert int(State.ACTIVE) in set(states.tolist())
    assert r.final_state == "READY"


@pytest.mark.parametrize("name", APPROACHES)
def test_reach_cap_engages_before_max_reach_at_the_braking_distance(sessions, machine, name):
    """The cap engages where a stop at brake_accel is just possible: x = max - margin - v^2 / (2 a)."""
    r = sessions[name]
    c = GatewayConfig().coordination
    v = c.speed_diverter_m_s if "diverter" in name else c.speed_standard_m_s
    expected = machine.approach.max_reach_m - c.reach_stop_margin_m - v * v / (2 * c.brake_accel_m_s2)
    print(f"\n{name}: reach cap from {r.reach_cap_from_m:.3f} m (braking-distance estimate {expected:.3f} m)")
    assert r.reach_cap_from_m is not None
    assert r.reach_cap_from_m < machine.approach.max_reach_m
    assert r.reach_cap_from_m == pytest.approx(expected, abs=0.05)
    # the cap acts only near the two reach limits (the return leg brakes at the minimum reach the same way)
    capped = r.trace["gw_reach_cap"] < 0.999
    x_capped = np.interp(r.trace["gw_t_s"][capped], r.trace["t_s"], r.trace["cgd_x_m"])
    brake = c.reach_stop_margin_m + v * v / (2 * c.brake_accel_m_s2) + 0.05
    near_max = x_capped >= machine.approach.max_reach_m - brake
    near_min = x_capped <= machine.approach.min_reach_m + brake
    assert near_max.any() and np.all(near_max | near_min)


@pytest.mark.parametrize("name", (*APPROACHES, MANUAL))
def test_frame_counts_agree_between_the_two_nodes(sessions, name):
    """Everything one node sent the other received, but for the last cycle's frames still on the bus."""
    r = sessions[name]
    assert r.frames_gateway_rx > 1000
    assert 0 <= r.frames_sim_tx - r.frames_gateway_rx <= 6
    assert 0 <= r.frames_gateway_tx - r.frames_sim_rx <= 6
    # the gateway sends 3 valve frames per 10 ms cycle plus status (100 ms), counters and DM1 (1 s)
    cycles = len(r.trace["gw_t_s"])
    assert r.frames_gateway_tx == pytest.approx(cycles * (3 + 0.1 + 0.01 * 2), rel=0.01)
    # the sim sends 3 sensor frames per 10 ms and BJM1 every 20 ms
    assert r.frames_sim_tx == pytest.approx(r.duration_s / 0.010 * 3.5, rel=0.01)


def test_nodes_coming_up_late_fault_then_recover_only_through_the_operator(machine):
    """The gateway boots 3 s before the machine: start-up timeouts latch; the operator's neutral + enable clears them."""
    from gateway.config import GatewayConfig
    from gateway.core import GatewayCore
    from sim.scenarios import build_node

    core = GatewayCore(GatewayConfig(), machine)
    node = build_node("approach", machine=machine)
    late_s, gw_in, sim_in, states = 3.0, [], [], []
    for k in range(int(12.0 / 0.002)):
        t = k * 0.002
        if t >= late_s:
            gw_in += [(f.arbitration_id, f.data, True) for f in node.step(t - late_s, sim_in)]
            sim_in = []
        if k % 5 == 0:
            out = core.step(t, gw_in)
            gw_in = []
            if t >= late_s:
                sim_in = [(f.arbitration_id, f.data) for f in out]
            name = core.report.state.name
            if not states or states[-1][1] != name:
                states.append((t, name))
    names = [n for _, n in states]
    assert names[:4] == ["INIT", "FAULT", "READY", "ACTIVE"]
    fault_t = states[1][0]
    assert fault_t == pytest.approx(2.0 + 0.01, abs=0.011)
    assert node.pose.cgd_x_m > 5.0
