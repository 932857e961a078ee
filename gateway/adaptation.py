"""Online valve adaptation: the coordinator's valve model learns each section's true gain and deadband as it works.

The straight-line heading (within 1° over every 2 cm) needs each section's flow to about 1 %: a 6 % gain error
or a 10 ‰ deadband error turns the CGD's path by 1–2° wherever one rod moves slowly (a leg's first and last
centimetres). `gateway calibrate` identifies the valves offline from recordings; this module does the same
online, per section and direction, from what the gateway sent and what the sensors then showed:

    model       a rod's flow follows the spool's: q = F (|s| - d) / (1000 - d) beyond the deadband d, through
                the same first-order lag as the twin (TwinConfig.lag_s); F = g x the machine file's full flow
    features    the lagged |s|/1000 and the lagged "valve open on this side", integrated exactly over a cycle
    observation the rod's sensor displacement over a 0.1 s window against that integral (no estimator lag)
    update      an extended Kalman filter on (g, d), with a slow random walk so it follows a warming oil

What it may learn is bounded by the plausibility twin's own tolerances around the machine file's valve
(TwinConfig.gain_tolerance, deadband_tolerance_permille: the region a calibration must lie in too), so the
coordinator never plans with a valve the independent twin would call faulty; the twin keeps the machine file's
model and is not adapted. It learns only in clean conditions: the supervisor ACTIVE with no fault, the twin not
alarmed on that rod, one side of the valve open and never inside the deadband's uncertain zone within the lag's
memory, the pump not near its limit, the rod not in its stroke cushions. A sensor fault on a rod resets its
sections to the starting model (what the fault may have taught is forgotten).

Once a rod's learner has converged, the core also checks that rod against the valve as learned (learned_check):
the twin's rule with tolerances from the learner's own spread, three to four times tighter than the machine
file's. A sensor whose scale goes wrong, or a section that changes, then shows at speeds where the machine
file's tolerances hide it. A restarted gateway (the learned file carries no spread) checks this way again once
its learners have converged in the new run.

No bus, no clock: one small mutable state per rod (like plausibility.RodTwin) and functions over floats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

from .bounds import Bound
from .kinematics.cylinders import M3_S_TO_L_MIN
from .kinematics.geometry import Cylinder
from .plausibility import TwinConfig
from .valve import SPOOL_FULL, ValveCharacteristic, velocity_for_flow_m_s


ONE_SIDED = 0.01
"""A reading interval counts as one side's when the other side's lagged opening is below this share of it (after a
reversal the other side's lag decays exponentially, never to exactly zero)."""


@dataclass(frozen=True)
class AdaptConfig:
    """The learner's noise model and switches (SI units)."""

    enabled: bool = True
    """Learn online (false: the coordinator plans with the starting model, the machine file's or the
    calibration's, all the time)."""
    window_s: float = 0.1
    """Each observation is the displacement over this long (10 cycles): the readings' noise does not grow with the
    window while the motion does, so a window carries ten times a cycle's information about the valve."""
    reading_noise_m: float = 0.00007
    """Standard deviation of a window's displacement against the model: two readings' noise and quantisation
    (0.03 mm, 0.05 mm steps: 0.05 mm) and the model's own small errors, with a margin."""
    gain_walk_per_s: float = 0.002
    """How fast a section's true gain may wander (1-sigma per sqrt(s)): about 1.5 % a minute, a warming oil."""
    deadband_walk_permille_per_s: float = 0.2
    """How fast a section's true deadband may wander (1-sigma per sqrt(s))."""
    uncertain_margin_permille: float = 5.0
    """Spools within the deadband's uncertain zone (0 < |s| <= deadband + tolerance + this) are not learned
    from: there the flow is not yet linear in the spool."""
    pump_margin: float = 0.9
    """Cycles whose modelled demand exceeds this share of the pump's flow are not learned from (the true
    machine's pump may already limit them)."""
    cushion_m: float = 0.06
    """Rods within this of a stroke end are not learned from (end cushions slow them whatever the spool)."""
    check: bool = True
    """Check each rod against its learned valve too, once its learner has converged (learned_check)."""
    check_sigmas: float = 3.0
    """The learned check's tolerances: this many of the learner's standard deviations (gain, deadband)."""
    check_gain_floor: float = 0.02
    """The learned check's gain tolerance is never below this: what the learned model leaves out (the sections'
    flow is not exactly linear beyond the deadband; the oil warms between two updates)."""
    check_deadband_floor_permille: float = 3.0
    """The learned check's deadband tolerance is never below this (‰ of the spool travel)."""
    converged_gain_sd: float = 0.012
    """A side has converged when its gain's standard deviation is at most this (the prior's is 4 %) ..."""
    converged_deadband_sd_permille: float = 2.5
    """... and its deadband's at most this (the prior's is 6 ‰); both sides of a rod must have."""


BOUNDS: Mapping[str, Bound] = {
    "window_s": Bound(0.02, 1.0, "a few cycles .. 1 s: longer blurs the lag, shorter learns from noise"),
    "reading_noise_m": Bound(0.00002, 0.002, "0.02..2 mm: smaller trusts every reading blindly, larger never "
                                             "learns"),
    "gain_walk_per_s": Bound(0.0, 0.02, "at most 2 %/sqrt(s): a valve does not change faster than its oil warms"),
    "deadband_walk_permille_per_s": Bound(0.0, 2.0, "at most 2 ‰/sqrt(s)"),
    "uncertain_margin_permille": Bound(0.0, 50.0, "0..5 % of the spool travel beyond the deadband tolerance"),
    "pump_margin": Bound(0.5, 1.0, "half to all of the pump's flow"),
    "cushion_m": Bound(0.0, 0.2, "0..200 mm: a cylinder's end cushion"),
    "check_sigmas": Bound(2.0, 6.0, "2..6 standard deviations: fewer alarms on the learner's own noise, more hide "
                                    "a fault"),
    "check_gain_floor": Bound(0.005, 0.08, "0.5..8 %: never wider than the twin's default tolerance"),
    "check_deadband_floor_permille": Bound(0.5, 12.0, "0.5..12 ‰: never wider than the twin's default tolerance"),
    "converged_gain_sd": Bound(0.001, 0.03, "0.1..3 %: under the prior's 4 %"),
    "converged_deadband_sd_permille": Bound(0.1, 5.0, "0.1..5 ‰: under the prior's 6 ‰"),
}
"""Hard bounds of the learner's settings (gateway.bounds); what it learns is bounded by the twin's tolerances."""


@dataclass
class SideEstimate:
    """One direction of one valve section: the learned (gain, deadband) and their 2x2 covariance."""

    gain: float
    deadband_permille: float
    p_gg: float
    p_gd: float
    p_dd: float


@dataclass
class RodLearner:
    """One rod's learner: the lagged features of each valve side and the two sides' estimates."""

    cylinder: Cylinder
    nominal_full_l_min: float
    """The machine file's flow at full spool (the gain's reference, as in a calibration file)."""
    nominal_deadband_permille: float
    start: tuple[tuple[float, float], tuple[float, float]]
    """(gain, deadband) per side (extend, retract) to start from and to reset to: the calibration's, or nominal."""
    prior_sd: tuple[float, float] = (0.04, 6.0)
    """The starting model's spread: (gain, deadband ‰) 1-sigma."""
    sides: list[SideEstimate] = field(default_factory=list)
    lagged: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    """Lagged features: extend |s|/1000, extend open, retract |s|/1000, retract open."""
    integral: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    """The features integrated over the window so far (s)."""
    after: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    """This cycle's part of the integral after its reading arrived (0 without receive times)."""
    clean: bool = False
    """Every cycle of the window so far was fit to learn from."""
    clean_since_s: float | None = None
    """Since when no spool lay in the uncertain zone (None: one does now)."""
    reading_m: float | None = None
    """The reading the window began with, where its displacement is measured from."""
    window_start_s: float = 0.0
    """When that reading came."""
    updates: int = 0
    """Observations learned from (informative)."""
    decay_dt_s: float = -1.0
    decay: float = 0.0


def _sides(valve: ValveCharacteristic, nominal: ValveCharacteristic) -> tuple[tuple[float, float], ...]:
    return tuple((valve.side(sign)[0] / nominal.flow_at_full_l_min, valve.side(sign)[1]) for sign in (1.0, -1.0))


def learners(cylinders: Sequence[Cylinder], nominal: Sequence[ValveCharacteristic],
             start: Sequence[ValveCharacteristic], gain_tol: float, deadband_tol: float,
             learned: Sequence[ValveCharacteristic] | None = None) -> tuple[RodLearner, ...]:
    """One learner per rod, starting from `learned` (what an earlier run learned) or else `start` (the
    coordinator's valves: the calibration's or the machine file's), gains relative to `nominal`; a fault resets
    it to `start`. The prior spread is half the twin's tolerance (what a section of the right type may differ by)."""
    out = []
    for k, (cyl, nom, st) in enumerate(zip(cylinders, nominal, start)):
        learner = RodLearner(cyl, nom.flow_at_full_l_min, nom.deadband_permille,
                             _sides(st, nom), prior_sd=(gain_tol / 2.0, deadband_tol / 2.0))  # type: ignore[arg-type]
        reset(learner)
        if learned is not None:
            for side, (g, d) in zip(learner.sides, _sides(learned[k], nom)):
                side.gain, side.deadband_permille = g, d
        out.append(learner)
    return tuple(out)


def learned_sides(all_learners: Sequence[RodLearner]) -> tuple[tuple[tuple[float, float], ...], ...]:
    """What the learners hold, per rod and direction (extend, retract): (gain, deadband ‰) for the learned file."""
    return tuple(tuple((s.gain, s.deadband_permille) for s in learner.sides) for learner in all_learners)


def reset(learner: RodLearner) -> None:
    """Back to the starting model and its prior spread (after a fault, and at start)."""
    gain_sd, deadband_sd = learner.prior_sd
    learner.sides = [SideEstimate(g, d, gain_sd ** 2, 0.0, deadband_sd ** 2) for g, d in learner.start]
    learner.lagged = [0.0, 0.0, 0.0, 0.0]
    learner.integral = [0.0, 0.0, 0.0, 0.0]
    learner.after = [0.0, 0.0, 0.0, 0.0]
    learner.clean, learner.clean_since_s, learner.reading_m = False, None, None


def valve(learner: RodLearner, min_flow_l_min: float) -> ValveCharacteristic:
    """The section's characteristic as learned so far (per direction)."""
    ext, ret = learner.sides
    f = learner.nominal_full_l_min
    return ValveCharacteristic(ext.gain * f, ext.deadband_permille, min_flow_l_min,
                               retract_flow_at_full_l_min=ret.gain * f, retract_deadband_permille=ret.deadband_permille)


@dataclass(frozen=True)
class LearnedCheck:
    """One rod's second plausibility check: the twin's rule (gateway.plausibility) against the learned valve."""

    twin: TwinConfig
    """The twin's settings with the tolerances from the learner's spread."""
    open_speeds_m_s: tuple[float, float]
    """The deadband tolerance's speed per side (extend, retract), as RodModel.deadband_speed_m_s gives the twin."""


def learned_check(learner: RodLearner, cfg: AdaptConfig, twin: TwinConfig) -> LearnedCheck | None:
    """The check against what the rod's learner holds, or None until both its sides have converged (spread within
    cfg's converged_* limits, and neither estimate held at the bound of what may be learned, where the spread no
    longer says how far the truth may lie: _clamp puts an estimate exactly on that bound)."""
    if not cfg.check:
        return None
    gain_lo, gain_hi = 1.0 - twin.gain_tolerance, 1.0 + twin.gain_tolerance
    nominal, deadband_tol = learner.nominal_deadband_permille, twin.deadband_tolerance_permille
    deadband_lo, deadband_hi = nominal - deadband_tol, nominal + deadband_tol
    spreads = []
    for side in learner.sides:
        gain_sd, deadband_sd = math.sqrt(max(side.p_gg, 0.0)), math.sqrt(max(side.p_dd, 0.0))
        if gain_sd > cfg.converged_gain_sd or deadband_sd > cfg.converged_deadband_sd_permille:
            return None
        if not (gain_lo < side.gain < gain_hi and deadband_lo < side.deadband_permille < deadband_hi):
            return None
        spreads.append((gain_sd, deadband_sd))
    k = cfg.check_sigmas
    gain_tol = max(cfg.check_gain_floor, k * max(g for g, _ in spreads))
    tols = [max(cfg.check_deadband_floor_permille, k * deadband_sd) for _, deadband_sd in spreads]
    speeds = []
    for sign, side, tol in zip((1.0, -1.0), learner.sides, tols):
        q = side.gain * learner.nominal_full_l_min * tol / (SPOOL_FULL - side.deadband_permille)
        speeds.append(abs(velocity_for_flow_m_s(learner.cylinder, sign * q)))
    return LearnedCheck(replace(twin, gain_tolerance=gain_tol, deadband_tolerance_permille=max(tols)),
                        (speeds[0], speeds[1]))


def in_uncertain_zone(learner: RodLearner, cfg: AdaptConfig, deadband_tol: float, spool_permille: float) -> bool:
    """The spool open but within the deadband's uncertain zone, where the flow is not yet linear in it."""
    s = spool_permille
    return s != 0.0 and abs(s) <= learner.nominal_deadband_permille + deadband_tol + cfg.uncertain_margin_permille


def in_cushion(learner: RodLearner, cfg: AdaptConfig, reading_m: float | None) -> bool:
    """The rod's reading within cfg.cushion_m of a stroke end (False without a reading)."""
    return reading_m is not None and (learner.cylinder.stroke_m - reading_m < cfg.cushion_m
                                      or reading_m < cfg.cushion_m)


def near_pump_limit(valves: Sequence[ValveCharacteristic], spools_permille: Sequence[float],
                    pump_l_min: float, cfg: AdaptConfig) -> bool:
    """The spools' modelled demand through these valves above cfg.pump_margin of the pump's flow."""
    demand = sum(abs(v.flow_l_min(float(s))) for v, s in zip(valves, spools_permille))
    return demand > cfg.pump_margin * pump_l_min


def learned_model_holds(learner: RodLearner, cfg: AdaptConfig, deadband_tol: float, spool_permille: float,
                        reading_m: float | None, pump_limited: bool) -> bool:
    """Whether this cycle lies where the learner learns (outside the deadband's uncertain zone and the stroke
    cushions, the pump not near its limit): only there is the learned check held to the learner's spread; elsewhere
    it allows what the machine file's twin allows (a real valve's flow near its deadband edge, an end cushion and
    the pump's flow sharing are not in the learned model)."""
    return not (pump_limited or in_uncertain_zone(learner, cfg, deadband_tol, spool_permille)
                or in_cushion(learner, cfg, reading_m))


def learned_rule(check: LearnedCheck, learner: RodLearner, cfg: AdaptConfig, twin: TwinConfig,
                 twin_open_speeds_m_s: tuple[float, float], spool_permille: float, reading_m: float | None,
                 pump_limited: bool) -> tuple[TwinConfig, float]:
    """The settings and the deadband's speed the learned check judges this cycle with: the learner's where its
    model holds (learned_model_holds), the machine file's twin's elsewhere; the open side's speed (extend for a
    positive spool, retract for a negative one), 0 with the valve closed."""
    if learned_model_holds(learner, cfg, twin.deadband_tolerance_permille, spool_permille, reading_m, pump_limited):
        settings, speeds = check.twin, check.open_speeds_m_s
    else:
        settings, speeds = twin, twin_open_speeds_m_s
    if spool_permille == 0.0:
        return settings, 0.0
    return settings, speeds[0 if spool_permille > 0.0 else 1]


def _clamp(side: SideEstimate, nominal_deadband: float, gain_tol: float, deadband_tol: float) -> None:
    side.gain = min(max(side.gain, 1.0 - gain_tol), 1.0 + gain_tol)
    side.deadband_permille = min(max(side.deadband_permille, nominal_deadband - deadband_tol),
                                 nominal_deadband + deadband_tol)


def step(learner: RodLearner, cfg: AdaptConfig, lag_s: float, gain_tol: float, deadband_tol: float, dt_s: float,
         spool_permille: float, reading_m: float | None, now_s: float, fit: bool,
         reading_age_s: float = 0.0) -> bool:
    """Advance one rod's learner by a cycle of dt_s in which spool_permille was held; learn from reading_m (the
    rod's new reading this cycle, None if none came; received reading_age_s before now_s, like the twin matches
    it) when every cycle of the window was `fit` (the caller's conditions: ACTIVE, no fault, no twin alarm, pump
    margin) and clean here. True if it learned."""
    s = spool_permille
    if in_uncertain_zone(learner, cfg, deadband_tol, s):
        learner.clean_since_s = None
    elif learner.clean_since_s is None:
        learner.clean_since_s = now_s
    if in_cushion(learner, cfg, reading_m):
        fit = False
    if dt_s > 0.0:
        if dt_s != learner.decay_dt_s:
            learner.decay_dt_s, learner.decay = dt_s, math.exp(-dt_s / lag_s)
        decay = learner.decay
        tail = lag_s * (1.0 - decay)
        lagged, integral, after = learner.lagged, learner.integral, learner.after
        age = min(reading_age_s, dt_s) if reading_m is not None else 0.0
        late = lag_s * (math.exp(-(dt_s - age) / lag_s) - decay) if age > 0.0 else 0.0
        a = abs(s) / SPOOL_FULL
        open_k = 0 if s > 0.0 else 2 if s < 0.0 else -1
        for k in range(4):                  # the exact integral of a first-order lag toward a held target
            w = (a if k % 2 == 0 else 1.0) if k // 2 * 2 == open_k else 0.0
            u0 = lagged[k]
            integral[k] += w * dt_s + (u0 - w) * tail
            after[k] = w * age + (u0 - w) * late      # the part after the reading arrived: the next window's
            lagged[k] = w + (u0 - w) * decay
    else:
        learner.after = [0.0, 0.0, 0.0, 0.0]
    settled = learner.clean_since_s is not None and now_s - learner.clean_since_s >= 4.0 * lag_s - 1e-9
    learner.clean = learner.clean and fit and settled
    if reading_m is None:
        return False
    at_s = now_s - min(reading_age_s, dt_s)
    if learner.reading_m is not None and at_s - learner.window_start_s < cfg.window_s - 1e-9:
        return False
    learner.integral = [x - y for x, y in zip(learner.integral, learner.after)]
    learned = learner.reading_m is not None and learner.clean and _update(learner, cfg, gain_tol, deadband_tol,
                                                                         reading_m - learner.reading_m)
    learner.reading_m, learner.window_start_s = reading_m, at_s
    learner.integral = list(learner.after)
    learner.clean = True
    return learned


def _update(learner: RodLearner, cfg: AdaptConfig, gain_tol: float, deadband_tol: float, moved_m: float) -> bool:
    """One EKF update of the side that was open since the last reading (none if both or neither were)."""
    i1, i0, r1, r0 = learner.integral
    if i0 + r0 <= 1e-9 or min(i0, r0) > ONE_SIDED * (i0 + r0):
        return False
    k = 0 if i0 > r0 else 1
    u1, u0 = (i1, i0) if k == 0 else (r1, r0)
    area = learner.cylinder.piston_area_m2 if k == 0 else learner.cylinder.annulus_area_m2
    sign = 1.0 if k == 0 else -1.0
    side = learner.sides[k]
    g, d = side.gain, side.deadband_permille
    f = learner.nominal_full_l_min
    to_m = sign / (M3_S_TO_L_MIN * area)
    span = SPOOL_FULL - d
    lin = SPOOL_FULL * u1 - d * u0
    predicted = to_m * g * f * lin / span
    hg = to_m * f * lin / span
    hd = to_m * g * f * SPOOL_FULL * (u1 - u0) / (span * span)
    side.p_gg += cfg.gain_walk_per_s ** 2 * u0          # the walk accrues while the side is open (u0: its time)
    side.p_dd += cfg.deadband_walk_permille_per_s ** 2 * u0
    pg = side.p_gg * hg + side.p_gd * hd
    pd = side.p_gd * hg + side.p_dd * hd
    innov_var = hg * pg + hd * pd + cfg.reading_noise_m ** 2
    innovation = moved_m - predicted
    side.gain = g + pg / innov_var * innovation
    side.deadband_permille = d + pd / innov_var * innovation
    side.p_gg -= pg * pg / innov_var
    side.p_gd -= pg * pd / innov_var
    side.p_dd -= pd * pd / innov_var
    _clamp(side, learner.nominal_deadband_permille, gain_tol, deadband_tol)
    learner.updates += 1
    return True


__all__ = ["AdaptConfig", "BOUNDS", "LearnedCheck", "ONE_SIDED", "RodLearner", "SideEstimate", "in_cushion",
           "in_uncertain_zone", "learned_check", "learned_model_holds", "learned_rule", "learned_sides", "learners",
           "near_pump_limit", "reset", "step", "valve"]
