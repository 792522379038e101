"""The fit's reports: the plain-text one (parameters +- standard errors, goodness of fit,
stand-ins, noise, cuts) and the HTML report's calibration parts (its fit tables, goodness of
fit, noise model and Fig. 4), both from one ``FitReport``."""

from __future__ import annotations

import numpy as np
import pandas as pd


def _pm(v, e, digits=5):
    e_txt = "nan" if e is None or not np.isfinite(e) else f"{e:.2g}"
    return f"{v:.{digits}g} +- {e_txt}"


def fit_report_text(report) -> str:
    """A plain-text table of everything ``fit_runs`` found (FitReport in, str out)."""
    m = report.models
    fit = report.fit
    prov = report.provenance
    lines = ["Droplet model characterisation (paper section IV, Fig. 4)", ""]
    lines.append("Data")
    for run in prov["runs"]:
        lines.append(f"  run {run['run']}: {run['rows']} usable rows, sweeps {', '.join(run['sweeps'])}, "
                     f"powers {', '.join(map(str, run['powers']))}, {run['entries_used']} entries in the fit")
    dropped = prov["rows_dropped"]
    lines.append(f"  rows: {prov['rows_total']} read; dropped {dropped.get('failed', 0)} failed, "
                 f"{dropped.get('spurious', 0)} flagged spurious, {dropped.get('no_pose', 0)} without pose")
    c = prov["cuts"]
    lines.append(f"  entries: {prov['entries_total']} read, {prov['entries_used']} used")
    ceil = c["ceiling"]["ceiling"]
    lines.append(f"  ADC ceiling: {'none seen' if ceil is None else f'{ceil:g} counts'} "
                 f"(largest entry {c['ceiling']['max_entry']:g}, {c['ceiling']['n_in_top_window']} in the top window)")
    lines.append(f"  cut: {c['saturated']} saturated, {c['near_pole']} near the amplitude pole, "
                 f"{c['tiny']} tiny (< 3 sd), "
                 f"{c['outlier_entries']} outlier entries, {prov['outlier_rows']['count']} outlier rows "
                 f"({c['outlier_rows']} entries), {c['not_finite_entries']} not finite")
    for p, sat in c["saturation"].items():
        if sat["entries"]:
            lines.append(f"  saturation at power {p}: {sat['entries']} entries in {sat['rows_with_cut']} rows, "
                         f"all at R <= {sat['saturates_below_R_cm']:.1f} cm")
    lines += ["", "Models (" + m.extra["fit"]["normalisation"] + ")"]
    lines.append(f"  {'parameter':34s} {'value +- standard error':>28s}")
    for name, val, err in zip(fit.names, fit.values, fit.stderr):
        if name.startswith("units."):
            continue
        lines.append(f"  {name:34s} {_pm(val, err):>28s}")
    for name, d in report.derived.items():
        if name.startswith("units."):
            continue
        lines.append(f"  {name + ' (' + d.get('unit', '') + ')':34s} {_pm(d['value'], d['stderr']):>28s}")
    lines.append(f"  sensor: {m.sensor_model.family} {_params(m.sensor_model)}")
    lines.append(f"  emitter: {m.emitter_model.family} {_params(m.emitter_model)}")
    for p, a in sorted(m.amplitude_models.items()):
        lines.append(f"  amplitude.{p}: {a.family} {_params(a)}")
    if any(k.startswith("units.") for k in report.derived):
        lines += ["", "Per-unit calibration (" + m.extra["fit"]["offset_gauge"] + ")"]
        n = m.platform.n
        d = report.derived
        lines.append("  unit   sensor gain        emitter gain       sensor offset (deg)  "
                     "emitter offset (deg)")
        for k in range(n):
            g, h, o, e = (d.get(f"units.{w}.{k}") for w in ("sensor_gain", "emitter_gain",
                                                            "sensor_offset_deg", "emitter_offset_deg"))
            lines.append(f"  {k:4d}   {_pm(g['value'], g['stderr'], 4):17s}  {_pm(h['value'], h['stderr'], 4):17s}  "
                         f"{_pm(o['value'], o['stderr'], 3):19s}  "
                         f"{'' if e is None else _pm(e['value'], e['stderr'], 3)}")
    g = fit.summary()
    lines += ["", "Goodness of fit",
              f"  chi2/dof = {g['chi2']:.1f}/{g['dof']} = {g['reduced_chi2']:.3f}; AIC {g['aic']:.1f}; "
              f"BIC {g['bic']:.1f}; rms residual {g['rms_residual_counts']:.3f} counts; "
              f"{g['n_params']} parameters; {'converged' if g['converged'] else 'NOT converged'}; "
              f"{report.seconds:.1f} s"]
    if report.stand_ins:
        lines += ["", "Stand-ins (each replaces its factor: its own parameters and the amplitude "
                  "scales a_p refitted, all else held at the fit above)",
                  f"  {'factor':10s} {'family':16s} {'delta AIC':>12s} {'delta BIC':>12s} {'rms (counts)':>13s} "
                  f"{'delta rms':>10s}  parameters"]
        for s in report.stand_ins:
            lines.append(f"  {s.factor:10s} {s.family:16s} {s.delta_aic:12.1f} {s.delta_bic:12.1f} "
                         f"{s.fit.rms_counts:13.3f} {s.delta_rms_counts:10.3f}  {_fmt_params(s.params)}")
    lines += model_choice_lines(report)
    lines += _observation_lines(report)
    nz = report.noise
    lines += ["", "Noise model of the residuals (entry - the model mean at the fitted intensity)",
              f"  Gaussian summary: {nz.model}; sd = sqrt({nz.sigma:.4g}^2 + {nz.shot:.4g} * lambda) counts",
              f"  residual mean {nz.mean:.4f} counts (t = {nz.t_statistic:.2f}, p = {nz.p_value:.3g} for zero mean); "
              f"sd {nz.sd:.4f} counts; n = {nz.n}",
              f"  AIC constant {nz.aic_constant:.1f}, shot-noise-like {nz.aic_shot:.1f} "
              f"(sigma {nz.shot_candidate[0]:.4g}, shot {nz.shot_candidate[1]:.4g})",
              "  sd by fitted intensity:"]
    for b in nz.bins:
        lines.append(f"    lambda {b['lambda_lo']:7.1f} - {b['lambda_hi']:7.1f}: n {b['n']:6d}, "
                     f"mean {b['mean_counts']:+.3f}, sd {b['sd_counts']:.3f}")
    listed = prov["outlier_rows"]["listed"]
    if listed:
        lines += ["", f"Outlier rows ({prov['outlier_rows']['count']}; first {min(len(listed), 20)})"]
        for r in listed[:20]:
            lines.append("  " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                                          for k, v in r.items()))
    return "\n".join(lines) + "\n"


