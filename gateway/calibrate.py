"""`gateway calibrate`: the machine's valve sections, flow lag, pump limit and sensor offsets from recorded logs.

Output-error least squares (scipy.optimize.least_squares, trust-region reflective) of the twin's model
(gateway.twinmodel) against the recorded rod positions: every motion of every section is predicted from the
spools that were held and from where the sensors had the rod at rest before it, and the parameters move until
the predicted positions match the readings. Free parameters: per section and direction the gain (flow at full
spool relative to the machine file's) and the deadband, one flow lag for all rods, and the pump limit of each
speed mode where the recorded demand came near it. Sensor zero offsets come from end-stop contacts (a rod held
still against its stop with the valve well open), where a recording has them.

Uncertainty: the standard error from the Jacobian at the solution, s^2 (J^T J)^-1 with s^2 the residual variance,
widened by the residuals' lag-1 autocorrelation (an AR(1) effective sample size); the 95 % interval is +/-1.96 SE.
A parameter the data do not pin down is refused, not returned: a direction commanded open for less than
MIN_OPEN_S, or whose standard error stays above its *_SE_MAX (one spool level only: the deadband and the gain
cannot be told apart), is reported unidentified with the reason and left at the machine file's value, and the
others are fitted again without it. Pure functions over numpy arrays; the shell (cli.py) reads the logs and
writes the file. scipy is the `calibrate` extra: the crane's `gateway run` never imports this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import numpy as np
from scipy.optimize import least_squares

from .actuators import NAMES
from .calibration import DIRECTIONS, Calibration, Side
from .kinematics.geometry import Machine
from .recording import Recording
from . import twinmodel as tm

EXIT_UNIDENTIFIED = 3
"""Exit code of `gateway calibrate` when a valve section's direction or the lag could not be identified (the
file is still written, without them: the gateway keeps the machine file's values there)."""
GAIN_SE_MAX = 0.01
"""A gain is identified when its standard error is at most this (95 % interval within about +/-2 %)."""
DEADBAND_SE_MAX = 2.5
"""A deadband is identified when its standard error is at most this many per mille (95 %: about +/-5)."""
LAG_SE_MAX = 0.005
"""The lag is identified when its standard error is at most 5 ms (95 %: about +/-10 ms)."""
PUMP_SE_MAX = 10.0
"""A pump limit is identified when its standard error is at most this many L/min."""
MIN_OPEN_S = 0.5
"""A section's direction commanded open for less than this in total cannot be identified."""
PUMP_NEAR = 0.7
"""The pump limit is fitted only where the recorded demand reached this share of the machine file's pump."""
PUMP_CUT = 0.05
"""The pump counts as reached where the demand exceeded the fitted limit by this share ..."""
PUMP_MIN_S = 0.5
"""... for at least this long in total (else its fitted value only trims a few peaks: not reached)."""
STALL_SPOOL_PERMILLE = 400.0
"""End-stop contact: a spool at least this open toward the stop ..."""
STALL_S = 0.3
"""... held at least this long ..."""
STALL_SPAN_M = 0.0003
"""... while the readings over its last STALL_S move less than this (the rod against its stop)."""
STALL_NEAR_M = 0.05
"""A contact counts as an end stop only within this of the stroke's end (else it is a jam, not a zero offset)."""
END_STOP_EXCLUDE_M = 0.003
"""Motions that come this close to a stroke end are left out of the valve fit (the stop holds the rod there)."""
Z95 = 1.96


def t_quantile(motions: int) -> float:
    """The 97.5 % quantile of Student's t with motions - 1 degrees of freedom (1.96 beyond 100 motions)."""
    if motions > 100:
        return Z95
    from scipy.stats import t

    return float(t.ppf(0.975, max(motions - 1, 1)))


