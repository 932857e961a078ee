"""The operator's inputs as the bus gives them, and time as the clock gives it (issue 11, items 4, 5 and 7).

Through GatewayCore.step on the lock-step rig: a button in error (10) or not available (11) is neither pressed
nor released, so it raises its DTC, stops motion and can never make the rising edge that acknowledges a fault;
the mode toggles only in READY, at neutral, with the enable released; a clock that steps back is a CLOCK fault
and makes nothing stale look fresh.
"""

from __future__ import annotations

import pytest

from gateway.codec import ActiveMode, ButtonState
from gateway.safety import Fault, State
from sim.operators import JoystickCommand

from gateway_helpers import ENABLE, ENABLED, NEUTRAL, PUSH, Rig, is_joystick, map_frames, valve_spools

MODE = 2
"""BJM1 button of the mode toggle in the default config."""


def _fault_by_joystick_timeout(rig: Rig) -> None:
    """Moving, then BJM1 silent for 0.1 s: JOYSTICK_TIMEOUT; the frames come back with the enable held."""
    rig.to_moving()
    rig.tamper = map_frames(lambda f: is_joystick(rig.db, f), lambda t, f: None)
    rig.run(0.1)
    assert rig.state == State.FAULT and Fault.JOYSTICK_TIMEOUT in rig.last.report.active_faults
    rig.tamper = None


def _replace_next_bjm1(rig: Rig, n: int, buttons: dict[int, int]) -> None:
    """The next n BJM1 frames carry these button states (stick at neutral)."""
    left = {"n": n}
    frame = rig.db.encode_joystick(0.0, 0.0, buttons=buttons)

    def fn(t, f):
        if left["n"] <= 0:
            return f
        left["n"] -= 1
        return frame.arbitration_id, frame.data, True

    rig.tamper = map_frames(lambda f: is_joystick(rig.db, f), fn)


@pytest.mark.parametrize("state, fault", [(ButtonState.ERROR, Fault.JOYSTICK_ERROR),
                                          (ButtonState.NOT_AVAILABLE, Fault.JOYSTICK_NOT_AVAILABLE)])
def test_an_enable_in_error_never_acknowledges_a_fault(machine, state, fault):
    """The issue's case: after a fault, enable held throughout, two single frames with Button1 = 10 (or 11)
    between held ones used to make two rising edges (FAULT -> READY -> ACTIVE with nobody letting go)."""
    rig = Rig(machine)
    _fault_by_joystick_timeout(rig)
    rig.run(0.3, ENABLED)
    for _ in range(2):
        _replace_next_bjm1(rig, 1, {ENABLE: int(state)})
        rig.run(0.04, ENABLED)
        assert fault in rig.last.report.active_faults or fault in {f for c in rig.history[-4:]
                                                                   for f in c.report.active_faults}
        rig.tamper = None
        rig.run(0.1, ENABLED)
    states = {c.report.state for c in rig.history[-30:]}
    assert states == {State.FAULT}, states
    assert all(valve_spools(rig.db, c.sent) == (0, 0, 0) for c in rig.history[-30:])
    # a real release and two presses still recover, as documented
    rig.run(0.1, NEUTRAL)
    rig.run(0.1, ENABLED)
    assert rig.state == State.READY
    rig.run(0.1, NEUTRAL)
    rig.run(0.1, ENABLED)
    assert rig.state == State.ACTIVE


@pytest.mark.parametrize("button", [ENABLE, MODE])
def test_a_watched_button_in_error_stops_motion_at_once(machine, button):
    rig = Rig(machine)
    rig.to_moving()
    frame = rig.db.encode_joystick(0.0, 1.0, buttons={ENABLE: 1, button: int(ButtonState.ERROR)} if button != ENABLE
                                   else {ENABLE: int(ButtonState.ERROR)})
    c = rig.cycle(extra=[(frame.arbitration_id, frame.data, True)])
    assert c.report.state == State.FAULT and Fault.JOYSTICK_ERROR in c.report.active_faults
    assert valve_spools(rig.db, c.sent) == (0, 0, 0)


def _toggle(rig: Rig, x: float, y: float, hold_enable: bool) -> list:
    """Press and release the mode toggle (3 BJM1 frames each) with the given stick and enable."""
    base = {ENABLE: 1} if hold_enable else {}
    return rig.run(0.06, JoystickCommand(x, y, {**base, MODE: 1})) + rig.run(0.06, JoystickCommand(x, y, base))


