"""Figures 4a, 4b, 4c as the paper draws them, from a FitReport (``matplotlib.figure.Figure``).

Each data point of a figure is one entry projected onto its factor with the
fitted others divided out: for 4a S = lambda / (g h E(beta) A(r)) over the
sensor sweep's aligned emitter; for 4b E = lambda / (g h S(alpha) A(r)) over the
emitter sweep's aligned sensor; for 4c A = lambda / (g h S(alpha) E(beta)) over
the amplitude sweeps' aligned pairs, against the sensor-emitter distance r
(cm; r = R - 2 rho when aligned). Points are binned (angle in deg, distance in
cm): mean with one sd error bars. Solid: the fitted model; dashed: sqrt(cos)
(4a, 4b, scaled to the model at zero) or the fitted 1/r^2 stand-in (4c); thin
solid in 4c: the low-power model. Entries cut as saturated are drawn faint.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from analysis.errors import InputError
from analysis.figures import legend_outside
from analysis.files import write_atomic_with
from analysis.models import InverseSquare, SqrtCosine
from analysis.platform import wrap_angle

FULL_POWER = 255


def _alpha(report, idx=slice(None)):
    """The incidence angle alpha (rad) of entries ``idx``, the fitted sensor offsets removed."""
    s = report.samples
    return wrap_angle(s.alpha0[idx] - report.units.sensor_offset_rad[s.i[idx]])


def _factors(report, idx):
    """alpha, g h, S, E, A of the entries ``idx`` (indices into the samples): a figure needs a
    few of the fit's million entries, so only those are computed."""
    s = report.samples
    m = report.models
    u = report.units
    alpha = _alpha(report, idx)
    gh = u.sensor_gain[s.i[idx]] * u.emitter_gain[s.j[idx]]
    S = np.real(m.sensor(alpha))
    E = np.real(m.emitter(_beta(report, idx)))
    r, power = s.r[idx], s.power[idx]
    A = np.empty(r.shape)
    for p in m.powers:
        sel = power == p
        A[sel] = np.real(m.amplitude(r[sel], p))
    return alpha, gh, S, E, A


def _rows_of(report, prefix):
    rows = report.samples.rows
    return rows["sweep"].astype(str).str.startswith(prefix).to_numpy()


def _aligned(report, column, index, fallback):
    """Entries whose sensor (or emitter) is the row's aligned one; ``fallback()`` (a mask of
    every entry) without the column."""
    s = report.samples
    rows = s.rows
    if column in rows.columns:
        a = rows[column].to_numpy()[s.row]
        return a == index
    return fallback()


def _beta(report, idx):
    """The emission angle beta (rad) of entries ``idx``, the fitted emitter offsets removed."""
    s = report.samples
    return wrap_angle(s.beta[idx] - report.units.emitter_offset_rad[s.j[idx]])


def _expected_line(ax, x, y_expected, width, label="expected reading (observation model)"):
    """The fit's expected reading, projected as the data are and binned as they are: the line
    the data's bin means scatter around (above the noise-free curve where the observation
    model's mean exceeds lambda, e.g. the firmware's max - min statistic)."""
    xc, mean, _ = binned(x, y_expected, width)
    if xc.size:
        ax.plot(xc, mean, "-", color="tab:blue", lw=1.6, label=label)


def binned(x, y, width):
    """Bin centres, means and sds of y in bins of x of ``width`` (bins with >= 2 points)."""
    if x.size == 0:
        return np.array([]), np.array([]), np.array([])
    k = np.floor(x / width + 0.5).astype(int)
    keys, inv, counts = np.unique(k, return_inverse=True, return_counts=True)
    sums = np.bincount(inv, y)
    sq = np.bincount(inv, y * y)
    mean = sums / counts
    var = np.maximum(sq / counts - mean ** 2, 0.0) * counts / np.maximum(counts - 1, 1)
    ok = counts >= 2
    return keys[ok] * width, mean[ok], np.sqrt(var[ok])