@dataclass(frozen=True)
class Estimate:
    """One identified (or refused) parameter with its uncertainty and fit quality."""

    name: str
    """Dotted: boom.extend.gain, arm.retract.deadband_permille, lag_s, pump.standard_l_min, sensors.boom.offset_m."""
    value: float | None
    """The estimate; None when refused."""
    se: float | None
    """Standard error (None when refused or not computable)."""
    nominal: float
    """The machine file's value (what the gateway keeps where this is refused)."""
    identified: bool
    reason: str | None = None
    """Why it was refused (None when identified)."""
    max_correlation: float | None = None
    """The largest |correlation| of this estimate with another fitted parameter (near 1: hard to separate)."""
    correlated_with: str | None = None
    samples: int = 0
    """Readings that inform it (its direction's motions; all fitted motions for the lag)."""
    rms_m: float | None = None
    """Residual RMS over those readings."""
    motions: int = 0
    """Motions that inform it: the clusters of its standard error (the interval's t quantile has motions - 1
    degrees of freedom)."""

    @property
    def ci95(self) -> tuple[float, float] | None:
        """The 95 % interval, value +/- t(0.975, motions - 1) SE (1.96 SE for many motions)."""
        if self.value is None or self.se is None:
            return None
        k = t_quantile(self.motions)
        return self.value - k * self.se, self.value + k * self.se

    def as_dict(self) -> dict[str, Any]:
        """JSON form (the interval as a two-element list)."""
        ci = self.ci95
        return {"value": self.value, "se": self.se, "ci95": None if ci is None else list(ci),
                "nominal": self.nominal, "identified": self.identified, "reason": self.reason,
                "max_correlation": self.max_correlation, "correlated_with": self.correlated_with,
                "samples": self.samples, "motions": self.motions, "rms_m": self.rms_m}


@dataclass(frozen=True)
class SectionFit:
    """How well the fitted model predicts one section's motions."""

    name: str
    samples: int
    motions: int
    rms_m: float | None
    """Residual RMS of the calibrated model."""
    nominal_rms_m: float | None
    """The same for the machine file's model (how far it was off)."""
    r2: float | None
    """Share of the variance of the measured displacements (from each motion's anchor) the model explains."""


@dataclass(frozen=True)
class Result:
    """Everything calibrate() found."""

    logs: tuple[str, ...]
    estimates: dict[str, Estimate]
    """Valve sides, the lag and the pump limits by dotted name."""
    offsets: tuple[Estimate, ...]
    """Per sensor (gateway.actuators order)."""
    sections: tuple[SectionFit, ...]
    samples: int
    rms_m: float | None
    cost_evaluations: int
    notes: tuple[str, ...] = field(default_factory=tuple)

    def value(self, name: str) -> float | None:
        """An estimate's value (None when refused)."""
        return self.estimates[name].value

    @property
    def unidentified(self) -> tuple[Estimate, ...]:
        """The refused valve and lag parameters (the pump and offsets are 'where reached' and not counted)."""
        return tuple(e for n, e in self.estimates.items() if not e.identified and not n.startswith("pump."))

    @property
    def exit_code(self) -> int:
        """0 when every valve parameter and the lag were identified, EXIT_UNIDENTIFIED otherwise."""
        return EXIT_UNIDENTIFIED if self.unidentified else 0

    def calibration(self) -> Calibration:
        """What a calibration file carries: the identified values only (the rest stays nominal)."""
        valves = []
        for name in NAMES:
            pair = []
            for d in DIRECTIONS:
                g, db = (self.estimates[f"{name}.{d}.{k}"] for k in ("gain", "deadband_permille"))
                pair.append(Side(g.value if g.identified else None, db.value if db.identified else None))
            valves.append(tuple(pair))
        lag = self.estimates["lag_s"]
        pump = tuple((m, e.value) for m in ("standard", "diverter")
                     if (e := self.estimates.get(f"pump.{m}_l_min")) is not None and e.identified)
        return Calibration("<calibrate>", tuple(valves), lag.value if lag.identified else None,  # type: ignore
                           tuple(o.value if o.identified else None for o in self.offsets),
                           pump, self.logs)  # type: ignore[arg-type]

    def as_dict(self) -> dict[str, Any]:
        """The issue's JSON shape: valves, lag_s, sensors, fit (every estimate, section and note under fit)."""
        def val(name: str) -> float | None:
            e = self.estimates[name]
            return e.value if e.identified else None

        return {
            "valves": {n: {d: {"gain": val(f"{n}.{d}.gain"), "deadband_permille": val(f"{n}.{d}.deadband_permille")}
                           for d in DIRECTIONS} for n in NAMES},
            "lag_s": val("lag_s"),
            "sensors": {n: {"offset_m": o.value if o.identified else None, "identified": o.identified}
                        for n, o in zip(NAMES, self.offsets)},
            "fit": {
                "logs": list(self.logs), "samples": self.samples, "rms_m": self.rms_m,
                "cost_evaluations": self.cost_evaluations,
                "parameters": {n: e.as_dict() for n, e in self.estimates.items()},
                "sensors": {o.name: o.as_dict() for o in self.offsets},
                "sections": {s.name: {"samples": s.samples, "motions": s.motions, "rms_m": s.rms_m,
                                      "nominal_rms_m": s.nominal_rms_m, "r2": s.r2} for s in self.sections},
                "unidentified": [f"{e.name}: {e.reason}" for e in self.unidentified],
                "notes": list(self.notes),
            },
        }


