"""The paper's estimator (eqs. 5-18, with the corrections in docs/architecture.md), vectorised over batches.

1. Row sums S_i and column sums T_j of L (per-unit gains taken out of each entry's light,
   ``_calibrated``).
2. theta = arg(sum_i S_i i-hat).
3. phi = theta + pi - arg(sum_j T_j j-hat)   (eq. 10 with the firmware's sign).
4. Far field (eqs. 13-16) for the pair (i, j) of the largest entry:
   r' = A^-1(lambda / (S(alpha) E(beta))), R0 = r' + 2 rho.
5. Refinement (eqs. 11-12, 17-18 through the geometry of eqs. 1-3 at R0):
   r = A^-1(lambda / (S E)), R = |r r-hat_ij + rho i-hat - rho j-hat|.
"""

from __future__ import annotations

import numpy as np

from analysis.estimators.common import (
    Estimate, as_matrices, by_power, finish, finite_or_zero, powers_for, screen,
)
from analysis.forward import emitter_skews, pair_geometry_of, sensor_directions
from analysis.platform import wrap_angle


def bearing_and_heading(L: np.ndarray, platform, sensor_offset_rad=None, emitter_offset_rad=None):
    """Eqs. 5-10: (theta, phi) in rad from the row and column sums of L (..., n, n), each
    sum weighting the direction its unit points in (psi plus the unit's offset, if known)."""
    S = np.einsum("...ij->...i", L)   # einsum: ~3x faster than sum over the small axes
    T = np.einsum("...ij->...j", L)
    sdir = sensor_directions(platform, sensor_offset_rad)
    edir = platform.angles + emitter_skews(platform, emitter_offset_rad)
    theta = np.arctan2(S @ np.sin(sdir), S @ np.cos(sdir))
    arg_phi = np.arctan2(T @ np.sin(edir), T @ np.cos(edir))
    phi = wrap_angle(theta + np.pi - arg_phi)
    return wrap_angle(theta), phi


def _calibrated(L, models):
    """L as the robots would read it with unit gains: each entry's intensity (the observation
    model's mean inverted) divided by its sensor's and its emitter's gains, then read through
    the mean again. The background an entry reads at no light (2-5 counts under the 2013
    firmware's statistic) is no unit's light: divided by the gains it would weigh the units'
    row and column sums unevenly, where a uniform one cancels in eqs. 5-10."""
    sg, eg = getattr(models, "sensor_gain", None), getattr(models, "emitter_gain", None)
    if sg is None and eg is None:
        return L
    obs = getattr(models, "noise", None)
    lam = L if obs is None else obs.intensity(L)
    if sg is not None:
        lam = lam / np.asarray(sg)[:, None]
    if eg is not None:
        lam = lam / np.asarray(eg)[None, :]
    return lam if obs is None else obs.mean(lam)


def ring_rotation(offsets):
    """A unit set's offsets (rad) as eqs. 5-18 take them: their mean, the whole ring's rotation,
    for every unit. Eq. 5 sums the units' directions weighted by their light, and its error is
    the sawtooth of a ring sampled at six directions; each unit at its own skewed direction
    takes out the mean bias of that sawtooth but samples the ring unevenly, and the sawtooth
    grows by more (docs/estimators.md). None stays None."""
    if offsets is None:
        return None
    o = np.asarray(offsets, dtype=float)
    return np.full(o.shape, float(o.mean()))


#: Matrices estimated together: large batches are cut into blocks whose temporaries stay
#: in cache (in one piece a 1e6 batch ran at 0.8e6/s against 1.4e6/s at 1e4).
BLOCK = 1 << 13


def estimate(L, models, power=255) -> Estimate:
    """The paper's range, bearing and heading for brightness matrices L (..., n, n)."""
    n = models.platform.n
    L = as_matrices(L, n)
    batch = L.shape[:-2]
    count = int(np.prod(batch)) if batch else 1
    if count <= BLOCK:
        return _estimate(L, models, power)
    flat = L.reshape(count, n, n)
    pw = powers_for(power, batch).reshape(count)
    parts = [_estimate(flat[k:k + BLOCK], models, pw[k:k + BLOCK]) for k in range(0, count, BLOCK)]
    return Estimate(*(np.concatenate([getattr(p, f) for p in parts]).reshape(batch)
                      for f in ("range_cm", "bearing", "heading", "pair_sensor", "pair_emitter",
                                "flag")))


def _estimate(L, models, power) -> Estimate:
    """``estimate`` on one block."""
    platform = models.platform
    n = platform.n
    L = as_matrices(L, n)
    batch = L.shape[:-2]
    flag = screen(L, getattr(models, "adc_ceiling", None))
    power = powers_for(power, batch)
    Lc = finite_or_zero(L, flag)
    Lc = _calibrated(Lc, models)
    offset = ring_rotation(getattr(models, "sensor_offset_rad", None))
    eoffset = ring_rotation(getattr(models, "emitter_offset_rad", None))

    theta, phi = bearing_and_heading(Lc, platform, offset, eoffset)

    flat = Lc.reshape(batch + (n * n,))
    k = flat.argmax(axis=-1)
    pi_, pj = k // n, k % n
    lam = np.take_along_axis(flat, k[..., None], axis=-1)[..., 0]

    # far field (eqs. 13-16): r_ij parallel to R
    sdir = sensor_directions(platform, offset)
    alpha0 = wrap_angle(theta - sdir[pi_])
    beta0 = wrap_angle(theta + np.pi - phi - platform.angles[pj]
                       - emitter_skews(platform, eoffset)[pj])
    se0 = np.real(models.sensor(alpha0) * models.emitter(beta0))
    with np.errstate(divide="ignore", invalid="ignore"):
        r_far = by_power(models.inverse_amplitude, np.where(se0 > 0, lam / se0, np.nan), power)
    R0 = r_far + 2 * platform.rho_cm

    # refinement (eqs. 11-12, 17-18): the pair's geometry at R0
    alpha, beta, _, rhat = pair_geometry_of(
        platform, np.where(np.isfinite(R0), R0, 1.0), theta, phi, pi_, pj, offset, eoffset)
    se = np.real(models.sensor(alpha) * models.emitter(beta))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = by_power(models.inverse_amplitude, np.where(se > 0, lam / se, np.nan), power)
    ihat = platform.unit_vectors[pi_]
    jang = phi + platform.angles[pj]
    jhat = np.stack([np.cos(jang), np.sin(jang)], axis=-1)
    Rvec = r[..., None] * rhat + platform.rho_cm * (ihat - jhat)
    R = np.hypot(Rvec[..., 0], Rvec[..., 1])
    R = np.where(np.isfinite(R0), R, np.nan)
    return finish(R, theta, phi, pi_, pj, flag)
