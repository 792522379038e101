"""Fit S, E, A_p, per-unit gains/offsets and the noise model to all entries of sweep runs.

``fit_runs(frames, ...) -> FitReport``: one joint fit of
lambda_ij = g_i h_j S(alpha_ij - o_i) E(beta_ij) A_p(r_ij) to every usable entry of every
matrix of every run (sensor, emitter, amplitude, amplitude-low sweeps alike).

Passes (each a ``calibration.fitting.fit_least_squares`` run):
0. soft_l1 loss (scale 20 counts), unweighted, on a row subsample; generic starts; entries
   selected by their measured value (>= 6 counts, below the saturation cut);
1. soft_l1 loss (scale 5 counts) from there; then the noise sd is the MAD of its
   residuals and rows whose entries mostly disagree with it are outlier rows;
2. Huber loss (scale 3 sd) on all clean rows, entries selected by the fitted
   intensity (cuts.py); entries beyond 5 sd are outlier entries;
3. linear loss, weighted by the noise model fitted to pass 2's residuals, on
   the clean entries: its Jacobian gives the covariance, chi2, AIC, BIC.
Then the noise model is refitted on pass 3's residuals, and each stand-in is
fitted in place of its factor (its own parameters and the amplitude scales a_p
free, everything else held at the fit) with the same weights, on every k-th row
of the used entries (about 20000), and scored (chi2, AIC, BIC, rms) on all of them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pandas as pd

from analysis.allocator import release_freed_memory
from analysis.errors import InputError
from analysis.models import ModelSet, NoiseModel
from analysis.platform import Platform
from calibration import cuts
from calibration.blas import one_blas_thread
from calibration.families import (AMPLITUDE_STAND_INS, EMITTER_STAND_INS, SENSOR_STAND_INS, Component,
                                  amplitude_component, emitter_component, sensor_component)
from calibration.fitting import FitResult, fit_least_squares
from calibration.joint import JointModel, Units
from calibration.noise import NoiseFit, fit_noise
from calibration.samples import Samples, build_samples

INITIAL_MIN_COUNTS = 6.0     # pass 0/1: entries measured below this are left out
START_SCALE_COUNTS = 20.0    # pass 0: robust loss scale from the generic start
SOFT_L1_SCALE_COUNTS = 5.0   # pass 1: robust loss scale before the noise is known
HUBER_SCALE_SD = 3.0         # pass 2: robust loss scale in noise sd
OUTLIER_SD = 5.0             # an entry this many sd off the fit is an outlier
OUTLIER_ROW_FRACTION = 0.25  # a row with this fraction of outlier entries is an outlier row
SUBSAMPLE_ENTRIES = 60000    # passes 0 and 1 use every k-th row to stay near this many entries
STAND_IN_ENTRIES = 20000    # stand-ins are fitted on every k-th row's used entries, then scored on all
MAX_OUTLIER_ROWS_LISTED = 200

NORMALISATION = ("S(0) = 1 and E(0) = 0.9375 held fixed (the paper's eqs. 19-20); A_p carries the "
                 "overall scale; sensor and emitter gains have geometric mean 1")


@dataclass
class StandIn:
    """One stand-in fitted in place of one factor, and how much worse it is than the paper's."""

    factor: str
    family: str
    params: dict
    fit: FitResult
    delta_aic: float
    delta_bic: float
    delta_rms_counts: float

    def to_dict(self) -> dict:
        return {"factor": self.factor, "family": self.family, "params": self.params,
                "aic": self.fit.aic, "bic": self.fit.bic, "delta_aic": self.delta_aic,
                "delta_bic": self.delta_bic, "rms_residual_counts": self.fit.rms_counts,
                "delta_rms_counts": self.delta_rms_counts, "reduced_chi2": self.fit.reduced_chi2}