@dataclass(frozen=True)
class _Data:
    """One recording prepared for the fit: its motions, and the rows and readings they are judged on."""

    rec: Recording
    segs: list[tm.Segment]
    rows: np.ndarray
    """(K,) grid rows of the judged readings."""
    cluster: np.ndarray
    """(K,) the motion (index into segs) each reading belongs to: the sandwich covariance's clusters."""
    cols: np.ndarray
    """(K,) their section."""
    reading: np.ndarray
    """(K,) the readings."""
    side: np.ndarray
    """(K,) the direction (0 extend, 1 retract) of the spool that moved that motion most."""


def _stroke_ends(machine: Machine) -> np.ndarray:
    return np.array([c.stroke_m for c in machine.cylinders])


def _prepare(machine: Machine, rec: Recording) -> tuple[_Data, list[tm.Segment]]:
    """Motions of a recording split into those the valve fit uses and those that touch an end stop."""
    stroke = _stroke_ends(machine)
    keep, touching = [], []
    for s in tm.segments(rec):
        r = rec.reading_m[s.start:s.end, s.section]
        r = r[~np.isnan(r)]
        near = r.size and (np.min(r) < END_STOP_EXCLUDE_M or np.max(r) > stroke[s.section] - END_STOP_EXCLUDE_M)
        (touching if near else keep).append(s)
    rows, cols, sides, clusters = [], [], [], []
    for c, s in enumerate(keep):
        k = np.arange(s.anchor_start, s.end)
        k = k[~np.isnan(rec.reading_m[k, s.section])]
        sp = rec.spool_permille[s.start:s.end, s.section]
        side = 0 if np.sum(np.maximum(sp, 0.0)) >= np.sum(np.maximum(-sp, 0.0)) else 1
        rows.append(k)
        cols.append(np.full(k.size, s.section))
        sides.append(np.full(k.size, side))
        clusters.append(np.full(k.size, c))
    cat = (lambda xs, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(0, dtype=dt))
    rows_a, cols_a = cat(rows, int), cat(cols, int)
    return _Data(rec, keep, rows_a, cat(clusters, int), cols_a, rec.reading_m[rows_a, cols_a],
                 cat(sides, int)), touching


def _open_time_s(data: Sequence[_Data]) -> np.ndarray:
    """(3, 2) total time each section's direction was commanded open inside the fitted motions."""
    out = np.zeros((len(NAMES), 2))
    for d in data:
        dt = np.diff(d.rec.t_s, append=d.rec.t_s[-1])
        for s in d.segs:
            sp = d.rec.spool_permille[s.start:s.end, s.section]
            out[s.section, 0] += float(np.sum(dt[s.start:s.end][sp > 0.0]))
            out[s.section, 1] += float(np.sum(dt[s.start:s.end][sp < 0.0]))
    return out


@dataclass(frozen=True)
class _Layout:
    """Which parameters are free, in the order of the fit's vector."""

    valve: tuple[tuple[int, int], ...]
    """Free (section, direction) pairs: each has a gain and a deadband entry (gain first)."""
    gain_fixed: frozenset[tuple[int, int]]
    """Free pairs whose gain is held at the machine file's (refused after a fit)."""
    deadband_fixed: frozenset[tuple[int, int]]
    """Free pairs whose deadband is held (refused after a fit)."""
    lag: bool
    pumps: tuple[str, ...]
    """Speed modes whose pump limit is free."""

    def names(self) -> list[str]:
        out = []
        for i, j in self.valve:
            if (i, j) not in self.gain_fixed:
                out.append(f"{NAMES[i]}.{DIRECTIONS[j]}.gain")
            if (i, j) not in self.deadband_fixed:
                out.append(f"{NAMES[i]}.{DIRECTIONS[j]}.deadband_permille")
        if self.lag:
            out.append("lag_s")
        out += [f"pump.{m}_l_min" for m in self.pumps]
        return out


