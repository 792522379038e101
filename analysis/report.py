"""The reproduction report: one self-contained HTML page and a summary.json for machines.

``ReportData`` holds plain values (dicts, DataFrames, matplotlib Figures or
PNG/SVG bytes, Claims); ``render_html`` turns it into a page whose figures are
PNG data URIs (nothing is loaded from the network, no JavaScript), and
``summary`` into a JSON-ready dict with the same numbers. ``write_report``
writes both. Nothing here runs a sweep, a fit or an evaluation: the parts come
from the modules that own the data (``calibration.report.calibration_parts``,
``validation_parts`` here).

The markup is ``analysis/templates/report.html`` (the report's fragments and every sentence
of its prose) over the pages' shared frame, stylesheet and fragments, through
``analysis.pages`` (the one template mechanism of the report, design.html and the watch
page; why ``string.Template``: see there).
"""

from __future__ import annotations

import datetime as _dt
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np
import pandas as pd

from analysis.claims import Claim, check_claims
from analysis.durations import format_duration
from analysis.evaluation import IDENTICAL_UNITS, VALIDATION, Evaluation
from analysis.figures import FIGURES, error_figures
from analysis.files import write_atomic
from analysis.jsonsafe import json_safe
from analysis.pages import (Html, Templates, figure, fmt_number, gallery, html_table, join,
                            kv_table, page, write_figure_files)

#: The report's sections, in order: (anchor, heading).
SECTIONS = [
    ("setup", "World and rig configuration"),
    ("sweeps", "Sweeps run"),
    ("models", "Model characterisation (Fig. 4)"),
    ("fits", "Fitted models"),
    ("noise", "Noise model"),
    ("validation", "Validation (Figs. 5-7)"),
    ("claims", "The paper's claims"),
    ("comparison", "Estimator comparison"),
]

FIGURE_CAPTIONS = {
    "4a": "Fig. 4a: sensor model S(\u03b1): data (mean \u00b1 1 sd) and the fitted model.",
    "4b": "Fig. 4b: emitter model E(\u03b2): data (mean \u00b1 1 sd) and the fitted model.",
    "4c": "Fig. 4c: amplitude model A(r) with the low-power near-range model.",
    "4d": "Residual maps: each factor's sweep, mean (y - mean) / sd by its argument (angle or r) "
          "and the range, under the paper's families and under the flexible curves.",
    "4e": "Lack of fit: the mean residual against each factor's argument, families and curves, "
          "with the ±2/√n band a fit without misfit stays inside; the title names the "
          "kind the held-out comparison chose.",
    "5": "Fig. 5: range error vs actual range; error bars one sd; shaded: \u00b11 Cramer-Rao sd.",
    "6": "Fig. 6: bearing error vs actual bearing; error bars one sd; shaded: \u00b11 Cramer-Rao sd.",
    "7": "Fig. 7: heading error vs actual heading; error bars one sd; shaded: \u00b11 Cramer-Rao sd.",
}

#: Figs. 5-7 drawn without the Cramer-Rao band (their data carries no ``bound_sd``).
NO_BOUND_CAPTIONS = {
    k: FIGURE_CAPTIONS[k].split("; shaded")[0] + " (no Cramer-Rao band: bound not available)."
    for k in ("5", "6", "7")}

#: What the headline estimator of the claims table is, in the report's words.
HEADLINE_DESCRIPTIONS = {
    IDENTICAL_UNITS: ("the paper's estimator on the calibrated models with the per-unit gains "
                      "and offsets dropped, i.e. under the paper's assumption that all sensors "
                      "and emitters are alike"),
}
DEFAULT_HEADLINE_DESCRIPTION = "the paper's algorithm"

#: Values of a list shown in a table cell before it is cut (summary.json has them all).
LIST_SHOWN = 12


