"""One robot's factors given the fleet's shared shapes: the forward model, the fit, the design.

A fleet shares the shape models (S, E, A_p) and the observation model of a calibration of a
reference pair (models.json); each robot has its own per-unit factors: sensor gains g_i and
angular offsets o_i (where it sits as RX), emitter gains h_j and angular skews e_j (as TX):

    lambda_ij = g_i h_j S(alpha_ij - o_i) E(beta_ij - e_j) A_p(r_ij)

(alpha, beta signed as in ``analysis.forward.pair_geometry``; emitter j of TX points at
phi + psi_j + e_j). The parameters of a pair are ``[log g (n), o (n), log h (n), e (n)]``;
a fit frees one side (``"rx"``: the RX robot's sensors with TX's emitters known, ``"tx"``
the reverse) or both (``"pair"``, the reference pair itself, with the mean of log g held:
the product g h is all the data see of the scale, which A_p carries).

The design is the designed calibration's (``calibration.design``): the Fisher information of
one matrix at each candidate pose for the free factors, under the shared shapes and the
observation model, with the same entry cuts (``design.entry_weights``), and an I-criterion on
the factors themselves (each gain's relative error, each offset's error in units of
``OFFSET_PER_GAIN``: 0.5 deg weighs as 1 % of gain, the targets' ratio).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.optimize import least_squares

from analysis.errors import InputError
from analysis.platform import wrap_angle
from analysis.forward import pair_geometry
from analysis.table import intensity_columns
from calibration import cuts, design

#: An offset's error weighed as a gain's relative error: 0.5 deg as 1 %.
OFFSET_PER_GAIN = math.radians(0.5) / 0.01
ROLES = ("rx", "tx", "pair")
#: A row whose informative entries lie beyond this many sd of the fit (a quarter of them or
#: more) is another pose's matrix or an unheard request's background: left out.
OUTLIER_SD = 8.0
OUTLIER_SHARE = 0.25
#: The robust loss's scale (sd) in the first fit, before outlier rows are known.
ROBUST_SCALE = 3.0
#: The greedy design's shortlist: the designed calibration ranks its candidates by each curve
#: (all of a role's gains are one curve), so with a few hundred a unit whose own factors lack
#: information can find none of the candidates it needs; a robot's 12 factors are a small
#: problem, so every candidate of the fleet's table stays in.
MAX_CANDIDATES = 10000
#: An offset smaller than this is not tried in its mirror (``_mirror_starts``).
MIRROR_MIN_DEG = 0.5


@dataclass
class Side:
    """One side of a pair: gains and angular offsets (rad) of its n units, with standard
    errors (None when not fitted)."""

    gain: np.ndarray
    offset_rad: np.ndarray
    gain_se: np.ndarray | None = None
    offset_se: np.ndarray | None = None

    @classmethod
    def nominal(cls, n: int) -> "Side":
        return cls(np.ones(n), np.zeros(n))


def free_mask(role: str, n: int) -> np.ndarray:
    """Which of the pair's 4n parameters ``role`` frees."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    m = np.zeros(4 * n, dtype=bool)
    if role in ("rx", "pair"):
        m[: 2 * n] = True
    if role in ("tx", "pair"):
        m[2 * n:] = True
    return m


def pack(sensor: Side, emitter: Side) -> np.ndarray:
    return np.concatenate([np.log(sensor.gain), sensor.offset_rad,
                           np.log(emitter.gain), emitter.offset_rad]).astype(float)


def unpack(x: np.ndarray, n: int):
    """(g, o, h, e) of a parameter vector."""
    return np.exp(x[:n]), x[n:2 * n], np.exp(x[2 * n:3 * n]), x[3 * n:]


def _parts(models, R, theta, phi, power, x):
    """g, h and S, S', E, E', A at every entry (M, n, n) for parameters ``x``."""
    n = models.platform.n
    g, o, h, e = unpack(np.asarray(x, float), n)
    R, theta, phi = (np.atleast_1d(np.asarray(v, float)) for v in (R, theta, phi))
    power = np.broadcast_to(np.asarray(power, int), R.shape)
    geo = pair_geometry(models.platform, R, theta, phi, o)
    beta = wrap_angle(geo.beta - e[None, None, :])
    S, dS = (np.real(v) for v in models.sensor_model.value_and_slope(geo.alpha))
    E, dE = (np.real(v) for v in models.emitter_model.value_and_slope(beta))
    amp = np.zeros_like(geo.r)
    for p in np.unique(power):
        sel = power == p
        amp[sel] = np.real(models.amplitude(geo.r[sel], int(p)))
    return g[None, :, None], h[None, None, :], S, dS, E, dE, amp


