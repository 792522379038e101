"""The observation model: the distribution of a reported matrix entry given the noise-free
intensity lambda (counts).

Two members behind one interface (`ObservationModel`):

- `Gaussian`: the paper's calibrated entry model, entry = lambda + N(0, sd^2) with
  sd = sqrt(sigma^2 + shot * lambda) (the ADC ceiling and the floor, when the models have
  them, censor it: `ModelSet.adc_ceiling`).
- `FirmwareStatistic`: what the 2013 Droplet firmware reports (cu-droplet 264557f,
  ``Range_Algorithms.c`` and ``IR_sensor.c``). A *conversion* is the ADC's rounded sample of
  ambient + signal + N(0, sigma^2), held in [floor, ceiling]; a *reading* is the median of 3
  conversions (``get_IR_sensor``); per emitter the receiver keeps 8 readings of each sensor
  (``bright_meas[e][s][0..7]``): one baseline taken before the request
  (``get_baseline_readings``), then 2 before the emitter turns on, 3 while it is on, 2 after
  (``get_IR_range_readings``, timed against ``IR_range_blast``); the entry is max - min of the
  8 (``pack_measurements_into_matrix``). The signal is lambda during the on-readings, 0 else.

The readings of one entry are independent, and max - min does not depend on their order, so the
distribution depends on the counts only: n_off = baseline + pre + post readings at the ambient
level and n_on readings at ambient + lambda. Its pmf is exact (no Monte Carlo): a conversion's
cdf at integer k is Phi((k + 1/2 - m) / sigma) below the ceiling, a median of 3's is
3 F^2 - 2 F^3, and with G(l, u) = P(every reading in [l, u]) (a product over the readings),

    P(entry <= d) = sum_l [G(l, l + d) - G(l + 1, l + d)]          (l runs over the minimum).

The mean, sd, their slopes d/d lambda and the Fisher information about lambda are tabulated
once per parameter set on a lambda grid (exact there; cubic Hermite in between, whose slope is
the derivative of the interpolated value), so `moments` costs a few array operations.

Units: counts throughout; lambda below 0 is treated as 0 (no light is no light).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import lru_cache
from typing import ClassVar, NamedTuple

import numpy as np
from scipy.special import comb, ndtr

from analysis.errors import InputError

__all__ = ["EntryMoments", "ObservationModel", "Gaussian", "FirmwareStatistic",
           "OBSERVATION_MODELS", "observation_from_dict"]


class EntryMoments(NamedTuple):
    """Moments of a reported entry at noise-free intensity lam (arrays shaped like lam, counts):
    mean, d mean / d lam, sd, d sd / d lam."""

    mean: np.ndarray
    mean_slope: np.ndarray
    sd: np.ndarray
    sd_slope: np.ndarray


class ObservationModel:
    """Base of the observation models: a frozen dataclass of named parameters.

    ``name`` is the model's key in the models file; ``censors_itself`` says whether the
    distribution already includes the ADC's ceiling and floor (then an estimator must not
    censor its entries again at ``ModelSet.adc_ceiling``).
    """

    name: ClassVar[str]
    censors_itself: ClassVar[bool] = False

    def moments(self, lam) -> EntryMoments:
        raise NotImplementedError

    def mean(self, lam) -> np.ndarray:
        """Mean of a reported entry (counts) at noise-free intensity lam."""
        return self.moments(lam).mean

    def sd(self, lam) -> np.ndarray:
        """Standard deviation of a reported entry (counts) at noise-free intensity lam."""
        return self.moments(lam).sd

    def __call__(self, lam) -> np.ndarray:
        """The sd (counts): the observation model as a noise-sigma function of lam."""
        return self.sd(lam)

    def intensity(self, reading) -> np.ndarray:
        """The noise-free intensity lam (counts) whose mean reading is ``reading``: the mean
        inverted (0 at or below the mean at no light; the saturation's intensity above the
        largest mean)."""
        raise NotImplementedError

    def information(self, lam) -> np.ndarray:
        """Fisher information (1/counts^2) of one entry about lam."""
        raise NotImplementedError

    @property
    def params(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def to_dict(self) -> dict:
        """``{"model": name, <parameters>}``, the models file's ``"observation"`` table."""
        return {"model": self.name, **self.params}


def _lam(lam) -> np.ndarray:
    return np.clip(np.asarray(lam, dtype=float), 0.0, None)


# --- the paper's Gaussian entry ---------------------------------------------------------------