def _params(layout: _Layout, x: np.ndarray, base: tm.Params) -> tm.Params:
    """The model's parameters from the fit's vector (everything not free from base)."""
    full, dead = base.flow_full_l_min.copy(), base.deadband_permille.copy()
    k = 0
    for i, j in layout.valve:
        if (i, j) not in layout.gain_fixed:
            full[i, j] = base.flow_full_l_min[i, j] * x[k]
            k += 1
        if (i, j) not in layout.deadband_fixed:
            dead[i, j] = x[k]
            k += 1
    lag = base.lag_s
    if layout.lag:
        lag = float(x[k])
        k += 1
    pumps = {"standard": base.pump_standard_l_min, "diverter": base.pump_diverter_l_min}
    for m in layout.pumps:
        pumps[m] = float(x[k])
        k += 1
    return tm.Params(full, dead, lag, pumps["standard"], pumps["diverter"])


def _residuals(machine: Machine, data: Sequence[_Data], p: tm.Params) -> np.ndarray:
    """Predicted minus measured position at every judged reading of every recording."""
    parts = []
    for d in data:
        pred = tm.predict_positions(machine, d.rec, p, d.segs, fit_offsets=True)
        parts.append(pred[d.rows, d.cols] - d.reading)
    return np.concatenate(parts) if parts else np.zeros(0)


def _lag1_inflation(r: np.ndarray, data: Sequence[_Data]) -> float:
    """sqrt((1 + rho) / (1 - rho)) for the residuals' lag-1 autocorrelation rho within motions (1 if rho <= 0)."""
    num = den = 0.0
    k = 0
    for d in data:
        rr = r[k:k + d.rows.size]
        same = (np.diff(d.rows) == 1) & (np.diff(d.cols) == 0)
        num += float(np.sum(rr[:-1][same] * rr[1:][same]))
        den += float(np.sum(rr * rr))
        k += d.rows.size
    rho = num / den if den > 0.0 else 0.0
    rho = min(max(rho, 0.0), 0.99)
    return math.sqrt((1.0 + rho) / (1.0 - rho))


def _fit(machine: Machine, data: Sequence[_Data], layout: _Layout, base: tm.Params,
         x0: dict[str, float], pump_hi: dict[str, float]) -> tuple[dict[str, float], dict[str, float],
                                                                    np.ndarray, np.ndarray, int]:
    """One least-squares fit: (values, standard errors, correlation matrix, residuals, evaluations) by name."""
    names = layout.names()
    lo, hi, start = [], [], []
    for n in names:
        if n.endswith(".gain"):
            lo.append(0.3), hi.append(2.0)
        elif n.endswith(".deadband_permille"):
            lo.append(0.0), hi.append(500.0)
        elif n == "lag_s":
            lo.append(0.005), hi.append(0.5)
        else:
            lo.append(10.0), hi.append(pump_hi[n.split(".")[1].removesuffix("_l_min")])
        start.append(min(max(x0[n], lo[-1]), hi[-1]))

    def fun(x: np.ndarray) -> np.ndarray:
        return _residuals(machine, data, _params(layout, x, base))

    sol = least_squares(fun, np.array(start), bounds=(np.array(lo), np.array(hi)), x_scale="jac",
                        method="trf", xtol=1e-10, ftol=1e-12, gtol=1e-10, max_nfev=400)
    r = sol.fun
    n, p = r.size, len(names)
    s2 = float(r @ r) / max(n - p - sum(len(d.segs) for d in data), 1)
    jac = np.asarray(sol.jac)
    jtj = jac.T @ jac
    bread = np.linalg.pinv(jtj)
    iid = bread * s2 * _lag1_inflation(r, data) ** 2
    clusters = np.concatenate([d.cluster + 100_000 * k for k, d in enumerate(data)])
    scores = np.zeros((int(clusters.max()) + 1 if clusters.size else 0, p))
    np.add.at(scores, clusters, jac * r[:, None])
    g = int(np.count_nonzero(np.abs(scores).sum(axis=1)))
    robust = bread @ (scores.T @ scores) @ bread * (g / max(g - 1, 1)) * ((n - 1) / max(n - p - g, 1))
    cov = np.where(np.diag(robust)[:, None] + np.diag(robust)[None, :] > np.diag(iid)[:, None] + np.diag(iid)[None, :],
                   robust, iid)
    se = np.sqrt(np.maximum(np.maximum(np.diag(iid), np.diag(robust)), 0.0))
    singular = np.linalg.matrix_rank(jtj) < p
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    if singular:
        weak = np.abs(jac).sum(axis=0) < 1e-12 * max(float(np.abs(jac).sum()), 1.0)
        se = np.where(weak, np.inf, se)
    return dict(zip(names, sol.x.tolist())), dict(zip(names, se.tolist())), corr, r, int(sol.nfev)


