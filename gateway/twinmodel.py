"""The twin's hydraulic model over whole recordings, vectorised: spools -> flows -> pump -> rod velocity -> position.

The same model as the plausibility twin (gateway/plausibility.py) and the simulated machine (sim/machine.py):
per section and direction a flow linear in the spool beyond the deadband up to the flow at full spool, one
common pump scale when the sum exceeds the pump, eq. 7 (piston area extending, annulus retracting), and a
first-order lag of each rod velocity toward its target, integrated exactly over every interval of the grid with
its spool held. Here for N grid points at once (numpy only: `gateway validate` uses it without scipy, `gateway
calibrate` fits its parameters).

A motion is predicted from where the sensors say the rod rested before it (segments()): the model has no
memory of positions across rests, so a long recording does not accumulate the drift of an open-loop run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .calibration import Calibration
from .kinematics.cylinders import M3_S_TO_L_MIN
from .kinematics.geometry import Machine
from .recording import Recording
from .valve import SPOOL_FULL, machine_valves

REST_S = 0.6
"""A section whose spool stayed 0 this long is at rest: its rod has stopped (e^-10 of its velocity with a 60 ms
lag), and the next motion is predicted from there."""
ANCHOR_S = 0.1
"""The readings over the last this-long of a rest are averaged for where the next motion starts."""
SCAN_EXPONENT = 300.0
"""The lag's scan restarts its products before they decay past e^-300 (far above float underflow, e^-745)."""


@dataclass(frozen=True)
class Params:
    """The model's parameters: per section (rows) and direction (0 extend, 1 retract), the lag, the pump."""

    flow_full_l_min: np.ndarray
    """(3, 2) flow at full spool."""
    deadband_permille: np.ndarray
    """(3, 2) spool travel with no flow."""
    lag_s: float
    """First-order lag of the rod velocities."""
    pump_standard_l_min: float
    """Pump limit in the standard speed mode."""
    pump_diverter_l_min: float
    """Pump limit with the diverter."""


def nominal_params(machine: Machine, lag_s: float = 0.060) -> Params:
    """The machine file's model (what the gateway assumes without a calibration)."""
    v = machine_valves(machine)
    full = np.array([[s.flow_at_full_l_min] * 2 for s in v], dtype=float)
    dead = np.array([[s.deadband_permille] * 2 for s in v], dtype=float)
    h = machine.hydraulics
    return Params(full, dead, lag_s, h.pump_capacity_l_min(False), h.pump_capacity_l_min(True))


def calibrated_params(machine: Machine, calibration: Calibration, lag_s: float = 0.060) -> Params:
    """The machine file's model with a calibration's values where it has them."""
    p = nominal_params(machine, lag_s)
    full, dead = p.flow_full_l_min.copy(), p.deadband_permille.copy()
    for i, sides in enumerate(calibration.valves):
        for j, side in enumerate(sides):
            if side.gain is not None:
                full[i, j] *= side.gain
            if side.deadband_permille is not None:
                dead[i, j] = side.deadband_permille
    return Params(full, dead, calibration.lag_s if calibration.lag_s is not None else lag_s,
                  calibration.pump_capacity_l_min(machine, False), calibration.pump_capacity_l_min(machine, True))


def flows_l_min(spool_permille: np.ndarray, p: Params) -> np.ndarray:
    """(N, 3) section flows for held spools, before the pump (signed like the spool)."""
    s = np.clip(spool_permille, -SPOOL_FULL, SPOOL_FULL)
    side = (s < 0.0).astype(int)
    rows = np.arange(s.shape[1])[None, :]
    full = p.flow_full_l_min[rows, side]
    dead = p.deadband_permille[rows, side]
    travel = np.maximum(np.abs(s) - dead, 0.0)
    return np.sign(s) * full * travel / (SPOOL_FULL - dead)