def test_mode_toggles_only_in_ready_at_neutral_with_enable_released(machine):
    rig = Rig(machine)
    rig.to_ready()
    assert rig.core.mode == ActiveMode.COORDINATED
    _toggle(rig, 0.0, 0.6, hold_enable=False)           # stick deflected in READY
    assert rig.core.mode == ActiveMode.COORDINATED
    rig.run(0.1, NEUTRAL)
    _toggle(rig, 0.0, 0.0, hold_enable=False)           # at rest: toggles
    assert rig.core.mode == ActiveMode.MANUAL
    _toggle(rig, 0.0, 0.0, hold_enable=False)
    assert rig.core.mode == ActiveMode.COORDINATED


def test_mode_does_not_toggle_in_the_cycle_the_enable_is_released_mid_motion(machine):
    rig = Rig(machine)
    rig.to_moving()
    # enable released and toggle pressed in the same frame, stick still forward
    rig.run(0.06, JoystickCommand(0.0, 1.0, {MODE: 1}))
    assert rig.state == State.READY and rig.core.mode == ActiveMode.COORDINATED
    rig.run(0.06, JoystickCommand(0.0, 1.0, {}))
    assert rig.core.mode == ActiveMode.COORDINATED


def test_a_clock_that_steps_back_is_a_fault_and_makes_nothing_fresh(machine):
    """The issue's case: a backward step, then 3 s with no BJM1 at all. Ages went negative and counted as fresh:
    300 of 300 cycles with non-zero spools, and status / counters / DM1 stopped (their times in the future)."""
    rig = Rig(machine)
    rig.to_moving()
    core = rig.core
    t_back = rig.t - 5.0
    cycles = []
    for k in range(300):
        out = core.step(t_back + k * 0.01, [])
        cycles.append((out, core.report))
    assert cycles[0][1].state == State.FAULT and Fault.CLOCK in cycles[0][1].active_faults
    assert core.clock_steps_back == 1
    assert all(valve_spools(rig.db, out) == (0, 0, 0) for out, _ in cycles)
    assert all(r.state == State.FAULT for _, r in cycles)
    names = [rig.db.decode(f.arbitration_id, f.data) for out, _ in cycles for f in out]
    status = sum(1 for d in names if getattr(d, "message_name", "") == "GatewayStatus")
    assert status >= 29, status                         # every 100 ms on the new time base
    dm1 = sum(1 for d in names if getattr(d, "message_name", "") in ("DM1", "TP_CM_BAM"))
    assert dm1 >= 3, dm1                                 # every 1 s (here five DTCs: a BAM each time)


def test_after_a_clock_step_back_the_gateway_runs_on_the_new_time_base_once_acknowledged(machine):
    """The gateway's clock reads 1 s less from one cycle on (frames keep flowing): CLOCK in that cycle, neutral,
    latched until the operator releases to neutral and presses the enable twice; then motion on the new base."""
    rig = Rig(machine)
    rig.to_moving()
    rig.lockstep.gateway_clock = lambda t: t - 1.0
    c = rig.cycle()
    assert c.report.state == State.FAULT and Fault.CLOCK in c.report.active_faults
    assert rig.core.clock_steps_back == 1
    for c in rig.run(0.5, PUSH):
        assert c.report.state == State.FAULT and valve_spools(rig.db, c.sent) == (0, 0, 0)
    rig.run(0.1, NEUTRAL)
    rig.run(0.1, ENABLED)
    assert rig.state == State.READY and not rig.last.report.active_faults
    rig.run(0.1, NEUTRAL)
    rig.run(0.1, ENABLED)
    rig.run(0.5, PUSH)
    assert rig.state == State.ACTIVE and any(valve_spools(rig.db, rig.last.sent))
    assert rig.core.clock_steps_back == 1


def test_a_config_built_in_code_outside_its_bounds_never_moves(machine):
    """The bounds hold for a config built in code too: the issue's 60 s joystick timeout kept the valves at
    (-380, -415, 549) permille 5 s after the last BJM1; now CONFIG from the first cycle and no motion at all."""
    import dataclasses

    from gateway.config import GatewayConfig

    cfg = GatewayConfig()
    bad = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, joystick_timeout_periods=3000))
    rig = Rig(machine, config=bad)
    rig.run(1.0, NEUTRAL)
    rig.run(1.0, ENABLED)
    rig.run(2.0, PUSH)
    assert Fault.CONFIG in rig.last.report.active_faults and rig.state == State.FAULT
    assert all(valve_spools(rig.db, c.sent) == (0, 0, 0) for c in rig.history)
    assert "safety.joystick_timeout_periods: 3000 is outside 2..5" in str(rig.core.config_problem)
