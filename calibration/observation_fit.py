"""The observation model inside the fit: the mean of a reported entry as the fitted quantity,
the observation model's own parameters from the data, and the choice between its members.

``ObservedModel(joint, observation)``: the joint model of eq. 4 seen through an observation
model: predict = the mean of a reported entry at the noise-free intensity lambda, Jacobian =
d mean / d lambda times lambda's (the chain rule).

The firmware statistic's parameters (``analysis.observation.FirmwareStatistic``):
- the conversion sigma starts from the entries whose fitted intensity is near zero (every
  sensor facing away from the lit emitter: the statistic of background readings alone, whose
  mean is a function of sigma only) and is then refined by maximum likelihood over every
  observed entry at the fitted intensities (alternating with the shapes: a joint maximum);
- the ambient level is read from the saturated entries (a saturated entry is the ceiling less
  the lowest background reading) when the data saturate, else the Droplet's typical level
  (it matters only near the ceiling and the floor);
- the reading ceiling and floor are the Droplet's ADC range (0 and 127 + the offset 72).

The likelihood of both members is the normal density with each member's mean and sd at the
entry's fitted intensity; model choice compares AIC = -2 ln L + 2 k on the same entries.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize
from scipy.special import ndtr

from analysis.observation import EntryMoments, FirmwareStatistic, Gaussian, ObservationModel

#: ``--observation`` choices: decided from the data, or forced.
CHOICES = ("auto", "gaussian", "firmware")
MEMBERS = ("gaussian", "firmware")
NEAR_ZERO_COUNTS = 0.5       # fitted intensity below this: a background-only entry
MIN_NEAR_ZERO = 50           # fewer background entries than this: sigma starts from the sd
SATURATED_BEYOND_SD = 5.0    # fitted intensity this many sd above the ceiling: fully saturated
DEFAULT_AMBIENT = FirmwareStatistic().ambient
SIGMA_BOUNDS = (0.05, 30.0)
SIGMA_SEARCH = 0.35          # ML sigma searched within this fraction of its start
SIGMA_STEP = 0.06            # first round's spacing of the trial sigmas (fraction of the start)
SIGMA_ROUNDS = 1             # parabolic rounds (each next at a quarter of the spacing)


class ClippedReading:
    """The mean of a Gaussian reading rounded and clipped at zero, entry = max(0, rint(lambda +
    N(0, sd^2))), as the fitted quantity where readings at no light read nothing (the
    emulator's Gaussian pipeline, a real ADC with its ambient subtracted):

        mean(lambda) = lambda + sum_{k >= 1} Phi((1/2 - k - lambda) / sd)

    (E[rint(X)] = lambda, and max(0, Z) - Z counts the k >= 1 with Z <= -k); 0.4 sd above
    lambda at no light, 0.08 sd at lambda = 1 sd, nothing from 4 sd. ``sd``: the noise at no
    light (counts)."""

    #: Phi's terms and the lambdas that need them: beyond 8 sd below zero Phi is below 1e-15
    REACH_SD = 8.0

    def __init__(self, sd: float):
        self.sd_counts = float(sd)

    def _near(self, lam):
        """lam as an array, where the clip bites (lambda within REACH_SD sd of zero), and the
        standardised distances (1/2 - k - lambda) / sd of those entries to each k."""
        lam = np.asarray(lam, dtype=float)
        near = lam < self.REACH_SD * self.sd_counts        # elsewhere the clip never bites
        k = np.arange(1, int(np.ceil(self.REACH_SD * self.sd_counts)) + 2)
        return lam, near, (0.5 - k - lam[near][:, None]) / self.sd_counts

    @staticmethod
    def _clipped_mean(lam, near, z) -> np.ndarray:
        mean = lam.copy()
        mean[near] += ndtr(z).sum(axis=-1)
        return mean

    def mean(self, lam) -> np.ndarray:
        return self._clipped_mean(*self._near(lam))

    def moments(self, lam) -> EntryMoments:
        lam, near, z = self._near(lam)
        mean, slope = self._clipped_mean(lam, near, z), np.ones_like(lam)
        slope[near] -= np.exp(-0.5 * z * z).sum(axis=-1) / (math.sqrt(2.0 * math.pi)
                                                            * self.sd_counts)
        return EntryMoments(mean, slope, np.full_like(lam, self.sd_counts), np.zeros_like(lam))


class ObservedModel:
    """``joint`` (lambda) seen through ``observation``: predicts the mean of a reported entry."""

    def __init__(self, joint, observation: ObservationModel):
        self.joint = joint
        self.observation = observation
        self.names, self.x0 = joint.names, joint.x0
        self.lower, self.upper = joint.lower, joint.upper

    def predict(self, theta, samples=None) -> np.ndarray:
        return self.observation.mean(self.joint.predict(theta, samples))

    def jacobian(self, theta, pad: int = 0) -> np.ndarray:
        lam = self.joint.predict(theta)
        J = self.joint.jacobian(theta, pad)
        J[:lam.size] *= self.observation.moments(lam).mean_slope[:, None]
        return J

    def grouped_jacobian(self, theta, pad: int = 0):
        """``JointModel.grouped_jacobian`` through the observation model's slope (a group
        shares lambda, so its slope too)."""
        G, inv = self.joint.grouped_jacobian(theta, pad)
        lam = self.joint.group_predict(theta)
        G[:lam.size] *= self.observation.moments(lam).mean_slope[:, None]
        return G, inv

    # the joint model's own views, for the code that reads factors and units off a fit
    def __getattr__(self, name):
        return getattr(self.joint, name)


def normal_nll(y: np.ndarray, mean: np.ndarray, sd: np.ndarray) -> float:
    """-ln L of entries y under N(mean, sd^2), summed."""
    z = (y - mean) / sd
    return float(0.5 * np.sum(z * z) + np.sum(np.log(sd)) + 0.5 * y.size * math.log(2 * math.pi))


def firmware(sigma: float, ambient: float) -> FirmwareStatistic:
    """The Droplet's firmware statistic with conversion sigma and ambient level (counts)."""
    return FirmwareStatistic(sigma=float(np.clip(sigma, *SIGMA_BOUNDS)), ambient=float(ambient))