@dataclass
class ReportData:
    """Everything the report shows; every field is plain data.

    - ``world``, ``rig``: configuration as (nested) dicts of key -> value.
    - ``sweeps``: one row per run: run, positions, measurements, failed, spurious,
      attempts, rig_time_s (the real rig's time; virtual on the emulator),
      wall_time_s, and optionally rig_estimate_s (the dry run's estimate).
    - ``calibration_figures`` / ``error_figures``: "4a".."4c" / "5".."7" -> a matplotlib
      Figure, PNG bytes or SVG text.
    - ``fits``: model name -> DataFrame (parameter, value, stderr, ...) and ``fit_stats``:
      model name -> dict (e.g. reduced chi-square, AIC, points); ``fit_text``: the fit
      report as text.
    - ``noise``: the noise model as a dict (model, sigma, shot, ...; lists of records
      become tables); ``noise_figures``: key -> figure, shown in the noise section in key
      order (e.g. the reported entry against the noise-free intensity with the model's
      mean and sd band, a QQ plot of the standardised residuals per power).
    - ``claims``: the claims for the headline estimator; ``claims_by_estimator``: for each.
    - ``comparison``: ``analysis.evaluation.comparison``'s table; ``figure_data``: figure ->
      its per-position table.
    - ``captions``: figure key -> caption, for any figure. Without one: FIGURE_CAPTIONS
      (Figs. 5-7 without the band when their figure_data has no ``bound_sd``), else a
      Figure's label (``Figure.set_label``), else the key.
    """

    title: str = "Miniature Six-channel Range and Bearing System: reproduction"
    source: str = ""
    quick: bool = False
    seed: int | None = None
    world: dict = field(default_factory=dict)
    rig: dict = field(default_factory=dict)
    sweeps: pd.DataFrame = field(default_factory=pd.DataFrame)
    calibration_figures: dict = field(default_factory=dict)
    fits: dict = field(default_factory=dict)
    fit_stats: dict = field(default_factory=dict)
    fit_text: str = ""
    noise: dict = field(default_factory=dict)
    noise_figures: dict = field(default_factory=dict)
    error_figures: dict = field(default_factory=dict)
    claims: list = field(default_factory=list)
    claims_by_estimator: dict = field(default_factory=dict)
    comparison: pd.DataFrame = field(default_factory=pd.DataFrame)
    figure_data: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    captions: dict = field(default_factory=dict)
    wall_time_s: float | None = None
    generated: str | None = None
    #: how the report was made: version, versions, command_line, world_sha256, seeds
    provenance: dict = field(default_factory=dict)

    def figures(self) -> Iterator[Any]:
        """Every figure the report embeds (to close them once written)."""
        for group in (self.calibration_figures, self.noise_figures, self.error_figures):
            yield from group.values()


# -- the template ----------------------------------------------------------------

_TEMPLATES = Templates("report")
_fill = _TEMPLATES.fill


#: The unit of a noise-table entry, by its last dotted part (counts: ADC counts of an entry).
NOISE_UNITS = {"sigma": "counts", "shot": "counts^2 per count", "mean_counts": "counts",
               "sd_counts": "counts", "ambient": "counts", "ceiling": "counts", "floor": "counts",
               "sd": "counts", "mean": "counts", "lam": "counts"}


def _kv_table(d: Mapping, units: Mapping[str, str] | None = None) -> Html:
    """A flat key/value table; nested dicts become dotted keys, each labelled with its unit
    from ``units`` (by the key's last part) when it has one."""
    def label(k: str) -> str:
        unit = (units or {}).get(k.rsplit(".", 1)[-1])
        return f"{k} ({unit})" if unit else k
    return kv_table((label(k), _fmt_value(v)) for k, v in _flatten(d))


def _flatten(d: Mapping, prefix: str = "") -> list[tuple[str, Any]]:
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            out += _flatten(v, key + ".")
        else:
            out.append((key, v))
    return out


def _fmt_value(v: Any) -> str:
    if isinstance(v, Mapping):
        return "{}"
    if isinstance(v, (list, tuple, np.ndarray)):
        if len(v) > LIST_SHOWN:
            return ("[" + ", ".join(_fmt_value(x) for x in list(v)[:3])
                    + f", \u2026] ({len(v)} values, in summary.json)")
        return "[" + ", ".join(_fmt_value(x) for x in v) + "]"
    if isinstance(v, (float, np.floating, int, np.integer, bool, np.bool_)) or v is None:
        return fmt_number(v)
    return str(v)


