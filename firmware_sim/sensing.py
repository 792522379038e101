"""What RX's sensors read: from the true brightness matrix to the measured one.

Two noise models (world ``[noise] model``):

- ``"firmware"``, the 2013 pipeline: a reading is the median of 3 ADC
  conversions; a conversion is round(ambient + signal + N(0, sigma)) clipped
  to [adc.floor, adc.ceiling]. Per emitter RX keeps 8 readings of every sensor
  (1 baseline taken before the first request, then 7: 2 before, 3 while the
  emitter is on, 2 after); the entry is max - min of the 8. Saturation at the
  ceiling follows by itself.
- ``"gaussian"``: entry = round(lambda + N(0, sigma)) clipped to
  [0, ceiling - ambient], the paper's calibrated noise model.

Matrices here are ``M[i, j]``: row i = RX sensor, column j = TX emitter
(the firmware's ``[emitter][sensor]`` order appears only when printing).
"""

from __future__ import annotations

import numpy as np

from .world import World

__all__ = [
    "NUMBER_OF_RB_MEASUREMENTS", "NUMBER_PRE_MEASUREMENTS", "NUMBER_POST_MEASUREMENTS",
    "NUMBER_ON_MEASUREMENTS", "CONVERSIONS_PER_READING", "BASELINE_NOISE_THRESHOLD",
    "measure_matrix", "sensor_sample", "heard",
]

# 2013 firmware (Range_Algorithms.h)
NUMBER_OF_RB_MEASUREMENTS = 8          # readings per emitter and sensor, baseline included
NUMBER_PRE_MEASUREMENTS = 2            # readings before the emitter turns on
NUMBER_POST_MEASUREMENTS = 2           # readings after it turns off
NUMBER_ON_MEASUREMENTS = NUMBER_OF_RB_MEASUREMENTS - NUMBER_PRE_MEASUREMENTS - NUMBER_POST_MEASUREMENTS - 1
CONVERSIONS_PER_READING = 3            # get_IR_sensor: median of 3 conversions
BASELINE_NOISE_THRESHOLD = 7           # largest entry below this: request not heard


def _readings(world: World, rng: np.random.Generator, level: np.ndarray) -> np.ndarray:
    """Firmware-model readings (counts, float of integers) at light `level` (counts), any shape.

    Each reading is the median of 3 conversions round(level + N(0, sigma))
    clipped to [adc.floor, adc.ceiling].
    """
    adc = world.adc
    conv = rng.normal(0.0, world.noise.sigma, size=(CONVERSIONS_PER_READING,) + level.shape)
    conv += level
    np.rint(conv, out=conv)
    np.clip(conv, adc.floor, adc.ceiling, out=conv)
    x, y, z = conv
    return np.maximum(np.minimum(x, y), np.minimum(np.maximum(x, y), z))


def measure_matrix(world: World, rng: np.random.Generator, truth: np.ndarray | None,
                   baseline: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """One measured brightness matrix M[i, j] (int, counts) and the baseline used.

    truth: noise-free L[i, j] (counts), or None when TX never blasts (the
    request was unheard: RX samples background only). baseline (firmware
    model): the baseline readings [emitter slot, sensor] returned by the first
    try of an rnb_c; None takes new ones (the 2013 firmware takes them once,
    before the first request, and reuses them in the retries). The gaussian
    model has no baseline and returns None for it.
    """
    n = world.platform.n
    if world.noise.model == "gaussian":
        lam = np.zeros((n, n)) if truth is None else truth
        top = np.floor(world.adc.ceiling - world.adc.ambient)
        m = np.clip(np.rint(lam + rng.normal(0.0, world.noise.sigma, size=(n, n))), 0, top)
        return m.astype(np.int16), None
    # firmware pipeline: level[e, k, s] for emitter slot e, reading k, sensor s;
    # reading 0 is the baseline, 1..7 follow the request
    fresh = baseline is None
    level = np.full((n, NUMBER_OF_RB_MEASUREMENTS if fresh else NUMBER_OF_RB_MEASUREMENTS - 1, n),
                    world.adc.ambient)
    if truth is not None:
        first_on = NUMBER_PRE_MEASUREMENTS + (1 if fresh else 0)
        level[:, first_on:first_on + NUMBER_ON_MEASUREMENTS, :] += truth.T[:, None, :]
    r = _readings(world, rng, level)
    if fresh:
        baseline = r[:, 0, :]
        hi, lo = r.max(axis=1), r.min(axis=1)
    else:
        hi = np.maximum(r.max(axis=1), baseline)
        lo = np.minimum(r.min(axis=1), baseline)
    return (hi - lo).T.astype(np.int16), baseline


def sensor_sample(world: World, rng: np.random.Generator) -> np.ndarray:
    """One reading of every sensor with no emitter on (counts, int), shape (n,)."""
    n = world.platform.n
    level = np.full(n, world.adc.ambient)
    if world.noise.model == "firmware":
        return _readings(world, rng, level).astype(np.int16)
    adc = world.adc
    return np.clip(np.rint(level + rng.normal(0.0, world.noise.sigma, size=n)),
                   adc.floor, adc.ceiling).astype(np.int16)


def heard(matrix: np.ndarray) -> bool:
    """The firmware's test of a measurement: largest entry >= 7 (BASELINE_NOISE_THRESHOLD)."""
    return int(matrix.max()) >= BASELINE_NOISE_THRESHOLD
