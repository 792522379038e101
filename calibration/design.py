"""Optimal design of a calibration: the Fisher information of candidate poses and a greedy choice.

Pure mathematics (no rig): ``lab.calibrate`` supplies the candidates (poses, powers, their
kinds), the costs (gantry moves, the firmware's time a matrix) and measures what is chosen.

- A candidate is one pose (R cm, theta, phi rad) at one emitter power; one matrix there holds
  n x n entries at their own (alpha_ij, beta_ij, r_ij) (``candidate_samples``).
- Its information for the joint model's parameters theta (S, E, A_p, log gains, offsets) is
  F = U^T U with U = J * mean_slope / sd: the joint model's Jacobian at the entries
  (``JointModel.jacobian``), times the observation model's slope d mean / d lambda, over its sd
  (``analysis.observation``: ``moments(lam)``); entries the fit would cut (predicted at the
  ceiling, or, for the Gaussian member, below 3 sd) carry none. This is the weighted
  least-squares information of the fit (``calibration.joint_fit``): its covariance is the
  inverse of the summed information of the entries it used.
- The observation model's scale (``sigma``) gets its own information,
  sum [(d mean / d sigma)^2 + 2 (d sd / d sigma)^2] / sd^2 (a normal entry), kept apart from
  theta because the fit estimates it from the residuals after theta.
- The criterion is I-optimal for the models' predictions: the average variance of
  S(alpha) / S(0), E(beta) / E(0) and S(0) E(0) A_p(r) (each relative to its peak) over the
  range the estimators use (``Predictions``: the angles and distances where entries carry
  information). Once something has been measured, each point is weighted by its current
  variance (``BALANCE_POWER``): the criterion becomes, to first order, the sum of the squared
  variances, which leans towards the largest one, the precision the targets are on.
  ``greedy`` picks (candidate, repeats) blocks by the drop of the criterion per second of rig
  time (the block's matrices plus the move to it from the nearest pose already chosen) until
  the round's budget is spent or the predicted precision (the largest relative standard error
  of any predicted point) reaches the target.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pandas as pd

from analysis.errors import InputError
from analysis.table import intensity_columns
from calibration import cuts
from calibration.joint import JointModel
from calibration.samples import Samples, build_samples

#: Points of each predicted curve on its grid.
GRID_POINTS = 60
#: Relative step of the observation model's sigma for its finite-difference slopes.
SIGMA_STEP = 1e-3
#: An entry predicted within this fraction of the ceiling below the fit's saturation cut carries
#: no information either: the current fit's prediction may be a few per cent low, and an entry
#: measured at the cut is lost to the next fit.
CEILING_SAFETY = 0.08
#: The criterion the greedy choice lowers, once balanced: the sum over the predicted points of
#: their variance to this power (1: the I-criterion's mean; larger: nearer the largest).
BALANCE_POWER = 2.0


def candidate_samples(platform, *, range_cm, theta_rad, phi_rad, power) -> Samples:
    """The n x n entries (y = 0) of one matrix at each candidate pose (``Samples.row`` = candidate)."""
    R = np.asarray(range_cm, dtype=float)
    n = platform.n
    frame = pd.DataFrame({"status": "ok", "range_cm": R,
                          "theta_deg": np.rad2deg(np.asarray(theta_rad, dtype=float)),
                          "phi_deg": np.rad2deg(np.asarray(phi_rad, dtype=float)),
                          "power": np.asarray(power, dtype=int), "run": "design",
                          **{c: 0 for c in intensity_columns(n)}})
    return build_samples([frame], platform)


def joint_at(joint: JointModel, samples: Samples) -> JointModel:
    """The same model (components, units, gauge) over other samples."""
    return JointModel(samples, joint.sensor, joint.emitter, joint.amplitudes,
                      fit_units=joint.fit_units, fixed_units=joint.fixed_units,
                      offset_gauge=joint.offset_gauge)


def theta_from_models(joint: JointModel, models) -> np.ndarray:
    """The parameter vector of ``joint`` holding a ModelSet's constants (units at identity or the
    set's gains/offsets): the prior when nothing has been measured yet."""
    th = joint.x0.copy()
    S, E = models.sensor_model, models.emitter_model
    for comp, model in [(joint.sensor, S), (joint.emitter, E),
                        *[(c, models.amplitude_models[p]) for p, c in joint.amplitudes.items()]]:
        sl = joint.slices[comp.label]
        th[sl] = comp.params_of(model) if hasattr(comp, "params_of") else \
            [model.params[k] for k in comp.free]
    if joint.fit_units:
        n = joint.n
        g = np.ones(n) if models.sensor_gain is None else np.asarray(models.sensor_gain, float)
        h = np.ones(n) if models.emitter_gain is None else np.asarray(models.emitter_gain, float)
        lg, lh = np.log(g) - np.log(g).mean(), np.log(h) - np.log(h).mean()
        th[joint.slices["log_g"]] = lg[:-1]
        th[joint.slices["log_h"]] = lh[:-1]
        for key, attr in (("offset", "sensor_offset_rad"), ("e_offset", "emitter_offset_rad")):
            given = getattr(models, attr, None)
            off = np.zeros(n) if given is None else np.asarray(given, float)
            sl = joint.slices[key]
            th[sl] = (off - off.mean())[: sl.stop - sl.start] if joint.offset_gauge == "mean-zero" else off
    return th