def pair_brightness(models, R, theta, phi, power, x) -> np.ndarray:
    """lambda (M, n, n) at M poses (theta, phi rad; power a byte or (M,)) for parameters ``x``."""
    g, h, S, _, E, _, A = _parts(models, R, theta, phi, power, x)
    return np.maximum(g * h * S * E * A, 0.0)


def brightness_and_jacobian(models, R, theta, phi, power, x, free):
    """lambda (M, n*n) and d lambda / d x[free] (M, n*n, F): the gains' logs scale their row
    (column); an offset turns its sensor (emitter) away, alpha - o_i (beta - e_j)."""
    g, h, S, dS, E, dE, A = _parts(models, R, theta, phi, power, x)
    n = models.platform.n
    raw = g * h * S * E * A
    lam = np.maximum(raw, 0.0)
    on = (raw > 0).astype(float)
    M = lam.shape[0]
    J = np.zeros((M, n, n, 4 * n))
    d_o = -g * h * dS * E * A * on
    d_e = -g * h * S * dE * A * on
    for k in range(n):
        J[:, k, :, k] = lam[:, k, :]
        J[:, k, :, n + k] = d_o[:, k, :]
        J[:, :, k, 2 * n + k] = lam[:, :, k]
        J[:, :, k, 3 * n + k] = d_e[:, :, k]
    return lam.reshape(M, -1), J.reshape(M, n * n, 4 * n)[:, :, np.asarray(free)]


def _poses(frame: pd.DataFrame):
    return (frame["range_cm"].to_numpy(float), np.deg2rad(frame["theta_deg"].to_numpy(float)),
            np.deg2rad(frame["phi_deg"].to_numpy(float)), frame["power"].to_numpy(int))


def usable_rows(frame: pd.DataFrame, n: int) -> pd.DataFrame:
    """Rows with status ok, not flagged spurious, a finite pose and all n^2 entries."""
    ok = frame["status"].astype(str).eq("ok")
    if "spurious" in frame.columns:
        ok &= ~frame["spurious"].fillna(False).astype(bool)
    for c in ("range_cm", "theta_deg", "phi_deg"):
        ok &= np.isfinite(frame[c].to_numpy(float))
    cols = intensity_columns(n)
    missing = [c for c in cols if c not in frame.columns]
    if missing:
        raise InputError(f"run rows lack the matrix columns ({missing[0]}, ...)")
    ok &= np.isfinite(frame[cols].to_numpy(float)).all(axis=1)
    return frame[ok.to_numpy()].reset_index(drop=True)


def _jacobian(models, poses, x, free) -> np.ndarray:
    """d lambda / d x[free] (M, n*n, F)."""
    return brightness_and_jacobian(models, *poses, x, free)[1]


@dataclass
class FactorFit:
    """A fit of the free factors: the pair's parameters, the sides with standard errors, the
    entries used, the outlier rows, the reduced chi-square."""

    x: np.ndarray
    sensor: Side
    emitter: Side
    role: str
    entries: int
    rows: int
    outlier_rows: int
    reduced_chi2: float