@dataclass(frozen=True)
class Gaussian(ObservationModel):
    """entry = lam + N(0, sd^2), sd = sqrt(sigma^2 + shot * lam) (counts; shot in counts^2 per
    count, 0 for constant noise)."""

    sigma: float = 2.0
    shot: float = 0.0
    name: ClassVar[str] = "gaussian"

    @property
    def kind(self) -> str:
        """"constant" or "shot": the legacy ``"noise"`` table's model name."""
        return "constant" if self.shot == 0 else "shot"

    def moments(self, lam) -> EntryMoments:
        raw = np.asarray(lam, dtype=float)
        lam = _lam(raw)
        sd = np.sqrt(self.sigma ** 2 + self.shot * lam)
        sd_slope = np.where(raw > 0, 0.5 * self.shot / sd, 0.0)
        return EntryMoments(raw.copy(), np.ones_like(raw), sd, sd_slope)

    def sd(self, lam) -> np.ndarray:
        return np.sqrt(self.sigma ** 2 + self.shot * _lam(lam))

    def mean(self, lam) -> np.ndarray:
        return np.asarray(lam, dtype=float)

    def intensity(self, reading) -> np.ndarray:
        return np.asarray(reading, dtype=float)

    def information(self, lam) -> np.ndarray:
        """1/sd^2 + 2 (d sd/d lam)^2 / sd^2: a normal whose mean and sd both follow lam."""
        m = self.moments(lam)
        return (1.0 + 2.0 * m.sd_slope ** 2) / m.sd ** 2

    def to_dict(self) -> dict:
        return {"model": self.name, "sigma": float(self.sigma), "shot": float(self.shot)}

    def to_noise_dict(self) -> dict:
        """The legacy models-file ``"noise"`` table: ``{"model": kind, "sigma", "shot"}``."""
        return {"model": self.kind, "sigma": float(self.sigma), "shot": float(self.shot)}

    @classmethod
    def from_dict(cls, d: dict, where: str = "observation") -> "Gaussian":
        p = _Params(d, where, ("sigma", "shot"))
        return cls(sigma=p.number("sigma", 2.0, lo=0.0, lo_open=True), shot=p.number("shot", 0.0, lo=0.0))


# --- the 2013 firmware's max - min statistic --------------------------------------------------

#: Probability mass below which a reading level is ignored when locating an entry's minimum.
_NEGLIGIBLE = 1e-17
#: pmf values below this are left out of the Fisher information (their terms are rounding noise).
_PMF_FLOOR = 1e-12


