"""The twin as a second channel: each rod's measured motion checked against what the valve commands predict.

The gateway knows what it sent to the valves. Through its own model of the machine (the valve characteristic,
the pump limit, eq. 7 and a first-order rod lag) it predicts how far each rod moved since the last cycle, and
compares that with how far the rod's sensor says it moved, at every commanded speed including zero:

    predicted   v_target = velocity_for_flow(valve.flow(spool sent)) x pump scale; the rod velocity follows
                it with the model's lag; the displacement is that lag integrated exactly over the cycle
    residual    over a sliding window: measured displacement - predicted displacement
    allowance   over the same window: gain_tolerance x |predicted displacement|
                + deadband velocity uncertainty x time with the spool open (0 with the valve closed)
                + lag_tolerance_s x |change of the predicted velocity|        (lag and timing mismatch)
    alarm       |residual| > allowance + floor_m in any of three windows (0.25 s, 1 s, 4 s: fast to slow faults)

A rod that does not move when commanded, moves when not commanded (a drifting sensor, a creeping cylinder, a
leaking load-holding valve), moves the wrong way or at the wrong speed, or whose reading steps, makes the
residual leave its allowance. The allowance is derived from stated model uncertainties (see TwinConfig), not
fitted; docs/plausibility.md gives the figures and the false-alarm margin measured in the soak.

Recovery checks instead of assuming: when a fault of a rod latches, the twin keeps that rod's position as the
model has it (the last reading minus the residual: where the model says the rod is) and propagates it with the
commanded motion (zero in FAULT: the rod coasts down by the lag). The sensor agrees again only when its
readings lie within the bound of that position for agree_s. Until then the rod's faults stay present, so the
operator cannot acknowledge them; a sensor that stays wrong keeps them latched until the gateway is restarted
(a deliberate service action).

No bus, no clock: a small state per rod (like the estimators) and functions over floats; the core calls step()
once per cycle and rod with the spools it sent and the rod's latest integrity-checked reading.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Mapping, Sequence

from .bounds import Bound
from .kinematics.geometry import Cylinder, Machine
from .valve import SPOOL_FULL, ValveCharacteristic, machine_valves, pump_scale, velocity_for_flow_m_s


@dataclass(frozen=True)
class TwinConfig:
    """The model's stated uncertainties and the check's windows (SI units)."""

    lag_s: float = 0.060
    """The rods' velocity lag the model assumes (first order)."""
    gain_tolerance: float = 0.08
    """How far a section's true flow gain may lie from the model's: ±8 % (the simulated machine's sections are
    0.94 / 1.05 / 0.97; a real machine whose sections differ more needs its machine file calibrated, or this
    widened at the cost of coverage: docs/plausibility.md)."""
    deadband_tolerance_permille: float = 12.0
    """How far a section's true deadband may lie from the machine file's (the simulated one: 90 vs 80 ‰, so 12 ‰
    leaves a fifth in hand): with the spool open, the rod may move this share of full-spool flow slower or faster
    than the model says."""
    lag_tolerance_s: float = 0.050
    """Lag mismatch plus timing: a velocity change of dv may show up to dv x this later or earlier in position
    (model lag 60 ms vs the real one, 3 ms bus jitter, one cycle of receive-stamp quantisation)."""
    floor_m: float = 0.001
    """Residual always allowed: sensor noise and quantisation (0.05 mm steps, 0.03 mm noise) with a wide margin.
    It sets the slowest drift caught with the valves closed: floor / long window = 0.25 mm/s."""
    short_window_s: float = 0.25
    """The short window: fast faults, within a few cycles."""
    medium_window_s: float = 1.0
    """The medium window: a slow drift soon after a motion stops."""
    long_window_s: float = 4.0
    """The short window catches fast faults within a few cycles, the medium one a slow drift soon after a motion
    stops (its allowance has left the window after 1 s), the long one the slowest (a drift of 1 mm/s with the
    valves closed reaches the floor in 1 s, 0.25 mm/s in the 4 s window)."""
    agree_s: float = 0.5
    """After a fault, readings must agree with the twin's position this long before the fault may clear."""


BOUNDS: Mapping[str, Bound] = {
    "lag_s": Bound(0.005, 0.5, "a hydraulic rod's velocity lag"),
    "gain_tolerance": Bound(0.02, 0.3, "at most ±30 %: beyond it a sensor reading 30 % short goes unseen"),
    "deadband_tolerance_permille": Bound(0.0, 100.0, "at most 10 % of the spool travel"),
    "lag_tolerance_s": Bound(0.0, 0.2, "at most 200 ms of timing mismatch"),
    "floor_m": Bound(0.0002, 0.01, "0.2..10 mm: the sensors' noise, and never more than a CGD error of ~0.1 m"),
    "short_window_s": Bound(0.05, 1.0, "a few cycles .. 1 s"),
    "medium_window_s": Bound(0.2, 4.0, "between the short and the long window"),
    "long_window_s": Bound(1.0, 10.0, "1..10 s"),
    "agree_s": Bound(0.1, 5.0, "long enough to see a reading hold, short enough for an operator"),
}
"""Hard bounds of the twin's uncertainties (gateway.bounds)."""


