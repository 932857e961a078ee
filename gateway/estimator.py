"""Per-cylinder rod position/velocity Kalman filter with an innovation (NIS) gate.

Model choice: constant velocity with white-noise acceleration (dim_x = 2: rod_m, rod_m_s).
The rods' accelerations (a few m/s², changing within one valve response) are not
persistent enough to be worth a state: a third (acceleration) state raises velocity
noise at the same manoeuvre tolerance and adds a lag-prone double differentiation.
With the default acceleration spectral density q = 0.2 m²/s³ (equivalent white
acceleration sqrt(q/dt) ≈ 4.5 m/s² per 10 ms cycle) accelerations up to 10 m/s² with
1000 m/s³ jerk pass the gate without a single rejection (benchmarks/bench_estimator.py),
at the price of a velocity noise of ≈ 12 mm/s rms on a 0.06 mm sensor.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from .bounds import Bound

CHI2_1DOF_Q9999 = 15.137
"""Chi-square 1-dof 0.9999 quantile: a healthy sensor is rejected once per 10⁴ frames."""


@dataclass(frozen=True)
class EstimatorConfig:
    """Filter tuning and fault thresholds for one cylinder position sensor (SI units)."""

    measurement_std_m: float = 6.0e-5
    """0.05 mm sensor noise ⊕ 0.1 mm/√12 = 0.029 mm quantisation ≈ 0.058 mm, rounded up."""
    accel_psd_m2_s3: float = 0.2
    """White-noise acceleration spectral density q; see the module docstring."""
    dt_s: float = 0.010
    """Nominal sensor/cycle period."""
    initial_velocity_std_m_s: float = 0.5
    """Velocity uncertainty after reset: the rods' maximum speed."""
    nis_gate: float = CHI2_1DOF_Q9999
    """A measurement whose normalised innovation squared exceeds this is rejected."""
    max_consecutive_rejections: int = 5
    """This many rejections in a row raise the (latched) innovation fault."""
    window_frames: int = 20
    """Length of the sliding window for the second innovation rule."""
    max_rejections_in_window: int = 6
    """This many rejections among the last window_frames also raise it: a noise burst that lets the odd reading
    through the gate never makes five in a row, but it cannot hide from a window."""
    timeout_s: float = 0.050
    """Age of the last accepted measurement beyond which the filter stops extrapolating; always
    safety.Limits.sensor_timeout_s in a gateway (the config sets it, GatewayCore enforces it): one knob."""
    timing_jitter_s: float = 0.003
    """How far a reading's real sampling time may lie from the cycle that uses it (bus and loop jitter): a rod
    moving at v adds (v * jitter)^2 to the measurement variance, so a moving rod on a real bus is not gated out."""

    def __post_init__(self) -> None:
        positive = (self.measurement_std_m, self.accel_psd_m2_s3, self.dt_s,
                    self.initial_velocity_std_m_s, self.nis_gate, self.timeout_s, self.timing_jitter_s)
        if not all(math.isfinite(v) and v > 0.0 for v in positive):
            raise ValueError(f"EstimatorConfig values must be finite and > 0: {self}")
        if self.max_consecutive_rejections < 1:
            raise ValueError("max_consecutive_rejections must be >= 1")
        if not 1 <= self.max_rejections_in_window <= self.window_frames:
            raise ValueError("need 1 <= max_rejections_in_window <= window_frames")


BOUNDS: Mapping[str, Bound] = {
    "measurement_std_m": Bound(1e-5, 1e-3, "0.01..1 mm, a rod sensor's noise: more widens the gate for wrong readings"),
    "accel_psd_m2_s3": Bound(0.01, 5.0, "the rods' acceleration spectrum: more lets a jump pass as motion"),
    "dt_s": Bound(0.5, 2.0, "the sensors' period", per="CylBoomPosition"),
    "initial_velocity_std_m_s": Bound(0.05, 2.0, "about the rods' top speed"),
    "nis_gate": Bound(6.63, 30.0, "χ², 1 dof: 6.63 is the 99 % point (1 % false rejections); above 30 (p < 1e-7) a "
                                  "reading 5.5 σ off passes"),
    "max_consecutive_rejections": Bound(1, 10, "at most 10 rejected readings (100 ms) before the fault"),
    "window_frames": Bound(5, 100, "a window of 50 ms .. 1 s of readings"),
    "max_rejections_in_window": Bound(1, 20, "at most 20 rejections in the window before the fault"),
    "timing_jitter_s": Bound(1e-4, 0.02, "bus and loop jitter: more hides a wrong reading of a moving rod"),
}
"""Hard bounds of the filter's tuning (gateway.bounds); timeout_s is not set here but from safety.sensor_timeout_s."""


@dataclass(frozen=True)
class UpdateResult:
    """Outcome of one measurement: accepted into the state or rejected by the gate."""

    accepted: bool
    nis: float