@dataclass
class FitReport:
    """Everything a fit produced: the ModelSet, statistics, cuts, stand-ins, provenance."""

    models: ModelSet
    fit: FitResult
    joint: JointModel
    noise: NoiseFit
    samples: Samples
    used: np.ndarray                 # (N,) entries in the final fit
    cut: dict                        # reason -> (N,) bool
    outlier_rows: np.ndarray         # row indices (into samples.rows)
    ceiling: cuts.Ceiling
    stand_ins: list[StandIn] = field(default_factory=list)
    derived: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def units(self) -> Units:
        return self.joint.units(self.fit.values)

    def stand_in(self, factor: str, family: str) -> StandIn:
        for s in self.stand_ins:
            if s.factor == factor and s.family == family:
                return s
        raise KeyError((factor, family))

    def to_dict(self) -> dict:
        """The models.json content (ModelSet.to_dict plus fit, stand_ins, noise_detail, provenance)."""
        return self.models.to_dict()


# -- helpers ------------------------------------------------------------------------------

def _log(progress, msg):
    if progress is not None:
        progress(msg)


def _row_stride(samples: Samples) -> int:
    n_rows = len(samples.rows)
    per_row = max(samples.n_entries / max(n_rows, 1), 1.0)
    return max(1, int(np.ceil(n_rows * per_row / SUBSAMPLE_ENTRIES)))


def _initial_components(s: Samples, keep: np.ndarray):
    S, E = sensor_component(), emitter_component()
    S0, E0 = S.build(S.start), E.build(E.start)
    se = np.real(S0(s.alpha0)) * np.real(E0(s.beta))
    amps = {}
    for p in s.powers:
        sel = (s.power == p)
        good = sel & keep & (se > 0.3)
        if good.sum() < 10:
            good = sel & keep & (se > 0.05)
        if good.sum() < 3:
            raise InputError(f"power {p}: too few usable entries to fit an amplitude model")
        scale = float(np.median(s.y[good] * s.r[good] ** 2 / se[good]))
        amps[p] = amplitude_component(p, r_max_cm=float(s.r[sel].max()), scale=scale,
                                      r_typical_cm=float(np.median(s.r[good])))
    return S, E, amps


def _start_for(joint: JointModel, values_by_name: dict) -> np.ndarray:
    """A start vector for ``joint`` taking every parameter it shares by name from a previous fit."""
    x = joint.x0.copy()
    for k, name in enumerate(joint.names):
        if name in values_by_name:
            x[k] = values_by_name[name]
    return np.clip(x, joint.lower, joint.upper)


def _fit_pass(samples, keep, comps, sd, x0, loss, f_scale, fit_units, fixed_units, gauge,
              extra_params=0):
    S, E, amps = comps
    sub = samples.subset(keep)
    joint = JointModel(sub, S, E, amps, fit_units=fit_units, fixed_units=fixed_units, offset_gauge=gauge)
    start = joint.x0 if x0 is None else _start_for(joint, x0)
    sd_sub = np.broadcast_to(np.asarray(sd, dtype=float), samples.y.shape)[keep]
    release_freed_memory()    # the previous pass's arrays, before this one's Jacobians
    res = fit_least_squares(joint, sub.y, sd_sub, start, loss=loss, f_scale=f_scale,
                            extra_params=extra_params)
    return joint, res


def _by_name(joint: JointModel, res: FitResult) -> dict:
    return dict(zip(joint.names, res.values))


def _mad_sd(e: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(e - np.median(e))))


def _outlier_rows(samples: Samples, z: np.ndarray, considered: np.ndarray) -> np.ndarray:
    """Rows where at least OUTLIER_ROW_FRACTION of the considered entries are beyond OUTLIER_SD."""
    n_rows = len(samples.rows)
    total = np.bincount(samples.row[considered], minlength=n_rows)
    bad = np.bincount(samples.row[considered & (np.abs(z) > OUTLIER_SD)], minlength=n_rows)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(total > 0, bad / np.maximum(total, 1), 0.0)
    return np.flatnonzero((bad >= 1) & (frac >= OUTLIER_ROW_FRACTION))