def components_for(models, powers) -> tuple:
    """(S, E, {p: A_p}) components of a ModelSet's own kinds (families or flexible curves),
    every parameter free: what a design under those models varies."""
    from calibration.families import component_for
    return (component_for(models.sensor_model, "sensor"),
            component_for(models.emitter_model, "emitter"),
            {p: component_for(models.amplitude_models[p], "amplitude", p) for p in powers})


def entry_weights(lam, observation, top: float | None, *, near_pole=None):
    """(slope / sd, keep) of every entry: the whitening of the Jacobian and which entries count
    (the fit's cuts: saturated, near an amplitude pole, and for the Gaussian member tiny)."""
    m = observation.moments(lam)
    keep = np.isfinite(m.sd) & (m.sd > 0)
    if near_pole is not None:
        keep &= ~near_pole
    if top is not None:
        keep &= ~cuts.saturated(lam, lam * (1.0 + CEILING_SAFETY), top, m.sd)
    if not getattr(observation, "censors_itself", False):
        keep &= ~cuts.tiny(lam, m.sd)
    w = np.where(keep, m.mean_slope / np.where(keep, m.sd, 1.0), 0.0)
    return w, keep


@dataclass
class Information:
    """Per candidate: U (C, m, P) with F_c = U_c^T U_c, the observation scale's information
    (C,), and the predicted intensity of every entry (C, m)."""

    U: np.ndarray
    noise: np.ndarray
    lam: np.ndarray
    keep: np.ndarray

    def matrix(self, counts) -> np.ndarray:
        """sum_c counts_c F_c (P, P): one product over the candidates counted (a BLAS matmul;
        most counts of a round are 0)."""
        k = np.asarray(counts, dtype=float)
        nz = np.flatnonzero(k)
        P = self.U.shape[2]
        if nz.size == 0:
            return np.zeros((P, P))
        Un = self.U[nz].reshape(-1, P)
        w = np.repeat(k[nz], self.U.shape[1])
        return (Un * w[:, None]).T @ Un

    def diagonal(self) -> np.ndarray:
        """diag(sum_c F_c) (P,)."""
        return np.einsum("cmp,cmp->p", self.U, self.U)

    def per_candidate(self) -> np.ndarray:
        """F_c = U_c^T U_c for every candidate (C, P, P), computed once (a batched matmul)."""
        if getattr(self, "_F", None) is None:
            self._F = np.matmul(self.U.transpose(0, 2, 1), self.U)
        return self._F

    def rows(self) -> np.ndarray:
        """U_c without its zero rows (C, R, P), R the most nonzero rows of any candidate, zero
        rows padding the rest: still F_c = W_c^T W_c. The entries the cuts drop carry nothing,
        so R is a few (the entries a matrix has in range), far below P. Computed once."""
        if getattr(self, "_rows", None) is None:
            nz = np.any(self.U != 0, axis=2)
            R = max(int(nz.sum(axis=1).max()) if nz.size else 0, 1)
            order = np.argsort(~nz, axis=1, kind="stable")[:, :R]
            self._rows = np.take_along_axis(self.U, order[:, :, None], axis=1)
        return self._rows


