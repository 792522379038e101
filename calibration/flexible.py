"""The flexible models beside the paper's families, and the held-out choice between them.

After the family fit, every factor (S, E, each A_p) is fitted as a flexible curve
(``calibration.families.CurveComponent``: PCHIP through free knot values, S and E even and
non-negative, A non-increasing) on the same entries, weights and observation model, started from
the family fit. Then both fits are refitted FOLDS times, each time without one fold of the sweep
positions (a position is one (run, point): all its repeats and all its entries leave together),
and predict the entries of the positions left out.

The choice is per factor, on the held-out entries of the sweep that moves its argument (the
sensor sweep for S, the emitter sweep for E, the amplitude sweeps of power p for A_p; every
held-out entry when the runs have no such sweep): the score is the entries' whitened squared
prediction error, summed per position. The flexible curve wins a factor only when it lowers the
sum by more than CHOICE_SE standard errors of the paired per-position differences; otherwise the
paper's family stays (a tie keeps the family). When any factor changes, the chosen mixture is
fitted once more on every entry and is the fit's result.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from calibration import cuts, observation_fit
from calibration.families import branches_meet, curve_component_like
from calibration.fitting import FitResult
from calibration.joint import JointModel
from calibration.passes import OUTLIER_SD, by_name, fit_pass

FOLDS = 5
#: The flexible curve must beat the family by this many standard errors: at 2, on the paper's
#: own truth (small sweeps, 12 positions a sweep) a curve won A_250 and A_255 at +2.1 se, and on
#: a designed calibration's first round one won at +2.8 se; curves that a world needs win by
#: 7-33 se on every table world measured.
CHOICE_SE = 3.0
FOLD_SEED = 25
#: The full flexible fit's evaluations at most: from the family's solution it converges in 5-10
#: where the curves fit; where they cannot follow a family's kink (the paper's S and E have
#: one at their breakpoint), or the family's weights are far from the entries' noise, it crawls
#: on at gains the held-out error would not show. Where the curves win, the refit at their own
#: noise (``refit_noise``) goes on from there.
FLEX_MAX_NFEV = 12
FOLD_MAX_NFEV = 12         # each fold starts at the full fit's solution: a few steps suffice
#: A fold also stops at a step predicted to lower chi2 by less than this, at the full fit's
#: residual variance (its weights are the family's, whose misfit they carry): from the full
#: fit's solution two or three steps gain all a fold's held-out error shows.
FOLD_GAIN_TOL = 0.05
#: The refit at the curves' own noise (``refit_noise``) stops at a step predicted to lower chi2
#: (at unit reduced chi2) by less than this, a twentieth of the unit a standard error spans. It
#: starts at the curves' solution under the family's weights and is there in a step or two;
#: after that its steps move knots the entries barely see (where the light is about 0).
REFIT_GAIN_TOL = 0.05
#: The curves' first fit (``_curves_on_their_entries``) on every k-th row, about this many entries
FIRST_CURVES_ENTRIES = 60000
#: The curves' own tiny cut (``_curves_on_their_entries``), in sd of their residuals. Their fits
#: take the mean of a reading clipped at zero (``observation_fit.ClippedReading``), so the cut
#: sets which faint entries inform them, not a bias; at 3 sd (the family's) the last degrees
#: of a lensed S's tail (1-2 % of S) had no entry and read as 0; at 1 sd the first round of a
#: designed calibration (168 positions) chose a curve for the family's own A_255.
CURVES_TINY_SD = 1.5
#: The folds fit and score every k-th position's entries, about this many (all when fewer).
CV_ENTRIES = 20000
COMPONENT_SWEEPS = {"sensor": ("sensor",), "emitter": ("emitter",),
                    "amplitude": ("amplitude", "amplitude-low")}
#: The roughness prior's sd (the curve's second difference at the finest knot spacing, about
#: f'' h^2): weak beside the entries where they see a knot (a supported knot's value is known to
#: about 1e-3), decisive only where they barely do.
ROUGHNESS_SD = 0.1
ANGLE_BIN_DEG = 7.5
RANGE_BIN_CM = 1.0


@dataclass
class Choice:
    """The outcome: per factor label the kind chosen and the held-out comparison; the fits."""

    chosen: dict                    # label -> "family" | "flexible"
    heldout: dict                   # label -> comparison record
    flexible_joint: JointModel
    flexible_result: FitResult
    joint: JointModel | None = None         # the chosen mixture's fit (None: the family fit stands)
    result: FitResult | None = None
    residual_maps: dict = field(default_factory=dict)
    seconds: float = 0.0
    family_models: tuple = ()       # (S, E, {p: A_p}) of the family fit compared (its tolerant
    family_units: dict = field(default_factory=dict)   # models) and its per-unit factors
    reading: object = None          # the curves' own entries: the clipped reading's mean fitted

    @property
    def changed(self) -> bool:
        return any(v == "flexible" for v in self.chosen.values())

    def to_dict(self) -> dict:
        return {"rule": f"per factor, the held-out whitened squared prediction error of the entries "
                        f"of the sweep that moves its argument, {FOLDS}-fold over sweep positions; "
                        f"the flexible curve wins only if it lowers the sum by more than "
                        f"{CHOICE_SE:g} standard errors of the paired per-position differences",
                "folds": FOLDS, "chosen": dict(self.chosen), "components": self.heldout,
                "flexible_fit": self.flexible_result.summary(),
                "residual_maps": self.residual_maps, "seconds": round(self.seconds, 3)}


def flexible_components(joint: JointModel, res: FitResult, samples, used):
    """(S, E, {p: A_p}) flexible components started from the family fit ``res`` (its tolerant
    models: on data no family fits, the paper's branches may not meet), their free knots where
    the used entries are."""
    S, E, A = joint.models(res.values)
    units = joint.units(res.values)
    alpha = samples.alpha0[used] - units.sensor_offset_rad[samples.i[used]]
    beta = samples.beta[used] - units.emitter_offset_rad[samples.j[used]]
    amps = {}
    for p, model in A.items():
        r = samples.r[used & (samples.power == p)]
        amps[p] = curve_component_like(model, "amplitude", r if r.size else samples.r, p)
    return (curve_component_like(S, "sensor", alpha), curve_component_like(E, "emitter", beta), amps)


class RoughnessPrior:
    """``model`` (the joint model, or its observation-model view) with pseudo-entries appended:
    each flexible S and E curve's second differences, expected 0 with sd ROUGHNESS_SD."""

    def __init__(self, model, joint: JointModel):
        self.model, self.joint = model, joint
        self.names, self.x0 = model.names, model.x0
        self.lower, self.upper = model.lower, model.upper
        self.rows = []
        for key, comp in (("sensor", joint.sensor), ("emitter", joint.emitter)):
            if hasattr(comp, "roughness"):
                D, offset = comp.roughness()
                self.rows.append((joint.slices[key], D, offset))
        n = sum(D.shape[0] for _, D, _ in self.rows)
        self.extra_y = np.zeros(n)
        self.extra_sd = np.full(n, ROUGHNESS_SD)

    def _prior(self, theta):
        th = np.asarray(theta, dtype=float)
        return np.concatenate([D @ th[sl] + off for sl, D, off in self.rows]) if self.rows \
            else np.zeros(0)

    def predict(self, theta, samples=None):
        out = self.model.predict(theta, samples)
        return out if samples is not None else np.concatenate([out, self._prior(theta)])

    def _fill(self, J):
        n = self.extra_y.size
        P = J[J.shape[0] - n:]
        P[...] = 0.0
        k = 0
        for sl, D, _ in self.rows:
            P[k:k + D.shape[0], sl] = D
            k += D.shape[0]
        return J

    def jacobian(self, theta):
        return self._fill(self.model.jacobian(theta, pad=self.extra_y.size))

    def grouped_jacobian(self, theta):
        """The model's ``grouped_jacobian`` with the pseudo-entries' rows below, each its own."""
        n = self.extra_y.size
        G, inv = self.model.grouped_jacobian(theta, pad=n)
        if inv is not None:
            inv = np.concatenate([inv, G.shape[0] - n + np.arange(n)])
        return self._fill(G), inv


def position_folds(samples, k: int = FOLDS, seed: int = FOLD_SEED):
    """(fold 0..k-1, position index) of every entry, by its sweep position: (run, point) when
    the rows carry a point, else the row itself; positions dealt to folds in a seeded random
    order."""
    rows = samples.rows
    if "point" in rows.columns:
        key = rows["run"].astype(str) + "/" + rows["point"].astype(str)
    else:
        key = rows.index.astype(str)
    codes, uniques = _factorize(key.to_numpy())
    order = np.random.default_rng(seed).permutation(len(uniques))
    fold_of_position = np.empty(len(uniques), dtype=np.int64)
    fold_of_position[order] = np.arange(len(uniques)) % k
    return fold_of_position[codes][samples.row], codes[samples.row]


def _factorize(values):
    uniques, codes = np.unique(values, return_inverse=True)
    return codes, uniques


def _component_entries(samples, used, label: str) -> np.ndarray:
    """The used entries that judge ``label``: its sweep's (power p's, for A_p), or all used."""
    role, _, power = label.partition(".")
    sweep = samples.rows["sweep"].astype(str).to_numpy()[samples.row] if "sweep" in samples.rows \
        else np.full(samples.y.shape, "unknown")
    sel = used & np.isin(sweep, COMPONENT_SWEEPS[role])
    if power:
        sel &= samples.power == int(power)
    if not sel.any():
        sel = used & (samples.power == int(power)) if power else used.copy()
    return sel


def _z2(joint, res, samples, keep, sd, observation) -> np.ndarray:
    """Whitened squared prediction error of the entries ``keep`` under the fit, each capped at
    OUTLIER_SD^2 (the fits' own outlier cut): an entry that far off is an outlier to either
    fit, and one held-out entry closer in than a fold's data (where a curve's first knot is
    barely seen) must not decide a factor by itself."""
    lam = joint.predict(res.values, samples.subset(keep))
    mean = lam if observation is None else observation.mean(lam)
    z = (samples.y[keep] - mean) / sd[keep]
    return np.minimum(z * z, OUTLIER_SD ** 2)


def _curves_on_their_entries(fit, samples, used, eligible, sd, family_joint, family_res):
    """The curves' first fit and the entries they keep: the family's cuts (tiny by its lambda,
    far from it) left out every entry the family mispredicts, and so the light a wrong family
    says is not there. First the family's entries and every eligible one measured at least
    SD_MARGIN sd (light seen); then the cuts again at the curves' own lambda (tiny below
    CURVES_TINY_SD sd, an outlier beyond OUTLIER_SD), which is free of the selection on the
    measured value, and the curves once more from there, their free knots where those entries
    are, fitting the mean of a reading clipped at zero (``observation_fit.ClippedReading`` at
    the curves' noise): the faint entries read high by up to 0.4 sd. Returns (entries,
    components, joint, result, the clipped reading)."""
    seen = used | (eligible & (samples.y >= cuts.SD_MARGIN * sd))
    # the first fit only places the second's cuts: every k-th row's entries suffice
    stride = max(1, int(np.ceil(int(seen.sum()) / FIRST_CURVES_ENTRIES)))
    seen &= samples.row % stride == 0
    comps = flexible_components(family_joint, family_res, samples, seen)
    joint, res = fit(comps, seen, by_name(family_joint, family_res), FLEX_MAX_NFEV)
    lam = joint.predict(res.values, samples)
    # the cuts at the curves' own noise: the family's weights carry its misfit (on the
    # datasheet world 5.7 counts of shot-like sd for the pipeline's 1.1)
    resid = (samples.y - lam)[seen]
    sd_curves = max(1.4826 * float(np.median(np.abs(resid - np.median(resid)))), 1e-3)
    keep = eligible & (lam >= CURVES_TINY_SD * sd_curves) \
        & (np.abs(samples.y - lam) <= OUTLIER_SD * sd_curves)
    reading = observation_fit.ClippedReading(sd_curves)
    comps = flexible_components(joint, res, samples, keep)
    joint, res = fit(comps, keep, by_name(joint, res), FLEX_MAX_NFEV, mean=reading)
    return keep, comps, joint, res, reading


def choose(*, samples, used, sd, observation, family_joint: JointModel, family_res: FitResult,
           fit_units: bool, offset_gauge: str, row_weight=None, progress=None,
           eligible=None) -> Choice:
    """The flexible fit, the held-out comparison and (when a factor changes) the mixture's fit.
    sd: per-entry weights (counts) of the family fit's last pass; observation: its observation
    model when that pass fitted the mean of a reported entry (None: lambda itself).
    eligible: the entries a fit may use at all (clean, not saturated, off the pole, no
    outlier); given, with lambda itself fitted, the curves choose their own entries
    (``_curves_on_their_entries``) and the mixture is fitted on those (``Choice.used``); the
    held-out comparison stays on the family's entries, where both were judged before."""
    t0 = time.perf_counter()
    sd = np.broadcast_to(np.asarray(sd, dtype=float), samples.y.shape)

    def log(msg):
        if progress is not None:
            progress(msg)

    def fit(comps, keep, start, max_nfev=200, mean=None, gain_tol=0.0):
        # the normal equations (lean) at every size: the curves' many columns make trf's SVD
        # of the Jacobian the cost of the whole comparison
        return fit_pass(samples=samples, keep=keep, comps=comps, sd=sd, start=start, loss="linear",
                        f_scale=1.0, fit_units=fit_units, fixed_units=None,
                        offset_gauge=offset_gauge,
                        observation=mean if mean is not None else observation,
                        max_nfev=max_nfev, row_weight=row_weight, lean=True, prior=RoughnessPrior,
                        gain_tol=gain_tol)

    fam_comps = (family_joint.sensor, family_joint.emitter, family_joint.amplitudes)
    fam_values = by_name(family_joint, family_res)
    own = used      # the entries of the curves' fits; the comparison stays on the family's
    reading = None
    if eligible is not None and observation is None:
        own, flex_comps, flex_joint, flex_res, reading = _curves_on_their_entries(
            fit, samples, used, eligible, sd, family_joint, family_res)
    else:
        flex_comps = flexible_components(family_joint, family_res, samples, used)
        flex_joint, flex_res = fit(flex_comps, used, fam_values, FLEX_MAX_NFEV)
    flex_values = by_name(flex_joint, flex_res)
    log(f"fit: flexible curves ({len(flex_res.values)} parameters): chi2/dof "
        f"{flex_res.reduced_chi2:.3f} (families {family_res.reduced_chi2:.3f}), "
        f"{flex_res.nfev} evaluations")

    fold, position = position_folds(samples)
    stride = max(1, int(np.ceil(int(used.sum()) / CV_ENTRIES)))
    cv = used & (position % stride == 0) if stride > 1 else used
    z2 = {"family": np.full(samples.y.shape, np.nan), "flexible": np.full(samples.y.shape, np.nan)}
    for name, comps, values, full in (("family", fam_comps, fam_values, family_res),
                                      ("flexible", flex_comps, flex_values, flex_res)):
        # a fold's chi2 is in the full fit's weights: its gain_tol at their residual variance
        tol = FOLD_GAIN_TOL * full.reduced_chi2
        for k in range(FOLDS):
            test = cv & (fold == k)
            if not test.any():
                continue
            j, r = fit(comps, cv & (fold != k), values, FOLD_MAX_NFEV, gain_tol=tol)
            z2[name][test] = _z2(j, r, samples, test, sd, observation)

    labels = ["sensor", "emitter"] + [f"amplitude.{p}" for p in sorted(family_joint.amplitudes)]
    chosen, heldout = {}, {}
    for label in labels:
        sel = _component_entries(samples, cv, label) & np.isfinite(z2["family"]) \
            & np.isfinite(z2["flexible"])
        heldout[label], chosen[label] = _compare(z2["family"][sel], z2["flexible"][sel], position[sel])
        rec = heldout[label]
        comp = getattr(family_joint, label, None)
        if chosen[label] == "family" and comp is not None \
                and not branches_meet(comp, family_res.values[family_joint.slices[label]]):
            # no model of the family at all (models.json refuses it): the curve stands in
            chosen[label] = rec["winner"] = "flexible"
            rec["note"] = "the family's two branches never meet (no breakpoint)"
        log(f"fit: held-out {label}: families {rec['family_mean_z2']:.3f}, flexible "
            f"{rec['flexible_mean_z2']:.3f} per entry ({rec['z']:+.1f} se) -> {chosen[label]}"
            + (f" ({rec['note']})" if "note" in rec and rec["winner"] == "flexible" else ""))

    choice = Choice(chosen, heldout, flex_joint, flex_res)
    choice.used = own
    choice.reading = reading
    choice.family_models = family_joint.models(family_res.values)
    u = family_joint.units(family_res.values)
    choice.family_units = {"sensor_gain": u.sensor_gain, "emitter_gain": u.emitter_gain,
                           "sensor_offset_rad": u.sensor_offset_rad,
                           "emitter_offset_rad": u.emitter_offset_rad}
    if all(v == "flexible" for v in chosen.values()):
        # the mixture is the curves, fitted on these entries already: refit_noise goes on
        # from their solution at the weights of their own noise
        choice.joint, choice.result = flex_joint, flex_res
        log("fit: the chosen models are the curves: every factor flexible")
    elif choice.changed:
        S = flex_comps[0] if chosen["sensor"] == "flexible" else fam_comps[0]
        E = flex_comps[1] if chosen["emitter"] == "flexible" else fam_comps[1]
        A = {p: (flex_comps[2][p] if chosen[f"amplitude.{p}"] == "flexible" else c)
             for p, c in fam_comps[2].items()}
        start = {**fam_values, **flex_values}
        choice.joint, choice.result = fit((S, E, A), own, start, mean=reading)
        log(f"fit: the chosen models: chi2/dof {choice.result.reduced_chi2:.3f}, "
            f"{choice.result.nfev} evaluations")
    choice.residual_maps = residual_maps(samples, used, sd, observation,
                                         {"family": (family_joint, family_res),
                                          "flexible": (flex_joint, flex_res)})
    choice.seconds = time.perf_counter() - t0
    return choice


def refit_noise(choice: Choice, *, samples, used, observation, noise_fitter, fit_units: bool,
                offset_gauge: str, row_weight=None):
    """After a factor changed: the observation model again from the chosen fit's residuals (the
    family's misfit had inflated it), and the chosen models refitted at those weights.
    Returns (noise fit, observation model, per-entry sd): the Gaussian member's noise refitted
    (``noise_fitter``), or the firmware statistic's conversion sigma by maximum likelihood."""
    lam = choice.joint.predict(choice.result.values, samples)
    if observation is None:
        mean = lam if choice.reading is None else choice.reading.mean(lam)
        noise = noise_fitter((samples.y - mean)[used], lam[used])
        obs, sd = observation_fit.gaussian_of(noise), noise.sd_at(lam)
        # the curves' own entries: the clipped reading's mean at the noise refitted
        mean_obs = None if choice.reading is None \
            else observation_fit.ClippedReading(float(np.asarray(noise.sd_at(np.zeros(1)))[0]))
    else:
        fitted = observation_fit.fit_firmware_sigma(observation, samples.y[used], lam[used])
        obs = observation_fit.firmware(fitted.sigma, observation.ambient)
        sd = np.ones_like(lam)
        sd[used] = obs.sd(lam[used])
        mean_obs = obs
    comps = (choice.joint.sensor, choice.joint.emitter, choice.joint.amplitudes)
    choice.joint, choice.result = fit_pass(
        samples=samples, keep=used, comps=comps, sd=sd, start=by_name(choice.joint, choice.result),
        loss="linear", f_scale=1.0, fit_units=fit_units, fixed_units=None, offset_gauge=offset_gauge,
        observation=mean_obs, row_weight=row_weight, lean=True, prior=RoughnessPrior,
        gain_tol=REFIT_GAIN_TOL)
    lam = choice.joint.predict(choice.result.values, samples)
    resid = samples.y[used] - (lam[used] if mean_obs is None else mean_obs.mean(lam[used]))
    noise = noise_fitter(resid, lam[used])
    gaussian = observation is None
    return noise, (observation_fit.gaussian_of(noise) if gaussian else obs), sd


def _compare(z2_fam: np.ndarray, z2_flex: np.ndarray, position: np.ndarray):
    """The held-out record of one factor and the kind it chooses."""
    n = z2_fam.size
    if n == 0:
        return {"entries": 0, "positions": 0, "family_mean_z2": float("nan"),
                "flexible_mean_z2": float("nan"), "difference": 0.0, "se": float("nan"),
                "z": 0.0, "winner": "family", "note": "no held-out entries"}, "family"
    codes, _ = _factorize(position)
    d = np.bincount(codes, weights=z2_fam - z2_flex)          # per position: family - flexible
    total = float(d.sum())
    se = float(np.sqrt(d.size * np.var(d, ddof=1))) if d.size > 1 else float("inf")
    z = total / se if se > 0 else 0.0
    winner = "flexible" if z > CHOICE_SE else "family"
    fam, flex = float(np.mean(z2_fam)), float(np.mean(z2_flex))
    return {"entries": int(n), "positions": int(d.size), "family_mean_z2": fam,
            "flexible_mean_z2": flex, "difference": total, "se": se, "z": float(z),
            "winner": winner,
            "improvement": float((fam - flex) / fam) if fam > 0 else 0.0}, winner


def residual_maps(samples, used, sd, observation, fits: dict) -> dict:
    """Per factor, the mean whitened residual of its sweep's entries binned by its argument
    (|alpha| or |beta| in deg, r in cm) and by range band (the rows' R, cm), for each fit."""
    out = {}
    R = samples.rows["range_cm"].to_numpy(float)[samples.row]
    resid = {}
    for name, (joint, res) in fits.items():
        lam = joint.predict(res.values, samples.subset(used))
        mean = lam if observation is None else observation.mean(lam)
        r = np.full(samples.y.shape, np.nan)
        r[used] = (samples.y[used] - mean) / sd[used]
        resid[name] = r
    labels = ["sensor", "emitter"] + [f"amplitude.{p}" for p in sorted(samples.powers)]
    for label in labels:
        sel = _component_entries(samples, used, label)
        if not sel.any():
            continue
        role = label.partition(".")[0]
        if role == "amplitude":
            x, unit, step = samples.r[sel], "cm", RANGE_BIN_CM
        else:
            ang = samples.alpha0 if role == "sensor" else samples.beta
            x, unit, step = np.rad2deg(np.abs(ang[sel])), "deg", ANGLE_BIN_DEG
        lo = np.floor(x.min() / step) * step
        edges = np.arange(lo, x.max() + step, step)
        bands = _range_bands(R[sel])
        rec = {"x_unit": unit, "x_edges": [float(e) for e in edges],
               "range_bands_cm": [[float(a), float(b)] for a, b in bands], "entries": [], }
        xb = np.clip(np.digitize(x, edges) - 1, 0, len(edges) - 2)
        counts = []
        for name in fits:
            grid = []
            for a, b in bands:
                inb = (R[sel] >= a) & (R[sel] <= b)
                n = np.bincount(xb[inb], minlength=len(edges) - 1)
                s = np.bincount(xb[inb], weights=resid[name][sel][inb], minlength=len(edges) - 1)
                with np.errstate(invalid="ignore", divide="ignore"):
                    grid.append([float(v) if c >= 3 else None for v, c in zip(s / n, n)])
                if name == next(iter(fits)):
                    counts.append([int(c) for c in n])
            rec[name] = grid
        rec["entries"] = counts
        out[label] = rec
    return out


def _range_bands(R: np.ndarray, most: int = 4):
    """Up to ``most`` bands of the rows' range R (cm): each distinct R when there are few (the
    sensor and emitter sweeps' fixed ranges), else quantile bands."""
    u = np.unique(np.round(R, 1))
    if u.size <= most:
        return [(float(v) - 0.05, float(v) + 0.05) for v in u]
    q = np.quantile(R, np.linspace(0, 1, most + 1))
    return [(float(q[k]), float(q[k + 1])) for k in range(most)]
