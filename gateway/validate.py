"""`gateway validate`: a log's recorded valve commands replayed through the twin, predicted vs measured rods and CGD.

The paper's "experimental validation using measured CGD trajectories, cylinder rod displacements and operator
control actions": the spools the machine was given (the operator's commands as the gateway turned them into
setpoints, or a logger's of any controller) go through the twin's hydraulic model (gateway.twinmodel: the machine
file's, and a calibration's when one is given), and the rod positions it predicts are compared with the
sensors'; the CGD path follows from both through the kinematic layer's forward map. Each motion is predicted from
where the sensors had the rod at rest before it (the twin never sees the sensors during the motion), or, with
free_run, the whole log from its first reading. Pure over arrays; write_plot is the edge.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .actuators import NAMES
from .calibration import Calibration
from .kinematics.cylinders import joint_angles_from_lengths
from .kinematics.geometry import Machine
from .kinematics.inverse import forward
from .recording import Recording
from . import twinmodel as tm


@dataclass(frozen=True)
class ModelError:
    """One model's prediction errors (m): per cylinder over its motions, and the CGD's while anything moves."""

    model: str
    rod_rms_m: tuple[float | None, ...]
    rod_max_m: tuple[float | None, ...]
    cgd_rms_m: float | None
    cgd_max_m: float | None
    rod_pred_m: np.ndarray
    """(N, 3) predicted rods (the reading where the rod is at rest: the twin predicts no motion there)."""
    cgd_pred_m: np.ndarray
    """(N, 2) the predicted CGD (x, y)."""


@dataclass(frozen=True)
class Validation:
    """The comparison: the measured rods and CGD, and each model's errors."""

    source: str
    free_run: bool
    t_s: np.ndarray
    rod_m: np.ndarray
    """(N, 3) the readings, forward-filled between frames."""
    moving: np.ndarray
    """(N, 3) rows inside a motion of each section (where its errors count)."""
    cgd_m: np.ndarray
    """(N, 2) the measured CGD (x, y) from the readings."""
    models: tuple[ModelError, ...]
    motions: int

    def as_dict(self) -> dict[str, Any]:
        """JSON form (no arrays)."""
        return {"log": self.source, "free_run": self.free_run, "motions": self.motions,
                "samples": int(self.moving.any(axis=1).sum()),
                "models": {m.model: {"rod_rms_m": dict(zip(NAMES, m.rod_rms_m)), "rod_max_m": dict(zip(NAMES, m.rod_max_m)),
                                     "cgd_rms_m": m.cgd_rms_m, "cgd_max_m": m.cgd_max_m} for m in self.models}}


def _cgd(machine: Machine, rods: np.ndarray) -> np.ndarray:
    """(N, 2) CGD (x, y) for rod extensions (N, 3): lengths -> joint angles -> forward map."""
    lengths = tuple(rods[:, i] + c.retracted_m for i, c in enumerate(machine.cylinders))
    theta1, theta2, _, _ = joint_angles_from_lengths(machine, lengths)
    _, _, ax, ay = forward(machine, theta1, theta2)
    return np.stack([np.asarray(ax, dtype=float), np.asarray(ay, dtype=float)], axis=1)


def _stats(err: np.ndarray) -> tuple[float | None, float | None]:
    e = err[np.isfinite(err)]
    if e.size == 0:
        return None, None
    return float(np.sqrt(np.mean(e * e))), float(np.max(np.abs(e)))


def validate(machine: Machine, rec: Recording, calibration: Calibration | None = None, *, free_run: bool = False,
             lag_s: float = 0.060) -> Validation:
    """Predict the log's rods with the nominal model (and the calibrated one) and measure the errors."""
    segs = tm.segments(rec)
    filled = fill_readings(rec.reading_m)
    n, m = rec.reading_m.shape
    moving = np.zeros((n, m), dtype=bool)
    if free_run:
        moving[:] = ~np.isnan(filled)
    else:
        for s in segs:
            moving[s.start:s.end, s.section] = True
    models = [("nominal", tm.nominal_params(machine, lag_s))]
    if calibration is not None:
        models.append(("calibrated", tm.calibrated_params(machine, calibration, lag_s)))
    cgd = _cgd(machine, filled)
    any_moving = moving.any(axis=1)
    out = []
    for name, p in models:
        pred = tm.free_run(machine, rec, p) if free_run else tm.predict_positions(machine, rec, p, segs)
        pred = np.where(moving & np.isfinite(pred), pred, filled)
        err = np.where(moving & ~np.isnan(rec.reading_m), pred - rec.reading_m, np.nan)
        rods = [_stats(err[:, i]) for i in range(m)]
        cgd_pred = _cgd(machine, pred)
        cgd_err = np.where(any_moving, np.hypot(*(cgd_pred - cgd).T), np.nan)
        c_rms, c_max = _stats(cgd_err)
        out.append(ModelError(name, tuple(r[0] for r in rods), tuple(r[1] for r in rods), c_rms, c_max, pred,
                              cgd_pred))
    return Validation(rec.source, free_run, rec.t_s, filled, moving, cgd, tuple(out), len(segs))