def column_z(rod_m: float | np.ndarray) -> np.ndarray:
    """Return a scalar measurement as the (1, 1) column filterpy needs (a 1-D z silently corrupts its x)."""
    z = np.asarray(rod_m, dtype=float)
    if z.size != 1:
        raise ValueError(f"one rod position expected, got shape {z.shape}")
    return z.reshape(1, 1)


def transition(dt_s: float) -> np.ndarray:
    """Constant-velocity state transition over dt_s."""
    return np.array([[1.0, dt_s], [0.0, 1.0]])


Vector2 = tuple[float, float]
"""The filter's state as floats: (rod position m, velocity m/s)."""
Matrix2 = tuple[float, float, float, float]
"""A 2x2 matrix as floats, row by row (the covariance, the process noise)."""


def process_noise_entries(dt_s: float, accel_psd_m2_s3: float) -> Matrix2:
    """Discretised continuous white-noise-acceleration covariance over dt_s, row by row."""
    q01 = accel_psd_m2_s3 * (dt_s**2 / 2.0)
    return accel_psd_m2_s3 * (dt_s**3 / 3.0), q01, q01, accel_psd_m2_s3 * dt_s


def process_noise(dt_s: float, accel_psd_m2_s3: float) -> np.ndarray:
    """process_noise_entries as the (2, 2) array filterpy takes."""
    return np.array(process_noise_entries(dt_s, accel_psd_m2_s3)).reshape(2, 2)


def predict_state(x: Vector2, p: Matrix2, dt_s: float, q: Matrix2) -> tuple[Vector2, Matrix2]:
    """filterpy's KalmanFilter.predict for F = transition(dt_s) and Q = q: x = F x, P = F P F' + Q.

    Closed form in floats: predict() took ~7 µs through filterpy's matrix products, well under 1 µs this way.
    """
    x0, x1 = x
    p00, p01, p10, p11 = p
    f00 = p00 + dt_s * p10
    f01 = p01 + dt_s * p11
    return (x0 + dt_s * x1, x1), (f00 + f01 * dt_s + q[0], f01 + q[1], p10 + p11 * dt_s + q[2], p11 + q[3])


def update_state(x: Vector2, p: Matrix2, z_m: float, r_m2: float) -> tuple[Vector2, Matrix2]:
    """filterpy's KalmanFilter.update for H = [1, 0] and R = [[r_m2]].

    Closed form in floats, with filterpy's Joseph form P = (I - KH) P (I - KH)' + K R K' (stable for any
    gain); update() took ~22 µs through filterpy (with its bookkeeping copies), about 1 µs this way.
    """
    x0, x1 = x
    p00, p01, p10, p11 = p
    s = p00 + r_m2
    k0 = p00 / s
    k1 = p10 / s
    y = z_m - x0
    a = 1.0 - k0
    a00, a01 = a * p00, a * p01
    a10, a11 = p10 - k1 * p00, p11 - k1 * p01
    return (x0 + k0 * y, x1 + k1 * y), (a00 * a + k0 * r_m2 * k0, a01 - a00 * k1 + k0 * r_m2 * k1,
                                        a10 * a + k1 * r_m2 * k0, a11 - a10 * k1 + k1 * r_m2 * k1)


def _as_arrays(x: Vector2, p: Matrix2) -> tuple[np.ndarray, np.ndarray]:
    """The state as filterpy holds it: x (2, 1), P (2, 2)."""
    return np.array(x).reshape(2, 1), np.array(p).reshape(2, 2)


def predict_2state(x: np.ndarray, P: np.ndarray, dt_s: float, q: Matrix2) -> None:
    """predict_state in place on x (2, 1) and P (2, 2), as filterpy's predict works (the tests compare them)."""
    x[:], P[:] = _as_arrays(*predict_state(tuple(x.ravel().tolist()), tuple(P.ravel().tolist()), dt_s, q))


def update_2state(x: np.ndarray, P: np.ndarray, z_m: float, r_m2: float) -> None:
    """update_state in place on x (2, 1) and P (2, 2), as filterpy's update works."""
    x[:], P[:] = _as_arrays(*update_state(tuple(x.ravel().tolist()), tuple(P.ravel().tolist()), z_m, r_m2))


