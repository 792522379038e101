"""How far fitted models are from a known truth (synthetic or emulated runs).

Shapes are compared normalised at zero angle, S(a)/S(0) and E(b)/E(0), so the
normalisation choice drops out; the distance law through the aligned product
G H S(0) E(0) A_p(r), with G, H the geometric means of the per-unit gains. Each
error is the largest absolute difference over the fitted domain (the angles or
distances of the entries the fit used), as a fraction of the truth's peak there.
"""

from __future__ import annotations

import numpy as np

from analysis.models import ModelSet
from analysis.platform import wrap_angle


def _geomean(x):
    return 1.0 if x is None else float(np.exp(np.mean(np.log(np.asarray(x, float)))))


def _rel_err(fit, true):
    return float(np.max(np.abs(fit - true)) / np.max(np.abs(true)))


def curve_errors(report, truth: ModelSet, points: int = 400) -> dict:
    """Relative curve errors of a FitReport against ``truth``: sensor, emitter, amplitude.<p>."""
    fit = report.models
    s = report.samples
    used = report.used
    u = report.units
    alpha = np.abs(wrap_angle(s.alpha0[used] - u.sensor_offset_rad[s.i[used]]))
    a = np.linspace(0.0, float(alpha.max()), points)
    beta = np.abs(wrap_angle(s.beta[used] - u.emitter_offset_rad[s.j[used]]))
    b = np.linspace(0.0, float(beta.max()), points)
    out = {
        "sensor": _rel_err(np.real(fit.sensor(a)) / np.real(fit.sensor(0.0)),
                           np.real(truth.sensor(a)) / np.real(truth.sensor(0.0))),
        "emitter": _rel_err(np.real(fit.emitter(b)) / np.real(fit.emitter(0.0)),
                            np.real(truth.emitter(b)) / np.real(truth.emitter(0.0))),
    }
    scale_fit = np.real(fit.sensor(0.0) * fit.emitter(0.0)) * _geomean(fit.sensor_gain) * \
        _geomean(fit.emitter_gain)
    scale_true = np.real(truth.sensor(0.0) * truth.emitter(0.0)) * _geomean(truth.sensor_gain) * \
        _geomean(truth.emitter_gain)
    for p in fit.powers:
        r_used = s.r[used & (s.power == p)]
        if r_used.size == 0:
            continue
        r = np.linspace(float(r_used.min()), float(r_used.max()), points)
        out[f"amplitude.{p}"] = _rel_err(scale_fit * np.real(fit.amplitude(r, p)),
                                         scale_true * np.real(truth.amplitude(r, p)))
    return out


def unit_errors(report, truth: ModelSet) -> dict:
    """Largest errors of the per-unit gains (relative, after the geometric-mean gauge) and offsets (deg)."""
    fit = report.models
    n = fit.platform.n

    def norm(g):
        g = np.ones(n) if g is None else np.asarray(g, float)
        return g / _geomean(g)

    out = {"sensor_gain": float(np.max(np.abs(norm(fit.sensor_gain) / norm(truth.sensor_gain) - 1))),
           "emitter_gain": float(np.max(np.abs(norm(fit.emitter_gain) / norm(truth.emitter_gain) - 1)))}
    gauge = report.joint.offset_gauge
    for side in ("sensor", "emitter"):
        fitted, true = getattr(fit, f"{side}_offset_rad"), getattr(truth, f"{side}_offset_rad", None)
        o_fit = np.zeros(n) if fitted is None else np.asarray(fitted)
        o_true = np.zeros(n) if true is None else np.asarray(true)
        if gauge == "mean-zero":
            o_true = o_true - o_true.mean()
        out[f"{side}_offset_deg"] = float(np.rad2deg(np.max(np.abs(o_fit - o_true))))
    return out
