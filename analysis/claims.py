"""The paper's claims about its validation (sect. V), checked on the data.

Each check takes the per-position error table of one estimator (rows of
``Evaluation.positions`` for one sweep and quantity: columns range_cm,
theta_deg, phi_deg, mean, sd, mean_abs, count) and returns a ``Claim``. The
thresholds, chosen to be read off the figures as the paper does:

- C1 range within one robot diameter up to 4.5 diameters (Fig. 5): the worst
  per-position mean absolute range error over R <= 4.5 diameters is <= 1
  diameter. The mean absolute error (not mean + sd) because the paper keeps
  spurious points in the data, and one spurious point in 250 can blow up an sd
  while it moves the mean absolute error by a fraction of a centimetre.
- C2 near-constant range error at close range (Fig. 5): over R <= 12 cm (where
  the paper's sensors saturate at full power), the per-position mean range
  error varies (max - min) by <= 1/4 robot diameter (1.1 cm for the Droplet).
  Needs >= 3 close positions.
- C3 bearing error biased below zero (Fig. 6): the mean over positions of the
  per-position mean bearing error is < 0 and its one-sided 97.5 % upper limit
  (mean + 1.96 standard errors over positions) is < 0 as well.
- C4 heading error larger than bearing error (Figs. 6, 7): decided on both
  statistics the paper's figures let a reader compare, since its words fit either:
  the mean absolute heading error of the heading sweep over the mean absolute
  bearing error of the bearing sweep (both pooled over measurements; the claim's
  value), and the error bars' size, the pooled within-position sd of the heading
  error over that of the bearing error. Both ratios must be > 1; both are reported.
- C5 heading error n-fold periodic (Fig. 7, n = 6 for the Droplet): a least
  squares Fourier fit of the per-position mean heading error vs actual heading
  with harmonics 1..min(2n, (positions - 1) // 2); the harmonics that are
  multiples of n carry >= 50 % of the variance of the position means about
  their mean, and the strongest harmonic is a multiple of n. Needs
  >= 2n + 1 positions.

A check that lacks the data to decide returns ``decided=False`` and
``holds=False``, and says why.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from analysis.evaluation import Evaluation

MAX_DIAMETERS = 4.5
CLOSE_RANGE_CM = 12.0
CONSTANT_FRACTION_OF_DIAMETER = 0.25
Z_975 = 1.959963984540054
PERIODIC_SHARE = 0.5


@dataclass
class Claim:
    """One claim: whether it holds on the data, the number behind it and its threshold."""

    id: str
    statement: str
    holds: bool
    value: float
    unit: str
    threshold: str
    figure: str
    detail: str
    decided: bool = True
    estimator: str = "paper"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["holds"] = bool(self.holds)
        d["value"] = None if not np.isfinite(self.value) else float(self.value)
        return d


def _undecided(cid, statement, unit, threshold, figure, why, estimator) -> Claim:
    return Claim(cid, statement, False, float("nan"), unit, threshold, figure,
                 f"not decided: {why}", decided=False, estimator=estimator)


def range_within_diameter(pos: pd.DataFrame, diameter_cm: float = 4.4,
                          max_diameters: float = MAX_DIAMETERS, estimator: str = "paper") -> Claim:
    """C1 (Fig. 5): max per-position mean |range error| over R <= max_diameters * d is <= d."""
    statement = (f"Range error stays within one robot diameter ({diameter_cm:g} cm) "
                 f"up to {max_diameters:g} diameters.")
    threshold = f"max mean |error| <= {diameter_cm:g} cm"
    sel = pos[(pos["range_cm"] <= max_diameters * diameter_cm + 1e-6) & (pos["count"] > 0)]
    if sel.empty:
        return _undecided("C1", statement, "cm", threshold, "Fig. 5",
                          "no range positions within the span", estimator)
    worst = sel.loc[sel["mean_abs"].idxmax()]
    value = float(worst["mean_abs"])
    return Claim("C1", statement, value <= diameter_cm, value, "cm", threshold, "Fig. 5",
                 f"worst position R = {worst['range_cm']:.1f} cm (mean {worst['mean']:+.2f} cm, "
                 f"sd {worst['sd']:.2f} cm) over {len(sel)} positions "
                 f"{sel['range_cm'].min():.1f}-{sel['range_cm'].max():.1f} cm",
                 estimator=estimator)


def range_constant_close(pos: pd.DataFrame, diameter_cm: float = 4.4,
                         close_cm: float = CLOSE_RANGE_CM,
                         fraction: float = CONSTANT_FRACTION_OF_DIAMETER,
                         estimator: str = "paper") -> Claim:
    """C2 (Fig. 5): peak-to-peak of the per-position mean range error over R <= close_cm is
    <= fraction * diameter."""
    tol = fraction * diameter_cm
    statement = "Range error is near constant at close range."
    threshold = f"max - min of mean error over R <= {close_cm:g} cm <= {tol:.2f} cm"
    sel = pos[(pos["range_cm"] <= close_cm + 1e-6) & (pos["count"] > 0)].sort_values("range_cm")
    if len(sel) < 3:
        return _undecided("C2", statement, "cm", threshold, "Fig. 5",
                          f"{len(sel)} position(s) at R <= {close_cm:g} cm, need 3", estimator)
    spread = float(sel["mean"].max() - sel["mean"].min())
    slope = float(np.polyfit(sel["range_cm"], sel["mean"], 1)[0])
    return Claim("C2", statement, spread <= tol, spread, "cm", threshold, "Fig. 5",
                 f"{len(sel)} positions {sel['range_cm'].min():.1f}-{sel['range_cm'].max():.1f} cm; "
                 f"mean error {sel['mean'].min():+.2f} to {sel['mean'].max():+.2f} cm; "
                 f"slope {slope:+.3f} cm/cm", estimator=estimator)


def bearing_biased_negative(pos: pd.DataFrame, estimator: str = "paper") -> Claim:
    """C3 (Fig. 6): mean over positions of the mean bearing error, and its upper 97.5 % limit,
    both below zero."""
    statement = "Bearing error is biased below zero."
    threshold = "mean < 0 and mean + 1.96 SE < 0 (SE over positions)"
    m = pos.loc[pos["count"] > 0, "mean"].to_numpy(dtype=float)
    m = m[np.isfinite(m)]
    if m.size < 3:
        return _undecided("C3", statement, "deg", threshold, "Fig. 6",
                          f"{m.size} bearing position(s), need 3", estimator)
    grand = float(m.mean())
    se = float(m.std(ddof=1) / np.sqrt(m.size))
    upper = grand + Z_975 * se
    below = float(np.mean(m < 0))
    return Claim("C3", statement, grand < 0 and upper < 0, grand, "deg", threshold, "Fig. 6",
                 f"mean {grand:+.2f} deg, SE {se:.2f} deg, upper limit {upper:+.2f} deg; "
                 f"{below:.0%} of {m.size} positions below zero", estimator=estimator)


def _pooled_mean_abs(pos: pd.DataFrame) -> tuple[float, int]:
    p = pos[(pos["count"] > 0) & np.isfinite(pos["mean_abs"])]
    n = int(p["count"].sum())
    if n == 0:
        return float("nan"), 0
    return float((p["mean_abs"] * p["count"]).sum() / n), n


def _pooled_sd(pos: pd.DataFrame) -> float:
    """The within-position sd pooled over positions (each weighted by its count - 1)."""
    p = pos[(pos["count"] > 1) & np.isfinite(pos["sd"])]
    dof = float((p["count"] - 1).sum())
    return float(np.sqrt(((p["count"] - 1) * p["sd"] ** 2).sum() / dof)) if dof > 0 else float("nan")


def heading_larger_than_bearing(heading_pos: pd.DataFrame, bearing_pos: pd.DataFrame,
                                estimator: str = "paper",
                                heading_sweep_bearing: pd.DataFrame | None = None) -> Claim:
    """C4 (Figs. 6, 7): pooled mean |heading error| (heading sweep) / pooled mean |bearing
    error| (bearing sweep) > 1, and the pooled sd (the error bars) heading / bearing > 1.

    ``heading_sweep_bearing`` (the bearing error on the heading sweep's own matrices) only
    adds context to the detail: the heading estimate inherits that bearing error (eq. 10),
    so where the heading sweep holds TX on a symmetry axis the comparison can go either way.
    """
    statement = "Heading error is larger than bearing error."
    threshold = "mean |heading error| / mean |bearing error| > 1 and sd heading / sd bearing > 1"
    h, nh = _pooled_mean_abs(heading_pos)
    b, nb = _pooled_mean_abs(bearing_pos)
    if nh == 0 or nb == 0 or not b > 0:
        return _undecided("C4", statement, "ratio", threshold, "Figs. 6, 7",
                          "no heading or no bearing measurements", estimator)
    ratio = h / b
    sd_h, sd_b = _pooled_sd(heading_pos), _pooled_sd(bearing_pos)
    sd_ratio = sd_h / sd_b if sd_b > 0 else float("nan")
    detail = (f"mean |heading error| {h:.2f} deg ({nh} measurements) vs mean |bearing error| "
              f"{b:.2f} deg ({nb}), ratio {ratio:.2f}; error bars (pooled sd) {sd_h:.2f} vs "
              f"{sd_b:.2f} deg, ratio {sd_ratio:.2f}")
    if heading_sweep_bearing is not None:
        hb, nhb = _pooled_mean_abs(heading_sweep_bearing)
        if nhb and hb > 0:
            detail += (f"; on the heading sweep's own matrices the bearing error is {hb:.2f} deg "
                       f"and the heading error {h / hb:.1f} times it")
    holds = bool(ratio > 1.0 and sd_ratio > 1.0)      # a NaN sd ratio does not hold
    return Claim("C4", statement, holds, ratio, "ratio", threshold, "Figs. 6, 7",
                 detail, estimator=estimator)


def harmonic_power(phi_deg, values, kmax: int) -> tuple[np.ndarray, float]:
    """Least-squares Fourier fit of values(phi) with harmonics 1..kmax: (power of each
    harmonic k = (a_k^2 + b_k^2) / 2, shape (kmax,), and the variance of values about
    their mean). Power is in squared units of values."""
    phi = np.deg2rad(np.asarray(phi_deg, dtype=float))
    y = np.asarray(values, dtype=float)
    k = np.arange(1, kmax + 1)
    X = np.column_stack([np.ones_like(phi), np.cos(np.outer(phi, k)), np.sin(np.outer(phi, k))])
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    a, b = coef[1:kmax + 1], coef[kmax + 1:]
    return (a * a + b * b) / 2.0, float(np.mean((y - y.mean()) ** 2))


def heading_periodicity(pos: pd.DataFrame, n: int = 6, share: float = PERIODIC_SHARE,
                        estimator: str = "paper") -> Claim:
    """C5 (Fig. 7): harmonics that are multiples of n carry >= share of the variance of the
    per-position mean heading error, and the strongest harmonic is one of them."""
    statement = f"Heading error shows a {n}-fold periodicity."
    threshold = f"share of variance at harmonics {n}, {2 * n}, ... >= {share:.0%}; strongest is one"
    p = pos[(pos["count"] > 0) & np.isfinite(pos["mean"])]
    if len(p) < 2 * n + 1:
        return _undecided("C5", statement, "share", threshold, "Fig. 7",
                          f"{len(p)} heading positions, need {2 * n + 1} to resolve harmonic {n}",
                          estimator)
    kmax = min(2 * n, (len(p) - 1) // 2)
    power, var = harmonic_power(p["phi_deg"], p["mean"], kmax)
    if not var > 0:
        return _undecided("C5", statement, "share", threshold, "Fig. 7",
                          "the mean heading error does not vary", estimator)
    harmonics = np.arange(1, kmax + 1)
    multiple = harmonics % n == 0
    frac = float(power[multiple].sum() / var)
    strongest = int(harmonics[np.argmax(power)])
    amp_n = float(np.sqrt(2 * power[n - 1]))
    holds = frac >= share and strongest % n == 0
    return Claim("C5", statement, holds, frac, "share", threshold, "Fig. 7",
                 f"harmonic {n} amplitude {amp_n:.2f} deg; strongest harmonic {strongest}; "
                 f"{len(p)} positions, harmonics 1-{kmax}", estimator=estimator)


def check_claims(evaluation: Evaluation, estimator: str = "paper", platform=None) -> list[Claim]:
    """C1-C5 for one estimator on an Evaluation (``platform``: n and body diameter; default
    the Droplet's)."""
    n = 6 if platform is None else platform.n
    d = 4.4 if platform is None else platform.body_diameter_cm

    def fig(sweep):
        f = evaluation.figure_data(sweep)
        return f[f["estimator"] == estimator]

    def quantity(sweep, q):
        p = evaluation.positions
        return p[(p["sweep"] == sweep) & (p["quantity"] == q) & (p["estimator"] == estimator)]

    rng, brg, hdg = fig("range"), fig("bearing"), fig("heading")
    return [
        range_within_diameter(rng, d, estimator=estimator),
        range_constant_close(rng, d, estimator=estimator),
        bearing_biased_negative(brg, estimator=estimator),
        heading_larger_than_bearing(hdg, quantity("bearing", "bearing"), estimator=estimator,
                                    heading_sweep_bearing=quantity("heading", "bearing")),
        heading_periodicity(hdg, n, estimator=estimator),
    ]