@dataclass(frozen=True)
class FirmwareStatistic(ObservationModel):
    """max - min of the firmware's readings of one sensor: n_off = baseline + pre + post readings
    at the ambient level, ``on`` readings at ambient + lam; a reading is the median of
    ``conversions`` conversions round(level + N(0, sigma^2)) held in [floor, ceiling].

    sigma: conversion noise sd (counts); ambient: the background level (counts, before
    rounding); ceiling, floor: the highest and lowest reading (counts, integers; 127 + the
    differential offset and max(0, offset - 128) on the Droplet); rounding: "nearest" (the
    emulator's, and an ADC whose code is centred on its step) or "truncate" (floor(level +
    noise): the same distribution as "nearest" with ambient lowered by 1/2).
    """

    sigma: float = 1.5
    ambient: float = 20.0
    ceiling: int = 199
    floor: int = 0
    conversions: int = 3
    baseline: int = 1
    pre: int = 2
    on: int = 3
    post: int = 2
    rounding: str = "nearest"
    name: ClassVar[str] = "firmware-statistic"
    censors_itself: ClassVar[bool] = True

    def __post_init__(self):
        _check_firmware(self, "observation")

    @property
    def n_off(self) -> int:
        """Readings per entry with the emitter off (baseline, before, after)."""
        return self.baseline + self.pre + self.post

    @property
    def n_values(self) -> int:
        """The entry takes the values 0 .. ceiling - floor."""
        return self.ceiling - self.floor + 1

    @property
    def values(self) -> np.ndarray:
        """The entry's possible values (counts), the last axis of `pmf` and `cdf`."""
        return np.arange(self.n_values, dtype=float)

    @property
    def level_offset(self) -> float:
        """What the ADC's rounding adds to the ambient level (0 nearest, -1/2 truncate)."""
        return ROUNDING[self.rounding]

    @property
    def saturation(self) -> float:
        """lam (counts) beyond which every on-conversion is at the ceiling (to 1e-23): the
        distribution no longer changes."""
        return float(self.ceiling - self.ambient - self.level_offset + 0.5 + 10.0 * self.sigma)

    def pmf(self, lam) -> np.ndarray:
        """P(entry = d) for d = 0 .. ceiling - floor, shape lam.shape + (n_values,); exact."""
        lam = _lam(lam)
        p, _ = _distribution(self._key, lam.ravel())
        return p.reshape(lam.shape + (self.n_values,))

    def cdf(self, lam) -> np.ndarray:
        """P(entry <= d) for d = 0 .. ceiling - floor, shape lam.shape + (n_values,); exact."""
        return np.minimum(np.cumsum(self.pmf(lam), axis=-1), 1.0)

    def pmf_slope(self, lam) -> np.ndarray:
        """d P(entry = d) / d lam, shape lam.shape + (n_values,); exact."""
        lam = _lam(lam)
        _, dp = _distribution(self._key, lam.ravel())
        return dp.reshape(lam.shape + (self.n_values,))

    def exact_moments(self, lam) -> EntryMoments:
        """The moments from the pmf at lam itself (no table; slower than `moments`)."""
        raw = np.asarray(lam, dtype=float)
        lam = _lam(raw)
        p, dp = _distribution(self._key, lam.ravel())
        m = _moments_of(p, dp)
        zero = (raw.ravel() < 0)
        out = [x.reshape(raw.shape) for x in m[:4]]
        out[1] = np.where(zero.reshape(raw.shape), 0.0, out[1])
        out[3] = np.where(zero.reshape(raw.shape), 0.0, out[3])
        return EntryMoments(*out)

    def moments(self, lam) -> EntryMoments:
        """mean, d mean/d lam, sd, d sd/d lam at lam (any shape): the tabulated exact values,
        cubic Hermite between the grid's nodes (exact at them), constant below 0 and beyond
        saturation; NaN where lam is NaN."""
        return EntryMoments(*_interpolate(_table(self._key), lam, (0, 1), slopes=True))

    def mean(self, lam) -> np.ndarray:
        return _interpolate(_table(self._key), lam, (0,), slopes=False)[0]

    def intensity(self, reading) -> np.ndarray:
        """The mean inverted on the table's nodes (linear between them; the mean rises with
        lam, a node that would not is skipped)."""
        t = _table(self._key)
        rising = np.concatenate([[True], np.diff(np.maximum.accumulate(t.mean)) > 0])
        return np.interp(np.asarray(reading, dtype=float), t.mean[rising], t.grid[rising])

    def sd(self, lam) -> np.ndarray:
        return _interpolate(_table(self._key), lam, (1,), slopes=False)[0]

    def information(self, lam) -> np.ndarray:
        """Fisher information of one entry about lam, sum_d (dP_d/d lam)^2 / P_d (1/counts^2):
        tabulated exactly, linear between the nodes; 0 beyond saturation and below lam = 0."""
        t = _table(self._key)
        raw = np.asarray(lam, dtype=float)
        out = np.interp(np.clip(raw, 0.0, t.top), t.grid, t.information)
        return np.where(raw < t.top, out, 0.0)

    def to_dict(self) -> dict:
        return {"model": self.name, "sigma": float(self.sigma), "ambient": float(self.ambient),
                "ceiling": int(self.ceiling), "floor": int(self.floor),
                "conversions": int(self.conversions), "baseline": int(self.baseline),
                "pre": int(self.pre), "on": int(self.on), "post": int(self.post),
                "rounding": self.rounding}

    @classmethod
    def from_dict(cls, d: dict, where: str = "observation") -> "FirmwareStatistic":
        p = _Params(d, where, tuple(f.name for f in fields(cls)))
        dflt = cls()
        ceiling = p.integer("ceiling", dflt.ceiling, lo=1, hi=255)
        floor = p.integer("floor", dflt.floor, lo=0, hi=ceiling - 1)
        values = dict(
            sigma=p.number("sigma", dflt.sigma, lo=MIN_SIGMA),
            ambient=p.number("ambient", dflt.ambient, lo=float(floor), hi=float(ceiling), hi_open=True),
            ceiling=ceiling, floor=floor,
            conversions=p.integer("conversions", dflt.conversions, lo=1, hi=15),
            baseline=p.integer("baseline", dflt.baseline, lo=0, hi=64),
            pre=p.integer("pre", dflt.pre, lo=0, hi=64),
            on=p.integer("on", dflt.on, lo=1, hi=64),
            post=p.integer("post", dflt.post, lo=0, hi=64),
            rounding=p.choice("rounding", dflt.rounding, tuple(ROUNDING)))
        try:
            return cls(**values)
        except InputError as exc:              # the checks across keys, named from ``where``
            raise InputError(where + str(exc)[len("observation"):]) from None

    @property
    def _key(self) -> tuple:
        return (float(self.sigma), float(self.ambient) + self.level_offset, int(self.ceiling),
                int(self.floor), int(self.conversions), int(self.n_off), int(self.on))


