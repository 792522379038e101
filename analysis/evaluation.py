"""Estimation error against the rig's ground truth, per position (the paper's Figs. 5-7).

Input: run DataFrames (``rig.load_run``) of the validation sweeps ``range``,
``bearing`` and ``heading``, and a ModelSet. Every estimator in ``ESTIMATORS``
runs on every measured matrix; the error is estimate minus truth (range in cm,
bearing and heading in deg, wrapped to (-180, 180]).

Accounting, as in the paper (sect. V):

- ``failed`` rows (the request went unheard through every firmware and rig
  attempt) carry no matrix: they are left out of the statistics and counted
  per position (``n_failed``).
- ``spurious`` rows (an unnoticed failure: a background-only matrix the
  firmware took for a measurement) stay in the statistics and are counted
  (``n_spurious``).
- A matrix an estimator flags (NaN estimate, e.g. out of the amplitude model)
  cannot give an error: it is left out of that estimator's statistics and
  counted (``n_flagged``).

All outputs are tidy DataFrames: one row per (sweep, estimator, point,
quantity) for positions, one row per (sweep, estimator, quantity) for the
pooled comparison.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np
import pandas as pd

from analysis.errors import InputError
from analysis.estimators import ESTIMATORS, FLAG_NAMES
from analysis.platform import wrap_angle
from analysis.table import matrices_from_frame

#: quantity -> (truth column, estimate column, error column, unit)
QUANTITIES = {
    "range": ("range_cm", "est_range_cm", "err_range_cm", "cm"),
    "bearing": ("theta_deg", "est_bearing_deg", "err_bearing_deg", "deg"),
    "heading": ("phi_deg", "est_heading_deg", "err_heading_deg", "deg"),
}

#: The validation sweeps, the quantity each one validates and the paper's figure.
VALIDATION = {
    "range": ("range", "Fig. 5"),
    "bearing": ("bearing", "Fig. 6"),
    "heading": ("heading", "Fig. 7"),
}

#: Columns a run DataFrame must carry for evaluation.
REQUIRED = ("point", "status", "spurious", "range_cm", "theta_deg", "phi_deg")

POSE = ("range_cm", "theta_deg", "phi_deg")

#: The paper's estimator on the models without per-unit gains and offsets: the paper's own
#: assumption (sect. VI: every sensor and emitter alike), under which its Fig. 6 bias arises.
IDENTICAL_UNITS = "paper-identical-units"


def identical_units(models):
    """The models with the per-unit gains and offsets dropped."""
    return dataclasses.replace(models, sensor_gain=None, emitter_gain=None, sensor_offset_rad=None,
                               emitter_offset_rad=None)


def has_unit_terms(models) -> bool:
    """Whether the models carry any per-unit gain or offset."""
    return any(getattr(models, k, None) is not None
               for k in ("sensor_gain", "emitter_gain", "sensor_offset_rad", "emitter_offset_rad"))


def with_identical_units_variant(estimators: Mapping[str, Callable], models) -> dict:
    """``estimators`` plus IDENTICAL_UNITS (the paper's estimator on ``identical_units(models)``)
    when the models have per-unit terms and "paper" is among the estimators."""
    out = dict(estimators)
    if "paper" in out and has_unit_terms(models):
        shared = identical_units(models)
        fn = out["paper"]
        out[IDENTICAL_UNITS] = lambda L, _models, power=255: fn(L, shared, power=power)
    return out


#: firmware-2013 with the functions `droplet-rig firmware-models` writes for the calibration.
FIRMWARE_CALIBRATED = "firmware-2013-calibrated"


def with_firmware_calibrated_variant(estimators: Mapping[str, Callable], models) -> dict:
    """``estimators`` with "firmware-2013" as the robot ships it and, right after it,
    FIRMWARE_CALIBRATED (the same estimator with the calibrated models' firmware functions),
    when the models are not the published ones and a firmware file can hold them."""
    from analysis.estimators import firmware2013

    if estimators.get("firmware-2013") is not firmware2013.estimate \
            or firmware2013.functions_for(models).name != "models":
        return dict(estimators)
    out = {}
    for name, fn in estimators.items():
        if name == "firmware-2013":
            out[name] = lambda L, m, power=255: firmware2013.estimate(L, m, power=power,
                                                                      functions="shipped")
            out[FIRMWARE_CALIBRATED] = lambda L, m, power=255: firmware2013.estimate(
                L, m, power=power, functions="models")
        else:
            out[name] = fn
    return out


def _check_run(df: pd.DataFrame, name: str) -> None:
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise InputError(f"run {name!r}: missing column(s) {', '.join(missing)}")
    bad = sorted(set(df["status"].dropna().unique()) - {"ok", "failed"})
    if bad:
        raise InputError(f"run {name!r}: unknown status value(s) {bad} (expected ok, failed)")


def _sweep_name(df: pd.DataFrame, default: str) -> pd.Series:
    if "sweep" in df.columns:
        return df["sweep"].fillna(default).astype(str)
    return pd.Series(default, index=df.index)


def angle_error_deg(estimate_rad, truth_deg) -> np.ndarray:
    """Wrapped difference estimate - truth in deg, in (-180, 180]."""
    truth = np.deg2rad(np.asarray(truth_deg, dtype=float))
    return np.rad2deg(wrap_angle(np.asarray(estimate_rad, dtype=float) - truth))


def measurement_errors(runs: Mapping[str, pd.DataFrame], models,
                       estimators: Mapping[str, Callable] | None = None) -> pd.DataFrame:
    """One row per (ok measurement, estimator): truth, estimate, flag and the three errors.

    ``runs`` maps a run name (the plan) to its DataFrame; failed rows are left out here
    (``position_errors`` counts them). Columns: sweep, point, repeat, spurious, power,
    range_cm, theta_deg, phi_deg, estimator, est_range_cm, est_bearing_deg, est_heading_deg,
    flag, err_range_cm, err_bearing_deg, err_heading_deg.
    """
    estimators = dict(ESTIMATORS if estimators is None else estimators)
    if not estimators:
        raise InputError("no estimators to evaluate")
    n = models.platform.n
    frames = []
    for name, df in runs.items():
        _check_run(df, name)
        ok = df[df["status"] == "ok"]
        if ok.empty:
            continue
        base = pd.DataFrame({
            "sweep": _sweep_name(ok, name).to_numpy(),
            "point": ok["point"].to_numpy(dtype=int),
            "repeat": ok["repeat"].to_numpy(dtype=int) if "repeat" in ok else np.zeros(len(ok), int),
            "spurious": ok["spurious"].fillna(False).to_numpy(dtype=bool),
            "power": ok["power"].to_numpy(dtype=int) if "power" in ok else np.full(len(ok), 255),
            **{c: ok[c].to_numpy(dtype=float) for c in POSE},
        })
        L = matrices_from_frame(ok, n)
        for est_name, fn in estimators.items():
            est = fn(L, models, power=base["power"].to_numpy())
            out = base.copy()
            out["estimator"] = est_name
            out["est_range_cm"] = np.asarray(est.range_cm, dtype=float)
            out["est_bearing_deg"] = np.rad2deg(np.asarray(est.bearing, dtype=float))
            out["est_heading_deg"] = np.rad2deg(np.asarray(est.heading, dtype=float))
            out["flag"] = [FLAG_NAMES.get(int(f), str(int(f))) for f in np.asarray(est.flag)]
            out["err_range_cm"] = out["est_range_cm"] - out["range_cm"]
            out["err_bearing_deg"] = angle_error_deg(est.bearing, out["theta_deg"])
            out["err_heading_deg"] = angle_error_deg(est.heading, out["phi_deg"])
            frames.append(out)
    if not frames:
        raise InputError("no ok measurements in the runs: nothing to evaluate")
    return pd.concat(frames, ignore_index=True)


def _stats(err: np.ndarray) -> dict[str, float]:
    """mean, sd (ddof 1), mean absolute, RMS and count of the finite errors."""
    e = err[np.isfinite(err)]
    k = e.size
    return {
        "mean": float(e.mean()) if k else np.nan,
        "sd": float(e.std(ddof=1)) if k > 1 else np.nan,
        "mean_abs": float(np.abs(e).mean()) if k else np.nan,
        "rms": float(np.sqrt(np.mean(e * e))) if k else np.nan,
        "count": int(k),
    }


def _failed_counts(runs: Mapping[str, pd.DataFrame]) -> pd.DataFrame:
    """Per (sweep, point): failed rows, rig attempts and the position's mean true pose."""
    rows = []
    for name, df in runs.items():
        d = df.assign(sweep=_sweep_name(df, name))
        attempts = d["attempts"] if "attempts" in d else pd.Series(1, index=d.index)
        d = d.assign(_failed=(d["status"] == "failed").astype(int), _attempts=attempts)
        g = d.groupby(["sweep", "point"], sort=True)
        extra = {"power": ("power", "first")} if "power" in d.columns else {}
        agg = g.agg(n_failed=("_failed", "sum"), attempts=("_attempts", "sum"),
                    **{c: (c, "mean") for c in POSE}, **extra)
        rows.append(agg.reset_index())
    return pd.concat(rows, ignore_index=True)


def position_errors(measurements: pd.DataFrame,
                    runs: Mapping[str, pd.DataFrame] | None = None) -> pd.DataFrame:
    """Per (sweep, estimator, point, quantity): the error statistics at that position.

    Columns: sweep, estimator, point, range_cm, theta_deg, phi_deg (mean true pose),
    power (the position's TX power, when the measurements carry it), quantity, unit, mean,
    sd, mean_abs, rms, count, n_spurious, n_flagged, n_failed,
    attempts. ``runs`` (the same mapping given to ``measurement_errors``) supplies the
    failed counts and the pose of positions with no ok measurement; without it
    n_failed is 0.
    """
    out = []
    for (sweep, est, point), g in measurements.groupby(["sweep", "estimator", "point"], sort=True):
        flagged = int((g["flag"] != "ok").sum())
        spurious = int(g["spurious"].sum())
        pose = {c: float(g[c].mean()) for c in POSE}
        if "power" in g.columns:
            pose["power"] = int(g["power"].iloc[0])
        for q, (_, _, err_col, unit) in QUANTITIES.items():
            s = _stats(g[err_col].to_numpy(dtype=float))
            out.append({"sweep": sweep, "estimator": est, "point": int(point), **pose,
                        "quantity": q, "unit": unit, **s,
                        "n_spurious": spurious, "n_flagged": flagged})
    pos = pd.DataFrame(out)
    if runs is None:
        pos["n_failed"] = 0
        pos["attempts"] = pos["count"] + pos["n_flagged"]
        return pos
    failed = _failed_counts(runs)
    estimators = sorted(measurements["estimator"].unique())
    keys = pos[["sweep", "estimator", "point", "quantity"]]
    # positions where every measurement failed still appear (count 0), as in the paper's tally
    full = (failed[["sweep", "point"]].merge(pd.DataFrame({"estimator": estimators}), how="cross")
            .merge(pd.DataFrame({"quantity": list(QUANTITIES)}), how="cross"))
    missing = full.merge(keys, how="left", indicator=True)
    missing = missing[missing["_merge"] == "left_only"].drop(columns="_merge")
    if not missing.empty:
        have = [c for c in (*POSE, "power") if c in failed.columns and c in pos.columns]
        missing = missing.merge(failed[["sweep", "point", *have]], on=["sweep", "point"])
        missing["unit"] = missing["quantity"].map({q: v[3] for q, v in QUANTITIES.items()})
        for c in ("mean", "sd", "mean_abs", "rms"):
            missing[c] = np.nan
        missing[["count", "n_spurious", "n_flagged"]] = 0
        pos = pd.concat([pos, missing[pos.columns]], ignore_index=True)
    pos = pos.merge(failed[["sweep", "point", "n_failed", "attempts"]], on=["sweep", "point"],
                    how="left")
    pos[["n_failed", "attempts"]] = pos[["n_failed", "attempts"]].fillna(0).astype(int)
    return pos.sort_values(["sweep", "estimator", "quantity", "point"]).reset_index(drop=True)


def comparison(measurements: pd.DataFrame, positions: pd.DataFrame | None = None) -> pd.DataFrame:
    """Pooled over all positions of a sweep, per (sweep, quantity, estimator): mean, sd,
    mean_abs, RMS of the error, count, flagged, spurious; plus ``bound_rms`` (the RMS of
    the per-position Cramer-Rao sd, when ``positions`` carries ``bound_sd``)."""
    rows = []
    for (sweep, est), g in measurements.groupby(["sweep", "estimator"], sort=True):
        for q, (_, _, err_col, unit) in QUANTITIES.items():
            s = _stats(g[err_col].to_numpy(dtype=float))
            rows.append({"sweep": sweep, "quantity": q, "unit": unit, "estimator": est, **s,
                         "n_flagged": int((g["flag"] != "ok").sum()),
                         "n_spurious": int(g["spurious"].sum())})
    comp = pd.DataFrame(rows)
    if positions is not None and "bound_sd" in positions.columns:
        b = (positions.drop_duplicates(["sweep", "point", "quantity"])
             .groupby(["sweep", "quantity"])["bound_sd"]
             .apply(lambda s: float(np.sqrt(np.nanmean(np.square(s)))) if s.notna().any() else np.nan)
             .rename("bound_rms").reset_index())
        comp = comp.merge(b, on=["sweep", "quantity"], how="left")
    return comp


def sweep_summary(runs: Mapping[str, pd.DataFrame], rig_time_s: Mapping[str, float] | None = None
                  ) -> pd.DataFrame:
    """Per run: positions, rows, ok measurements, failed, spurious, rig attempts, the virtual
    time the rig took (s; the real rig's time on the emulator) and the wall time (s)."""
    rows = []
    for name, df in runs.items():
        ok = df["status"] == "ok"
        virt = _span(df, "t_virtual_s")
        if rig_time_s and name in rig_time_s:
            virt = float(rig_time_s[name])
        rows.append({
            "run": name,
            "positions": int(df["point"].nunique()),
            "rows": int(len(df)),
            "measurements": int(ok.sum()),
            "failed": int((~ok).sum()),
            "spurious": int(df.loc[ok, "spurious"].fillna(False).astype(bool).sum()),
            "attempts": int(df["attempts"].sum()) if "attempts" in df else int(len(df)),
            "rig_time_s": virt,
            "wall_time_s": _span(df, "t_wall_s"),
        })
    return pd.DataFrame(rows)


def _span(df: pd.DataFrame, col: str) -> float:
    if col not in df.columns or df[col].dropna().empty:
        return float("nan")
    t = df[col].dropna().to_numpy(dtype=float)
    return float(t.max() - t.min())


def position_bounds(positions: pd.DataFrame, models, power: int | None = None,
                    bound: Callable | None = None) -> pd.DataFrame:
    """The Cramer-Rao sd at each position's true pose and TX power, per quantity: columns sweep,
    point, quantity, bound_sd (cm or deg). A position's power is its ``power`` column (the
    power its matrices were taken at), else ``power`` (default 255).
    ``bound(models, R_cm, theta_rad, phi_rad, power)`` returns the three sds (R cm, theta rad,
    phi rad) as arrays; default: ``analysis.crlb``."""
    if bound is None:
        bound = _crlb_sd()
    fallback = 255 if power is None else int(power)
    pose = positions.drop_duplicates(["sweep", "point"])
    powers = (pose["power"].fillna(fallback).astype(int) if "power" in pose.columns
              else pd.Series(fallback, index=pose.index))
    rows = []
    for pw, at in pose.groupby(powers.to_numpy(), sort=True):
        sd_r, sd_t, sd_p = bound(models, at["range_cm"].to_numpy(float),
                                 np.deg2rad(at["theta_deg"].to_numpy(float)),
                                 np.deg2rad(at["phi_deg"].to_numpy(float)), int(pw))
        for q, vals in (("range", np.asarray(sd_r, float)),
                        ("bearing", np.rad2deg(np.asarray(sd_t, float))),
                        ("heading", np.rad2deg(np.asarray(sd_p, float)))):
            rows.append(at[["sweep", "point"]].assign(quantity=q, bound_sd=vals))
    return pd.concat(rows, ignore_index=True)


def _crlb_sd() -> Callable:
    """analysis.crlb's bound on the sd of (R, theta, phi), as ``bound(models, R, t, p, power)``
    (the ADC ceiling, when the models have one, censors the entries)."""
    from analysis import crlb

    def bound(models, R, theta, phi, power):
        b = crlb.bound(models, R, theta, phi, power=power)
        return b.range_cm, b.bearing, b.heading
    return bound


def crlb_available() -> bool:
    """Whether analysis.crlb can give the bound."""
    try:
        from analysis import crlb
    except ImportError:
        return False
    return hasattr(crlb, "bound")


@dataclass
class Evaluation:
    """Everything the figures, claims and report need from the validation runs."""

    measurements: pd.DataFrame
    positions: pd.DataFrame
    comparison: pd.DataFrame
    sweeps: pd.DataFrame
    estimators: list[str]
    has_bound: bool = False
    notes: list[str] = field(default_factory=list)

    def figure_data(self, sweep: str) -> pd.DataFrame:
        """Positions of ``sweep`` for the quantity it validates (the figure's data)."""
        quantity = VALIDATION[sweep][0]
        p = self.positions
        return p[(p["sweep"] == sweep) & (p["quantity"] == quantity)].copy()


def evaluate(runs: Mapping[str, pd.DataFrame], models,
             estimators: Mapping[str, Callable] | None = None, bound: bool | Callable = True,
             rig_time_s: Mapping[str, float] | None = None,
             identical_units_variant: bool = True) -> Evaluation:
    """Run every estimator on the runs and tabulate the errors per position and pooled.

    ``identical_units_variant`` adds IDENTICAL_UNITS when the models carry per-unit terms;
    with calibrated models, "firmware-2013" is the shipped firmware and FIRMWARE_CALIBRATED the
    firmware rebuilt with them (``with_firmware_calibrated_variant``).

    ``bound``: True adds the Cramer-Rao sd per position when analysis.crlb is present; a
    callable ``bound(models, R_cm, theta_rad, phi_rad, power) -> (sd_R, sd_theta, sd_phi)``
    supplies it; False leaves it out.
    """
    estimators = dict(ESTIMATORS if estimators is None else estimators)
    if identical_units_variant:
        estimators = with_identical_units_variant(estimators, models)
    estimators = with_firmware_calibrated_variant(estimators, models)
    meas = measurement_errors(runs, models, estimators)
    pos = position_errors(meas, runs)
    notes = []
    has_bound = False
    fn = bound if callable(bound) else (_crlb_sd() if bound and crlb_available() else None)
    if bound is True and fn is None:
        notes.append("Cramer-Rao bound left out: analysis.crlb is not available.")
    if fn is not None:
        b = position_bounds(pos, models, None, fn)
        pos = pos.merge(b, on=["sweep", "point", "quantity"], how="left")
        has_bound = True
    comp = comparison(meas, pos)
    return Evaluation(meas, pos, comp, sweep_summary(runs, rig_time_s),
                      list(dict.fromkeys(meas["estimator"])), has_bound, notes)
