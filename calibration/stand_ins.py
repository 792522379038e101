"""The stand-ins of the paper's section IV, each fitted in place of one factor of the paper fit.

Each stand-in's own parameters and the amplitude scales a_p are free, everything else is held
at the paper fit, with the paper fit's weights, on every k-th row of the used entries (about
STAND_IN_ENTRIES), and scored (chi2, AIC, BIC, rms) on all of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.families import (AMPLITUDE_STAND_INS, EMITTER_STAND_INS, SENSOR_STAND_INS, Component,
                                  amplitude_component, emitter_component, sensor_component)
from calibration.fitting import FitResult
from calibration.joint import JointModel
from calibration.passes import by_name, fit_pass
from calibration.samples import Samples

STAND_IN_ENTRIES = 20000    # stand-ins are fitted on every k-th row's used entries, then scored on all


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


def stand_in_specs(*, joint: JointModel, res: FitResult, samples: Samples, used: np.ndarray):
    """(factor, family, (S, E, amps)) for every stand-in: the stand-in's own parameters and the
    amplitude scales a_p free, everything else held at the paper fit."""
    values = by_name(joint, res)

    def held(comp: Component, keep=()) -> Component:
        return comp.held([values[n] for n in comp.names()], keep)

    S_held, E_held = held(joint.sensor), held(joint.emitter)
    A_scaled = {p: held(c, ("a",)) for p, c in joint.amplitudes.items()}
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


def fit_stand_ins(*, joint: JointModel, res: FitResult, samples: Samples, used: np.ndarray, sd,
                  offset_gauge: str, progress=None, observation=None) -> list[StandIn]:
    """Every stand-in fitted and scored against the paper fit ``res`` (weights ``sd``, counts;
    the mean of a reported entry under ``observation`` when given, else lambda)."""
    y = samples.y
    units = joint.units(res.values)
    n_used = int(used.sum())
    k_sub = max(1, int(np.ceil(n_used / STAND_IN_ENTRIES)))
    fit_sub = used & (samples.row % k_sub == 0)
    all_used = samples.subset(used)
    n_amp = sum(1 for n in res.names if n.startswith("amplitude."))
    n_scale = sum(1 for n in res.names if n.startswith("amplitude.") and n.endswith(".a"))
    out = []
    for factor, fam, comps in stand_in_specs(joint=joint, res=res, samples=samples, used=used):
        held = res.p - (n_amp if factor == "amplitude" else n_scale)
        j2, r2 = fit_pass(samples=samples, keep=fit_sub, comps=comps, sd=sd, start=None, loss="linear",
                          f_scale=1.0, fit_units=False, fixed_units=units, offset_gauge=offset_gauge,
                          extra_params=held, observation=observation)
        if k_sub > 1:   # the stand-in's goodness of fit on every used entry, as the paper fit's
            lam_all = j2.predict(r2.values, all_used)
            if observation is not None:
                lam_all = observation.mean(lam_all)
            w_all = (y[used] - lam_all) / sd[used]
            r2 = FitResult(names=r2.names, values=r2.values, stderr=r2.stderr, cov=r2.cov, n=n_used,
                           chi2=float(w_all @ w_all),
                           rms_counts=float(np.sqrt(np.mean((y[used] - lam_all) ** 2))),
                           success=r2.success, message=r2.message, nfev=r2.nfev, residuals=w_all,
                           prediction=lam_all, extra_params=held)
        S2, E2, A2 = j2.models(r2.values)
        params = {"sensor": S2.params, "emitter": E2.params}.get(factor) or \
            {str(p): m.params for p, m in A2.items()}
        if factor != "amplitude":
            params = {**params, "amplitude_scale": {str(p): m.params["a"] for p, m in A2.items()}}
        out.append(StandIn(factor=factor, family=fam, params=params, fit=r2,
                           delta_aic=r2.aic - res.aic, delta_bic=r2.bic - res.bic,
                           delta_rms_counts=r2.rms_counts - res.rms_counts))
        if progress is not None:
            progress(f"fit: stand-in {factor} {fam}: delta AIC {r2.aic - res.aic:+.1f}, "
                     f"rms {r2.rms_counts:.2f} counts, {r2.nfev} evaluations")
    return out