def _derived(joint: JointModel, res: FitResult) -> dict:
    """Breakpoints and per-unit gains/offsets with delta-method standard errors."""
    out = {}
    names = res.names
    cov = res.cov

    def delta(fun, label, unit=""):
        base = fun(res.values)
        grad = np.zeros(len(names))
        for k in range(len(names)):
            h = 1e-6 * max(1.0, abs(res.values[k]))
            v = res.values.copy()
            v[k] += h
            grad[k] = (fun(v) - base) / h
        with np.errstate(invalid="ignore"):
            se = float(np.sqrt(max(grad @ cov @ grad, 0.0)))
        out[label] = {"value": float(base), "stderr": se, **({"unit": unit} if unit else {})}

    S, E, _ = joint.models(res.values)
    if hasattr(S, "breakpoint"):
        delta(lambda v: joint.models(v)[0].breakpoint, "sensor.breakpoint", "rad")
    if hasattr(E, "breakpoint"):
        delta(lambda v: joint.models(v)[1].breakpoint, "emitter.breakpoint", "rad")
    if joint.fit_units:
        n = joint.n
        for i in range(n):
            delta(lambda v, i=i: joint.units(v).sensor_gain[i], f"units.sensor_gain.{i}")
        for j in range(n):
            delta(lambda v, j=j: joint.units(v).emitter_gain[j], f"units.emitter_gain.{j}")
        for i in range(n):
            delta(lambda v, i=i: np.rad2deg(joint.units(v).sensor_offset_rad[i]),
                  f"units.sensor_offset_deg.{i}", "deg")
    return out


def _stand_in_specs(joint: JointModel, res: FitResult, samples: Samples, used: np.ndarray):
    """(factor, family, (S, E, amps)) for every stand-in: the stand-in's own parameters and the
    amplitude scales a_p free, everything else held at the paper fit."""
    by_name = _by_name(joint, res)

    def held(comp: Component, keep=()) -> Component:
        return comp.held([by_name[n] for n in comp.names()], keep)

    S_held, E_held = held(joint.sensor), held(joint.emitter)
    A_scaled = {p: held(c, ("a",)) for p, c in joint.amplitudes.items()}
    A_held = {p: held(c) for p, c in joint.amplitudes.items()}
    out = []
    for fam in SENSOR_STAND_INS:
        out.append(("sensor", fam, (sensor_component(fam), E_held, A_scaled)))
    for fam in EMITTER_STAND_INS:
        out.append(("emitter", fam, (S_held, emitter_component(fam), A_scaled)))
    _, _, A_models = joint.models(res.values)
    for fam in AMPLITUDE_STAND_INS:
        amps = {}
        for p, model in A_models.items():
            r = samples.r[used & (samples.power == p)]
            lam = np.real(model(r))
            pos = lam > 0
            if fam == "inverse-square":
                start = (float(np.median(lam[pos] * r[pos] ** 2)),)
            else:
                slope, icpt = np.polyfit(r[pos], np.log(lam[pos]), 1)
                s = -1.0 / slope if slope < 0 else float(np.median(r))
                start = (float(np.exp(icpt)), float(s))
            amps[p] = amplitude_component(p, fam).with_start(start)
        out.append(("amplitude", fam, (S_held, E_held, amps)))
    return out


def _saturation_summary(samples: Samples, sat: np.ndarray) -> dict:
    """Where saturation happened: count per power and the largest centre distance R with a cut."""
    rows = samples.rows
    out = {}
    for p in samples.powers:
        sel = sat & (samples.power == p)
        r_rows = rows["range_cm"].to_numpy()[np.unique(samples.row[sel])] if sel.any() else np.array([])
        out[str(p)] = {"entries": int(sel.sum()),
                       "rows_with_cut": int(r_rows.size),
                       "saturates_below_R_cm": float(r_rows.max()) if r_rows.size else None}
    return out