def fit_factors(models, frame: pd.DataFrame, *, sensor: Side, emitter: Side, role: str,
                log_gain_mean: float | None = None) -> FactorFit:
    """Fit ``role``'s factors to the run rows ``frame`` with the shapes of ``models`` held and
    the other side's factors known (``sensor`` / ``emitter`` give the known side and the free
    side's start). ``role="pair"`` holds the mean of log g at ``log_gain_mean`` (default the
    start's)."""
    n = models.platform.n
    rows = usable_rows(frame, n)
    if len(rows) < 3:
        raise InputError(f"only {len(rows)} usable rows to fit a robot's factors")
    poses = _poses(rows)
    Y = rows[intensity_columns(n)].to_numpy(float)
    x0 = pack(sensor, emitter)
    free = free_mask(role, n)
    target = float(np.mean(x0[:n])) if log_gain_mean is None else float(log_gain_mean)
    obs, top = models.observation, models.adc_ceiling
    row_ok = np.ones(len(rows), dtype=bool)

    def selection(x):
        lam = pair_brightness(models, *poses, x).reshape(len(rows), -1)
        _, keep = design.entry_weights(lam, obs, top)
        if top is not None:
            sd = obs.moments(lam).sd
            keep &= ~cuts.saturated(Y, lam, top, sd)
        return keep & row_ok[:, None]

    def resid(xf, keep, x_full):
        x = x_full.copy()
        x[free] = xf
        lam = pair_brightness(models, *poses, x).reshape(len(rows), -1)
        m = obs.moments(lam)
        r = ((Y - m.mean) / m.sd)[keep]
        if role == "pair":
            r = np.append(r, 1e3 * (np.mean(x[:n]) - target))
        return r

    def jac(xf, keep, x_full):
        # d r / d x with the sd held (its slope is second order in the residual)
        x = x_full.copy()
        x[free] = xf
        lam, J = brightness_and_jacobian(models, *poses, x, free)
        m = obs.moments(lam)
        Jr = -(J * (m.mean_slope / m.sd)[:, :, None])[keep]
        if role == "pair":
            row = np.zeros(int(free.sum()))
            row[:n] = 1e3 / n
            Jr = np.vstack([Jr, row])
        return Jr

    x = x0.copy()
    keep = selection(x)
    for stage in range(2):
        loss = "soft_l1" if stage == 0 else "linear"
        sol = least_squares(resid, x[free], jac=jac, args=(keep, x), loss=loss,
                            f_scale=ROBUST_SCALE, x_scale=0.01, method="trf")
        x[free] = sol.x
        lam = pair_brightness(models, *poses, x).reshape(len(rows), -1)
        m = obs.moments(lam)
        z = np.abs((Y - m.mean) / m.sd)
        info_keep = selection(x)
        share = (np.where(info_keep, z > OUTLIER_SD, False).sum(axis=1)
                 / np.maximum(info_keep.sum(axis=1), 1))
        row_ok = share < OUTLIER_SHARE
        keep = selection(x) & (z <= OUTLIER_SD)
    x = _mirror_starts(resid, jac, x, free, keep, n)
    r = resid(x[free], keep, x)
    dof = max(1, r.size - int(free.sum()))
    chi2 = float(np.sum(r ** 2)) / dof
    J = _jacobian(models, poses, x, free)
    W = obs.moments(pair_brightness(models, *poses, x).reshape(len(rows), -1))
    Jw = (J / W.sd[:, :, None] * W.mean_slope[:, :, None])[keep]
    F = Jw.T @ Jw
    if role == "pair":
        gauge = np.zeros(int(free.sum()))
        gauge[:n] = 1.0 / n
        F = F + 1e6 * np.outer(gauge, gauge)
    cov = np.linalg.pinv(F) * max(chi2, 1.0)
    se = np.full(4 * n, np.nan)
    se[free] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    g, o, h, e = unpack(x, n)
    sens = Side(g, o, g * se[:n] if free[0] else sensor.gain_se,
                se[n:2 * n] if free[0] else sensor.offset_se)
    emit = Side(h, e, h * se[2 * n:3 * n] if free[-1] else emitter.gain_se,
                se[3 * n:] if free[-1] else emitter.offset_se)
    return FactorFit(x, sens, emit, role, int(keep.sum()), len(rows), int((~row_ok).sum()), chi2)


def _mirror_starts(resid, jac, x, free, keep, n):
    """S and E are even, so a unit's offset o and -o fit the entries on one side of its axis
    alike; the fit may stop in the mirror (a skew of -3 deg for +3.5, its gain compensating).
    Each free offset beyond ``MIRROR_MIN_DEG`` is flipped and the fit run again from there; the
    lower cost wins."""
    best = float(np.sum(resid(x[free], keep, x) ** 2))
    offsets = [k for k in range(4 * n) if free[k] and (n <= k < 2 * n or k >= 3 * n)
               and abs(x[k]) > math.radians(MIRROR_MIN_DEG)]
    for k in offsets:
        trial = x.copy()
        trial[k] = -trial[k]
        sol = least_squares(resid, trial[free], jac=jac, args=(keep, trial), x_scale=0.01,
                            method="trf")
        cost = float(np.sum(sol.fun ** 2))
        if cost < best - 1.0:
            best = cost
            x = trial.copy()
            x[free] = sol.x
    return x


# -- the design ------------------------------------------------------------------------------