# -- figures ---------------------------------------------------------------------

def caption(d: ReportData, key: str, fig: Any = None) -> str:
    """The caption of figure ``key`` (see ``ReportData``), with what its data would otherwise
    let a reader misread (`caption_notes`)."""
    if d.captions.get(key):
        return d.captions[key]
    data = d.figure_data.get(key)
    positions = data.get("positions") if isinstance(data, Mapping) else None
    if key in NO_BOUND_CAPTIONS and "bound_sd" not in getattr(positions, "columns", ()):
        base = NO_BOUND_CAPTIONS[key]
    elif key in FIGURE_CAPTIONS:
        base = FIGURE_CAPTIONS[key]
    else:
        label = fig.get_label() if hasattr(fig, "get_label") else ""
        return label or f"Fig. {key}"
    notes = caption_notes(key, positions) if isinstance(positions, pd.DataFrame) else []
    return " ".join([base, *notes])


#: A firmware-2013 range error whose per-position means spread less than this share of their
#: median is called near-constant in Fig. 5's caption.
CONSTANT_OFFSET_SPREAD = 0.5


def caption_notes(key: str, positions: pd.DataFrame) -> list[str]:
    """Sentences for a figure's caption from its per-position table: firmware-2013's
    near-constant range offset (Fig. 5), and ML's RMS below the Cramer-Rao sd (Figs. 5-7),
    which the sampling error of an RMS explains."""
    notes = []
    if "estimator" not in positions.columns:
        return notes
    unit = "cm" if key == "5" else "deg"
    fw = positions[positions["estimator"] == "firmware-2013"]
    means = fw["mean"].to_numpy(float)
    means = means[np.isfinite(means)]
    if key == "5" and means.size >= 3:
        med = float(np.median(means))
        q1, q3 = np.percentile(means, [25, 75])
        if abs(med) > 0 and (q3 - q1) < CONSTANT_OFFSET_SPREAD * abs(med):
            notes.append(f"firmware-2013's range error is a near-constant {med:+.1f} {unit} "
                         f"(half its positions within {q1:+.1f} to {q3:+.1f} {unit}): the robot "
                         "inverts its own amplitude constants, not the calibrated model.")
    ml = positions[positions["estimator"] == "ml"]
    if "bound_sd" in ml.columns and "rms" in ml.columns:
        ok = ml[np.isfinite(ml["rms"]) & np.isfinite(ml["bound_sd"]) & (ml["count"] > 1)]
        below = int((ok["rms"] < ok["bound_sd"]).sum())
        if below:
            n = float(ok["count"].median())
            notes.append(f"ML's RMS is below the Cramer-Rao sd at {below} of {len(ok)} positions: "
                         f"the RMS of {n:.0f} readings has a sampling error of about "
                         f"{100 / np.sqrt(2 * n):.0f} % of itself, so an estimator at the bound "
                         "falls below it at about half of them.")
    return notes


def _gallery(d: ReportData, figures: Mapping[str, Any], css: str) -> Html:
    """The figures in key order in a <div class=css>."""
    return gallery((figure(k, f, caption(d, k, f)) for k, f in sorted(figures.items())), css)


# -- sections --------------------------------------------------------------------

def _section_setup(d: ReportData) -> Html:
    seed = _fill("setup_seed", seed=d.seed) if d.seed is not None else ""
    setup = _fill("setup", source=d.source or "unknown", seed=seed, world=_kv_table(d.world),
                  rig=_kv_table(d.rig))
    if not d.provenance:
        return setup
    return join([setup, _fill("setup_provenance", table=_kv_table(d.provenance))])