def noise_slopes(observation, lam):
    """d mean / d sigma and d sd / d sigma of the observation model (central differences)."""
    if "sigma" not in {f.name for f in dataclasses.fields(observation)}:
        return np.zeros_like(lam), np.zeros_like(lam)
    s = float(observation.sigma)
    h = SIGMA_STEP * s
    up = dataclasses.replace(observation, sigma=s + h).moments(lam)
    dn = dataclasses.replace(observation, sigma=s - h).moments(lam)
    return (up.mean - dn.mean) / (2 * h), (up.sd - dn.sd) / (2 * h)


def information(joint: JointModel, theta, samples: Samples, observation, top: float | None,
                chunk: int = 400) -> Information:
    """The information of one matrix at each candidate of ``samples`` (see the module docstring)."""
    n_c = int(samples.row.max()) + 1 if samples.n_entries else 0
    m = samples.platform.n ** 2
    if samples.n_entries != n_c * m:
        raise ValueError("candidate samples must hold every entry of every candidate")
    P = len(joint.names)
    U = np.empty((n_c, m, P))
    lam_all = np.empty((n_c, m))
    keep_all = np.empty((n_c, m), dtype=bool)
    noise = np.empty(n_c)
    for a in range(0, n_c, chunk):
        b = min(n_c, a + chunk)
        sub = samples.subset((samples.row >= a) & (samples.row < b))
        jm = joint_at(joint, sub)
        lam = jm.predict(theta)
        J = jm.jacobian(theta)
        _, _, A = jm.models(theta)
        w, keep = entry_weights(lam, observation, top,
                                near_pole=cuts.near_pole(sub.r, sub.power, A))
        U[a:b] = (J * w[:, None]).reshape(b - a, m, P)
        lam_all[a:b] = lam.reshape(b - a, m)
        keep_all[a:b] = keep.reshape(b - a, m)
        dmu, dsd = noise_slopes(observation, np.maximum(lam, 0.0))
        sd = observation.moments(lam).sd
        contrib = np.where(keep, (dmu ** 2 + 2 * dsd ** 2) / np.where(keep, sd, 1.0) ** 2, 0.0)
        noise[a:b] = contrib.reshape(b - a, m).sum(axis=1)
    return Information(U, noise, lam_all, keep_all)


# -- the predictions the criterion is about ------------------------------------------------