def fill_readings(reading: np.ndarray) -> np.ndarray:
    """Readings forward-filled between frames (backward before the first)."""
    out = reading.copy()
    for i in range(out.shape[1]):
        col = out[:, i]
        ok = np.flatnonzero(~np.isnan(col))
        if ok.size == 0:
            continue
        idx = np.maximum.accumulate(np.where(np.isnan(col), 0, np.arange(col.size)))
        idx[:ok[0]] = ok[0]
        out[:, i] = col[idx]
    return out


def format_result(v: Validation) -> str:
    """The error table: per model, RMS and max per cylinder and for the CGD (mm)."""
    def mm(x: float | None) -> str:
        return "-" if x is None else f"{x * 1e3:.2f}"

    mode = "free run from the first reading" if v.free_run else "each motion from the rod's rest before it"
    lines = [f"log             {v.source}", f"prediction      {mode} ({v.motions} motions)", "",
             f"{'model':<12}" + "".join(f"{n + ' RMS':>11}{n + ' max':>11}" for n in NAMES)
             + f"{'CGD RMS':>11}{'CGD max':>11}   (mm)"]
    for m in v.models:
        lines.append(f"{m.model:<12}" + "".join(f"{mm(r):>11}{mm(x):>11}" for r, x in zip(m.rod_rms_m, m.rod_max_m))
                     + f"{mm(m.cgd_rms_m):>11}{mm(m.cgd_max_m):>11}")
    return "\n".join(lines)


def write_plot(v: Validation, path: str | Path) -> None:
    """PNG: measured vs predicted rods, the rod errors over time, the CGD path, the CGD error over time."""
    from .errors import require_plotting

    require_plotting("gateway validate --plot")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11.0, 10.0), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2)
    ax_rod, ax_path, ax_err, ax_cgd = axes[0, 0], axes[0, 1], axes[1, 0], axes[1, 1]
    t = v.t_s - v.t_s[0]
    colours = ("tab:green", "tab:blue", "tab:gray")
    styles = {"nominal": ":", "calibrated": "--"}
    for i, (name, c) in enumerate(zip(NAMES, colours)):
        ax_rod.plot(t, v.rod_m[:, i] * 1e3, color=c, linewidth=1.2, label=f"{name} measured")
        for m in v.models:
            ax_rod.plot(t, m.rod_pred_m[:, i] * 1e3, styles.get(m.model, "-"), color=c, linewidth=0.9,
                        label=f"{name} {m.model}")
            err = np.where(v.moving[:, i], m.rod_pred_m[:, i] - v.rod_m[:, i], np.nan)
            ax_err.plot(t, err * 1e3, styles.get(m.model, "-"), color=c, linewidth=0.8,
                        label=f"{name} {m.model} (RMS {(m.rod_rms_m[i] or 0) * 1e3:.2f} mm)")
    ax_path.plot(v.cgd_m[:, 0], v.cgd_m[:, 1], color="k", linewidth=1.2, label="measured (sensors)")
    for m in v.models:
        ax_path.plot(m.cgd_pred_m[:, 0], m.cgd_pred_m[:, 1], styles.get(m.model, "-"), linewidth=1.0,
                     label=f"{m.model} twin")
        err = np.where(v.moving.any(axis=1), np.hypot(*(m.cgd_pred_m - v.cgd_m).T), np.nan)
        ax_cgd.plot(t, err * 1e3, styles.get(m.model, "-"), linewidth=0.9,
                    label=f"{m.model} (RMS {(m.cgd_rms_m or 0) * 1e3:.2f} mm, max {(m.cgd_max_m or 0) * 1e3:.1f} mm)")
    ax_rod.set_ylabel("rod extension, mm")
    ax_err.set_ylabel("predicted - measured rod, mm")
    ax_path.set_xlabel("CGD reach x, m")
    ax_path.set_ylabel("CGD height y, m")
    ax_cgd.set_ylabel("CGD position error, mm")
    for ax in (ax_rod, ax_err, ax_cgd):
        ax.set_xlabel("time, s")
    for ax in (ax_rod, ax_path, ax_err, ax_cgd):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle(f"gateway validate {Path(v.source).name}: the twin replaying the recorded valve commands "
                 f"({'free run' if v.free_run else 'each motion from rest'})", fontsize=10)
    fig.savefig(path, format="png", dpi=100)
