"""The noise model from fit residuals: Gaussian sigma, zero-mean test, sigma against intensity.

Two candidates for the variance of an entry of expected intensity lambda
(counts^2): constant, sigma^2 = s0^2; shot-noise-like, sigma^2 = s0^2 + s1 * lambda.
Both are fitted by maximum likelihood on the residuals; the one with the lower
AIC is chosen. QQ data (standard normal quantiles against the standardised
residuals' quantiles) go to the report and figures.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import optimize, stats

from analysis.models import Gaussian

QQ_POINTS = 199
INTENSITY_BINS = 10
MIN_VARIANCE = 1e-6


@dataclass
class NoiseFit:
    """The chosen noise model and the evidence for it (sigma, shot in counts^2 per count)."""

    model: str
    sigma: float
    shot: float
    n: int
    mean: float
    sd: float
    t_statistic: float
    p_value: float
    aic_constant: float
    aic_shot: float
    shot_candidate: tuple[float, float]
    bins: list[dict] = field(default_factory=list)
    qq_theoretical: np.ndarray | None = None
    qq_sample: np.ndarray | None = None

    @property
    def noise_model(self) -> Gaussian:
        return Gaussian(self.sigma, self.shot)

    def sd_at(self, lam) -> np.ndarray:
        """Noise sd (counts) at expected intensity lam (counts)."""
        return self.noise_model(lam)

    def to_dict(self) -> dict:
        return {
            "chosen": self.model, "sigma": self.sigma, "shot": self.shot, "n_residuals": self.n,
            "mean_counts": self.mean, "sd_counts": self.sd,
            "zero_mean_t": self.t_statistic, "zero_mean_p": self.p_value,
            "aic_constant": self.aic_constant, "aic_shot": self.aic_shot,
            "shot_candidate": {"sigma": self.shot_candidate[0], "shot": self.shot_candidate[1]},
            "sigma_by_intensity": self.bins,
            "qq": {"theoretical": [float(x) for x in self.qq_theoretical],
                   "sample": [float(x) for x in self.qq_sample]},
        }


def _nll(e2: np.ndarray, var: np.ndarray) -> float:
    return 0.5 * float(np.sum(np.log(2 * np.pi * var) + e2 / var))


def fit_noise(residual_counts: np.ndarray, lam: np.ndarray) -> NoiseFit:
    """Noise model from residuals y - lambda (counts) at fitted intensities lambda (counts)."""
    e = np.asarray(residual_counts, dtype=float)
    lam = np.clip(np.asarray(lam, dtype=float), 0.0, None)
    e2 = e * e
    n = e.size
    mean = float(e.mean())
    sd = float(e.std(ddof=1))
    t, p = stats.ttest_1samp(e, 0.0)

    var_c = max(float(e2.mean()), MIN_VARIANCE)
    aic_c = 2 * _nll(e2, np.full(n, var_c)) + 2 * 1

    def nll_shot(x):
        return _nll(e2, x[0] + x[1] * lam)

    scale = max(float(lam.mean()), 1.0)
    best = optimize.minimize(nll_shot, x0=[0.5 * var_c, 0.5 * var_c / scale], method="L-BFGS-B",
                             bounds=[(MIN_VARIANCE, None), (0.0, None)])
    s0sq, s1 = (float(best.x[0]), float(best.x[1])) if best.success else (var_c, 0.0)
    aic_s = 2 * nll_shot([s0sq, s1]) + 2 * 2
    shot_wins = aic_s < aic_c and s1 > 0
    sigma, shot = (np.sqrt(s0sq), s1) if shot_wins else (np.sqrt(var_c), 0.0)

    edges = np.unique(np.quantile(lam, np.linspace(0, 1, INTENSITY_BINS + 1)))
    bins = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (lam >= lo) & (lam <= hi if hi == edges[-1] else lam < hi)
        if sel.sum() >= 3:
            bins.append({"lambda_lo": float(lo), "lambda_hi": float(hi), "n": int(sel.sum()),
                         "mean_counts": float(e[sel].mean()), "sd_counts": float(e[sel].std(ddof=1))})

    z = e / np.sqrt(sigma ** 2 + shot * lam)
    probs = (np.arange(1, QQ_POINTS + 1) - 0.5) / QQ_POINTS
    return NoiseFit("shot" if shot_wins else "constant", float(sigma), float(shot), int(n), mean, sd,
                    float(t), float(p), float(aic_c), float(aic_s), (float(np.sqrt(s0sq)), s1), bins,
                    stats.norm.ppf(probs), np.quantile(z, probs))
