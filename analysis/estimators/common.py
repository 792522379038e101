"""What every estimator returns, and the checks that make degenerate input a flag, not a crash."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from analysis.errors import InputError
from droplet_firmware.range_algorithms import Undefined


class Flag(IntEnum):
    """Why an estimate is NaN (OK: it is not)."""

    OK = 0
    NOT_FINITE = 1     # a NaN or infinite entry (named so that pandas does not read it as NaN)
    NEGATIVE = 2       # a negative entry
    NO_SIGNAL = 3      # every entry zero
    SATURATED = 4      # every entry at the ADC ceiling
    OUT_OF_MODEL = 5   # no distance of the amplitude model explains the intensity
    NO_CONVERGENCE = 6  # an iterative estimator did not converge
    OUT_OF_RANGE = 7   # an entry above what the ADC can report (the models' ceiling)
    # firmware-2013: the C source has no defined result (the range is NaN, the angles kept)
    UNDEFINED_UNINITIALISED = int(Undefined.UNINITIALISED)  # an index or amplitude never set
    UNDEFINED_NAN_ABS = int(Undefined.NAN_ABS)  # a NaN angle through the integer abs()


FLAG_NAMES = {f.value: f.name.lower() for f in Flag}

#: The largest entry a result line can carry (one byte, counts): the ceiling of a table of
#: reported matrices when the models give none (their unclipped intensities may exceed it).
REPORTABLE_MAX = 255.0


def above_ceiling(flat: np.ndarray, ceiling: float) -> np.ndarray:
    """Per row of ``flat`` (..., k): whether an entry exceeds ``ceiling`` (counts), which no
    ADC reading can give. Non-finite entries are not counted here (they are NOT_FINITE)."""
    with np.errstate(invalid="ignore"):
        return (np.where(np.isfinite(flat), flat, 0.0) > ceiling).any(axis=-1)


@dataclass
class Estimate:
    """Per matrix: range (cm), bearing theta and heading phi (rad, (-pi, pi]), the (sensor,
    emitter) pair the range came from (-1 if none), and a Flag code."""

    range_cm: np.ndarray
    bearing: np.ndarray
    heading: np.ndarray
    pair_sensor: np.ndarray
    pair_emitter: np.ndarray
    flag: np.ndarray

    @property
    def flag_names(self) -> np.ndarray:
        return np.vectorize(FLAG_NAMES.get, otypes=[object])(self.flag)


def as_matrices(L, n: int) -> np.ndarray:
    """Check and return L as float (..., n, n)."""
    L = np.asarray(L, dtype=float)
    if L.ndim < 2 or L.shape[-2:] != (n, n):
        raise InputError(f"brightness matrices must have shape (..., {n}, {n}), got {L.shape}")
    return L


def screen(L: np.ndarray, adc_ceiling=None) -> np.ndarray:
    """Flag codes (batch shape) for degenerate matrices; Flag.OK where usable. With a ceiling
    (counts), a matrix with an entry above it is OUT_OF_RANGE.

    Whole-batch checks first, so a clean batch costs one pass and a row-sum.
    """
    flat = L.reshape(L.shape[:-2] + (L.shape[-2] * L.shape[-1],))
    flag = np.full(flat.shape[:-1], Flag.OK, dtype=np.int8)
    with np.errstate(invalid="ignore", over="ignore"):
        total = np.einsum("...k->...", flat)
        if not np.isfinite(total).all():
            finite = np.isfinite(flat).all(axis=-1)
            flag[~finite] = Flag.NOT_FINITE
            flat = np.where(np.isfinite(flat), flat, 0.0)
        if flat.size and flat.min() < 0:
            flag[(flag == Flag.OK) & (flat < 0).any(axis=-1)] = Flag.NEGATIVE
        # with no negative entry, "every entry zero" is "the total is zero"
        flag[(flag == Flag.OK) & (np.einsum("...k->...", flat) <= 0)] = Flag.NO_SIGNAL
        if adc_ceiling is not None and flat.size and flat.max() >= adc_ceiling:
            flag[(flag == Flag.OK) & (flat.min(axis=-1) >= adc_ceiling)] = Flag.SATURATED
            flag[(flag == Flag.OK) & above_ceiling(flat, adc_ceiling)] = Flag.OUT_OF_RANGE
    return flag


def finite_or_zero(L: np.ndarray, flag: np.ndarray) -> np.ndarray:
    """L with non-finite entries replaced by 0 (a copy only when there are any)."""
    if np.any(flag == Flag.NOT_FINITE):
        return np.where(np.isfinite(L), L, 0.0)
    return L


def powers_for(power, batch_shape) -> np.ndarray:
    """The emitter power byte of each matrix, broadcast to the batch shape."""
    p = np.asarray(power)
    if not np.issubdtype(p.dtype, np.number) or np.any(~np.isfinite(p.astype(float))):
        raise InputError("emitter power must be numeric")
    return np.broadcast_to(p.astype(int), batch_shape)


def by_power(func, values: np.ndarray, power: np.ndarray) -> np.ndarray:
    """Apply ``func(values, p)`` per distinct power byte p (one call when all rows share it)."""
    first = power.flat[0] if power.size else 255
    if power.size == 0 or (power == first).all():
        return np.asarray(func(values, int(first)), dtype=float)
    out = np.full(values.shape, np.nan)
    for p in np.unique(power):
        sel = power == p
        out[sel] = func(values[sel], int(p))
    return out


def finish(R, theta, phi, pi_, pj, flag) -> Estimate:
    """NaN out every flagged estimate, and flag every NaN one."""
    bad_value = ~(np.isfinite(R) & np.isfinite(theta) & np.isfinite(phi))
    flag = np.where((flag == Flag.OK) & bad_value, Flag.OUT_OF_MODEL, flag).astype(np.int8)
    bad = flag != Flag.OK
    nan = np.float64("nan")
    return Estimate(np.where(bad, nan, R), np.where(bad, nan, theta), np.where(bad, nan, phi),
                    np.where(bad, -1, pi_), np.where(bad, -1, pj), flag)