@dataclass
class Predictions:
    """Gradients (K, P) of the predicted curves, each row relative to its curve's peak, and the
    curve (group) each row belongs to."""

    G: np.ndarray
    group: np.ndarray             # (K,) labels: "sensor", "emitter", "amplitude.<p>"
    grids: dict = field(default_factory=dict)

    @property
    def groups(self) -> list[str]:
        return list(dict.fromkeys(self.group.tolist()))

    def weight(self, group_weights: dict | None = None) -> np.ndarray:
        """B = G^T diag(w_group / K_group) G: the I-criterion is trace(M^-1 B), the weighted
        mean over the curves of each curve's mean relative variance (equal weights by default)."""
        return self.point_weight(self.curve_weights(group_weights))

    def curve_weights(self, group_weights: dict | None = None) -> np.ndarray:
        """A weight a predicted point: its curve's weight (equal by default) shared equally
        among the curve's points."""
        counts = {g: int((self.group == g).sum()) for g in self.groups}
        gw = group_weights or {g: 1.0 / len(counts) for g in counts}
        return np.array([gw[g] / counts[g] for g in self.group])

    def point_weight(self, w) -> np.ndarray:
        """B = G^T diag(w) G for a weight a predicted point."""
        return (self.G * np.asarray(w, float)[:, None]).T @ self.G

    def balancing_weights(self, cov) -> np.ndarray:
        """A weight a predicted point, proportional to its current variance to the power
        ``BALANCE_POWER - 1``: trace(M^-1 B) under them is, to first order, the sum of the
        points' variances to the power ``BALANCE_POWER``, so the greedy step spends where the
        largest errors are (the targets are on the largest error of any point, and the points
        where it lies change as rounds are measured: an edge of a curve's range, a curve no
        round has spent on yet)."""
        var = self.variances(cov)
        if not np.all(np.isfinite(var)) or not np.any(var > 0):
            return self.curve_weights()
        w = np.maximum(var, 0.0) ** (BALANCE_POWER - 1)
        return w / w.sum()

    def variances(self, cov) -> np.ndarray:
        """Each predicted point's variance under ``cov`` (relative to its curve's peak, squared)."""
        return np.einsum("kp,pq,kq->k", self.G, cov, self.G)

    def standard_errors(self, cov) -> dict:
        """Largest predicted standard error of each curve, relative to its peak."""
        se = np.sqrt(np.maximum(self.variances(cov), 0.0))
        return {g: float(se[self.group == g].max()) for g in self.groups}


def _forward_difference(f, values):
    """d f / d values (f's shape + (len(values),)) and f(values), by one-sided differences;
    ``f`` maps a parameter vector to an array."""
    base = np.asarray(f(np.asarray(values, dtype=float)))
    cols = []
    for k in range(len(values)):
        h = 1e-6 * max(1.0, abs(values[k]))
        v = np.array(values, dtype=float)
        v[k] += h
        cols.append((np.asarray(f(v)) - base) / h)
    return (np.stack(cols, axis=-1) if cols else np.zeros(base.shape + (0,))), base


def _component_gradient(comp, values, x):
    """d comp(x) / d values (len(x), len(values)) and comp(x), by one-sided differences."""
    return _forward_difference(lambda v: np.real(comp.build(v)(x)), values)


def _kink_gradient(comp, values, x_max: float):
    """d (error where the breakpoint moves to) / d values (1, len(values)) for a family of two
    branches that meet at a breakpoint b (the paper's S and E), or None (no breakpoint within
    [0, x_max]). Between the true and the fitted breakpoint the fit is on the other branch than
    the truth, an error of (slope jump) x (shift of b) that no gradient at a fixed angle sees;
    at the fitted b it is grad inner(b) + (s_inner - s_outer) grad b, to first order. The
    curve's standard error peaks there too, between two points of an even grid: on the Gaussian
    sigma-3 world the largest error of E/E(0), 0.79 %, lay at 41.2 deg, 0.1 deg inside the
    fitted b, where the grid's nearest points put the standard error 15 % lower."""
    model = comp.build(values)
    if not hasattr(model, "breakpoint") or not len(values):
        return None
    try:
        b = float(model.breakpoint)
    except InputError:
        return None
    if not 0.0 < b < x_max:
        return None
    eps = 1e-7 * b
    (_, s_in), (_, s_out) = (model.value_and_slope(np.array([x])) for x in (b - eps, b + eps))
    jump = float(np.real(s_in[0] - s_out[0]))
    d_inner, _ = _component_gradient(comp, values, np.array([b - eps]))
    try:
        grad_b, _ = _forward_difference(lambda v: float(comp.build(v).breakpoint), values)
    except InputError:          # a step on which the branches no longer meet
        return None
    return d_inner + jump * grad_b[None, :]