def _time_over_s(data: Sequence[_Data], p: tm.Params, diverter: bool, level_l_min: float) -> float:
    """Total time the flow demand of the fitted valves exceeded level_l_min in a speed mode."""
    total = 0.0
    for d in data:
        dt = np.diff(d.rec.t_s, append=d.rec.t_s[-1])
        demand = np.abs(tm.flows_l_min(d.rec.spool_permille, p)).sum(axis=1)
        total += float(np.sum(dt[(demand > level_l_min) & (d.rec.diverter == diverter)]))
    return total


def _limit(name: str) -> float:
    if name.endswith(".gain"):
        return GAIN_SE_MAX
    if name.endswith(".deadband_permille"):
        return DEADBAND_SE_MAX
    if name == "lag_s":
        return LAG_SE_MAX
    return PUMP_SE_MAX


def _spool_levels(data: Sequence[_Data], i: int, j: int) -> str:
    """The range of spools a direction was held at (10th-90th percentile), for the refusal message."""
    vals = [d.rec.spool_permille[s.start:s.end, i] for d in data for s in d.segs if s.section == i]
    v = np.concatenate(vals) if vals else np.zeros(0)
    v = np.abs(v[(v > 0) if j == 0 else (v < 0)])
    if v.size == 0:
        return "no open spool"
    return f"spools {np.percentile(v, 10):.0f}-{np.percentile(v, 90):.0f} per mille"