def _angular_figure(report, which: str, bin_deg: float):
    s = report.samples
    m = report.models
    if which == "sensor":
        rows = _rows_of(report, "sensor")[s.row]
        sel = rows & _aligned(report, "aligned_emitter", s.j, lambda: np.abs(s.beta) < np.deg2rad(15))
    else:
        rows = _rows_of(report, "emitter")[s.row]
        sel = rows & _aligned(report, "aligned_sensor", s.i,
                              lambda: np.abs(_alpha(report)) < np.deg2rad(15))
    idx = np.flatnonzero(sel)
    alpha, gh, S, E, A = _factors(report, idx)
    expected = np.real(m.entry_mean(gh * S * E * A))
    with np.errstate(divide="ignore", invalid="ignore"):
        if which == "sensor":
            other = gh * E * A
            x = alpha
            model, label, title, sym = m.sensor_model, "sensor model S", "(a) sensor model", "\\alpha"
        else:
            other = gh * S * A
            x = _beta(report, idx)
            model, label, title, sym = m.emitter_model, "emitter model E", "(b) emitter model", "\\beta"
        proj, proj_expected = s.y[idx] / other, expected / other
    used = report.used[idx] & np.isfinite(proj)
    fig = Figure(figsize=(7.2, 4.0))
    ax = fig.add_subplot()
    xc, mean, sd = binned(np.rad2deg(x[used]), proj[used], bin_deg)
    ax.errorbar(xc, mean, yerr=sd, fmt="o", ms=2.5, lw=0.8, color="0.35", ecolor="0.6", capsize=0,
                label=f"data, mean +- 1 sd ({int(used.sum())} entries)")
    _expected_line(ax, np.rad2deg(x[used]), proj_expected[used], bin_deg)
    cut = report.cut["saturated"][idx] & np.isfinite(proj)
    if cut.any():
        ax.plot(np.rad2deg(x[cut]), proj[cut], "x", ms=2.5, color="0.8", label="cut: saturated")
    grid = np.linspace(-np.pi, np.pi, 1441)
    ax.plot(np.rad2deg(grid), np.real(model(grid)), "-", color="k", lw=1.0,
            label=f"{label} (fit, noise-free)")
    scale = float(np.real(model(0.0)))
    ax.plot(np.rad2deg(grid), SqrtCosine(scale)(grid), "--", color="k", lw=1.0,
            label=r"$\sqrt{\cos}$ stand-in")
    ax.set_xlim(-180, 180)
    ax.set_xticks(np.arange(-180, 181, 45))
    top = max(scale, float(np.nanmax(mean)) if mean.size else scale)
    ax.set_ylim(-0.05 * top, 1.15 * top)
    ax.set_xlabel(f"${sym}$ (deg)")
    ax.set_ylabel(f"${which[0].upper()}({sym})$")
    ax.set_title(title)
    legend_outside(ax, fontsize=7)
    fig.tight_layout()
    return fig


def figure_4a(report, bin_deg: float = 1.8):
    """Fig. 4a: the sensor model S(alpha) over the sensor sweep's data."""
    return _angular_figure(report, "sensor", bin_deg)


def figure_4b(report, bin_deg: float = 1.8):
    """Fig. 4b: the emitter model E(beta) over the emitter sweep's data."""
    return _angular_figure(report, "emitter", bin_deg)