@dataclass(frozen=True)
class RodModel:
    """What the twin knows of one rod's hydraulics: its valve section and cylinder."""

    valve: ValveCharacteristic
    cylinder: Cylinder

    def velocity_m_s(self, flow_l_min: float) -> float:
        """Rod velocity (m/s) a signed flow gives (eq. 7 inverted)."""
        return velocity_for_flow_m_s(self.cylinder, flow_l_min)

    def deadband_speed_m_s(self, spool_permille: float, tolerance_permille: float) -> float:
        """How far the true speed may lie from the model's because of the deadband's uncertainty (0 when closed);
        it depends only on the spool's sign, so the core computes both once."""
        if spool_permille == 0.0:
            return 0.0
        q = self.valve.flow_at_full_l_min * tolerance_permille / (SPOOL_FULL - self.valve.deadband_permille)
        return abs(self.velocity_m_s(math.copysign(q, spool_permille)))


def rod_models(machine: Machine) -> tuple[RodModel, ...]:
    """The twin's model of each rod, from the machine file (the same valve model the coordinator inverts)."""
    return tuple(RodModel(v, c) for v, c in zip(machine_valves(machine), machine.cylinders))


def target_velocities(models: Sequence[RodModel], spools_permille: Sequence[float],
                      pump_capacity_l_min: float | None) -> tuple[float, ...]:
    """The rod velocities the spools ask for, with the pump's common scale when it cannot supply them all."""
    flows = [m.valve.flow_l_min(float(s)) for m, s in zip(models, spools_permille)]
    scale = pump_scale(flows, pump_capacity_l_min)
    return tuple(m.velocity_m_s(q * scale) for m, q in zip(models, flows))


@dataclass
class RodTwin:
    """One rod's twin state: the model's velocity, the cumulative sums, the latched reference."""

    v_model_m_s: float = 0.0
    """The model's rod velocity: a first-order lag (lag_s) toward what the held spools ask for."""
    reading_m: float | None = None
    """The last reading, where the next one's displacement is measured from (None before the first)."""
    unmatched_m: float = 0.0
    """Predicted displacement since the last reading (cycles without a new frame): matched when one comes."""
    cum_residual_m: float = 0.0
    """Running sum of measured minus predicted displacement; a window's residual is a difference of two sums."""
    cum_allowance_m: float = 0.0
    """Running sum of what the gain, deadband and lag tolerances allow of that residual."""
    history: deque[tuple[float, float]] = field(default_factory=deque)
    """(cum_residual_m, cum_allowance_m) of the last long-window cycles, oldest first."""
    ref_m: float | None = None
    """While a fault of this rod is latched: where the twin has the rod."""
    bound_m: float = 0.0
    """While latched: how far a reading may lie from ref_m and agree (the short window's allowance + floor)."""
    agree_since_s: float | None = None
    """When the readings began to agree with ref_m (None: they do not, or no fault is latched)."""
    verdict: RodVerdict | None = None
    """The last cycle's check (None before the first)."""
    decay_dt_s: float = -1.0
    """The dt that decay was computed for (-1: none yet)."""
    decay: float = 0.0
    """The lag's decay over the last dt (the cycle is nearly always the same: computed once)."""


@dataclass(frozen=True)
class RodVerdict:
    """One rod's check this cycle."""

    alarm: bool
    """The residual left its allowance in a window: the rod does not move as commanded."""
    agrees: bool
    """No fault latched, or the readings have agreed with the twin's position for agree_s."""
    ratio: float
    """The largest |residual| / (allowance + floor) of the three windows: the margin (alarm above 1)."""


QUIET = RodVerdict(False, True, 0.0)
"""No alarm, agreeing, no residual: before a rod's first reading."""


def _rebase(twin: RodTwin) -> None:
    """Forget the windows' sums: after a recovery the residual counts from the agreed readings on."""
    twin.history.clear()
    twin.cum_residual_m = twin.cum_allowance_m = 0.0
    twin.unmatched_m = 0.0


def window_cycles(cfg: TwinConfig, cycle_s: float) -> tuple[int, int, int]:
    """The three windows in cycles (short, medium, long)."""
    return tuple(max(1, round(w / cycle_s)) for w in (cfg.short_window_s, cfg.medium_window_s,
                                                     cfg.long_window_s))  # type: ignore[return-value]


