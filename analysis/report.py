"""The reproduction report: one self-contained HTML page and a summary.json for machines.

``ReportData`` holds plain values (dicts, DataFrames, matplotlib Figures or
PNG/SVG bytes, Claims); ``render_html`` turns it into a page whose figures are
PNG data URIs (nothing is loaded from the network, no JavaScript), and
``summary`` into a JSON-ready dict with the same numbers. ``write_report``
writes both. Nothing here runs a sweep or a fit.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from analysis.claims import Claim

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
    "5": "Fig. 5: range error vs actual range; error bars one sd; shaded: \u00b11 Cramer-Rao sd.",
    "6": "Fig. 6: bearing error vs actual bearing; error bars one sd; shaded: \u00b11 Cramer-Rao sd.",
    "7": "Fig. 7: heading error vs actual heading; error bars one sd; shaded: \u00b11 Cramer-Rao sd.",
}

QUANTITY_OF_SWEEP = {"range": "range", "bearing": "bearing", "heading": "heading"}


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
    - ``noise``: the noise model as a dict (model, sigma, shot, ...).
    - ``claims``: the claims for the headline estimator; ``claims_by_estimator``: for each.
    - ``comparison``: ``analysis.evaluation.comparison``'s table; ``figure_data``: figure ->
      its per-position table; ``captions``: figure -> caption (default FIGURE_CAPTIONS).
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
    error_figures: dict = field(default_factory=dict)
    claims: list = field(default_factory=list)
    claims_by_estimator: dict = field(default_factory=dict)
    comparison: pd.DataFrame = field(default_factory=pd.DataFrame)
    figure_data: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    captions: dict = field(default_factory=dict)
    wall_time_s: float | None = None
    generated: str | None = None


# -- formatting ------------------------------------------------------------------

def _esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


def fmt_number(x: Any, digits: int = 4) -> str:
    """Numbers for tables: ints as is, floats to ``digits`` significant digits, NaN as an
    en dash."""
    if x is None:
        return "\u2013"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        if not math.isfinite(float(x)):
            return "\u2013"
        v = float(x)
        if v == 0:
            return "0"
        if abs(v) >= 1e9 or abs(v) < 1e-3:
            return f"{v:.{digits - 1}e}"
        if v == round(v) and abs(v) < 1e9:
            return str(int(round(v)))
        decimals = max(0, digits - 1 - int(math.floor(math.log10(abs(v)))))
        text = f"{v:.{decimals}f}"
        return text.rstrip("0").rstrip(".") if "." in text else text
    return str(x)


def fmt_duration(seconds: Any) -> str:
    """``2 h 05 min``, ``3 min 04 s`` or ``12.3 s``; NaN/None as an en dash."""
    if seconds is None or not isinstance(seconds, (int, float, np.number)) or not math.isfinite(
            float(seconds)):
        return "\u2013"
    s = float(seconds)
    if s >= 3600:
        h, rem = divmod(int(round(s)), 3600)
        return f"{h} h {rem // 60:02d} min"
    if s >= 60:
        m, sec = divmod(int(round(s)), 60)
        return f"{m} min {sec:02d} s"
    return f"{s:.1f} s"


def html_table(df: pd.DataFrame, columns: Mapping[str, str] | None = None,
               formatters: Mapping[str, Any] | None = None, cls: str = "") -> str:
    """A DataFrame as an escaped HTML table; ``columns`` maps column -> header (and picks
    and orders them), ``formatters`` column -> function(value) -> str (HTML-escaped after)."""
    if df is None or len(df) == 0:
        return '<p class="empty">(none)</p>'
    columns = dict(columns) if columns else {c: c for c in df.columns}
    formatters = formatters or {}
    head = "".join(f"<th>{_esc(h)}</th>" for h in columns.values())
    rows = []
    for _, r in df.iterrows():
        cells = []
        for c in columns:
            v = r.get(c)
            text = formatters[c](v) if c in formatters else fmt_number(v)
            num = isinstance(v, (int, float, np.number)) and not isinstance(v, (bool, np.bool_))
            cells.append(f'<td class="num">{_esc(text)}</td>' if num else f"<td>{_esc(text)}</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    c = f' class="{_esc(cls)}"' if cls else ""
    return f"<table{c}><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"


def _kv_table(d: Mapping, title: str | None = None) -> str:
    """A flat key/value table; nested dicts become sections with dotted keys."""
    flat = _flatten(d)
    if not flat:
        return '<p class="empty">(none)</p>'
    rows = "".join(f"<tr><th>{_esc(k)}</th><td>{_esc(_fmt_value(v))}</td></tr>" for k, v in flat)
    cap = f"<caption>{_esc(title)}</caption>" if title else ""
    return f'<table class="kv">{cap}<tbody>{rows}</tbody></table>'


def _flatten(d: Mapping, prefix: str = "") -> list[tuple[str, Any]]:
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            out += _flatten(v, key + ".")
        else:
            out.append((key, v))
    return out


LIST_SHOWN = 12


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

def figure_data_uri(fig: Any) -> str:
    """A data: URI for a matplotlib Figure (PNG), PNG bytes, or SVG text/bytes."""
    if hasattr(fig, "savefig"):
        import io

        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        data, mime = buf.getvalue(), "image/png"
    elif isinstance(fig, (bytes, bytearray)):
        data = bytes(fig)
        mime = "image/png" if data.startswith(b"\x89PNG") else "image/svg+xml"
    elif isinstance(fig, str):
        data, mime = fig.encode(), "image/svg+xml"
    else:
        raise TypeError(f"cannot embed a {type(fig).__name__} as a figure")
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _figure(key: str, fig: Any, captions: Mapping[str, str] | None = None) -> str:
    cap = (captions or {}).get(key) or FIGURE_CAPTIONS.get(key, f"Fig. {key}")
    return (f'<figure id="fig-{_esc(key)}"><img src="{figure_data_uri(fig)}" '
            f'alt="{_esc(cap)}"><figcaption>{_esc(cap)}</figcaption></figure>')


# -- sections --------------------------------------------------------------------

def _section_setup(d: ReportData) -> str:
    parts = [f"<p>Data source: <strong>{_esc(d.source or 'unknown')}</strong>"
             + (f"; seed {d.seed}" if d.seed is not None else "") + ".</p>"]
    parts.append('<div class="cols">')
    parts.append(f'<div><h3>World</h3>{_kv_table(d.world)}</div>')
    parts.append(f'<div><h3>Rig</h3>{_kv_table(d.rig)}</div>')
    parts.append("</div>")
    return "".join(parts)


def _section_sweeps(d: ReportData) -> str:
    cols = {"run": "sweep", "positions": "positions", "measurements": "measurements",
            "failed": "failed", "spurious": "spurious", "attempts": "attempts",
            "rig_time_s": "rig time", "wall_time_s": "wall time"}
    fmts = {"rig_time_s": fmt_duration, "wall_time_s": fmt_duration}
    if "rig_estimate_s" in d.sweeps.columns:
        cols["rig_estimate_s"] = "dry-run estimate"
        fmts["rig_estimate_s"] = fmt_duration
    text = ("<p><em>measurements</em>: matrices received; <em>failed</em>: requests unheard "
            "through every retry, left out of the statistics as in the paper; <em>spurious</em>: "
            "measurements the rig flagged as background-only, kept in the statistics as in the "
            "paper; <em>rig time</em>: the time the real rig takes (the emulator's virtual "
            "clock); <em>wall time</em>: the time this run took.</p>")
    total = ""
    if len(d.sweeps):
        s = d.sweeps
        total = (f"<p>Total: {int(s['positions'].sum())} positions, "
                 f"{int(s['measurements'].sum())} measurements, {int(s['failed'].sum())} failed, "
                 f"{int(s['spurious'].sum())} spurious; rig time "
                 f"{fmt_duration(float(np.nansum(s['rig_time_s'])))}"
                 + (f"; wall time {fmt_duration(d.wall_time_s)}" if d.wall_time_s is not None else "")
                 + ".</p>")
    return text + html_table(d.sweeps, cols, fmts) + total


def _gallery(figures: Mapping[str, Any], captions, css: str, empty: str) -> str:
    """The figures in key order in a <div class=css>, or a note ``empty`` when there are none."""
    if not figures:
        return f'<p class="empty">{empty}</p>'
    return f'<div class="{css}">' + "".join(_figure(k, f, captions)
                                           for k, f in sorted(figures.items())) + "</div>"


def _section_models(d: ReportData) -> str:
    return _gallery(d.calibration_figures, d.captions, "figs",
                    "No calibration figures (the calibration sweeps were not fitted).")


def _section_fits(d: ReportData) -> str:
    if not d.fits and not d.fit_text:
        return '<p class="empty">No fit results.</p>'
    parts = []
    for name, table in d.fits.items():
        parts.append(f"<h3>{_esc(name)}</h3>")
        df = table if isinstance(table, pd.DataFrame) else pd.DataFrame(table)
        parts.append(html_table(df))
        stats = d.fit_stats.get(name)
        if stats:
            parts.append('<p class="stats">' + "; ".join(
                f"{_esc(k)} {_esc(_fmt_value(v))}" for k, v in stats.items()) + "</p>")
    if d.fit_text:
        parts.append("<details><summary>Full fit report</summary>"
                     f"<pre>{_esc(d.fit_text)}</pre></details>")
    return "".join(parts)


def _section_noise(d: ReportData) -> str:
    if not d.noise:
        return '<p class="empty">No noise model.</p>'
    scalars = {k: v for k, v in d.noise.items() if not _is_records(v)}
    tables = "".join(f"<h3>{_esc(k.replace('_', ' '))}</h3>" + html_table(pd.DataFrame(v))
                     for k, v in d.noise.items() if _is_records(v))
    return ("<p>Per-entry noise sd (counts) of the calibrated model, fitted to the calibration "
            "residuals; the paper finds the error after calibration approximately Gaussian with "
            "zero mean.</p>" + _kv_table(scalars) + tables)


def _is_records(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)


def _section_validation(d: ReportData) -> str:
    return _gallery(d.error_figures, d.captions, "figs wide", "No validation figures.")


def _badge(c: Claim) -> str:
    if not c.decided:
        return '<span class="badge undecided">undecided</span>'
    return ('<span class="badge holds">holds</span>' if c.holds
            else '<span class="badge fails">fails</span>')


def _section_claims(d: ReportData) -> str:
    if not d.claims:
        return '<p class="empty">No claims checked.</p>'
    others = [e for e in d.claims_by_estimator if d.claims and e != d.claims[0].estimator]
    header = ("<tr><th>id</th><th>claim</th><th>figure</th><th>value</th><th>threshold</th>"
            f"<th>{_esc(d.claims[0].estimator)}</th>"
            + "".join(f"<th>{_esc(e)}</th>" for e in others) + "<th>detail</th></tr>")
    rows = []
    for c in d.claims:
        cells = [f"<td>{_esc(c.id)}</td>", f"<td>{_esc(c.statement)}</td>",
                 f"<td>{_esc(c.figure)}</td>",
                 f'<td class="num">{_esc(fmt_number(c.value))} {_esc(c.unit)}</td>',
                 f"<td>{_esc(c.threshold)}</td>", f"<td>{_badge(c)}</td>"]
        for e in others:
            match = [o for o in d.claims_by_estimator[e] if o.id == c.id]
            cells.append(f"<td>{_badge(match[0])}</td>" if match else "<td>\u2013</td>")
        cells.append(f'<td class="detail">{_esc(c.detail)}</td>')
        rows.append("<tr>" + "".join(cells) + "</tr>")
    held = sum(c.holds for c in d.claims)
    head = d.claims[0].estimator
    what = ("the paper's estimator on the calibrated models with the per-unit gains and offsets "
            "dropped, i.e. under the paper's assumption that all sensors and emitters are alike"
            if head == "paper-identical-units" else "the paper's algorithm")
    return (f"<p>{held} of {len(d.claims)} claims hold for "
            f"<strong>{_esc(head)}</strong> ({_esc(what)}); "
            "the other columns check the same claims for the other estimators "
            "(<em>paper</em>: the same algorithm with the per-unit calibration). "
            "Thresholds are documented in <code>analysis/claims.py</code>.</p>"
            f'<table class="claims"><thead>{header}</thead><tbody>{"".join(rows)}</tbody></table>')


def comparison_pivot(comp: pd.DataFrame) -> pd.DataFrame:
    """Each validation sweep's own quantity: RMS error per estimator and the bound's RMS sd."""
    if comp is None or comp.empty:
        return pd.DataFrame()
    own = comp[comp.apply(lambda r: QUANTITY_OF_SWEEP.get(r["sweep"]) == r["quantity"], axis=1)]
    if own.empty:
        return pd.DataFrame()
    piv = own.pivot_table(index=["sweep", "quantity", "unit"], columns="estimator", values="rms",
                          aggfunc="first")
    known = ["paper", "paper-identical-units", "firmware-2013", "ml"]
    order = [e for e in known if e in piv.columns] + [e for e in piv.columns if e not in known]
    piv = piv[order]
    piv.columns = [f"{c} RMS" for c in piv.columns]
    if "bound_rms" in own.columns:
        piv["bound (RMS sd)"] = own.groupby(["sweep", "quantity", "unit"])["bound_rms"].first()
    order = {"range": 0, "bearing": 1, "heading": 2}
    out = piv.reset_index()
    return out.sort_values("sweep", key=lambda s: s.map(order).fillna(9)).reset_index(drop=True)


def _section_comparison(d: ReportData) -> str:
    if d.comparison is None or d.comparison.empty:
        return '<p class="empty">No comparison.</p>'
    piv = comparison_pivot(d.comparison)
    cols = {"sweep": "sweep", "quantity": "quantity", "estimator": "estimator", "unit": "unit",
            "mean": "mean", "sd": "sd", "mean_abs": "mean |error|", "rms": "RMS",
            "count": "n", "n_flagged": "flagged", "n_spurious": "spurious"}
    if "bound_rms" in d.comparison.columns:
        cols["bound_rms"] = "bound RMS sd"
    return ("<p>RMS error of each estimator on each validation sweep's own quantity, with the "
            "Cramer-Rao bound (the RMS over positions of the smallest sd an unbiased estimator "
            "can reach, under the calibrated model and noise).</p>"
            + html_table(piv)
            + "<details><summary>All sweeps and quantities</summary>"
            + html_table(d.comparison, cols) + "</details>")


CSS = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:0;color:#222;
background:#fafafa;line-height:1.45}
header{background:#23395d;color:#fff;padding:1.2em 2em}
header h1{margin:0;font-size:1.5em}header p{margin:.3em 0 0;opacity:.85}
main{max-width:1150px;margin:0 auto;padding:1em 2em 3em}
nav{margin:1em 0}nav a{margin-right:1em;color:#23395d}
section{background:#fff;border:1px solid #e3e3e3;border-radius:6px;padding:.6em 1.4em 1.2em;
margin:1.2em 0}
h2{color:#23395d;border-bottom:1px solid #e3e3e3;padding-bottom:.3em}
table{border-collapse:collapse;margin:.6em 0;font-size:.88em}
th,td{border:1px solid #ddd;padding:.25em .6em;text-align:left;vertical-align:top}
thead th{background:#eef2f7}td.num{text-align:right;font-variant-numeric:tabular-nums}
table.kv th{background:#f6f6f6;font-weight:normal;font-family:monospace}
.cols{display:flex;gap:2em;flex-wrap:wrap}.cols>div{flex:1 1 420px}
.figs{display:flex;flex-wrap:wrap;gap:1em}.figs figure{margin:0;flex:1 1 480px}
.figs.wide figure{flex-basis:100%}
figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.85em;color:#555}
.badge{display:inline-block;padding:.05em .5em;border-radius:3px;font-size:.85em;color:#fff}
.holds{background:#2e7d32}.fails{background:#c62828}.undecided{background:#888}
.notice{background:#fff4e0;border:1px solid #f0c36d;padding:.6em 1em;border-radius:4px}
td.detail{font-size:.9em;color:#444}pre{background:#f6f6f6;padding:.8em;overflow-x:auto;
font-size:.8em}.empty{color:#888;font-style:italic}.stats{font-size:.85em;color:#444}
"""