def _section_sweeps(d: ReportData) -> Html:
    cols = {"run": "sweep", "positions": "positions", "measurements": "measurements",
            "failed": "failed", "spurious": "spurious", "attempts": "attempts",
            "rig_time_s": "rig time", "wall_time_s": "wall time"}
    fmts = {"rig_time_s": format_duration, "wall_time_s": format_duration}
    if "rig_estimate_s" in d.sweeps.columns:
        cols["rig_estimate_s"] = "dry-run estimate"
        fmts["rig_estimate_s"] = format_duration
    total = ""
    if len(d.sweeps):
        s = d.sweeps
        wall = (_fill("sweeps_wall", wall_time=format_duration(d.wall_time_s))
                if d.wall_time_s is not None else "")
        total = _fill("sweeps_total", positions=int(s["positions"].sum()),
                      measurements=int(s["measurements"].sum()), failed=int(s["failed"].sum()),
                      spurious=int(s["spurious"].sum()),
                      rig_time=format_duration(float(np.nansum(s["rig_time_s"]))),
                      wall_time=wall)
    return _fill("sweeps", table=html_table(d.sweeps, columns=cols, formatters=fmts),
                 total=total)


def _section_models(d: ReportData) -> Html:
    if not d.calibration_figures:
        return _fill("empty", text="No calibration figures (the calibration sweeps were not "
                                   "fitted).")
    return _gallery(d, d.calibration_figures, "figs")


def _section_fits(d: ReportData) -> Html:
    if not d.fits and not d.fit_text:
        return _fill("empty", text="No fit results.")
    parts = []
    for name, table in d.fits.items():
        df = table if isinstance(table, pd.DataFrame) else pd.DataFrame(table)
        stats = d.fit_stats.get(name)
        parts.append(_fill("fit", name=name, table=html_table(df), stats=_fill(
            "fit_stats", stats="; ".join(f"{k} {_fmt_value(v)}" for k, v in stats.items()))
            if stats else ""))
    if d.fit_text:
        parts.append(_fill("fit_text", text=d.fit_text))
    return join(parts)


def _is_records(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)


def _section_noise(d: ReportData) -> Html:
    if not d.noise and not d.noise_figures:
        return _fill("empty", text="No noise model.")
    parts = []
    if d.noise:
        scalars = {k: v for k, v in d.noise.items() if not _is_records(v)}
        tables = join(_fill("noise_table", title=k.replace("_", " "),
                             table=html_table(pd.DataFrame(v).rename(columns=lambda c: (
                                 f"{c} ({NOISE_UNITS[c]})" if c in NOISE_UNITS else c))))
                       for k, v in d.noise.items() if _is_records(v))
        parts.append(_fill("noise", scalars=_kv_table(scalars, NOISE_UNITS), tables=tables))
    else:
        parts.append(_fill("empty", text="No noise model."))
    if d.noise_figures:
        parts.append(_gallery(d, d.noise_figures, "figs"))
    return join(parts)


def _section_validation(d: ReportData) -> Html:
    if not d.error_figures:
        return _fill("empty", text="No validation figures.")
    return _gallery(d, d.error_figures, "figs wide")


def _badge(c: Claim) -> Html:
    if not c.decided:
        return _fill("badge_undecided")
    return _fill("badge_holds") if c.holds else _fill("badge_fails")


def _section_claims(d: ReportData) -> Html:
    if not d.claims:
        return _fill("empty", text="No claims checked.")
    head = d.claims[0].estimator
    others = [e for e in d.claims_by_estimator if e != head]
    header = _fill("claims_header", headline=head,
                   others=join(_fill("th", text=e) for e in others))
    rows = []
    for c in d.claims:
        cells = []
        for e in others:
            match = [o for o in d.claims_by_estimator[e] if o.id == c.id]
            cells.append(_fill("claim_other", badge=_badge(match[0])) if match
                         else _fill("claim_missing"))
        rows.append(_fill("claim_row", id=c.id, statement=c.statement, figure=c.figure,
                          value=fmt_number(c.value), unit=c.unit, threshold=c.threshold,
                          badge=_badge(c), others=join(cells), detail=c.detail))
    return _fill("claims", held=sum(c.holds for c in d.claims), total=len(d.claims),
                 headline=head, what=HEADLINE_DESCRIPTIONS.get(head, DEFAULT_HEADLINE_DESCRIPTION),
                 header=header, rows=join(rows))