#: The ADC's rounding of a conversion: what it adds to the level before rounding to nearest.
ROUNDING = {"nearest": 0.0, "truncate": -0.5}

#: Smallest conversion sigma (counts) the statistic accepts: below it the entry is a staircase in
#: lam whose tabulation would need an ever finer grid.
MIN_SIGMA = 0.05


def _check_firmware(m: FirmwareStatistic, where: str) -> None:
    """Validate a FirmwareStatistic's parameters (InputError naming the key)."""
    def bad(key, msg):
        raise InputError(f"{where}: {key} {msg}")

    for key in ("ceiling", "floor", "conversions", "baseline", "pre", "on", "post"):
        v = getattr(m, key)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                or not math.isfinite(v) or v != int(v):
            bad(key, f"must be an integer, got {v!r}")
        object.__setattr__(m, key, int(v))          # 199.0 is 199
    for key in ("sigma", "ambient"):
        v = getattr(m, key)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) \
                or not math.isfinite(v):
            bad(key, f"must be a finite number, got {v!r}")
        object.__setattr__(m, key, float(v))
    if not 1 <= m.ceiling <= 255:
        bad("ceiling", f"must be in 1-255, got {m.ceiling}")
    if not 0 <= m.floor < m.ceiling:
        bad("floor", f"must be in 0-{m.ceiling - 1} (below the ceiling), got {m.floor}")
    if m.sigma < MIN_SIGMA:
        bad("sigma", f"must be >= {MIN_SIGMA} counts, got {m.sigma}")
    if not m.floor <= m.ambient < m.ceiling:
        bad("ambient", f"must be in [floor, ceiling) = [{m.floor}, {m.ceiling}), got {m.ambient}")
    if m.conversions < 1 or m.conversions % 2 == 0 or m.conversions > 15:
        bad("conversions", f"must be odd, 1-15 (a median), got {m.conversions}")
    for key in ("baseline", "pre", "post"):
        if not 0 <= getattr(m, key) <= 64:
            bad(key, f"must be in 0-64, got {getattr(m, key)}")
    if not 1 <= m.on <= 64:
        bad("on", f"must be in 1-64, got {m.on}")
    if not isinstance(m.rounding, str) or m.rounding not in ROUNDING:
        bad("rounding", f"must be one of {', '.join(ROUNDING)}, got {m.rounding!r}")
    if m.n_off < 1:
        bad("baseline", "+ pre + post must be at least 1 (an entry needs an emitter-off reading)")


# --- the exact distribution ------------------------------------------------------------------

def _reading_cdf(key, level):
    """cdf of one reading and its d/d level at k = floor-1 .. ceiling: arrays (..., K + 1)."""
    sigma, _, ceiling, floor, c = key[:5]
    k = np.arange(floor, ceiling + 1, dtype=float)
    z = (k + 0.5 - np.asarray(level, dtype=float)[..., None]) / sigma
    F = ndtr(z)
    dF = -np.exp(-0.5 * z * z) / (sigma * math.sqrt(2 * math.pi))     # d F / d level
    F[..., -1] = 1.0                                                    # the ceiling holds
    dF[..., -1] = 0.0
    h = (c + 1) // 2                                                    # median's rank
    R = np.zeros_like(F)
    for j in range(h, c + 1):
        R += comb(c, j) * F ** j * (1.0 - F) ** (c - j)
    dR = (c * comb(c - 1, h - 1)) * F ** (h - 1) * (1.0 - F) ** (c - h) * dF
    R[..., -1] = 1.0
    pad = np.zeros(R.shape[:-1] + (1,))
    return np.concatenate([pad, R], axis=-1), np.concatenate([pad, dR], axis=-1)


