"""The Cramer-Rao bound on range, bearing and heading for any pose under a forward model and
its observation model (``analysis.observation``).

Fisher information of the n*n reported entries about p = (R, theta, phi):

    F = J^T W J,   J_ij = d lambda_ij / dp,   W = diag(w_ij),

w_ij the information of one entry about its noise-free intensity lambda_ij, at the predicted
intensity:

- the firmware statistic (``FirmwareStatistic``): the exact information of its discrete
  distribution, w = sum_d (dP_d / d lambda)^2 / P_d. It holds everything the entry's mean slope,
  its sd and the sd's slope carry, and the clipping at the ADC's ceiling and floor, which is part
  of that distribution (so ``models.adc_ceiling`` is not applied again);
- a normal entry (the Gaussian member; ``models.entry_moments``: mean m(lambda), sd):
  m'^2 / sd^2 + 2 (d sd / d lambda)^2 / sd^2 (m = lambda and the second term zero for the
  paper's constant noise). With an ADC ceiling c in the models (and ``censored=True``) the
  entry is a normal censored at c, and its first term becomes

    m'^2 [Phi(z) - z phi(z) + phi(z)^2 / (1 - Phi(z))] / sd^2,   z = (c - m_ij) / sd

  (1 / sd^2 far below the ceiling, 0 far above); the sd term is the uncensored normal's.

Any unbiased estimator has cov >= F^-1; the bound on each standard deviation is
sqrt(diag F^-1): cm for R, rad for theta and phi. A parameter that the intensities cannot
determine (F singular along it) has an infinite bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import log_ndtr, ndtr

from analysis.jacobian import brightness_and_jacobian

#: Eigenvalues of the scaled information below this fraction of the largest count as zero.
SINGULAR_RTOL = 1e-12
_LOG_2PI = np.log(2 * np.pi)


@dataclass
class CRLB:
    """Lower bounds on the standard deviations of range (cm), bearing and heading (rad)."""

    range_cm: np.ndarray
    bearing: np.ndarray
    heading: np.ndarray


def entry_information(lam, sigma, ceiling=None) -> np.ndarray:
    """Fisher information per unit of d lambda^2 (1/counts^2) of each entry: 1/sigma^2, or the
    censored normal's when a ceiling (counts) is given."""
    lam = np.asarray(lam, dtype=float)
    sigma = np.asarray(sigma, dtype=float)
    w = 1.0 / (sigma * sigma)
    if ceiling is None:
        return np.broadcast_to(w, lam.shape)
    with np.errstate(invalid="ignore", over="ignore", under="ignore"):
        z = (ceiling - lam) / sigma
        log_pdf = -0.5 * z * z - 0.5 * _LOG_2PI
        pdf = np.exp(log_pdf)
        tail = np.exp(2 * log_pdf - log_ndtr(-z))      # phi^2 / (1 - Phi), safe in both tails
        factor = ndtr(z) - z * pdf + tail
    return np.where(np.isfinite(z), factor, np.where(z > 0, 1.0, 0.0)) * w


def observation_information(models, lam, censored: bool = True) -> np.ndarray:
    """Fisher information (1/counts^2) of each reported entry about its intensity lam (counts)
    under the models' observation model (see the module docstring); ``censored``: honour the
    models' ADC ceiling for a Gaussian entry."""
    lam = np.asarray(lam, dtype=float)
    obs = getattr(models, "observation", None)
    if obs is not None and getattr(obs, "censors_itself", False):
        return np.asarray(obs.information(lam), dtype=float)
    ceiling = getattr(models, "adc_ceiling", None) if censored else None
    if not hasattr(models, "entry_moments"):    # a duck-typed model set with noise_sigma only
        sigma = np.asarray(models.noise_sigma(lam), dtype=float)
        return entry_information(lam, sigma, ceiling)
    m = models.entry_moments(lam)               # a normal entry about its mean m(lam)
    sd = np.asarray(m.sd, dtype=float)
    w = entry_information(m.mean, sd, ceiling) * np.asarray(m.mean_slope, dtype=float) ** 2
    return w + 2.0 * (np.asarray(m.sd_slope, dtype=float) / sd) ** 2


def fisher_information(models, R, theta, phi, power=255, censored: bool = True) -> np.ndarray:
    """F (..., 3, 3) for poses (R cm, theta, phi rad; broadcast together), in the order
    (R, theta, phi); ``censored``: honour the models' ADC ceiling, if any (Gaussian entries;
    the firmware statistic's clipping is part of its distribution)."""
    lam, J = brightness_and_jacobian(models, R, theta, phi, power)
    batch = lam.shape[:-2]
    K = lam.shape[-1] * lam.shape[-2]
    with np.errstate(invalid="ignore"):
        w = observation_information(models, np.where(np.isfinite(lam), lam, 0.0), censored)
        w = np.broadcast_to(w, lam.shape).reshape(batch + (K,))
        w = np.where(np.isfinite(lam.reshape(batch + (K,))), w, np.nan)
        J = J.reshape(batch + (K, 3))
        return np.einsum("...ka,...k,...kb->...ab", J, w, J)


def bound_from_information(F) -> CRLB:
    """sqrt(diag F^-1) for information matrices F (..., 3, 3): inf along any direction F cannot
    see, NaN where F is not finite."""
    F = np.asarray(F, dtype=float)
    batch = F.shape[:-2]
    Ff = F.reshape(-1, 3, 3)
    out = np.full((Ff.shape[0], 3), np.nan)
    finite = np.all(np.isfinite(Ff), axis=(-2, -1))
    if np.any(finite):
        G = Ff[finite]
        d = np.diagonal(G, axis1=-2, axis2=-1)
        seen = d > 0
        s = np.where(seen, 1.0 / np.sqrt(np.where(seen, d, 1.0)), 0.0)
        B = G * s[:, :, None] * s[:, None, :]             # unit diagonal where seen
        B = 0.5 * (B + np.swapaxes(B, -1, -2))
        ev, V = np.linalg.eigh(B)
        null = ev <= SINGULAR_RTOL * np.maximum(ev[:, -1:], 0.0)
        inv_ev = np.where(null, 0.0, 1.0 / np.where(null, 1.0, ev))
        var = np.einsum("mkj,mj->mk", V * V, inv_ev) * s * s
        blind = np.einsum("mkj,mj->mk", V * V, null.astype(float)) > 1e-9
        out[finite] = np.where(blind | ~seen, np.inf, np.sqrt(var))
    out = out.reshape(batch + (3,))
    return CRLB(out[..., 0], out[..., 1], out[..., 2])


def bound(models, R, theta, phi, power=255, censored: bool = True) -> CRLB:
    """The Cramer-Rao bound on the standard deviations of range (cm), bearing and heading (rad)
    at poses (R cm, theta, phi rad; any broadcast shape) under ``models``."""
    return bound_from_information(fisher_information(models, R, theta, phi, power, censored))
