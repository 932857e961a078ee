"""Motion laws of the CGD along a straight path: steady (constant V_A), trapezoidal, and jerk-limited S-curve.

The paper evaluates the steady phase only and names the transient phases as future work; a profile here is
a chain of segments of constant jerk, so position, velocity, acceleration and jerk are exact polynomials
(no numerical integration), which the rate blocks differentiate further analytically.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import WorkspaceError

PROFILES = ("steady", "trapezoid", "scurve")


@dataclass(frozen=True)
class Profile:
    """Path coordinate s(t) as segments of constant jerk: rows (t_start, s0, v0, a0, jerk)."""

    name: str
    segments: np.ndarray
    duration_s: float

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Path position, speed, acceleration and jerk at times t (clamped to [0, duration])."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration_s)
        i = np.searchsorted(self.segments[:, 0], t, side="right") - 1
        i = np.clip(i, 0, len(self.segments) - 1)
        t0, s0, v0, a0, j = (self.segments[i, k] for k in range(5))
        u = t - t0
        s = s0 + v0 * u + a0 * u * u / 2.0 + j * u**3 / 6.0
        v = v0 + a0 * u + j * u * u / 2.0
        a = a0 + j * u
        return s, v, a, j

    def time_at(self, distance_m: float) -> float:
        """When the path coordinate first reaches distance_m (bisection: s(t) never decreases on a profile)."""
        lo, hi = 0.0, self.duration_s
        if distance_m <= 0.0:
            return 0.0
        if distance_m >= float(self.sample(hi)[0]):
            return hi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if float(self.sample(mid)[0]) >= distance_m:
                hi = mid
            else:
                lo = mid
        return hi


def _chain(name: str, v_start: float, pieces: list[tuple[float, float, float]]) -> Profile:
    """Build a Profile from (duration, a0, jerk) pieces, carrying s and v across the joins exactly."""
    rows = []
    t = s = 0.0
    v = v_start
    for dur, a0, j in pieces:
        if dur <= 0.0:
            continue
        rows.append((t, s, v, a0, j))
        s += v * dur + a0 * dur * dur / 2.0 + j * dur**3 / 6.0
        v += a0 * dur + j * dur * dur / 2.0
        t += dur
    return Profile(name, np.array(rows, dtype=float), t)


def _positive(value: float, what: str) -> float:
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{what} must be a positive number, got {value}")
    return value


def steady(distance_m: float, speed_m_s: float) -> Profile:
    """The paper's steady phase: V_A constant over the whole path (starts and stops as steps)."""
    _positive(distance_m, "distance")
    _positive(speed_m_s, "speed")
    return _chain("steady", speed_m_s, [(distance_m / speed_m_s, 0.0, 0.0)])


def trapezoid(distance_m: float, speed_m_s: float, accel_m_s2: float) -> Profile:
    """Constant acceleration to V, cruise, constant deceleration to rest; a triangle if V is not reached."""
    _positive(distance_m, "distance")
    _positive(speed_m_s, "speed")
    _positive(accel_m_s2, "acceleration")
    v = min(speed_m_s, math.sqrt(accel_m_s2 * distance_m))
    ta = v / accel_m_s2
    cruise = (distance_m - v * ta) / v
    return _chain("trapezoid", 0.0, [(ta, accel_m_s2, 0.0), (cruise, 0.0, 0.0), (ta, -accel_m_s2, 0.0)])


def _scurve_ramp(v: float, accel: float, jerk: float) -> tuple[float, float]:
    """Peak acceleration and duration of a jerk-limited ramp from rest to v."""
    if v * jerk >= accel * accel:
        return accel, v / accel + accel / jerk
    peak = math.sqrt(v * jerk)
    return peak, 2.0 * peak / jerk


def stop_from(speed_m_s: float, decel_m_s2: float, jerk_m_s3: float) -> tuple[float, float]:
    """Time (s) and distance (m) of a jerk-limited stop from speed_m_s: the controlled stop's stated figures."""
    _positive(speed_m_s, "speed")
    duration = _scurve_ramp(speed_m_s, _positive(decel_m_s2, "deceleration"), _positive(jerk_m_s3, "jerk"))[1]
    return duration, speed_m_s * duration / 2.0