def _distribution(key, lam, chunk: int = 64):
    """Exact pmf and d pmf / d lam (N, K) of the entry at intensities lam (N,) >= 0."""
    sigma, ambient, ceiling, floor, c, n_off, n_on = key
    K = ceiling - floor + 1
    Fa, _ = _reading_cdf(key, ambient)                   # (K + 1,): index 0 is floor - 1
    # where the minimum can be: the off-readings' support (the on-readings sit above it)
    mass = np.nonzero((Fa[1:] > _NEGLIGIBLE) & (Fa[:-1] < 1.0 - _NEGLIGIBLE))[0]
    lo, hi = (int(mass[0]), int(mass[-1])) if mass.size else (0, K - 1)
    l = np.arange(lo, hi + 1)[None, :, None]             # index of the minimum (0 = floor)
    W = hi - lo + 1
    # the entry lies within min(lam, ceiling - ambient) +- (W + 4): the off- and on-readings'
    # supports are W wide
    j = np.arange(min(K, 2 * W + 10))
    P, dP = np.zeros((lam.size, K)), np.zeros((lam.size, K))
    for a in range(0, lam.size, chunk):
        x = lam[a:a + chunk]
        n = x.size
        centre = np.floor(np.minimum(x, ceiling - ambient)).astype(np.intp)   # on-readings clip
        d0 = np.clip(centre - W - 4, 0, K - j.size)                           # window start
        d = d0[:, None] + j[None, :]                                          # (n, J)
        u = np.minimum(l + d[:, None, :], K - 1)                              # (n, W, J)
        rows = np.arange(n)[:, None, None]
        Fb, dFb = _reading_cdf(key, ambient + x)                              # (n, K + 1)
        cdf = np.zeros((n, j.size))
        dcdf = np.zeros_like(cdf)
        for s, sign in ((0, 1.0), (1, -1.0)):
            wa = np.clip(Fa[u + 1] - Fa[l + s], 0.0, 1.0) ** n_off            # off readings in [l+s, u]
            wb = np.clip(Fb[rows, u + 1] - Fb[rows, l + s], 0.0, 1.0)         # on readings
            dwb = dFb[rows, u + 1] - dFb[rows, l + s]
            wbn = wb ** (n_on - 1)
            cdf += sign * np.sum(wbn * wb * wa, axis=1)
            dcdf += sign * np.sum(n_on * wbn * dwb * wa, axis=1)
        cdf = np.clip(np.maximum.accumulate(cdf, axis=-1), 0.0, 1.0)
        full = np.ones((n, K))
        dfull = np.zeros((n, K))
        below = np.arange(K)[None, :] < d0[:, None]
        full[below] = 0.0
        np.put_along_axis(full, d, cdf, axis=1)
        np.put_along_axis(dfull, d, dcdf, axis=1)
        full[:, -1] = 1.0
        dfull[:, -1] = 0.0
        P[a:a + chunk] = np.diff(full, axis=-1, prepend=0.0)
        dP[a:a + chunk] = np.diff(dfull, axis=-1, prepend=0.0)
    return P, dP


def _moments_of(p, dp):
    """mean, mean slope, sd, sd slope and the Fisher information from pmfs (N, K) and slopes."""
    d = np.arange(p.shape[-1], dtype=float)
    mean = p @ d
    m2 = p @ (d * d)
    var = np.maximum(m2 - mean * mean, 0.0)
    sd = np.sqrt(var)
    mean_slope = dp @ d
    var_slope = dp @ (d * d) - 2.0 * mean * mean_slope
    with np.errstate(divide="ignore", invalid="ignore"):
        sd_slope = np.where(sd > 0, 0.5 * var_slope / sd, 0.0)
        keep = p > _PMF_FLOOR
        info = np.sum(np.where(keep, dp * dp / np.where(keep, p, 1.0), 0.0), axis=-1)
    return mean, mean_slope, sd, sd_slope, info


class _Table(NamedTuple):
    grid: np.ndarray
    step: float
    top: float
    mean: np.ndarray
    mean_slope: np.ndarray
    sd: np.ndarray
    sd_slope: np.ndarray
    information: np.ndarray
    coef: np.ndarray          # (2, 4, intervals + 2): mean's and sd's cubics in u, flat at the ends


def _hermite(y, s, h):
    """Cubic coefficients (c0..c3 in u = (lam - node) / h) of each interval, (4, n - 1)."""
    dy = y[1:] - y[:-1]
    return np.stack([y[:-1], h * s[:-1], 3.0 * dy - h * (2.0 * s[:-1] + s[1:]),
                     -2.0 * dy + h * (s[:-1] + s[1:])])