def pump_scale(flows: np.ndarray, capacity_l_min: np.ndarray) -> np.ndarray:
    """(N,) the common factor on all flows where their sum exceeds the pump (gateway.valve.pump_scale)."""
    demand = np.abs(flows).sum(axis=1)
    return np.where(demand > capacity_l_min, capacity_l_min / np.maximum(demand, 1e-12), 1.0)


def target_velocity_m_s(machine: Machine, flows: np.ndarray) -> np.ndarray:
    """(N, 3) rod velocities the flows give (eq. 7 inverted: piston area extending, annulus retracting)."""
    piston = np.array([c.piston_area_m2 for c in machine.cylinders])
    annulus = np.array([c.annulus_area_m2 for c in machine.cylinders])
    return flows / M3_S_TO_L_MIN / np.where(flows >= 0.0, piston, annulus)


def targets(machine: Machine, rec: Recording, p: Params) -> np.ndarray:
    """(N, 3) the rod velocity each held spool asks for, the pump's common scale included."""
    q = flows_l_min(rec.spool_permille, p)
    capacity = np.where(rec.diverter, p.pump_diverter_l_min, p.pump_standard_l_min)
    return target_velocity_m_s(machine, q * pump_scale(q, capacity)[:, None])


def lag_scan(x: np.ndarray, b: np.ndarray, reset: np.ndarray) -> np.ndarray:
    """(N, m) v[k] for v[k + 1] = exp(-x[k]) v[k] + b[k] (x (N,), b (N, m)), v = 0 at 0 and wherever reset is True.

    A linear recursion solved piecewise with cumulative products, v[k + 1] = P[k] (v0 + sum b[j] / P[j]); a piece
    ends at every reset and before its decays multiply past e^-SCAN_EXPONENT, so P never underflows (a gap in a
    log decays the velocity fully: its exponent is capped there)."""
    n, m = b.shape
    x = np.minimum(x, SCAN_EXPONENT)
    e = np.cumsum(x)
    cuts = set(np.flatnonzero(reset.any(axis=1)).tolist()) | {0, n}
    cuts |= set((np.flatnonzero(np.diff(np.floor(e / SCAN_EXPONENT))) + 1).tolist())
    bounds = sorted(c for c in cuts if c <= n)
    v = np.zeros((n + 1, m))
    v0 = np.zeros(m)
    for s0, s1 in zip(bounds[:-1], bounds[1:]):
        v0 = v[s0] = np.where(reset[s0], 0.0, v0)
        prod = np.exp(-np.cumsum(x[s0:s1]))[:, None]
        v[s0 + 1:s1 + 1] = prod * (v0 + np.cumsum(b[s0:s1] / prod, axis=0))
        v0 = v[s1]
    return v[:-1]


def displacements(t_s: np.ndarray, u: np.ndarray, lag_s: float, reset: np.ndarray) -> np.ndarray:
    """(N, 3) each rod's displacement over [t[k], t[k + 1]) with target u[k] held (0 after the last point).

    Exact for the first-order lag: v' = (u - v) / lag, v = 0 at the resets (rests)."""
    dt = np.diff(t_s, append=t_s[-1])
    x = dt / lag_s
    a = np.exp(-np.minimum(x, SCAN_EXPONENT))[:, None]
    v = lag_scan(x, (1.0 - a) * u, reset)
    return u * dt[:, None] + (v - u) * lag_s * (1.0 - a)


@dataclass(frozen=True)
class Segment:
    """One section's motion between rests: grid rows [start, end), predicted from the anchor reading."""

    section: int
    start: int
    end: int
    anchor_m: float
    """Mean reading over the last ANCHOR_S of the rest before start."""
    anchor_start: int
    """First row of that anchor window (the rod at rest there: its predicted displacement is 0)."""