def sigma_from_background(y0: np.ndarray, *, ambient: float, fallback_sd: float) -> float:
    """Conversion sigma whose background-only entry (lambda = 0) has the mean of ``y0``."""
    if y0.size < MIN_NEAR_ZERO:
        return max(fallback_sd, SIGMA_BOUNDS[0])
    target = float(np.mean(y0))

    def gap(s):
        return float(firmware(s, ambient).exact_moments(0.0).mean) - target

    lo, hi = 0.1, 20.0
    if gap(lo) >= 0:
        return lo
    if gap(hi) <= 0:
        return hi
    return float(optimize.brentq(gap, lo, hi, xtol=1e-4))


def ambient_from_saturation(y_sat: np.ndarray, *, sigma: float) -> float:
    """Ambient level whose fully saturated entry has the mean of ``y_sat`` (counts); the
    default when nothing saturated."""
    if y_sat.size < MIN_NEAR_ZERO:
        return DEFAULT_AMBIENT
    target = float(np.mean(y_sat))
    top = FirmwareStatistic().ceiling
    big = 10.0 * top

    def gap(a):
        return float(firmware(sigma, a).exact_moments(big).mean) - target

    lo, hi = float(FirmwareStatistic().floor), top - 1.0
    if gap(lo) <= 0:
        return lo
    if gap(hi) >= 0:
        return hi
    return float(optimize.brentq(gap, lo, hi, xtol=1e-3))


def fit_firmware_sigma(start: FirmwareStatistic, y: np.ndarray, lam: np.ndarray) -> FirmwareStatistic:
    """The conversion sigma maximising the likelihood of entries y at fitted intensities lam.

    -ln L is smooth in sigma: it is evaluated at the start and SIGMA_STEP either side, the
    parabola through the three points gives the next trial (kept within SIGMA_SEARCH of the
    start), and the best point tried is taken (each trial tabulates the statistic once; the
    sigma from the background entries starts within a few % of it, and the passes alternate)."""
    s0 = start.sigma
    lo = max(SIGMA_BOUNDS[0], s0 * (1 - SIGMA_SEARCH))
    hi = min(SIGMA_BOUNDS[1], s0 * (1 + SIGMA_SEARCH))
    tried: dict[float, float] = {}

    def nll(s):
        s = float(np.clip(s, lo, hi))
        if s not in tried:
            m = firmware(s, start.ambient).moments(lam)
            tried[s] = normal_nll(y, m.mean, m.sd)
        return tried[s]

    centre, step = s0, SIGMA_STEP * s0
    for _ in range(SIGMA_ROUNDS):
        xs = np.array([centre - step, centre, centre + step])
        fs = np.array([nll(x) for x in xs])
        curv = fs[0] - 2 * fs[1] + fs[2]
        trial = centre + 0.5 * step * (fs[0] - fs[2]) / curv if curv > 0 else xs[int(np.argmin(fs))]
        nll(trial)
        centre = min(tried, key=tried.get)
        step /= 4
    return firmware(min(tried, key=tried.get), start.ambient)


def gaussian_of(noise_fit) -> Gaussian:
    """The Gaussian member from a ``calibration.noise.NoiseFit``."""
    return Gaussian(sigma=float(noise_fit.sigma), shot=float(noise_fit.shot))


def observation_params(observation: ObservationModel) -> int:
    """How many of the observation model's parameters a fit estimates from the data."""
    if isinstance(observation, Gaussian):
        return 2 if observation.shot > 0 else 1
    return 2        # the firmware statistic: conversion sigma and the ambient level


def aic(*, y: np.ndarray, lam: np.ndarray, observation: ObservationModel, n_params: int) -> dict:
    """AIC of entries y at fitted intensities lam under ``observation`` (normal likelihood)."""
    m = observation.moments(lam)
    nll = normal_nll(y, m.mean, m.sd)
    k = n_params + observation_params(observation)
    return {"nll": nll, "params": int(k), "aic": 2 * nll + 2 * k, "n": int(y.size)}