def calibrate(machine: Machine, recordings: Sequence[Recording], lag0_s: float = 0.060) -> Result:
    """Identify the valve sections, the lag, the pump limits and the sensor offsets from recordings."""
    prepared = [_prepare(machine, rec) for rec in recordings]
    data = [d for d, _ in prepared]
    touching = [(d.rec, t) for d, t in prepared]
    base = tm.nominal_params(machine, lag0_s)
    open_s = _open_time_s(data)
    refused: dict[str, str] = {}
    free = []
    for i, name in enumerate(NAMES):
        for j, direction in enumerate(DIRECTIONS):
            if open_s[i, j] >= MIN_OPEN_S:
                free.append((i, j))
                continue
            why = ("never commanded open" if open_s[i, j] == 0.0 else
                   f"commanded open only {open_s[i, j]:.2f} s (at least {MIN_OPEN_S:g} s needed)")
            why = f"{name} never moved {'out' if j == 0 else 'in'}: {why}" if open_s[i, j] == 0.0 else why
            for k in ("gain", "deadband_permille"):
                refused[f"{name}.{direction}.{k}"] = why
    layout = _Layout(tuple(free), frozenset(), frozenset(), bool(free), ())
    x0: dict[str, float] = {n: (1.0 if n.endswith(".gain") else base.deadband_permille[0, 0]) for n in layout.names()}
    x0["lag_s"] = lag0_s
    for n in layout.names():
        if n.endswith(".deadband_permille"):
            i, j = NAMES.index(n.split(".")[0]), DIRECTIONS.index(n.split(".")[1])
            x0[n] = float(base.deadband_permille[i, j])
    values: dict[str, float] = {}
    ses: dict[str, float] = {}
    corr = np.zeros((0, 0))
    resid = np.zeros(0)
    evaluations = 0
    notes: list[str] = []
    if not free:
        refused["lag_s"] = "no section moved: nothing to identify a lag from"
    for _ in range(4):
        if not layout.names():
            break
        values, ses, corr, resid, nfev = _fit(machine, data, layout, base, x0, {})
        evaluations += nfev
        x0.update(values)
        weak = [n for n in layout.names() if not ses[n] <= _limit(n)]
        if not weak:
            break
        gfix, dfix = set(layout.gain_fixed), set(layout.deadband_fixed)
        for n in weak:
            if n == "lag_s":
                refused[n] = (f"standard error {ses[n] * 1e3:.1f} ms (at most {LAG_SE_MAX * 1e3:g} ms): too few "
                              "starts and stops")
                layout = replace(layout, lag=False)
                continue
            i, j = NAMES.index(n.split(".")[0]), DIRECTIONS.index(n.split(".")[1])
            unit = "per mille" if n.endswith("permille") else ""
            se_text = f"{ses[n]:.3g}{' ' + unit if unit else ''}" if math.isfinite(ses[n]) else "unbounded"
            refused[n] = (f"standard error {se_text} (at most {_limit(n):g}{' ' + unit if unit else ''}): too little "
                          f"excitation ({_spool_levels(data, i, j)}); a deadband and a gain need two spool levels "
                          "or more")
            (gfix if n.endswith(".gain") else dfix).add((i, j))
        valve = tuple(v for v in layout.valve if not (v in gfix and v in dfix))
        layout = replace(layout, valve=valve, gain_fixed=frozenset(gfix), deadband_fixed=frozenset(dfix))
    fitted = _params(layout, np.array([values[n] for n in layout.names()]), base) if layout.names() else base
    # the pump limit, where the fitted valves' demand came near the machine file's pump
    pump_est: dict[str, Estimate] = {}
    for mode, diverter in (("standard", False), ("diverter", True)):
        nominal = machine.hydraulics.pump_capacity_l_min(diverter)
        demand = [np.abs(tm.flows_l_min(d.rec.spool_permille, fitted)).sum(axis=1)[d.rec.diverter == diverter]
                  for d in data]
        peak = max((float(np.max(q)) for q in demand if q.size), default=0.0)
        if peak < PUMP_NEAR * nominal:
            why = (f"not reached: the highest flow demand was {peak:.0f} L/min, the machine file's pump "
                   f"{nominal:.0f} L/min" if peak > 0 else f"no motion in the {mode} speed mode")
            pump_est[mode] = Estimate(f"pump.{mode}_l_min", None, None, nominal, False, why)
            continue
        playout = replace(layout, pumps=(mode,))
        x0[f"pump.{mode}_l_min"] = min(nominal, peak)
        pv, ps, pc, pr, nfev = _fit(machine, data, playout, base, x0, {mode: peak})
        evaluations += nfev
        q, se = pv[f"pump.{mode}_l_min"], ps[f"pump.{mode}_l_min"]
        if _time_over_s(data, fitted, mode == "diverter", q * (1.0 + PUMP_CUT)) < PUMP_MIN_S or not se <= PUMP_SE_MAX:
            why = (f"not reached: the pump never limited the flow (highest demand {peak:.0f} L/min, machine file "
                   f"{nominal:.0f} L/min)")
            pump_est[mode] = Estimate(f"pump.{mode}_l_min", None, None, nominal, False, why)
        else:
            values, ses, corr, resid, layout = pv, ps, pc, pr, playout
            x0.update(values)
            fitted = _params(layout, np.array([values[n] for n in layout.names()]), base)
            pump_est[mode] = Estimate(f"pump.{mode}_l_min", q, se, nominal, True, samples=int(resid.size))
    names = layout.names()
    estimates = _estimates(machine, data, base, fitted, names, values, ses, corr, resid, refused)
    for mode in ("standard", "diverter"):
        n = f"pump.{mode}_l_min"
        estimates[n] = pump_est[mode] if n not in names else _estimate(
            n, machine.hydraulics.pump_capacity_l_min(mode == "diverter"), names, values, ses, corr, refused,
            int(resid.size), float(np.sqrt(np.mean(resid ** 2))), sum(len(d.segs) for d in data))
    offsets = _offsets(machine, touching)
    if not any(o.identified for o in offsets):
        notes.append("sensor offsets: no end-stop contact in the recordings (the gateway stops every rod "
                     "25 mm before its end); the three rods are independent coordinates, so the kinematics "
                     "alone do not fix a zero offset")
    sections = _section_fits(machine, data, base, fitted)
    rms = float(np.sqrt(np.mean(resid ** 2))) if resid.size else None
    return Result(tuple(r.source for r in recordings), estimates, offsets, sections, int(resid.size), rms,
                  evaluations, tuple(notes))