def segments(rec: Recording, rest_s: float = REST_S, anchor_s: float = ANCHOR_S) -> list[Segment]:
    """Every section's motions: from the first open spool after a rest of at least rest_s to rest_s after its
    last open spool (the coast after the last spool is in the motion), or to the next motion's anchor window."""
    out: list[Segment] = []
    t = rec.t_s
    for i in range(rec.spool_permille.shape[1]):
        open_ = rec.spool_permille[:, i] != 0.0
        idx = np.flatnonzero(open_)
        if idx.size == 0:
            continue
        gaps_before = np.diff(t[idx], prepend=-np.inf) > rest_s
        starts = idx[gaps_before]
        for k, s in enumerate(starts):
            anchor_rows = np.flatnonzero((t >= t[s] - anchor_s) & (t < t[s]) & ~np.isnan(rec.reading_m[:, i]))
            if anchor_rows.size == 0 or (s > 0 and t[s] - _last_open_before(t, open_, s) < rest_s):
                continue
            next_start = starts[k + 1] if k + 1 < len(starts) else t.size
            last_open = idx[idx < next_start][-1]
            end_t = t[last_open] + rest_s
            if next_start < t.size:
                end_t = min(end_t, t[next_start] - anchor_s)
            end = int(np.searchsorted(t, end_t))
            out.append(Segment(i, int(s), max(end, int(s) + 1), float(np.mean(rec.reading_m[anchor_rows, i])),
                               int(anchor_rows[0])))
    return out


def _last_open_before(t: np.ndarray, open_: np.ndarray, k: int) -> float:
    """Time of the last open spool before row k (-inf if none)."""
    prior = np.flatnonzero(open_[:k])
    return float(t[prior[-1]]) if prior.size else -np.inf


def segment_masks(n: int, segs: list[Segment], m: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(reset (n, m), inside (n, m)): rows where a segment starts (velocity 0), rows a segment covers."""
    reset = np.zeros((n, m), dtype=bool)
    inside = np.zeros((n, m), dtype=bool)
    for s in segs:
        reset[s.start, s.section] = True
        inside[s.start:s.end, s.section] = True
    return reset, inside


def predict_positions(machine: Machine, rec: Recording, p: Params, segs: list[Segment],
                      fit_offsets: bool = False) -> np.ndarray:
    """(N, 3) the model's rod positions over every segment, its anchor window included (NaN outside them): the
    position at row k is where the rod is at t[k] (before that row's spool acts).

    Each motion starts from its anchor reading; with fit_offsets from the start position that fits the motion's
    readings best instead (their mean residual removed: the fit's nuisance parameter per motion, so a noisy or
    quantised anchor does not bias the valve parameters)."""
    n = rec.t_s.size
    reset, inside = segment_masks(n, segs, rec.spool_permille.shape[1])
    d = displacements(rec.t_s, targets(machine, rec, p), p.lag_s, reset)
    pred = np.full((n, d.shape[1]), np.nan)
    for s in segs:
        rel = np.concatenate([np.zeros(s.start - s.anchor_start + 1), np.cumsum(d[s.start:s.end - 1, s.section])])
        start = s.anchor_m
        if fit_offsets:
            r = rec.reading_m[s.anchor_start:s.end, s.section] - rel
            start = float(np.nanmean(r))
        pred[s.anchor_start:s.end, s.section] = start + rel
    return pred


def free_run(machine: Machine, rec: Recording, p: Params) -> np.ndarray:
    """(N, 3) the model's rod positions from the first reading of each rod to the log's end, never re-anchored."""
    n, m = rec.spool_permille.shape
    reset = np.zeros((n, m), dtype=bool)
    reset[0] = True
    d = displacements(rec.t_s, targets(machine, rec, p), p.lag_s, reset)
    pred = np.full((n, m), np.nan)
    for i in range(m):
        seen = np.flatnonzero(~np.isnan(rec.reading_m[:, i]))
        if seen.size == 0:
            continue
        k0 = int(seen[0])
        pred[k0:, i] = rec.reading_m[k0, i] + np.concatenate([[0.0], np.cumsum(d[k0:-1, i])])
    return pred