class CylinderEstimator:
    """Kalman filter of one rod's position and velocity with NIS gating and fault latching.

    The state and covariance are floats, advanced by the closed forms above (x and P give them as filterpy's
    arrays); the tests prove every step equal to filterpy's KalmanFilter with F = transition(dt),
    Q = process_noise(dt) and H = [1, 0], R = the gated measurement variance (the way codec.RawLayout is
    proven equal to cantools).
    """

    def __init__(self, config: EstimatorConfig = EstimatorConfig()) -> None:
        self.config = config
        self._x: Vector2 = (0.0, 0.0)
        """State: rod position (m) and velocity (m/s)."""
        self._p: Matrix2 = (1.0, 0.0, 0.0, 1.0)
        """State covariance, row by row."""
        self.last_r_m2 = config.measurement_std_m**2
        """Measurement variance of the last accepted update (the noise plus the timing-jitter term)."""
        self._r0 = config.measurement_std_m**2
        self._since_accept_s = 0.0
        self._model_dt_s = config.dt_s
        self._q = process_noise_entries(config.dt_s, config.accel_psd_m2_s3)
        self._initialised = False
        self._rejections = 0
        self._recent: deque[bool] = deque(maxlen=config.window_frames)
        self._fault = False
        self._last_accepted_s: float | None = None

    def reset(self, rod_m: float, now_s: float) -> None:
        """(Re-)initialise at a measured position, at rest, clearing rejections and the fault."""
        if not (math.isfinite(rod_m) and math.isfinite(now_s)):
            raise ValueError("reset needs a finite rod position and time")
        self._x = (float(rod_m), 0.0)
        self._p = (self.config.measurement_std_m**2, 0.0, 0.0, self.config.initial_velocity_std_m_s**2)
        self._initialised = True
        self._rejections = 0
        self._recent.clear()
        self._since_accept_s = 0.0
        self._fault = False
        self._last_accepted_s = now_s

    def predict(self, dt_s: float) -> None:
        """Propagate the state by dt_s; call once per cycle, also when the frame is missing."""
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")
        if not self._initialised or dt_s == 0.0:
            return
        self._since_accept_s += dt_s
        if self._fault or self._since_accept_s > self.config.timeout_s:
            self._x = (self._x[0], 0.0)
            return
        if dt_s != self._model_dt_s:
            self._model_dt_s = dt_s
            self._q = process_noise_entries(dt_s, self.config.accel_psd_m2_s3)
        self._x, self._p = predict_state(self._x, self._p, dt_s, self._q)

    def update(self, rod_m: float | np.ndarray, now_s: float) -> UpdateResult:
        """Gate a measurement on its NIS; only an accepted one touches the state."""
        z_m = float(rod_m) if isinstance(rod_m, float) else float(column_z(rod_m)[0, 0])
        if not self._initialised:
            if math.isfinite(z_m) and math.isfinite(now_s):
                self.reset(z_m, now_s)
                return UpdateResult(True, 0.0)
            return self._reject(math.inf)
        x0, x1 = self._x
        y = z_m - x0
        jitter_m = x1 * self.config.timing_jitter_s
        r = self._r0 + jitter_m * jitter_m
        nis = y * y / (self._p[0] + r)
        if self._fault or not math.isfinite(nis) or nis > self.config.nis_gate:
            return self._reject(nis if math.isfinite(nis) else math.inf)
        self.last_r_m2 = r
        self._x, self._p = update_state(self._x, self._p, z_m, r)
        self._rejections = 0
        self._recent.append(False)
        self._since_accept_s = 0.0
        self._last_accepted_s = now_s
        return UpdateResult(True, float(nis))

    def _reject(self, nis: float) -> UpdateResult:
        """Count a rejection and latch the innovation fault at the threshold."""
        self._rejections += 1
        self._recent.append(True)
        if (self._rejections >= self.config.max_consecutive_rejections
                or sum(self._recent) >= self.config.max_rejections_in_window):
            self._fault = True
        return UpdateResult(False, float(nis))

    @property
    def initialised(self) -> bool:
        """True once a first measurement (or reset) has set the state."""
        return self._initialised

    @property
    def x(self) -> np.ndarray:
        """State (2, 1): rod position (m) and velocity (m/s), a copy as filterpy holds it."""
        return np.array(self._x).reshape(2, 1)

    @property
    def P(self) -> np.ndarray:
        """State covariance (2, 2), a copy."""
        return np.array(self._p).reshape(2, 2)

    @property
    def rod_m(self) -> float:
        """Estimated rod position (m); NaN before initialisation."""
        return self._x[0] if self._initialised else math.nan

    @property
    def velocity_m_s(self) -> float:
        """Estimated rod velocity (m/s); NaN before initialisation."""
        return self._x[1] if self._initialised else math.nan

    @property
    def position_std_m(self) -> float:
        """One-sigma position uncertainty (m) of the current estimate."""
        return math.sqrt(self._p[0]) if self._initialised else math.inf

    @property
    def consecutive_rejections(self) -> int:
        """Measurements rejected in a row since the last accepted one (or reset)."""
        return self._rejections

    @property
    def innovation_fault(self) -> bool:
        """Latched after max_consecutive_rejections; cleared only by reset()."""
        return self._fault

    def age_s(self, now_s: float) -> float | None:
        """Time since the last accepted measurement; None if there never was one."""
        return None if self._last_accepted_s is None else now_s - self._last_accepted_s

    def timed_out(self, now_s: float) -> bool:
        """True if no measurement was accepted within timeout_s (or ever)."""
        age = self.age_s(now_s)
        return age is None or not age <= self.config.timeout_s