def predictions(joint: JointModel, theta, *, alpha_max: float, beta_max: float,
                r_ranges: dict, points: int = GRID_POINTS) -> Predictions:
    """The curves accuracy is judged on: S(a)/S(0) on [0, alpha_max], E(b)/E(0) on [0, beta_max],
    S(0) E(0) A_p(r) on each power's (r_min, r_max) cm; each row over its curve's peak."""
    th = np.asarray(theta, dtype=float)
    P = th.size
    rows, groups, grids = [], [], {}

    def add(label, comp, x, scale):
        sl = joint.slices[comp.label]
        d, base = _component_gradient(comp, th[sl], x)
        kink = _kink_gradient(comp, th[sl], float(x.max()))
        d = d if kink is None else np.vstack([d, kink])
        g = np.zeros((d.shape[0], P))
        g[:, sl] = d * scale
        peak = float(np.max(np.abs(base * scale)))
        rows.append(g / max(peak, 1e-300))
        groups.extend([label] * d.shape[0])
        grids[label] = x

    S0 = float(np.real(joint.sensor.build(th[joint.slices["sensor"]])(0.0)))
    E0 = float(np.real(joint.emitter.build(th[joint.slices["emitter"]])(0.0)))
    add("sensor", joint.sensor, np.linspace(0.0, alpha_max, points), 1.0 / S0)
    add("emitter", joint.emitter, np.linspace(0.0, beta_max, points), 1.0 / E0)
    for p, comp in joint.amplitudes.items():
        if p in r_ranges:
            lo, hi = r_ranges[p]
            add(f"amplitude.{p}", comp, np.linspace(lo, hi, points), S0 * E0)
    return Predictions(np.vstack(rows), np.asarray(groups), grids)


def informative_ranges(samples: Samples, info: Information) -> tuple[float, float, dict]:
    """(alpha_max, beta_max, {power: (r_min, r_max)}) over the entries that carry information."""
    keep = info.keep.reshape(-1)
    if not keep.any():
        raise ValueError("no candidate entry carries information")
    a = float(np.abs(samples.alpha0[keep]).max())
    b = float(np.abs(samples.beta[keep]).max())
    r = {}
    for p in samples.powers:
        sel = keep & (samples.power == p)
        if sel.any():
            r[int(p)] = (float(samples.r[sel].min()), float(samples.r[sel].max()))
    return a, b, r


# -- covariance, precision ---------------------------------------------------------------

def covariance(M) -> np.ndarray:
    """M^-1, column-equilibrated; a parameter without information has infinite variance."""
    M = np.asarray(M, dtype=float)
    d = np.sqrt(np.maximum(np.diag(M), 0.0))
    ok = d > 0
    cov = np.full(M.shape, np.inf)
    if ok.any():
        Ms = M[np.ix_(ok, ok)] / np.outer(d[ok], d[ok])
        try:
            inv = np.linalg.inv(Ms)
        except np.linalg.LinAlgError:
            inv = np.linalg.pinv(Ms, rcond=1e-12, hermitian=True)
        cov[np.ix_(ok, ok)] = inv / np.outer(d[ok], d[ok])
    return cov


def precision(cov, preds: Predictions) -> float:
    """The predicted precision: the largest relative standard error of any predicted point."""
    se = preds.standard_errors(cov)
    return max(se.values()) if se else float("inf")


# -- the greedy choice ----------------------------------------------------------------------

@dataclass
class Pick:
    """One greedy step: ``repeats`` more matrices at candidate ``index``; its gain (drop of the
    I-criterion) and cost (s), and the precision after it."""

    index: int
    repeats: int
    gain: float
    cost_s: float
    precision: float


@dataclass
class Choice:
    """What ``greedy`` chose: the picks in order, repeats per candidate, the information added,
    the predicted rig time of measuring it (matrices plus nearest-pose moves) and precision."""

    picks: list[Pick]
    repeats: np.ndarray           # (C,) matrices per candidate
    added: np.ndarray             # (P, P)
    cost_s: float
    precision: float
    stopped: str                  # "budget", "target" or "exhausted"