def comparison_pivot(comp: pd.DataFrame) -> pd.DataFrame:
    """Each validation sweep's own quantity: RMS error per estimator and the bound's RMS sd."""
    if comp is None or comp.empty:
        return pd.DataFrame()
    own = comp[comp.apply(lambda r: VALIDATION.get(r["sweep"], (None,))[0] == r["quantity"],
                          axis=1)]
    if own.empty:
        return pd.DataFrame()
    piv = own.pivot_table(index=["sweep", "quantity", "unit"], columns="estimator", values="rms",
                          aggfunc="first")
    known = ["paper", "paper-identical-units", "firmware-2013", "firmware-2013-calibrated", "ml"]
    order = [e for e in known if e in piv.columns] + [e for e in piv.columns if e not in known]
    piv = piv[order]
    piv.columns = [f"{c} RMS" for c in piv.columns]
    if "bound_rms" in own.columns:
        piv["bound (RMS sd)"] = own.groupby(["sweep", "quantity", "unit"])["bound_rms"].first()
    order = {"range": 0, "bearing": 1, "heading": 2}
    out = piv.reset_index()
    return out.sort_values("sweep", key=lambda s: s.map(order).fillna(9)).reset_index(drop=True)


def _section_comparison(d: ReportData) -> Html:
    if d.comparison is None or d.comparison.empty:
        return _fill("empty", text="No comparison.")
    cols = {"sweep": "sweep", "quantity": "quantity", "estimator": "estimator", "unit": "unit",
            "mean": "mean", "sd": "sd", "mean_abs": "mean |error|", "rms": "RMS",
            "count": "n", "n_flagged": "flagged", "n_spurious": "spurious"}
    if "bound_rms" in d.comparison.columns:
        cols["bound_rms"] = "bound RMS sd"
    return _fill("comparison", pivot=html_table(comparison_pivot(d.comparison)),
                 all=html_table(d.comparison, columns=cols))


_SECTION_BODIES = {
    "setup": _section_setup, "sweeps": _section_sweeps, "models": _section_models,
    "fits": _section_fits, "noise": _section_noise, "validation": _section_validation,
    "claims": _section_claims, "comparison": _section_comparison,
}


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def render_html(d: ReportData) -> str:
    """The report as one self-contained HTML page (inline CSS, figures as data URIs)."""
    notices = ([_fill("quick_notice")] if d.quick else []) + list(d.notes)
    body = _fill(
        "body", nav=join(_fill("nav_link", anchor=a, heading=h) for a, h in SECTIONS),
        notices=join(_fill("notice", text=n) for n in notices),
        sections=join(_fill("section", anchor=a, heading=h, body=_SECTION_BODIES[a](d))
                      for a, h in SECTIONS))
    return page(title=d.title, subtitle=_fill("subtitle", generated=d.generated or _now()),
                body=body)


# -- summary.json ----------------------------------------------------------------

def summary(d: ReportData) -> dict:
    """The report's numbers as a JSON-ready dict (NaN as null); ``claims`` is a list."""
    return json_safe({
        "title": d.title,
        "generated": d.generated,
        "source": d.source,
        "quick": d.quick,
        "seed": d.seed,
        "world": d.world,
        "rig": d.rig,
        "sweeps": d.sweeps,
        "wall_time_s": d.wall_time_s,
        "fits": {k: (v if isinstance(v, pd.DataFrame) else pd.DataFrame(v))
                 for k, v in d.fits.items()},
        "fit_stats": d.fit_stats,
        "noise": d.noise,
        "claims": [c.to_dict() for c in d.claims],
        "claims_by_estimator": {e: [c.to_dict() for c in cs]
                                for e, cs in d.claims_by_estimator.items()},
        "comparison": d.comparison,
        "figures": dict(d.figure_data),
        "notes": d.notes,
        "provenance": d.provenance,
    })


