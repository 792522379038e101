"""Fit S, E, A_p, per-unit gains/offsets and the noise model to all entries of sweep runs.

``fit_runs(frames, ...) -> FitReport``: one joint fit of
lambda_ij = g_i h_j S(alpha_ij - o_i) E(beta_ij) A_p(r_ij) to every usable entry of every
matrix of every run (sensor, emitter, amplitude, amplitude-low sweeps alike).

The passes are declared in ``calibration.passes`` and run by one loop:
0. soft_l1 loss (scale 20 counts), unweighted, on a row subsample; generic starts; entries
   selected by their measured value (>= 6 counts, below the saturation cut);
1. soft_l1 loss (scale 5 counts) from there; then the noise sd is the MAD of its
   residuals and rows whose entries mostly disagree with it are outlier rows;
2. Huber loss (scale 3 sd) on all clean rows, entries selected by the fitted
   intensity (cuts.py); entries beyond 8 sd are outlier entries;
3. per member of the observation model (``analysis.observation``), weighted least squares of
   the mean of a reported entry at lambda: the Gaussian member (entry = lambda + noise) on the
   clean entries above 3 sd, weighted by the noise model fitted to pass 2's residuals, then that
   noise model refitted; the firmware statistic (max - min of the readings) on those and the
   entries near zero, its conversion sigma started from the background entries, refitted by
   maximum likelihood, and a second pass at it (``calibration.observation_fit``).
The member is chosen by AIC on the entries both fit (or forced: ``observation``); its last
pass's Jacobian gives the covariance, chi2, AIC, BIC. Then each stand-in is fitted in place of
its factor (``calibration.stand_ins``) under the chosen member.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pandas as pd

from analysis.errors import InputError
from analysis.models import ModelSet
from analysis.platform import Platform
from calibration import cuts, observation_fit
from calibration.families import (CurveComponent, amplitude_component, branches_meet,
                                  emitter_component, sensor_component)
from calibration.fitting import FitResult
from calibration.flexible import RoughnessPrior, flexible_components, refit_noise
from calibration.flexible import choose as choose_model
from calibration.joint import JointModel, Units
from calibration.noise import NoiseFit, fit_noise
from calibration.passes import (COMMON_PASSES, MEMBER_PASSES, OUTLIER_ROW_FRACTION, OUTLIER_SD,
                                FitState, background_level, by_name, first_entries, row_stride,
                                run_passes)
from calibration.samples import Samples, build_samples
from calibration.stand_ins import StandIn, fit_stand_ins

MAX_OUTLIER_ROWS_LISTED = 200

NORMALISATION = ("S(0) = 1 and E(0) = 0.9375 held fixed (the paper's eqs. 19-20); A_p carries the "
                 "overall scale; sensor and emitter gains have geometric mean 1")

__all__ = ["FitReport", "StandIn", "fit_runs"]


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
    observation_choice: dict = field(default_factory=dict)
    model_choice: object = None      # calibration.flexible.Choice (None: flexible fit skipped)

    @property
    def units(self) -> Units:
        return self.joint.units(self.fit.values)

    @property
    def observation(self):
        """The fitted observation model (``analysis.observation``), ``models.noise``."""
        return self.models.noise

    @property
    def observation_label(self) -> str:
        return {"gaussian": "Gaussian entry", "firmware-statistic": "firmware statistic"}.get(
            self.observation.name, self.observation.name)

    @property
    def lam(self) -> np.ndarray:
        """The fitted noise-free intensity lambda (counts) of every entry of ``samples``."""
        return self.joint.predict(self.fit.values, self.samples)

    def entry_moments(self, lam) -> tuple[np.ndarray, np.ndarray]:
        """(mean, sd) of a reported entry at noise-free intensity lam (counts) under the fit."""
        m = self.observation.moments(np.asarray(lam, dtype=float))
        return m.mean, m.sd

    def stand_in(self, factor: str, family: str) -> StandIn:
        for s in self.stand_ins:
            if s.factor == factor and s.family == family:
                return s
        raise KeyError((factor, family))

    def to_dict(self) -> dict:
        """The models.json content (ModelSet.to_dict plus fit, stand_ins, noise_detail, provenance)."""
        return self.models.to_dict()


# -- helpers ------------------------------------------------------------------------------

#: Counts below which the entries the fit expects no light in read nothing (their median): 0
#: for clipped Gaussian readings, 2-5 for the 2013 firmware's statistic.
NO_LIGHT_READS_BELOW = 1.0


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
        if good.sum() < 3:       # a round cut short: whatever this power has, to start from
            good = sel & keep & (se > 0)
        if not good.any():
            raise InputError(f"power {p}: too few usable entries to fit an amplitude model")
        scale = float(np.median(s.y[good] * s.r[good] ** 2 / se[good]))
        amps[p] = amplitude_component(p, r_max_cm=float(s.r[sel].max()), scale=scale,
                                      r_typical_cm=float(np.median(s.r[good])))
    return S, E, amps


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
        for j in range(n):
            delta(lambda v, j=j: np.rad2deg(joint.units(v).emitter_offset_rad[j]),
                  f"units.emitter_offset_deg.{j}", "deg")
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


def _provenance(*, samples: Samples, frames, used, cut, outlier_rows, unheard_rows,
                unheard_share, ceiling, sd) -> dict:
    """Where the entries came from and which cuts removed how many (models.json "provenance")."""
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
                "unheard_rows": "rows more likely background alone (TX never lit) than the fit at "
                                "their pose, in a two-component mixture fitted by EM; counted "
                                "among the outlier rows; every other row weighted by its "
                                "posterior of being heard",
            },
            "not_finite_entries": int(samples.dropped.get("not_finite_entries", 0)),
            **{k: int(v.sum()) for k, v in cut.items()},
            "saturation": _saturation_summary(samples, cut["saturated"]),
            "ceiling": ceiling.to_dict(),
            "noise_sd_for_cuts_counts": float(np.median(sd)),
        },
        "outlier_rows": {"count": int(len(outlier_rows)), "listed": listed},
        "unheard_rows": int(len(unheard_rows)),
        "unheard_share": float(unheard_share),
    }


# -- the fit ------------------------------------------------------------------------------

def fit_runs(frames: list[pd.DataFrame], *, platform: Platform | None = None,
             adc_ceiling: float | None = None, fit_units: bool = True,
             offset_gauge: str = "free", stand_ins: bool = True, observation: str = "auto",
             flexible: bool = True, progress: Callable[[str], None] | None = None) -> FitReport:
    """Fit the paper's families (and the stand-ins) to sweep runs; see the module docstring.

    frames: DataFrames as ``rig.load_run`` returns them (one per run). adc_ceiling: entry
    counts at which readings saturate (None: estimated from the pile-up in the data).
    fit_units: fit per-sensor/per-emitter gains and per-sensor offsets. offset_gauge:
    "mean-zero" (offsets sum to 0) or "free" (all n offsets; S is even so a common one is seen).
    observation: "auto" (the member with the lower AIC), "gaussian" or "firmware" (forced).
    flexible: also fit the flexible curves and choose per factor by held-out prediction error
    (``calibration.flexible``); False keeps the paper's families without comparing.
    """
    if observation not in observation_fit.CHOICES:
        raise InputError(f"observation must be one of {', '.join(observation_fit.CHOICES)}, got {observation!r}")
    def log(msg):
        if progress is not None:
            progress(msg)

    t_start = time.perf_counter()
    platform = platform or Platform.droplet()
    samples = build_samples(frames, platform)
    y = samples.y
    log(f"fit: {len(samples.rows)} usable rows, {samples.n_entries} entries, powers {samples.powers}")
    ceiling = cuts.Ceiling(float(adc_ceiling), float(np.max(y)), 0, 0.0, 0.0) if adc_ceiling is not None \
        else cuts.estimate_ceiling(y)
    top = ceiling.value

    first = first_entries(samples, top)
    state = FitState(samples=samples, comps=_initial_components(samples, first), top=top,
                     fit_units=fit_units, offset_gauge=offset_gauge, noise_fitter=fit_noise,
                     progress=progress, subsample=first & (samples.row % row_stride(samples) == 0),
                     forced=observation != "auto")
    run_passes(state, COMMON_PASSES)
    members = observation_fit.MEMBERS if observation == "auto" else (observation,)
    fitted = {m: run_passes(dataclasses.replace(state), MEMBER_PASSES[m]) for m in members}
    choice = _choose(fitted, forced=observation != "auto")
    state = fitted[choice["chosen"]]
    log(f"fit: observation model {choice['chosen']} ({choice['reason']})")
    joint, res, noise, used = state.joint, state.result, state.noise, state.used

    firmware = choice["chosen"] == "firmware"
    stand = fit_stand_ins(joint=joint, res=res, samples=samples, used=used,
                          sd=state.obs_sd if firmware else state.sd, offset_gauge=offset_gauge,
                          progress=progress, observation=state.observation if firmware else None) \
        if stand_ins else []
    model_choice = None
    if flexible:
        eligible = None
        if not firmware and _reads_zero_at_no_light(state):
            eligible = state.clean & ~state.sat & ~state.pole & ~state.outlier_entries
        model_choice = choose_model(samples=samples, used=used,
                                    sd=state.obs_sd if firmware else state.sd,
                                    observation=state.observation if firmware else None,
                                    family_joint=joint, family_res=res, fit_units=fit_units,
                                    offset_gauge=offset_gauge, row_weight=state.heard,
                                    progress=progress, eligible=eligible)
        if model_choice.changed:
            used = model_choice.used
            noise, state.observation, _ = refit_noise(
                model_choice, samples=samples, used=used,
                observation=state.observation if firmware else None, noise_fitter=fit_noise,
                fit_units=fit_units, offset_gauge=offset_gauge, row_weight=state.heard)
            joint, res = model_choice.joint, model_choice.result
            log(f"fit: the chosen models at their own noise: chi2/dof {res.reduced_chi2:.3f}, "
                f"{res.nfev} evaluations, {state.observation.name} sd at 50 counts "
                f"{float(state.observation.sd(np.array([50.0]))[0]):.3f} counts")
            if observation == "auto" and not firmware:
                state = dataclasses.replace(state, joint=joint, result=res, noise=noise, used=used)
                state, choice = _members_on_curves(state, choice)
                firmware = choice["chosen"] == "firmware"
                joint, res, noise, used = state.joint, state.result, state.noise, state.used
    for what in ("sensor", "emitter"):
        if not branches_meet(getattr(joint, what), res.values[joint.slices[what]]):
            raise InputError(
                f"fit: the paper's {what} family fitted to these runs has two branches that "
                f"never meet (no breakpoint), so it is no model of that family: the runs do not "
                f"follow the paper's {what} curve"
                + ("; fit them with the flexible curves (leave out --no-flexible)"
                   if not flexible else ""))
    final_units = joint.units(res.values)
    S_model, E_model, A_models = joint.models(res.values, tolerant=False)
    derived = _derived(joint, res)

    clean, sat, small = state.clean, state.sat, state.small
    cut = {"saturated": clean & sat, "near_pole": clean & state.pole, "tiny": clean & small,
           "outlier_rows": ~clean, "outlier_entries": state.outlier_entries & ~sat & ~small}
    prov = _provenance(samples=samples, frames=frames, used=used, cut=cut, outlier_rows=state.bad_rows,
                       unheard_rows=state.unheard_rows, unheard_share=state.unheard_share,
                       ceiling=ceiling, sd=state.sd)
    seconds = time.perf_counter() - t_start

    fit_info = {
        "method": "joint weighted least squares of the mean of a reported entry at "
                  "lambda_ij = g_i h_j S(alpha_ij - o_i) E(beta_ij - e_j) A_p(r_ij) under the observation "
                  "model, over every entry of every matrix (calibration.fitting: bounded "
                  "Levenberg-Marquardt on the normal equations, or scipy trf for small passes); "
                  "covariance = (J^T J)^-1 chi2/dof at the solution",
        "normalisation": NORMALISATION,
        "offset_gauge": ("sensor and emitter offsets each have mean 0" if offset_gauge == "mean-zero"
                         else "all sensor and emitter offsets free (S and E are even)"),
        "parameters": {n: {"value": float(v), "stderr": float(e)}
                       for n, v, e in zip(res.names, res.values, res.stderr)},
        "derived": derived,
        "covariance": {"names": list(res.names), "matrix": [[float(x) for x in row] for row in res.cov]},
        "goodness": res.summary(),
        "seconds": round(seconds, 3),
    }
    extra = {"fit": fit_info, "noise_detail": noise.to_dict(), "observation_choice": choice,
             "provenance": prov}
    if model_choice is not None:
        extra["model_choice"] = model_choice.to_dict()
    if stand:
        extra["stand_ins"] = [s.to_dict() for s in stand]
    models = ModelSet(
        platform=platform, sensor_model=S_model, emitter_model=E_model, amplitude_models=A_models,
        noise=state.observation, adc_ceiling=top,
        sensor_gain=final_units.sensor_gain if fit_units else None,
        emitter_gain=final_units.emitter_gain if fit_units else None,
        sensor_offset_rad=final_units.sensor_offset_rad if fit_units else None,
        emitter_offset_rad=final_units.emitter_offset_rad if fit_units else None,
        extra=extra)
    log(f"fit: done in {seconds:.1f} s")
    return FitReport(models=models, fit=res, joint=joint, noise=noise, samples=samples, used=used,
                     cut=cut, outlier_rows=state.bad_rows, ceiling=ceiling, stand_ins=stand,
                     derived=derived, provenance=prov, seconds=seconds, observation_choice=choice,
                     model_choice=model_choice)


def _reads_zero_at_no_light(state: FitState) -> bool:
    """Whether an entry reads nothing where the fit expects no light: clipped Gaussian readings
    have a median of 0 there (half of them clip), so faint entries are unbiased enough for the
    curves to choose their own (``flexible._curves_on_their_entries``); the 2013 firmware's
    max - min reads 2-5 counts there, and its faint entries are the firmware statistic's."""
    lam = state.joint.predict(state.result.values, state.samples)
    return background_level(state.samples.y, lam) < NO_LIGHT_READS_BELOW