def model_choice_lines(report) -> list[str]:
    """Families or flexible curves, per factor: the held-out comparison and the choice."""
    choice = getattr(report, "model_choice", None)
    if choice is None:
        return []
    d = choice.to_dict()
    g = d["flexible_fit"]
    lines = ["", "Model choice: the paper's families or flexible curves (held out, by position)",
             f"  rule: {d['rule']}",
             f"  flexible curves on every entry: chi2/dof {g['reduced_chi2']:.3f}, "
             f"{g['n_params']} parameters ({d['seconds']:.1f} s for the comparison)",
             f"  {'factor':14s} {'family z^2':>11s} {'flexible z^2':>13s} {'change':>8s} "
             f"{'z (se)':>8s} {'positions':>9s}  chosen"]
    for label, c in d["components"].items():
        lines.append(f"  {label:14s} {c['family_mean_z2']:11.3f} {c['flexible_mean_z2']:13.3f} "
                     f"{-100 * c.get('improvement', 0.0):+7.1f}% {c['z']:+8.1f} {c['positions']:9d}  "
                     f"{d['chosen'][label]}")
    lines.append("  (mean held-out whitened squared prediction error per entry of the factor's "
                 "sweep; change: flexible against family)")
    return lines


def _observation_lines(report) -> list[str]:
    """The observation model: the chosen member, its parameters, the AIC of every candidate."""
    ch = getattr(report, "observation_choice", None) or {}
    obs = report.models.noise
    lines = ["", "Observation model (a reported entry at noise-free intensity lambda)"]
    if not ch:
        return lines + [f"  {obs.to_dict()}"]
    how = "forced (--observation)" if ch["forced"] else f"chosen by AIC ({ch['reason']})"
    params = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                       for k, v in obs.to_dict().items() if k != "model")
    lines.append(f"  {ch['chosen']}: {how}; {params}")
    m50, sd50 = report.entry_moments([50.0])
    lines.append(f"  at lambda = 50 counts: mean {float(m50[0]):.3f}, sd {float(sd50[0]):.3f} counts")
    for name, c in ch["candidates"].items():
        lines.append(f"  {name:9s} AIC {c['aic']:.1f} (-ln L {c['nll']:.1f}, {c['params']} parameters, "
                     f"{c['n']} entries)")
    return lines


def _params(model) -> str:
    if hasattr(model, "knots"):          # a flexible curve: its knots and values
        unit = "deg" if model.kind == "angular" else "cm"
        return "knots (" + unit + ") " + " ".join(f"{k:g}" for k in model.knots) + "; values " + \
            " ".join(f"{v:.4g}" for v in model.values)
    return _fmt_params(model.params)