def _estimates(machine: Machine, data: Sequence[_Data], base: tm.Params, fitted: tm.Params, names: list[str],
               values: dict[str, float], ses: dict[str, float], corr: np.ndarray, resid: np.ndarray,
               refused: dict[str, str]) -> dict[str, Estimate]:
    """Every valve side's gain and deadband, and the lag, as Estimates (fitted or refused)."""
    side_rows = np.concatenate([d.cols * 2 + d.side for d in data]) if data else np.zeros(0, int)
    motion_ids = np.concatenate([d.cluster + 100_000 * k for k, d in enumerate(data)]) if data else np.zeros(0, int)
    out: dict[str, Estimate] = {}
    for i, name in enumerate(NAMES):
        for j, direction in enumerate(DIRECTIONS):
            for key, nominal in (("gain", 1.0), ("deadband_permille", float(base.deadband_permille[i, j]))):
                n = f"{name}.{direction}.{key}"
                mask = side_rows == 2 * i + j
                rms = float(np.sqrt(np.mean(resid[mask] ** 2))) if mask.any() and resid.size == mask.size else None
                motions = int(np.unique(motion_ids[mask]).size) if mask.size == motion_ids.size else 0
                out[n] = _estimate(n, nominal, names, values, ses, corr, refused, int(mask.sum()), rms, motions)
    rms_all = float(np.sqrt(np.mean(resid ** 2))) if resid.size else None
    out["lag_s"] = _estimate("lag_s", base.lag_s, names, values, ses, corr, refused, int(resid.size), rms_all,
                             int(np.unique(motion_ids).size))
    return out


def _estimate(n: str, nominal: float, names: list[str], values: dict[str, float], ses: dict[str, float],
              corr: np.ndarray, refused: dict[str, str], samples: int, rms: float | None,
              motions: int) -> Estimate:
    """One parameter's Estimate from the last fit (refused when it was not in it)."""
    if n in refused or n not in names:
        return Estimate(n, None, None, nominal, False, refused.get(n, "not fitted"), samples=samples, rms_m=rms,
                        motions=motions)
    k = names.index(n)
    others = [(abs(float(corr[k, m])), names[m]) for m in range(len(names)) if m != k and np.isfinite(corr[k, m])]
    top = max(others, default=(None, None))
    return Estimate(n, values[n], ses[n], nominal, True, None, top[0], top[1], samples, rms, motions)


def _section_fits(machine: Machine, data: Sequence[_Data], base: tm.Params, fitted: tm.Params
                  ) -> tuple[SectionFit, ...]:
    """Per section: residual RMS of the fitted and the nominal model, and the displacement R^2."""
    out = []
    preds = [(tm.predict_positions(machine, d.rec, fitted, d.segs, fit_offsets=True),
              tm.predict_positions(machine, d.rec, base, d.segs, fit_offsets=True)) for d in data]
    for i, name in enumerate(NAMES):
        r_fit, r_nom, disp = [], [], []
        motions = 0
        for d, (pf, pn) in zip(data, preds):
            m = d.cols == i
            rows = d.rows[m]
            r_fit.append(pf[rows, i] - d.reading[m])
            r_nom.append(pn[rows, i] - d.reading[m])
            anchors = np.zeros(d.rec.t_s.size)
            for s in d.segs:
                if s.section == i:
                    anchors[s.anchor_start:s.end] = s.anchor_m
                    motions += 1
            disp.append(d.reading[m] - anchors[rows])
        rf, rn, dd = (np.concatenate(x) if x else np.zeros(0) for x in (r_fit, r_nom, disp))
        if rf.size == 0:
            out.append(SectionFit(name, 0, 0, None, None, None))
            continue
        ss = float(np.sum(dd ** 2))
        out.append(SectionFit(name, int(rf.size), motions, float(np.sqrt(np.mean(rf ** 2))),
                              float(np.sqrt(np.mean(rn ** 2))), 1.0 - float(np.sum(rf ** 2)) / ss if ss > 0 else None))
    return tuple(out)


def _offsets(machine: Machine, touching: Sequence[tuple[Recording, list[tm.Segment]]]) -> tuple[Estimate, ...]:
    """Each sensor's zero offset from its end-stop contacts: the reading against the stop minus where the stop
    is (0 retracted, the stroke extended); unidentified without a contact, or when the two ends disagree."""
    out = []
    for i, (name, cyl) in enumerate(zip(NAMES, machine.cylinders)):
        found: dict[str, list[float]] = {"retracted": [], "extended": []}
        for rec, _ in touching:
            found_i = _contacts(rec, i, cyl.stroke_m)
            for end, values in found_i.items():
                found[end] += values
        contacts = [(end, v) for end, vs in found.items() for v in vs]
        n = f"sensors.{name}.offset_m"
        if not contacts:
            out.append(Estimate(n, None, None, 0.0, False, "no end-stop contact in the recordings"))
            continue
        means = {end: float(np.mean(vs)) for end, vs in found.items() if vs}
        if len(means) == 2 and abs(means["retracted"] - means["extended"]) > 0.002:
            out.append(Estimate(n, None, None, 0.0, False,
                                f"the end stops disagree: {means['retracted'] * 1e3:.1f} mm at the retracted end, "
                                f"{means['extended'] * 1e3:.1f} mm at the extended end (the stroke is not the machine "
                                "file's?)"))
            continue
        values = np.array([v for _, v in contacts])
        se = float(np.std(values, ddof=1) / math.sqrt(values.size)) if values.size > 1 else 0.05e-3 / math.sqrt(12)
        out.append(Estimate(n, float(np.mean(values)), se, 0.0, True, samples=int(values.size)))
    return tuple(out)