def figure_4c(report, bin_cm: float = 0.2):
    """Fig. 4c: the amplitude model A(r) at full power, the low-power model, a 1/r^2 stand-in."""
    s = report.samples
    m = report.models
    rows = _rows_of(report, "amplitude")[s.row]
    def fallback():
        return (np.abs(_alpha(report)) < np.deg2rad(5)) & (np.abs(s.beta) < np.deg2rad(5))

    sel = rows & _aligned(report, "aligned_sensor", s.i, fallback) & \
        _aligned(report, "aligned_emitter", s.j, fallback)
    idx = np.flatnonzero(sel)
    alpha, gh, S, E, A = _factors(report, idx)
    expected = np.real(m.entry_mean(gh * S * E * A))
    with np.errstate(divide="ignore", invalid="ignore"):
        proj, proj_expected = s.y[idx] / (gh * S * E), expected / (gh * S * E)
    r, power = s.r[idx], s.power[idx]
    used_here = report.used[idx]
    fig = Figure(figsize=(7.2, 4.0))
    ax = fig.add_subplot()
    powers = m.powers
    full = FULL_POWER if FULL_POWER in powers else max(powers)
    r_lo = float(r.min()) if idx.size else 2.0
    r_hi = float(r.max()) if idx.size else 30.0
    for p in powers:
        here = (power == p) & np.isfinite(proj)
        used = here & used_here
        xc, mean, sd = binned(r[used], proj[used], bin_cm)
        marker = "o" if p == full else "s"
        ax.errorbar(xc, mean, yerr=sd, fmt=marker, ms=2.5, lw=0.8, color="0.35" if p == full else "0.55",
                    ecolor="0.7", capsize=0, label=f"data, power {p}, mean +- 1 sd")
        _expected_line(ax, r[used], proj_expected[used], bin_cm,
                       label=f"expected reading, power {p}" if p != full else None)
        cut = here & report.cut["saturated"][idx]
        if cut.any():
            ax.plot(r[cut], proj[cut], "x", ms=2.5, color="0.8",
                    label=f"cut: saturated (power {p})")
        grid = np.linspace(max(r_lo, m.amplitude_models[p].params.get("r0", 0.0) + 0.3), r_hi, 600)
        ax.plot(grid, np.real(m.amplitude(grid, p)), "-", color="k", lw=1.0 if p == full else 0.7,
                label=f"amplitude model, power {p}, noise-free" + (" (low power)" if p != full else ""))
    try:
        inv = report.stand_in("amplitude", "inverse-square").params[str(full)]["a"]
    except KeyError:
        inv = float(np.median(np.real(m.amplitude(r[used_here], full)) * r[used_here] ** 2)) \
            if used_here.any() else 1.0
    grid = np.linspace(r_lo, r_hi, 600)
    ax.plot(grid, InverseSquare(inv)(grid), "--", color="k", lw=1.0, label=r"$1/r^2$ stand-in")
    ceiling = m.adc_ceiling
    top = 1.3 * (ceiling / float(np.real(m.sensor(0.0) * m.emitter(0.0))) if ceiling else
                 float(np.nanmax(proj[used_here])) if used_here.any() else 1.0)
    ax.set_ylim(0, top)
    ax.set_xlim(max(0.0, r_lo - 0.5), r_hi + 0.5)
    ax.set_xlabel("$r$ (cm), sensor to emitter ($r = R - 2\\rho$ when aligned)")
    rho = float(m.platform.rho_cm)
    top_axis = ax.secondary_xaxis("top", functions=(lambda v: v + 2 * rho, lambda v: v - 2 * rho))
    top_axis.set_xlabel("$R$ (cm), centre to centre, as in the paper", fontsize=8)
    ax.set_ylabel("$A(r)$ (counts)")
    ax.set_title("(c) amplitude model")
    legend_outside(ax, fontsize=7)
    fig.tight_layout()
    return fig


def figures(report) -> dict:
    """{"4a": Figure, "4b": Figure, "4c": Figure} (the model choice's residual maps and lack of
    fit: ``calibration.choice_figures``)."""
    return {"4a": figure_4a(report), "4b": figure_4b(report), "4c": figure_4c(report)}


def save_figures(report, directory: str | Path, formats=("png", "svg")) -> list[Path]:
    """Write fig4a/4b/4c and the noise figures (fignoise-<power>) as PNG and SVG into
    ``directory`` (created, each file atomically); the paths written."""
    from calibration.noise_figures import noise_figures
    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise InputError(f"{d}: not a directory")
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for name, fig in {**figures(report), **noise_figures(report)}.items():
        for fmt in formats:
            p = d / f"fig{name}.{fmt}"
            write_atomic_with(p, lambda tmp, fig=fig, fmt=fmt: fig.savefig(tmp, format=fmt, dpi=150))
            out.append(p)
    return out