def _interpolate(t: _Table, lam, quantities, *, slopes: bool) -> list:
    """The tabulated cubics at lam: per quantity (0 mean, 1 sd) its value and, with ``slopes``,
    its d/d lam; flat below 0 and beyond the table; NaN where lam is NaN."""
    raw = np.asarray(lam, dtype=float)
    x = np.clip(raw, -t.step, t.top) / t.step          # -1 .. number of intervals
    bad = np.isnan(x)
    if bad.any():
        x = np.where(bad, 0.0, x)
    k = np.floor(x)
    u = x - k
    row = k.astype(np.intp) + 1
    out = []
    for q in quantities:
        c0, c1, c2, c3 = (t.coef[q, j].take(row) for j in range(4))
        out.append(((c3 * u + c2) * u + c1) * u + c0)
        if slopes:
            out.append((c1 + u * (2.0 * c2 + 3.0 * u * c3)) / t.step)
    if bad.any():
        out = [np.where(bad, np.nan, o) for o in out]
    return out


@lru_cache(maxsize=32)
def _table(key) -> _Table:
    """The moments and information on a lam grid (step min(0.25, sigma / 4) counts) from 0 to
    saturation, built once per parameter set."""
    sigma, ambient, ceiling = key[:3]
    step = min(0.25, sigma / 4.0)
    top = ceiling - ambient + 0.5 + 10.0 * sigma
    n = int(math.ceil(top / step)) + 1
    grid = step * np.arange(n)
    mean, mean_slope, sd, sd_slope, info = _moments_of(*_distribution(key, grid))
    top = float(grid[-1])
    for arr in (mean_slope, sd_slope):
        arr[-1] = 0.0
    coef = np.zeros((2, 4, grid.size + 1))                # rows contiguous: take() per row
    for q, (y, sl) in enumerate(((mean, mean_slope), (sd, sd_slope))):
        coef[q, 0, 0], coef[q, 0, -1] = y[0], y[-1]      # below 0 and beyond saturation: flat
        coef[q, :, 1:-1] = _hermite(y, sl, step)
    return _Table(grid, step, top, mean, mean_slope, sd, sd_slope, info, coef)


# --- the models file's "observation" table ---------------------------------------------------

OBSERVATION_MODELS: dict[str, type[ObservationModel]] = {
    Gaussian.name: Gaussian, FirmwareStatistic.name: FirmwareStatistic}


def observation_from_dict(d, where: str = "observation") -> ObservationModel:
    """Build an observation model from ``{"model": name, <parameters>}``; one-line InputErrors
    name the key (``observation: sigma must be ...``)."""
    if not isinstance(d, dict):
        raise InputError(f"{where}: expected a table with 'model' and its parameters, got {d!r}")
    name = d.get("model")
    if not isinstance(name, str) or name not in OBSERVATION_MODELS:
        raise InputError(f"{where}: model must be one of {', '.join(sorted(OBSERVATION_MODELS))}, "
                         f"got {name!r}")
    return OBSERVATION_MODELS[name].from_dict(d, where)


class _Params:
    """Typed access to a parameter table, each error one line naming ``where.key``."""

    def __init__(self, d: dict, where: str, known: tuple[str, ...]):
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a table, got {d!r}")
        unknown = sorted(set(d) - set(known) - {"model"})
        if unknown:
            raise InputError(f"{where}: unknown key(s) {unknown} (known: {', '.join(known)})")
        self.d, self.where = d, where

    def _err(self, key, msg):
        return InputError(f"{self.where}: {key} {msg}")

    def number(self, key, default, *, lo=None, hi=None, lo_open=False, hi_open=False) -> float:
        v = self.d.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self._err(key, f"must be a finite number, got {v!r}")
        v = float(v)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self._err(key, f"must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
        if hi is not None and (v > hi or (hi_open and v == hi)):
            raise self._err(key, f"must be {'<' if hi_open else '<='} {hi:g}, got {v:g}")
        return v

    def choice(self, key, default, choices) -> str:
        v = self.d.get(key, default)
        if v not in choices:
            raise self._err(key, f"must be one of {', '.join(choices)}, got {v!r}")
        return v

    def integer(self, key, default, *, lo, hi) -> int:
        v = self.d.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or v != int(v):
            raise self._err(key, f"must be an integer, got {v!r}")
        v = int(v)
        if not lo <= v <= hi:
            raise self._err(key, f"must be in {lo}-{hi}, got {v}")
        return v