def render_html(d: ReportData) -> str:
    """The report as one self-contained HTML page (inline CSS, figures as data URIs)."""
    body = {
        "setup": _section_setup, "sweeps": _section_sweeps, "models": _section_models,
        "fits": _section_fits, "noise": _section_noise, "validation": _section_validation,
        "claims": _section_claims, "comparison": _section_comparison,
    }
    notices = []
    if d.quick:
        notices.append("<strong>Quick run:</strong> the sweeps were scaled down (fewer positions "
                       "and measurements than the paper); numbers are indicative only.")
    notices += [_esc(n) for n in d.notes]
    nav = "".join(f'<a href="#{a}">{_esc(h)}</a>' for a, h in SECTIONS)
    sections = "".join(f'<section id="{a}"><h2>{_esc(h)}</h2>{body[a](d)}</section>'
                       for a, h in SECTIONS)
    generated = d.generated or _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    notice_html = "".join(f'<p class="notice">{n}</p>' for n in notices)
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
        f"<title>{_esc(d.title)}</title><style>{CSS}</style></head><body>"
        f"<header><h1>{_esc(d.title)}</h1><p>Farrow, Klingner, Reishus, Correll: six-channel "
        f"infrared range and bearing on the Droplets, characterised and validated on a gantry "
        f"rig. Generated {_esc(generated)}.</p></header>"
        f"<main><nav>{nav}</nav>{notice_html}{sections}</main></body></html>\n")