def _fmt_params(params: dict) -> str:
    parts = []
    for k, v in params.items():
        if isinstance(v, dict):
            parts.append(f"[{k}: {_fmt_params(v)}]")
        else:
            parts.append(f"{k}={v:.5g}")
    return " ".join(parts)


# -- the HTML report's calibration sections (analysis.report.ReportData fields) ---------

_GROUP_TITLES = {
    "sensor": "sensor model S(\u03b1) (eq. 19 family)",
    "emitter": "emitter model E(\u03b2) (eq. 20 family)",
    "units.sensor_gain": "per-sensor gain g_i",
    "units.emitter_gain": "per-emitter gain h_j",
    "units.sensor_offset_deg": "per-sensor angular offset o_i",
    "units.emitter_offset_deg": "per-emitter angular offset e_j",
}


def _group_of(name: str) -> str:
    """The report table a fitted or derived parameter belongs to (by its dotted name)."""
    parts = name.split(".")
    key = parts[0] if parts[0] in ("sensor", "emitter") else ".".join(parts[:2])
    if key.startswith("amplitude."):
        p = key.split(".")[1]
        return f"amplitude model A(r), power {p}" + (" (eq. 21 family)" if p == "255" else "")
    return _GROUP_TITLES.get(key, key)


def _parameter_unit(models, name: str) -> str:
    """The unit of fitted parameter ``name`` (e.g. "amplitude.255.r0": cm) from its model."""
    parts = name.split(".")
    if parts[0] == "sensor":
        model = models.sensor_model
    elif parts[0] == "emitter":
        model = models.emitter_model
    else:
        model = models.amplitude_models.get(int(parts[1]))
    return model.param_unit(parts[-1]) if model is not None and hasattr(model, "param_unit") else ""


def fit_tables(report) -> dict[str, pd.DataFrame]:
    """Model name -> (parameter, value, stderr, unit): the fitted parameters of S, E and each
    A_p, the derived breakpoints (in degrees, as the figures are), and the per-unit gains
    ("1": dimensionless) and offsets (deg)."""
    models = report.models
    rows = [(n, float(v), float(e), _parameter_unit(models, n))
            for n, v, e in zip(report.fit.names, report.fit.values, report.fit.stderr)
            if not n.startswith("units.")]
    for n, d in report.derived.items():
        if isinstance(d, dict) and "value" in d and (n.startswith("units.") or "breakpoint" in n):
            value, se = float(d["value"]), float(d.get("stderr", float("nan")))
            unit = str(d.get("unit", "")) or "1"
            if unit == "rad":
                value, se, unit = float(np.rad2deg(value)), float(np.rad2deg(se)), "deg"
            rows.append((n, value, se, unit))
    out: dict[str, list] = {}
    for n, v, e, u in rows:
        out.setdefault(_group_of(n), []).append({"parameter": n, "value": v, "stderr": e, "unit": u})
    return {k: pd.DataFrame(v) for k, v in out.items()}


def calibration_parts(report) -> dict:
    """The ReportData fields of a FitReport: fits (the fit tables with standard errors),
    fit_stats (goodness of fit and each stand-in's deltas), fit_text (the text report), noise
    (the observation model and how it was chosen), calibration_figures (Figs. 4a-4c,
    calibration.figures) and noise_figures (entry against intensity and QQ, per power)."""
    from calibration.figures import figures as figure_4
    from calibration.noise_figures import noise_figures

    stats = {"joint fit": report.fit.summary()}
    for s in report.stand_ins:
        stats[f"stand-in for {s.factor}: {s.family}"] = {
            "delta AIC": s.delta_aic, "delta BIC": s.delta_bic,
            "delta rms (counts)": s.delta_rms_counts}
    choice_mc = getattr(report, "model_choice", None)
    if choice_mc is not None:
        for label, c in choice_mc.heldout.items():
            stats[f"held-out {label}: {choice_mc.chosen[label]}"] = {
                "family z^2": c["family_mean_z2"], "flexible z^2": c["flexible_mean_z2"],
                "z (se)": c["z"]}
    noise = {**report.noise.to_dict(), "observation": report.models.noise.to_dict()}
    choice = getattr(report, "observation_choice", None) or {}
    if choice:
        noise["chosen"] = choice.get("chosen")
        noise["how"] = "forced" if choice.get("forced") else "AIC"
        for name, c in (choice.get("candidates") or {}).items():
            noise[f"AIC ({name})"] = c.get("aic")
    return {"fits": fit_tables(report), "fit_stats": stats, "noise": noise,
            "fit_text": fit_report_text(report), "calibration_figures": figure_4(report),
            "noise_figures": noise_figures(report)}