def scurve(distance_m: float, speed_m_s: float, accel_m_s2: float, jerk_m_s3: float,
           decel_m_s2: float | None = None) -> Profile:
    """Seven-segment jerk-limited profile; the cruise speed drops below V if the path is too short for it.

    decel_m_s2 (default: accel_m_s2) sets a different peak deceleration for the stop, as when a controller
    plans a gentler braking toward a limit than its start.
    """
    _positive(distance_m, "distance")
    _positive(speed_m_s, "speed")
    _positive(accel_m_s2, "acceleration")
    _positive(jerk_m_s3, "jerk")
    decel = accel_m_s2 if decel_m_s2 is None else _positive(decel_m_s2, "deceleration")

    def ramps_distance(v: float) -> float:
        return v * (_scurve_ramp(v, accel_m_s2, jerk_m_s3)[1] + _scurve_ramp(v, decel, jerk_m_s3)[1]) / 2.0

    v = speed_m_s
    if ramps_distance(v) > distance_m:
        lo, hi = 0.0, v
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            if ramps_distance(mid) > distance_m:
                hi = mid
            else:
                lo = mid
        v = lo
    pieces = []
    for sign, limit in ((1.0, accel_m_s2), (-1.0, decel)):
        peak, ramp = _scurve_ramp(v, limit, jerk_m_s3)
        tj = peak / jerk_m_s3
        a = sign * peak
        j = sign * jerk_m_s3
        pieces.append([(tj, 0.0, j), (ramp - 2.0 * tj, a, 0.0), (tj, a, -j)])
    cruise = (distance_m - ramps_distance(v)) / v
    return _chain("scurve", 0.0, pieces[0] + [(cruise, 0.0, 0.0)] + pieces[1])


def make_profile(name: str, distance_m: float, speed_m_s: float, accel_m_s2: float | None = None,
                 jerk_m_s3: float | None = None) -> Profile:
    """Profile by name ('steady', 'trapezoid', 'scurve'); the transient ones need their accel (and jerk)."""
    if name == "steady":
        return steady(distance_m, speed_m_s)
    if name == "trapezoid":
        if accel_m_s2 is None:
            raise ValueError("the trapezoid profile needs an acceleration")
        return trapezoid(distance_m, speed_m_s, accel_m_s2)
    if name == "scurve":
        if accel_m_s2 is None or jerk_m_s3 is None:
            raise ValueError("the scurve profile needs an acceleration and a jerk")
        return scurve(distance_m, speed_m_s, accel_m_s2, jerk_m_s3)
    raise ValueError(f"unknown profile {name!r}; choose one of {', '.join(PROFILES)}")


@dataclass(frozen=True)
class StraightPath:
    """A straight CGD path from start to end (metres, base frame)."""

    start: tuple[float, float]
    end: tuple[float, float]

    @property
    def length_m(self) -> float:
        return math.hypot(self.end[0] - self.start[0], self.end[1] - self.start[1])

    @property
    def direction(self) -> tuple[float, float]:
        n = self.length_m
        if n <= 0.0:
            raise WorkspaceError("the path's start and end coincide")
        return ((self.end[0] - self.start[0]) / n, (self.end[1] - self.start[1]) / n)

    def sample(self, profile: Profile, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """CGD position, velocity, acceleration and jerk components (x, y, vx, vy, ax, ay, jx, jy) at times t."""
        ux, uy = self.direction
        s, v, a, j = profile.sample(t)
        j = np.broadcast_to(j, s.shape)
        return (self.start[0] + ux * s, self.start[1] + uy * s, ux * v, uy * v, ux * a, uy * a, ux * j, uy * j)


def sample_times(duration_s: float, samples: int | None = None, dt_s: float | None = None) -> np.ndarray:
    """Evenly spaced times over [0, duration]: a count of samples or a step (default 1001 samples)."""
    if samples is not None and dt_s is not None:
        raise ValueError("give a number of samples or a time step, not both")
    _positive(duration_s, "duration")
    if dt_s is not None:
        _positive(dt_s, "time step")
        n = int(math.floor(duration_s / dt_s + 1e-9)) + 1
        return np.arange(n) * dt_s
    n = 1001 if samples is None else samples
    if n < 2:
        raise ValueError(f"need at least 2 samples, got {n}")
    return np.linspace(0.0, duration_s, n)