# -- summary.json ----------------------------------------------------------------

def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return [_jsonable(v) for v in x.tolist()]
    if isinstance(x, pd.DataFrame):
        return [_jsonable(r) for r in x.to_dict(orient="records")]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, Claim):
        return _jsonable(x.to_dict())
    if x is None or isinstance(x, str):
        return x
    return str(x)


def summary(d: ReportData) -> dict:
    """The report's numbers as a JSON-ready dict (NaN as null); ``claims`` is a list."""
    return _jsonable({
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
        "figures": {k: v for k, v in d.figure_data.items()},
        "notes": d.notes,
    })


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_report(d: ReportData, html_path: str | Path, summary_path: str | Path | None = None
                 ) -> tuple[Path, Path]:
    """Write the HTML page and summary.json (default: beside the page); returns both paths."""
    if d.generated is None:
        d.generated = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    html_path = Path(html_path)
    summary_path = html_path.with_name("summary.json") if summary_path is None else Path(summary_path)
    _write_atomic(html_path, render_html(d))
    _write_atomic(summary_path, json.dumps(summary(d), indent=2, allow_nan=False) + "\n")
    return html_path, summary_path


def validation_parts(evaluation, platform=None, headline: str | None = None) -> dict:
    """From an ``analysis.evaluation.Evaluation``: the ReportData fields error_figures, claims,
    claims_by_estimator, comparison and figure_data (keyword arguments for ReportData).

    ``headline``: the estimator whose claims lead the table; default the paper's setup,
    ``paper-identical-units`` when evaluated (the paper's estimator under the paper's
    assumption of identical units), else ``paper``."""
    from analysis.evaluation import IDENTICAL_UNITS

    from analysis.claims import check_claims
    from analysis.figures import FIGURES, error_figures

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
        fig_data[num] = {"sweep": sweep, "x": xcol, "quantity": QUANTITY_OF_SWEEP[sweep],
                         "unit": data["unit"].iloc[0], "positions": data[cols]}
    captions = {} if evaluation.has_bound else {
        k: FIGURE_CAPTIONS[k].split("; shaded")[0] + " (no Cramer-Rao band: bound not available)."
        for k in ("5", "6", "7")}
    return {
        "captions": captions,
        "error_figures": error_figures(evaluation, diameter),
        "claims": by_est[head],
        "claims_by_estimator": by_est,
        "comparison": evaluation.comparison,
        "figure_data": fig_data,
    }