def _members_on_curves(gaussian: FitState, family_choice: dict) -> tuple[FitState, dict]:
    """The observation model chosen again once curves replaced a family: the family's misfit
    near zero (where the 2013 firmware's max - min reads 2-5 counts) can stop the firmware
    statistic's passes there, and the Gaussian member then bends the curves' tails to follow
    that floor. The firmware passes are run from the curves' solution, with their roughness
    prior, and the member with the lower AIC on the entries both fit is the fit's."""
    # the curves again from their own fit: the knot past a pattern's end is free only where
    # the fitted curve still shines at the last knot the entries see (the family's tail, which
    # the first curves started from, may shine where the parts are dark)
    S, E, A = flexible_components(gaussian.joint, gaussian.result, gaussian.samples, gaussian.used)
    j = gaussian.joint
    curves = (S if isinstance(j.sensor, CurveComponent) else j.sensor,
              E if isinstance(j.emitter, CurveComponent) else j.emitter,
              {p: (A[p] if isinstance(c, CurveComponent) else c) for p, c in j.amplitudes.items()})
    firmware = dataclasses.replace(gaussian, comps=curves, observation=None, obs_sd=None,
                                   observed=None, observed_start=None, prior=RoughnessPrior,
                                   values=by_name(gaussian.joint, gaussian.result), forced=False)
    firmware = run_passes(firmware, MEMBER_PASSES["firmware"])
    choice = _choose({"gaussian": gaussian, "firmware": firmware}, forced=False)
    choice["on"] = "the chosen curves"
    choice["families"] = family_choice
    firmware.log(f"fit: observation model on the chosen curves: {choice['chosen']} "
                 f"({choice['reason']})")
    return (firmware if choice["chosen"] == "firmware" else gaussian), choice


def _choose(fitted: dict, *, forced: bool) -> dict:
    """Which member of the observation model the data prefer: AIC (normal likelihood with each
    member's mean and sd at its own fitted intensities) on the entries every member fitted."""
    common = None
    for st in fitted.values():
        common = st.used if common is None else common & st.used
    out = {}
    for name, st in fitted.items():
        lam = st.joint.predict(st.result.values, st.samples)[common]
        out[name] = {**observation_fit.aic(y=st.samples.y[common], lam=lam, observation=st.observation,
                                   n_params=len(st.result.values)),
                     "converged": bool(st.result.success), "evaluations": int(st.result.nfev),
                     "observation": st.observation.to_dict()}
    if forced:
        chosen = next(iter(fitted))
        reason = "forced"
    else:
        chosen = min(out, key=lambda k: out[k]["aic"])
        other = [k for k in out if k != chosen]
        reason = "lower AIC" + (f" by {out[other[0]]['aic'] - out[chosen]['aic']:.1f}" if other else "")
    return {"chosen": chosen, "forced": forced, "reason": reason,
            "criterion": "AIC = 2 nll + 2 k, normal likelihood with the member's mean and sd of a "
                         "reported entry at its fitted intensity, on the entries every member fitted",
            "candidates": out}