def information(models, table: pd.DataFrame, *, sensor: Side, emitter: Side,
                role: str) -> design.Information:
    """The information of one matrix at each candidate of ``table`` (``range_cm``,
    ``theta_deg``, ``phi_deg``, ``power``) for ``role``'s free factors."""
    n = models.platform.n
    poses = _poses(table)
    x = pack(sensor, emitter)
    free = free_mask(role, n)
    lam = pair_brightness(models, *poses, x).reshape(len(table), -1)
    w, keep = design.entry_weights(lam, models.observation, models.adc_ceiling)
    J = _jacobian(models, poses, x, free)
    if role == "pair":          # the scale is held: a gauge row in every candidate's U would
        J = J[:, :, 1:]         # count it once a matrix, so drop g_0's log instead
    return design.Information(J * w[:, :, None], np.zeros(len(table)), lam, keep)


def predictions(role: str, n: int) -> design.Predictions:
    """The criterion's points: each free gain (relative error) and each free offset (over
    ``OFFSET_PER_GAIN``)."""
    free = free_mask(role, n)
    labels = []
    for side in ("sensor", "emitter"):
        labels += [f"{side}_gain"] * n + [f"{side}_offset"] * n
    labels = np.asarray(labels)[free]
    scale = np.where(np.char.endswith(labels.astype(str), "offset"), 1.0 / OFFSET_PER_GAIN, 1.0)
    G = np.diag(scale)
    if role == "pair":
        G, labels = G[1:, 1:], labels[1:]
    return design.Predictions(G, labels)


def choose(models, table: pd.DataFrame, *, sensor: Side, emitter: Side, role: str,
           budget_s: float, seconds_per_matrix: float, move_from, block: int = 2,
           prior: np.ndarray | None = None,
           max_candidates: int = MAX_CANDIDATES) -> np.ndarray:
    """Matrices per candidate (C,) chosen by ``design.greedy`` within ``budget_s`` of rig time
    (``move_from(i, idx)``: move times from candidate i, None the start, to ``idx``);
    ``prior``: the information already held (the phase's earlier runs)."""
    info = information(models, table, sensor=sensor, emitter=emitter, role=role)
    preds = predictions(role, models.platform.n)
    P = info.U.shape[2]
    held = np.zeros((P, P)) if prior is None else np.asarray(prior, float)
    ch = design.greedy(prior=held, info=info, preds=preds, budget_s=budget_s,
                       seconds_per_matrix=seconds_per_matrix, move_from=move_from, block=block,
                       balance=True, max_candidates=max_candidates)
    return ch.repeats


def predicted_se(models, table: pd.DataFrame, repeats, *, sensor: Side, emitter: Side,
                 role: str, prior: np.ndarray | None = None) -> dict:
    """The largest predicted standard error of the free gains (relative) and offsets (deg)."""
    info = information(models, table, sensor=sensor, emitter=emitter, role=role)
    cov = design.covariance(info.matrix(repeats) + (0 if prior is None else prior))
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    labels = predictions(role, models.platform.n).group
    gains = np.char.endswith(labels.astype(str), "gain")
    return {"gain": float(se[gains].max()), "offset_deg": float(np.degrees(se[~gains].max()))}


# -- the fleet's robots --------------------------------------------------------------------

def side_to_dict(side: Side) -> dict:
    def lst(v):
        return None if v is None else [float(a) for a in np.asarray(v, float)]
    return {"gain": lst(side.gain), "gain_se": lst(side.gain_se),
            "offset_deg": lst(np.degrees(side.offset_rad)),
            "offset_se_deg": None if side.offset_se is None else lst(np.degrees(side.offset_se))}


def side_from_dict(d: dict, n: int, where: str) -> Side:
    try:
        g = np.asarray(d["gain"], float)
        o = np.radians(np.asarray(d["offset_deg"], float))
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{where}: expected gain and offset_deg lists") from None
    if g.shape != (n,) or o.shape != (n,) or not (np.all(np.isfinite(g)) and np.all(g > 0)
                                                    and np.all(np.isfinite(o))):
        raise InputError(f"{where}: gain and offset_deg must be {n} finite numbers (gains > 0)")
    gs, os_ = d.get("gain_se"), d.get("offset_se_deg")
    return Side(g, o, None if gs is None else np.asarray(gs, float),
                None if os_ is None else np.radians(np.asarray(os_, float)))


def median_side(sides: list[Side], n: int) -> Side:
    """The fleet's median factors (unit by unit); nominal with no robots."""
    if not sides:
        return Side.nominal(n)
    return Side(np.median([s.gain for s in sides], axis=0),
                np.median([s.offset_rad for s in sides], axis=0))