def _provenance(samples: Samples, frames, used, cut, outlier_rows, ceiling, sd) -> dict:
    rows = samples.rows
    runs = []
    for run, grp in rows.groupby("run", sort=False):
        idx = grp.index.to_numpy()
        in_fit = np.isin(samples.row, idx) & used
        runs.append({"run": str(run), "rows": int(len(grp)),
                     "sweeps": sorted(str(x) for x in grp["sweep"].unique()),
                     "powers": sorted(int(x) for x in grp["power"].unique()),
                     "entries_used": int(in_fit.sum())})
    listed = []
    for k in outlier_rows[:MAX_OUTLIER_ROWS_LISTED]:
        r = rows.iloc[int(k)]
        listed.append({c: (r[c].item() if hasattr(r[c], "item") else r[c])
                       for c in ("run", "sweep", "point", "repeat", "range_cm", "theta_deg", "phi_deg")
                       if c in rows.columns})
    n_total = sum(len(f) for f in frames)
    return {
        "runs": runs,
        "rows_total": int(n_total),
        "rows_used": int(len(rows) - len(outlier_rows)),
        "rows_dropped": {k: int(v) for k, v in samples.dropped.items() if k != "not_finite_entries"},
        "entries_total": int(samples.n_entries + samples.dropped.get("not_finite_entries", 0)),
        "entries_used": int(used.sum()),
        "cuts": {
            "rules": {
                "failed": "rows with status != ok dropped",
                "spurious": "rows the rig flagged spurious dropped",
                "saturated": f"measured >= ceiling - margin, or fitted >= ceiling - margin - {cuts.SD_MARGIN:g} sd; "
                             f"margin = max({cuts.SD_MARGIN:g} sd, {100 * cuts.MARGIN_FRACTION:g} % of the ceiling)",
                "tiny": f"fitted intensity < {cuts.SD_MARGIN:g} noise sd (readings clip at zero there)",
                "near_pole": f"closer than r0 + {cuts.POLE_CUT_CM:g} cm to the pole of A(r) = a/(r - r0)^2 + c",
                "outlier_rows": f">= {100 * OUTLIER_ROW_FRACTION:g} % of a row's entries beyond {OUTLIER_SD:g} sd",
                "outlier_entries": f"entries beyond {OUTLIER_SD:g} sd of the robust fit",
            },
            "not_finite_entries": int(samples.dropped.get("not_finite_entries", 0)),
            **{k: int(v.sum()) for k, v in cut.items()},
            "saturation": _saturation_summary(samples, cut["saturated"]),
            "ceiling": ceiling.to_dict(),
            "noise_sd_for_cuts_counts": float(np.median(sd)),
        },
        "outlier_rows": {"count": int(len(outlier_rows)), "listed": listed},
    }


# -- the fit ------------------------------------------------------------------------------

def fit_runs(frames: list[pd.DataFrame], *, platform: Platform | None = None,
             adc_ceiling: float | None = None, fit_units: bool = True,
             offset_gauge: str = "free", stand_ins: bool = True,
             progress: Callable[[str], None] | None = None) -> FitReport:
    """Fit the paper's families (and the stand-ins) to sweep runs; see the module docstring.

    frames: DataFrames as ``rig.load_run`` returns them (one per run). adc_ceiling: entry
    counts at which readings saturate (None: estimated from the pile-up in the data).
    fit_units: fit per-sensor/per-emitter gains and per-sensor offsets. offset_gauge:
    "mean-zero" (offsets sum to 0) or "free" (all n offsets; S is even so a common one is seen).
    """
    with one_blas_thread():
        return _fit_runs(frames, platform, adc_ceiling, fit_units, offset_gauge, stand_ins, progress)