def greedy(*, prior: np.ndarray, info: Information, preds: Predictions, budget_s: float,
           seconds_per_matrix: float, move_from: Callable[[int | None, np.ndarray], np.ndarray],
           block: int = 1, target: float | None = None, ridge: float = 1e-9,
           max_candidates: int = 500, balance: bool = True, reweight_every: int = 5,
           shortlists: dict | None = None) -> Choice:
    """Greedy I-optimal choice of (candidate, ``block`` repeats) by gain per second.

    prior: information already held (P, P). move_from(i, idx): move times (s) from candidate i
    (None: the gantry's start) to the candidates ``idx``. Stops when the next pick does not fit the
    budget, when the predicted precision reaches ``target``, or when nothing gains. With
    ``balance`` each predicted point is weighted by its current variance
    (``Predictions.balancing_weights``, recomputed every ``reweight_every`` picks), so the
    criterion spends where the largest errors are. The picks are drawn from a shortlist of
    ``max_candidates`` holding each curve's best candidates (``_shortlist``). ``shortlists``: a
    dict the caller keeps between calls with the same prior, information and block (only the
    budget changed): the shortlist is computed once."""
    P = prior.shape[0]
    def weighted(Mcur):
        if not balance:
            return preds.weight()
        return preds.point_weight(preds.balancing_weights(covariance(Mcur)))

    B = weighted(prior + ridge * np.eye(P))
    scale = np.sqrt(np.maximum(np.diag(prior), 0.0) + info.diagonal())
    scale = np.where(scale > 0, scale, 1.0)
    Bs = B / np.outer(scale, scale)
    M = prior / np.outer(scale, scale) + ridge * np.eye(P)
    F_all = info.per_candidate()
    active = np.flatnonzero(np.einsum("cpp->c", F_all) > 0)
    if active.size > max_candidates:
        key = (block, max_candidates)
        if shortlists is not None and key in shortlists:
            active = shortlists[key]
        else:
            rows = info.rows()
            active = _shortlist(M, F_all, active, preds, scale, block * seconds_per_matrix
                                + move_from(None, active), block, max_candidates,
                                rows=rows if rows.shape[1] < P else None)
            if shortlists is not None:
                shortlists[key] = active
    F = F_all[active] / np.outer(scale, scale)   # equilibrated
    W = info.rows()[active] * (np.sqrt(block) / scale)     # block * F_c = W_c^T W_c
    # Woodbury pays where a candidate has fewer informative rows than parameters (the
    # designed calibration: 8 of 33); a fleet phase's 12 factors see up to 36 rows
    low_rank = W.shape[1] < P
    near = np.asarray(move_from(None, active), dtype=float)
    repeats = np.zeros(len(info.U), dtype=int)
    chosen_here = np.zeros(active.size, dtype=bool)
    picks: list[Pick] = []
    spent = 0.0
    added = np.zeros((P, P))
    stopped = "exhausted"
    cov = covariance(M * np.outer(scale, scale))
    prec = precision(cov, preds)
    while True:
        if target is not None and prec <= target:
            stopped = "target"
            break
        if balance and picks and len(picks) % reweight_every == 0:
            Bs = weighted(M * np.outer(scale, scale)) / np.outer(scale, scale)
        Minv = np.linalg.inv(M)
        gains = (_gains_low_rank(Minv, W, Bs[None])[0] if low_rank
                 else _gains(M, F * block, Bs, Minv))
        cost = block * seconds_per_matrix + np.where(chosen_here, 0.0, near)
        fits = spent + cost <= budget_s
        if not fits.any():
            stopped = "budget"
            break
        ratio = np.where(fits & (gains > 0), gains / cost, -np.inf)
        k = int(np.argmax(ratio))
        if not np.isfinite(ratio[k]):
            break
        c = int(active[k])
        M = M + block * F[k]
        add = block * F_all[c]
        added += add
        spent += cost[k]
        repeats[c] += block
        if not chosen_here[k]:
            chosen_here[k] = True
            near = np.minimum(near, move_from(c, active))
        if target is not None:
            prec = precision(covariance(M * np.outer(scale, scale)), preds)
        picks.append(Pick(c, block, float(gains[k]), float(cost[k]), prec))
    prec = precision(covariance(M * np.outer(scale, scale)), preds)
    return Choice(picks, repeats, added, spent, prec, stopped)


