"""Cylinder position sensors: rod extension plus Gaussian noise, a 4-bit rolling counter, CRC-sealed frames.

The codec quantises to the DBC resolution (0.05 mm) and seals the frame; noise comes from a numpy Generator
the caller seeds, so a run is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from gateway.codec import COUNTER_MODULO, Frame, GatewayDatabase, SensorStatus

NOISE_STD_M = 0.03e-3
ROD_MAX_M = 1.5
"""Largest rod extension the DBC signal carries (1500 mm): readings are clipped into 0..this."""


@dataclass(frozen=True)
class SensorConfig:
    """Sensor noise and the status they report (the period is the node's, from the DBC)."""

    noise_std_m: float = NOISE_STD_M
    status: SensorStatus = SensorStatus.OK


@dataclass(frozen=True)
class SensorState:
    """The three sensors' rolling counters (the value the next frame carries)."""

    counters: tuple[int, int, int] = (0, 0, 0)


def readings_m(config: SensorConfig, extension_m: tuple[float, float, float],
               rng: np.random.Generator) -> tuple[float, float, float]:
    """Noisy readings of the three rods, clipped into the range the frame can carry."""
    noise = rng.normal(0.0, config.noise_std_m, 3) if config.noise_std_m > 0.0 else np.zeros(3)
    return tuple(min(max(float(x + n), 0.0), ROD_MAX_M) for x, n in zip(extension_m, noise))  # type: ignore


def sample(db: GatewayDatabase, config: SensorConfig, state: SensorState,
           extension_m: tuple[float, float, float], rng: np.random.Generator) -> tuple[SensorState, list[Frame]]:
    """One sensor period: boom, arm and stand frames for the rods, counters advanced (mod 16)."""
    values = readings_m(config, extension_m, rng)
    frames = [db.encode_sensor(i, v, config.status, c) for i, (v, c) in enumerate(zip(values, state.counters))]
    return replace(state, counters=tuple((c + 1) % COUNTER_MODULO for c in state.counters)), frames  # type: ignore