def _fit_runs(frames, platform, adc_ceiling, fit_units, offset_gauge, stand_ins, progress) -> FitReport:
    t_start = time.perf_counter()
    platform = platform or Platform.droplet()
    samples = build_samples(frames, platform)
    y = samples.y
    _log(progress, f"fit: {len(samples.rows)} usable rows, {samples.n_entries} entries, "
                   f"powers {samples.powers}")
    ceiling = cuts.Ceiling(float(adc_ceiling), float(np.max(y)), 0, 0.0, 0.0) if adc_ceiling is not None \
        else cuts.estimate_ceiling(y)
    top = ceiling.value

    # pass 0 and 1: a row subsample, entries chosen by their measured value
    sd0 = 2.0
    keep0 = (y >= INITIAL_MIN_COUNTS) & ~cuts.saturated(y, None, top, sd0)
    comps = _initial_components(samples, keep0)
    stride = _row_stride(samples)
    sub = keep0 & (samples.row % stride == 0)
    joint, res = _fit_pass(samples, sub, comps, 1.0, None, "soft_l1", START_SCALE_COUNTS, fit_units, None,
                           offset_gauge)
    _log(progress, f"fit: pass 0 (soft_l1, 1/{stride} of rows): rms {res.rms_counts:.2f} counts, {res.nfev} evaluations")
    joint, res = _fit_pass(samples, sub, comps, 1.0, _by_name(joint, res), "soft_l1",
                           SOFT_L1_SCALE_COUNTS, fit_units, None, offset_gauge)
    x1 = _by_name(joint, res)
    lam1 = joint.predict(res.values, samples)
    sd1 = max(_mad_sd(res.residuals[np.abs(res.residuals) < 10 * SOFT_L1_SCALE_COUNTS]), 0.1)
    _log(progress, f"fit: pass 1 (soft_l1): noise sd ~ {sd1:.2f} counts (MAD)")

    # outlier rows: their entries disagree with the robust fit wherever signal is expected
    z1 = (y - lam1) / sd1
    pole = cuts.near_pole(samples.r, samples.power, joint.models(res.values)[2])
    expected_sat = cuts.saturated(np.zeros_like(y), lam1, top, sd1) | pole
    considered = ~expected_sat & (~cuts.tiny(lam1, sd1) | (np.abs(z1) > OUTLIER_SD))
    bad_rows = _outlier_rows(samples, z1, considered)
    clean = ~np.isin(samples.row, bad_rows)

    # pass 2: all clean rows, entries chosen by the fitted intensity, Huber loss
    sat = cuts.saturated(y, lam1, top, sd1) | pole
    small = cuts.tiny(lam1, sd1)
    keep2 = clean & ~sat & ~small
    del lam1, z1, expected_sat, considered     # every entry's: freed before the next pass
    joint, res = _fit_pass(samples, keep2, comps, sd1, x1, "huber", HUBER_SCALE_SD, fit_units, None,
                           offset_gauge)
    lam2 = joint.predict(res.values, samples)
    z2 = (y - lam2) / sd1
    _log(progress, f"fit: pass 2 (huber, {int(keep2.sum())} entries): rms {res.rms_counts:.2f} counts, {res.nfev} evaluations")

    # outlier rows again, from the better fit; then the noise model from the clean residuals
    pole = cuts.near_pole(samples.r, samples.power, joint.models(res.values)[2])
    expected_sat = cuts.saturated(np.zeros_like(y), lam2, top, sd1) | pole
    considered = ~expected_sat & (~cuts.tiny(lam2, sd1) | (np.abs(z2) > OUTLIER_SD))
    bad_rows = _outlier_rows(samples, z2, considered)
    clean = ~np.isin(samples.row, bad_rows)
    keep2 = clean & ~cuts.saturated(y, lam2, top, sd1) & ~cuts.tiny(lam2, sd1)
    sat = cuts.saturated(y, lam2, top, sd1) & ~pole
    outlier_entries = clean & ~sat & ~pole & (np.abs(z2) > OUTLIER_SD)
    inl = keep2 & ~outlier_entries & ~pole
    noise2 = fit_noise((y - lam2)[inl], lam2[inl])
    sd = noise2.sd_at(lam2)
    del z2, expected_sat, considered
    sat = cuts.saturated(y, lam2, top, sd) & ~pole
    small = cuts.tiny(lam2, sd) & ~sat & ~pole
    used = clean & ~sat & ~small & ~pole & ~outlier_entries
    del lam2
    joint, res = _fit_pass(samples, used, comps, sd, _by_name(joint, res), "linear", 1.0, fit_units,
                           None, offset_gauge)
    lam3 = joint.predict(res.values, samples)
    noise = fit_noise((y - lam3)[used], lam3[used])
    _log(progress, f"fit: pass 3 (weighted, {int(used.sum())} entries): chi2/dof {res.reduced_chi2:.3f}, "
                   f"noise {noise.model} sigma {noise.sigma:.3f} counts, {res.nfev} evaluations")

    final_units = joint.units(res.values)
    S_model, E_model, A_models = joint.models(res.values, tolerant=False)
    by_name = _by_name(joint, res)
    derived = _derived(joint, res)

    stand = []
    if stand_ins:
        n_used = int(used.sum())
        k_sub = max(1, int(np.ceil(n_used / STAND_IN_ENTRIES)))
        fit_sub = used & (samples.row % k_sub == 0)
        all_used = samples.subset(used)
        for factor, fam, comp in _stand_in_specs(joint, res, samples, used):
            held = res.p - sum(1 for n in res.names if n.startswith("amplitude.")) if factor == "amplitude" \
                else res.p - sum(1 for n in res.names if n.startswith("amplitude.") and n.endswith(".a"))
            j2, r2 = _fit_pass(samples, fit_sub, comp, sd, None, "linear", 1.0, False, final_units,
                               offset_gauge, extra_params=held)
            if k_sub > 1:   # the stand-in's goodness of fit on every used entry, as the paper fit's
                lam_all = j2.predict(r2.values, all_used)
                w_all = (y[used] - lam_all) / sd[used]
                r2 = FitResult(r2.names, r2.values, r2.stderr, r2.cov, n_used, float(w_all @ w_all),
                               float(np.sqrt(np.mean((y[used] - lam_all) ** 2))), r2.success, r2.message,
                               r2.nfev, w_all, lam_all, held)
            S2, E2, A2 = j2.models(r2.values)
            params = {"sensor": S2.params, "emitter": E2.params}.get(factor) or \
                {str(p): m.params for p, m in A2.items()}
            if factor != "amplitude":
                params = {**params, "amplitude_scale": {str(p): m.params["a"] for p, m in A2.items()}}
            stand.append(StandIn(factor, fam, params, r2, r2.aic - res.aic, r2.bic - res.bic,
                                 r2.rms_counts - res.rms_counts))
            _log(progress, f"fit: stand-in {factor} {fam}: delta AIC {r2.aic - res.aic:+.1f}, "
                           f"rms {r2.rms_counts:.2f} counts, {r2.nfev} evaluations")

    cut = {"saturated": clean & sat, "near_pole": clean & pole, "tiny": clean & small,
           "outlier_rows": ~clean, "outlier_entries": outlier_entries & ~sat & ~small}
    prov = _provenance(samples, frames, used, cut, bad_rows, ceiling, sd)
    seconds = time.perf_counter() - t_start

    fit_info = {
        "method": "joint weighted least squares of lambda_ij = g_i h_j S(alpha_ij - o_i) E(beta_ij) "
                  "A_p(r_ij) over every entry of every matrix (calibration.fitting: bounded "
                  "Levenberg-Marquardt on the normal equations, or scipy trf for small passes); "
                  "covariance = (J^T J)^-1 chi2/dof at the solution",
        "normalisation": NORMALISATION,
        "offset_gauge": ("sensor offsets have mean 0" if offset_gauge == "mean-zero"
                         else "all sensor offsets free (S is even)"),
        "parameters": {n: {"value": float(v), "stderr": float(e)}
                       for n, v, e in zip(res.names, res.values, res.stderr)},
        "derived": derived,
        "covariance": {"names": list(res.names), "matrix": [[float(x) for x in row] for row in res.cov]},
        "goodness": res.summary(),
        "seconds": round(seconds, 3),
    }
    extra = {"fit": fit_info, "noise_detail": noise.to_dict(), "provenance": prov}
    if stand:
        extra["stand_ins"] = [s.to_dict() for s in stand]
    models = ModelSet(
        platform=platform, sensor_model=S_model, emitter_model=E_model, amplitude_models=A_models,
        noise=NoiseModel(noise.sigma, noise.shot), adc_ceiling=top,
        sensor_gain=final_units.sensor_gain if fit_units else None,
        emitter_gain=final_units.emitter_gain if fit_units else None,
        sensor_offset_rad=final_units.sensor_offset_rad if fit_units else None,
        extra=extra)
    _log(progress, f"fit: done in {seconds:.1f} s")
    return FitReport(models, res, joint, noise, samples, used, cut, bad_rows, ceiling, stand, derived,
                     prov, seconds)