def _shortlist(M, F, active, preds: Predictions, scale, cost, block: int, size: int,
               chunk: int = 2000, rows: np.ndarray | None = None) -> np.ndarray:
    """The candidates the greedy choice considers: for each predicted curve in turn, the most
    informative per second about that curve alone, until ``size`` are kept. One list ranked
    under the round's first weights would hold only what the worst curve needs then, and a
    curve that becomes the worst later in the round would find none of its candidates.
    ``F``: the candidates' unscaled F_c; each (M + F_c)^-1 is formed once for every curve
    (``rows``: the candidates' ``Information.rows``, when given: through ``_gains_low_rank``)."""
    groups = preds.groups
    Bs = np.stack([preds.weight({h: float(h == g) for h in groups}) / np.outer(scale, scale)
                   for g in groups])
    Minv = np.linalg.inv(M)
    base = np.einsum("pq,gqp->g", Minv, Bs)
    gains = np.empty((len(groups), active.size))
    ss = np.outer(scale, scale)
    for a in range(0, active.size, chunk):
        if rows is not None:
            W = rows[active[a:a + chunk]] * (np.sqrt(block) / scale)
            gains[:, a:a + chunk] = _gains_low_rank(Minv, W, Bs)
            continue
        Fc = F[active[a:a + chunk]] * (block / ss)
        X = np.linalg.inv(M[None] + Fc)
        gains[:, a:a + chunk] = base[:, None] - _traces(X, Bs)
    ranked = [active[np.argsort(-(gains[i] / cost))] for i in range(len(groups))]
    keep: list[int] = []
    seen: set[int] = set()
    for rank in range(active.size):
        for order in ranked:
            c = int(order[rank])
            if c not in seen:
                seen.add(c)
                keep.append(c)
        if len(keep) >= size:
            break
    return np.asarray(sorted(keep[:size]), dtype=int)


def _traces(X, Bs) -> np.ndarray:
    """trace(X_c B_g) for every c, g (G, C): one matmul over the flattened matrices."""
    P = X.shape[-1]
    return Bs.transpose(0, 2, 1).reshape(len(Bs), P * P) @ X.reshape(len(X), P * P).T


def _low_rank_parts(Minv, W):
    """For candidates of rows ``W`` (C, R, P): V_c = W_c M^-1 and (I + V_c W_c^T)^-1 (C, R, R),
    so that (M + W_c^T W_c)^-1 = M^-1 - V_c^T (I + V_c W_c^T)^-1 V_c (Woodbury)."""
    V = W @ Minv
    S = np.eye(W.shape[1])[None] + V @ W.transpose(0, 2, 1)
    return V, np.linalg.inv(S)


def _gains_low_rank(Minv, W, Bs, chunk: int = 4000) -> np.ndarray:
    """``_gains`` through the candidates' rows (``Information.rows``): trace(M^-1 B) -
    trace((M + W_c^T W_c)^-1 B) = trace((I + V_c W_c^T)^-1 V_c B V_c^T), an R x R inverse a
    candidate instead of a P x P one. ``Bs``: (G, P, P) weights; the gains (G, C)."""
    out = np.empty((len(Bs), len(W)))
    for a in range(0, len(W), chunk):
        V, Sinv = _low_rank_parts(Minv, W[a:a + chunk])
        for g, B in enumerate(Bs):
            T = V @ B @ V.transpose(0, 2, 1)
            out[g, a:a + chunk] = np.einsum("cij,cji->c", Sinv, T)
    return out


def _gains(M, F, B, Minv, chunk: int = 2000) -> np.ndarray:
    """trace(M^-1 B) - trace((M + F_c)^-1 B) for each candidate (C,), ``chunk`` at a time."""
    base = float(np.trace(Minv @ B))
    out = np.empty(len(F))
    for a in range(0, len(F), chunk):
        X = np.linalg.inv(M[None] + F[a:a + chunk])
        out[a:a + chunk] = base - _traces(X, B[None])[0]
    return out