def _contacts(rec: Recording, i: int, stroke_m: float) -> dict[str, list[float]]:
    """The offsets one recording shows for sensor i: one value per end-stop contact (the mean reading held)."""
    out: dict[str, list[float]] = {"retracted": [], "extended": []}
    sp = rec.spool_permille[:, i]
    for sign, end, at in ((-1.0, "retracted", 0.0), (1.0, "extended", stroke_m)):
        pushing = sign * sp >= STALL_SPOOL_PERMILLE
        for k0, k1 in _runs(pushing):
            t0, t1 = rec.t_s[k0], rec.t_s[k1]
            if t1 - t0 < STALL_S:
                continue
            rows = np.arange(k0, k1 + 1)
            rows = rows[(rec.t_s[rows] >= t1 - STALL_S) & ~np.isnan(rec.reading_m[rows, i])]
            r = rec.reading_m[rows, i]
            if r.size < 3 or np.ptp(r) > STALL_SPAN_M:
                continue
            offset = float(np.mean(r)) - at
            if abs(offset) <= STALL_NEAR_M:
                out[end].append(offset)
    return out


def _runs(flag: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive index runs of True."""
    f = np.concatenate([[0], flag.astype(np.int8), [0]])
    edges = np.diff(f)
    return list(zip(np.flatnonzero(edges == 1).tolist(), (np.flatnonzero(edges == -1) - 1).tolist()))


def format_result(result: Result) -> str:
    """The result as a readable table: every parameter, its uncertainty and fit quality, then each section."""
    lines = [f"calibrated from {', '.join(result.logs)}: {result.samples} readings, residual RMS "
             f"{_mm(result.rms_m)} mm, {result.cost_evaluations} model evaluations", "",
             f"{'parameter':<32}{'value':>10}{'SE':>10}{'95 % interval':>22}{'nominal':>10}{'max corr':>10}"
             f"{'readings':>10}{'RMS mm':>9}"]
    rows = list(result.estimates.values()) + list(result.offsets)
    for e in rows:
        scale, fmt = (1e3, ".3f") if e.name == "lag_s" or e.name.endswith("offset_m") else (1.0, ".5f")
        unit = " ms" if e.name == "lag_s" else " mm" if e.name.endswith("offset_m") else ""
        if e.name.endswith("deadband_permille") or e.name.startswith("pump"):
            fmt = ".2f"
        if not e.identified:
            lines.append(f"{e.name:<32}{'-':>10}{'':>10}{'':>22}{format(e.nominal * scale if unit else e.nominal, fmt):>10}"
                         f"   unidentified: {e.reason}")
            continue
        v, se = e.value * scale, e.se * scale  # type: ignore[operator]
        lo, hi = (x * scale for x in e.ci95)  # type: ignore[union-attr]
        corr = "-" if e.max_correlation is None else f"{e.max_correlation:.2f}"
        lines.append(f"{e.name:<32}{format(v, fmt) + unit:>10}{format(se, '.1e'):>10}"
                     f"{format(lo, fmt) + '..' + format(hi, fmt):>22}{format(e.nominal * (scale if unit else 1.0), fmt):>10}"
                     f"{corr:>10}{e.samples:>10}{_mm(e.rms_m):>9}")
    lines += ["", f"{'section':<10}{'motions':>9}{'readings':>10}{'RMS mm':>10}{'nominal RMS mm':>16}{'R^2':>10}"]
    for s in result.sections:
        lines.append(f"{s.name:<10}{s.motions:>9}{s.samples:>10}{_mm(s.rms_m):>10}{_mm(s.nominal_rms_m):>16}"
                     f"{'-' if s.r2 is None else format(s.r2, '.6f'):>10}")
    for note in result.notes:
        lines += ["", f"note: {note}"]
    return "\n".join(lines)


def _mm(v: float | None) -> str:
    return "-" if v is None else f"{v * 1e3:.3f}"