def _figure_stem(key: str) -> str:
    return "fig-" + re.sub(r"[^A-Za-z0-9_.-]+", "-", str(key)).strip("-")


def figure_files(d: ReportData) -> list[str]:
    """The file names :func:`write_figures` writes beside the page: a matplotlib Figure as
    PNG and SVG, PNG bytes as PNG, SVG text as SVG."""
    names = []
    for group in (d.calibration_figures, d.noise_figures, d.error_figures):
        for key, fig in sorted(group.items()):
            stem = _figure_stem(key)
            if hasattr(fig, "savefig"):
                names += [f"{stem}.png", f"{stem}.svg"]
            elif isinstance(fig, (bytes, bytearray)) and bytes(fig).startswith(b"\x89PNG"):
                names.append(f"{stem}.png")
            else:
                names.append(f"{stem}.svg")
    return names


def write_figures(d: ReportData, directory: str | Path) -> list[Path]:
    """Every report figure as files in ``directory`` (names: :func:`figure_files`), each
    written atomically; returns the paths."""
    directory = Path(directory)
    out = []
    for group in (d.calibration_figures, d.noise_figures, d.error_figures):
        for key, fig in sorted(group.items()):
            out += write_figure_files(fig, directory / _figure_stem(key))
    return [Path(p) for p in out]


def write_report(d: ReportData, html_path: str | Path, *,
                 summary_path: str | Path | None = None) -> tuple[Path, Path]:
    """Write the HTML page and summary.json (default: beside the page), each atomically, and
    every figure as PNG and SVG files beside the page (:func:`write_figures`); returns the
    page's and summary.json's paths."""
    if d.generated is None:
        d.generated = _now()
    html_path = Path(html_path)
    summary_path = html_path.with_name("summary.json") if summary_path is None else Path(summary_path)
    for p in (html_path, summary_path):
        p.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(html_path, render_html(d))
    write_atomic(summary_path, json.dumps(summary(d), indent=2, allow_nan=False) + "\n")
    write_figures(d, html_path.parent)
    return html_path, summary_path


def validation_parts(evaluation: Evaluation, *, platform=None, headline: str | None = None) -> dict:
    """The report's view of an Evaluation: the ``analysis.report.ReportData`` fields
    error_figures (Figs. 5-7), claims, claims_by_estimator, comparison and figure_data (each
    figure's sweep, x column, quantity, unit and per-position table), as keyword arguments.

    ``platform``: the body diameter for the figures (default 4.4 cm). ``headline``: the
    estimator whose claims lead the table; default the paper's setup,
    ``paper-identical-units`` when evaluated (the paper's estimator under the paper's
    assumption of identical units), else ``paper``."""
    diameter = 4.4 if platform is None else platform.body_diameter_cm
    by_est = {e: check_claims(evaluation, e, platform) for e in evaluation.estimators}
    if headline is None:
        headline = IDENTICAL_UNITS if IDENTICAL_UNITS in by_est else "paper"
    head = headline if headline in by_est else evaluation.estimators[0]
    keep = ["estimator", "point", "range_cm", "theta_deg", "phi_deg", "mean", "sd", "mean_abs",
            "rms", "count", "n_spurious", "n_flagged", "n_failed"]
    fig_data = {}
    for num, (sweep, xcol, *_rest) in FIGURES.items():
        data = evaluation.figure_data(sweep)
        if data.empty:
            continue
        cols = keep + (["bound_sd"] if "bound_sd" in data.columns else [])
        fig_data[num] = {"sweep": sweep, "x": xcol, "quantity": VALIDATION[sweep][0],
                         "unit": data["unit"].iloc[0], "positions": data[cols]}
    return {
        "error_figures": error_figures(evaluation, diameter),
        "claims": by_est[head],
        "claims_by_estimator": by_est,
        "comparison": evaluation.comparison,
        "figure_data": fig_data,
    }