def _window(twin: RodTwin, cycles: int) -> tuple[float, float]:
    """(residual, allowance) summed over the last `cycles` cycles (fewer at start-up)."""
    h = twin.history
    if not h:
        return 0.0, 0.0
    old_r, old_a = h[-1 - min(cycles, len(h) - 1)]
    return twin.cum_residual_m - old_r, twin.cum_allowance_m - old_a


def _moved(v0_m_s: float, v_target_m_s: float, lag_s: float, t_s: float) -> float:
    """How far a rod moves in t_s from velocity v0 under the first-order lag toward v_target."""
    return v_target_m_s * t_s + (v0_m_s - v_target_m_s) * lag_s * (1.0 - math.exp(-t_s / lag_s))


def step(twin: RodTwin, cfg: TwinConfig, dt_s: float, v_target_m_s: float, open_speed_m_s: float,
         reading_m: float | None, now_s: float, latched: bool, windows: tuple[int, int, int],
         reading_age_s: float = 0.0) -> RodVerdict:
    """Advance one rod's twin by a cycle of dt_s in which its spool was held: v_target_m_s the velocity it asks
    for, open_speed_m_s the deadband's speed uncertainty (0 with the valve closed: RodModel.deadband_speed_m_s);
    reading_m the rod's new integrity-checked reading of this cycle, None if no frame came; windows from
    window_cycles(); reading_age_s how long before now_s the reading arrived (0..dt_s): it is matched with the
    displacement predicted up to then, and the rest of the cycle's waits for the next reading."""
    v0 = twin.v_model_m_s
    if dt_s > 0.0:
        if dt_s != twin.decay_dt_s:
            twin.decay_dt_s, twin.decay = dt_s, math.exp(-dt_s / cfg.lag_s)
        decay = twin.decay
        v1 = v_target_m_s + (v0 - v_target_m_s) * decay
        moved = v_target_m_s * dt_s + (v0 - v_target_m_s) * cfg.lag_s * (1.0 - decay)
    else:
        v1, moved = v0, 0.0
    twin.v_model_m_s = v1
    if twin.ref_m is not None:
        twin.ref_m += moved
    if twin.reading_m is None:
        if reading_m is not None:
            twin.reading_m = reading_m
        twin.verdict = QUIET
        return QUIET
    twin.cum_allowance_m += (cfg.gain_tolerance * abs(moved) + open_speed_m_s * dt_s
                             + cfg.lag_tolerance_s * abs(v1 - v0))
    twin.unmatched_m += moved
    if reading_m is not None:
        after = 0.0
        if 0.0 < reading_age_s < dt_s:
            after = moved - _moved(v0, v_target_m_s, cfg.lag_s, dt_s - reading_age_s)
        elif reading_age_s >= dt_s > 0.0:
            after = moved
        twin.cum_residual_m += (reading_m - twin.reading_m) - (twin.unmatched_m - after)
        twin.reading_m, twin.unmatched_m = reading_m, after
    h = twin.history
    h.append((twin.cum_residual_m, twin.cum_allowance_m))
    n_short, _, n_long = windows
    if len(h) > n_long + 1:
        h.popleft()
    floor = cfg.floor_m
    ratio = 0.0
    for n in windows:
        r, a = _window(twin, n)
        ratio = max(ratio, abs(r) / (a + floor))
    alarm = ratio > 1.0
    if not latched:
        if twin.ref_m is not None:
            _rebase(twin)                               # recovered: the windows start over at agreed readings
            ratio, alarm = 0.0, False
        twin.ref_m, twin.agree_since_s = None, None
        twin.verdict = RodVerdict(alarm, True, ratio)
        return twin.verdict
    # a fault of this rod is latched: agreement with the twin's position decides, not the windows (they still
    # hold the fault's own steps, which would alarm again as each one leaves a window)
    alarm = False
    if twin.ref_m is None:
        r, a = _window(twin, n_short)
        twin.ref_m = twin.reading_m + twin.unmatched_m - r
        twin.bound_m = a + floor
    if reading_m is None:
        prev = twin.verdict
        twin.verdict = RodVerdict(alarm, prev.agrees if prev is not None else False, ratio)
        return twin.verdict
    if abs(reading_m - twin.ref_m) <= twin.bound_m:
        if twin.agree_since_s is None:
            twin.agree_since_s = now_s
    else:
        twin.agree_since_s = None
    agrees = twin.agree_since_s is not None and now_s - twin.agree_since_s >= cfg.agree_s - 1e-9
    twin.verdict = RodVerdict(alarm, agrees, ratio)
    return twin.verdict


__all__ = ["BOUNDS", "QUIET", "RodModel", "RodTwin", "RodVerdict", "TwinConfig", "rod_models", "step",
           "target_velocities", "window_cycles"]
