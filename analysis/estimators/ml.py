"""Maximum-likelihood range, bearing and heading: weighted nonlinear least squares over all n*n
intensities under a forward model (a ModelSet) and its entry model.

The objective (the negative log-likelihood times two, up to a constant) is

    C(R, theta, phi) = sum_ij e_ij^2,   e_ij = (L_ij - m_ij) / sigma_ij

with m_ij and sigma_ij the mean and sd of a reported entry at the predicted noise-free
intensity lambda_ij (``models.entry_moments``; for the paper's Gaussian entry m = lambda and
sigma = noise_sigma(lambda)); the Jacobian chains d m / d lambda. Censored entries contribute
Tobit terms instead: one at or above the ADC ceiling c (``models.adc_ceiling``) says only that
the entry is >= c, e_ij^2 = -2 log Phi((m_ij - c) / sigma_ij); one at or below the reading
floor f (0 counts: readings cannot go negative) says it is <= f,
e_ij^2 = -2 log Phi((f - m_ij) / sigma_ij).

The minimiser is ``analysis.lm.minimise`` (batched Levenberg-Marquardt: every matrix iterates
at once with its own damping, and finished ones drop out); this module is the strategy around
it. ML starts from the paper's estimate and from the n - 1 other rotations phi0 + 2 pi k / n of
its heading (the matrix is nearly n-fold symmetric): all n are scored from one forward
evaluation (a rotation permutes the emitter columns), the best (and a close runner-up) take a
few steps, then each matrix keeps its best and runs to convergence; rows still iterating after
PAUSE_AT steps finish together with those of the other batches (``_finish_stragglers``). R is
kept >= the body diameter. A fit whose chi-square is improbable is refitted from a grid of
starts (``_retry_improbable``); a matrix stuck on a crease of a piecewise model (one-sided
slopes give no descent) is moved off it with central differences (``_move_off_kinks``;
docs/estimators.md). The objective itself (censoring, residuals, the batch as rows of the
minimiser) is ``analysis.estimators.ml_objective``. With a signal-dependent sigma the weights are refreshed every step (iteratively reweighted least
squares): the fixed point is the quasi-likelihood estimate whose covariance is the inverse of
``analysis.crlb.fisher_information``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri

from analysis import lm
from analysis.estimators import paper
from analysis.estimators.common import Estimate, Flag, as_matrices, finish, powers_for, screen
from analysis.estimators.ml_objective import AcrossKinks, Problem, Weighted, censoring
from analysis.jacobian import PoseJacobian
from analysis.platform import wrap_angle

#: Defaults of ``estimate``.
MAX_ITERATIONS = 50
#: No signal (a background-only matrix the firmware printed: the request was not heard and TX
#: never lit): the fit does not explain the matrix better than lambda = 0 in every entry does,
#: by this much in the objective (2 x the log-likelihood ratio; chi-square, 3 dof, p = 1e-6).
#: Such a matrix is flagged NO_SIGNAL, not given a pose.
NO_SIGNAL_CHI2 = float(chdtri(3, 1e-6))
#: Below this the ratio is taken again from the observation model's exact distribution when it
#: has one (the firmware statistic's tails are heavier than the normal of its moments: a lone
#: background entry of 8 is 5.6 sds above zero intensity's mean, and far less improbable)
NO_SIGNAL_EXACT_BELOW = 4.0 * NO_SIGNAL_CHI2
NO_SIGNAL_EXACT_CHUNK = 256   # matrices whose exact likelihood is evaluated together
TOLERANCE = 1e-3          # converged: a Gauss-Newton step shorter than this many standard deviations
STARTS_CLOSE = 3.0        # a second rotation also starts when its cost is within 3x the best
RETRY_P = 1e-3            # a fit whose chi-square tail probability is below this is retried
#: the retry's starts: range factors and bearing, heading offsets (rad) about the paper's estimate
RETRY_GRID = np.array([(f, np.deg2rad(a), np.deg2rad(b)) for f in (0.6, 0.8, 1.0, 1.25, 1.6)
                       for a in (-20, -10, 0, 10, 20) for b in (-30, -15, 0, 15, 30)])
#: a fit whose range is off the paper's by more than this factor (either way) is retried too: a
#: wrong basin that the noise could explain (at the head-on poses of the range sweep, a fit at
#: two thirds of the range, chi-square p ~ 0.1)
RETRY_RANGE_FACTOR = 1.25
#: so is a fit nearer than this many body diameters: at the head-on poses the second basin lies
#: near contact (R 5.2-5.9 cm for true ranges of 6.6-10.2 cm, the paper's estimate itself
#: short there, so the range test above misses it)
RETRY_NEAR_DIAMETERS = 1.4
#: the second retry's starts, for the fits the first left improbable: RETRY_GRID with its range
#: factors replaced by ranges in body diameters (6.6-29 cm on a Droplet)
RETRY_FAR_GRID = RETRY_GRID.copy()
RETRY_FAR_GRID[:, 0] = np.repeat([1.5, 2.2, 3.2, 4.6, 6.6], RETRY_GRID.shape[0] // 5)
#: the third retry's starts, for the fits both left improbable: ranges in body diameters as
#: the second's, bearings within 30 deg and headings all round the circle about the paper's
#: (whose heading is 30-35 deg off on average on robots with wide patterns, so a +-30 deg grid
#: about it can miss the basin: 1 of 300 fits at 10 cm on the datasheet world stopped at
#: 4.4 cm with a cost of 75,000 against 51 at the truth)
RETRY_TURN_GRID = np.array([(f, np.deg2rad(a), np.deg2rad(b)) for f in (1.5, 2.2, 3.2, 4.6, 6.6)
                            for a in (-30, 0, 30) for b in range(0, 360, 60)])
RETRY_KEPT = 4            # of those, how many take a head start
RETRY_BLOCK = 128         # matrices retried together (the grid multiplies the working set)
RETRY_MIN_BATCH = 32      # below this many matrices the batch median says too little
STEPS_BEFORE_PRUNING = 2  # iterations both take before each matrix keeps its best
FLOOR = 0.0               # counts: an entry at or below it is censored below
CHUNK = 2048              # matrices per batch (keeps the working set in cache)

CONVERGED, STUCK, PAUSED = lm.CONVERGED, lm.STUCK, lm.PAUSED    # row status of the fits
PAUSE_AT = 12             # iterations after which the stragglers of a batch wait for the others
UNSTICK_STEP = 0.1         # standard deviations: the difference step across a kink
UNSTICK_ITERATIONS = 10
UNSTICK_GAIN = 1e-3        # stop freeing a row when its step is predicted to gain less (cost)
_MU0_FAR, _FAR = 0.1, 20  # initial damping where the start's cost is above _FAR per entry


@dataclass
class MLEstimate(Estimate):
    """An Estimate plus, per matrix, the objective C at the estimate (NaN when flagged) and the
    Levenberg-Marquardt iterations spent on the kept start."""

    cost: np.ndarray
    iterations: np.ndarray


def _mu0(cost, K: int):
    """The initial damping: far from a minimum (a cost far above its degrees of freedom) the
    linearisation is poor, so start damped there instead of spending the first evaluations on
    rejected steps."""
    return np.where(cost > _FAR * K, _MU0_FAR, lm.MU0)


def _minimise(prob: Problem, p0, max_iterations: int, tol: float, group=None, prune_at=0,
              pause_at=None, damping=None) -> lm.Fits:
    """``lm.minimise`` of rows of ``prob`` from poses p0 (M, 3) with R >= r_min: converged at a
    step shorter than ``tol`` standard deviations; STUCK on a kink; ``group``, ``prune_at``,
    ``pause_at``, ``damping`` as there."""
    K = prob.L.shape[1]
    return lm.minimise(Weighted(prob), p0, max_iterations=max_iterations, step_tol=tol,
                       lower=(prob.r_min, -np.inf, -np.inf), mu0=lambda c: _mu0(c, K),
                       damping=damping, pause_at=pause_at, group=group, prune_at=prune_at)


def _step_across_kinks(prob: Problem, p0, tol: float, iterations: int) -> lm.Fits:
    """Rows stuck on a kink, moved off it: ``lm.minimise`` with the central-difference Jacobian
    of ``AcrossKinks``, stopping when a step is predicted to gain less than UNSTICK_GAIN."""
    lam, d = prob.predict(p0)
    sigma = prob.sigma(lam)
    _, J, _ = prob.weigh(lam, d, sigma)
    h = UNSTICK_STEP / np.sqrt(np.maximum(np.stack([np.einsum("mk,mk->m", j, j) for j in J], -1),
                                          1e-300))
    return lm.minimise(AcrossKinks(prob, sigma, h), p0, max_iterations=iterations, step_tol=tol,
                       gain_tol=UNSTICK_GAIN, lower=(prob.r_min, -np.inf, -np.inf))


# --- the estimator's strategy: starts, stragglers, retry, kinks ----------------------------------

def _paper_start(models, L, power):
    """The paper's estimate on L and a finite range to start from."""
    est = paper.estimate(L, models, power)
    R0 = est.range_cm
    bad = ~np.isfinite(R0)
    if np.any(bad):   # the paper's range is undefined: invert the largest entry instead
        flat = L.reshape(L.shape[0], -1).max(axis=-1)
        pw = np.broadcast_to(power, R0.shape)
        guess = np.full(R0.shape, np.nan)
        for p in np.unique(pw[bad]):
            sel = bad & (pw == p)
            guess[sel] = np.asarray(models.inverse_amplitude(flat[sel], int(p)), dtype=float) \
                + 2 * models.platform.rho_cm
        R0 = np.where(bad, np.where(np.isfinite(guess), guess, 3 * models.platform.body_diameter_cm), R0)
    return R0, est


def _rotation_scores(prob: Problem, p0):
    """The objective at the n rotations phi0 + 2 pi k / n of each start p0 (m, 3): (m, n), from
    one evaluation of the forward model (``PoseJacobian.evaluate_turns``), or None when the
    platform's channels are not evenly spaced."""
    R = np.maximum(p0[:, 0], prob.r_min)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        lam = prob.fwd.evaluate_turns(R, p0[:, 1], p0[:, 2], prob.power)
    if lam is None:
        return None
    m, n, K = lam.shape
    lam = lam.reshape(m * n, K)
    return prob.take(np.repeat(np.arange(m), n)).cost_of_prediction(lam).reshape(m, n)


def _multistart(prob: Problem, starts, keep: int, close: float, max_iterations: int, tol: float,
                scores=None, free: bool = True, pause_at=None) -> lm.Fits:
    """Starts (m, S, 3) per matrix of ``prob``: all are scored (or ``scores`` (m, S) are their
    costs), the ``keep`` best (those within ``close`` times the best cost) take
    STEPS_BEFORE_PRUNING steps, the best of them goes on to convergence (or to ``pause_at``,
    see ``lm.minimise``); with ``free``, rows that end on a kink are moved off it
    (``_move_off_kinks``)."""
    m, S = starts.shape[:2]
    starts = starts.reshape(m * S, 3).copy()
    starts[:, 0] = np.maximum(starts[:, 0], prob.r_min)
    rep = np.repeat(np.arange(m), S)
    if S > 1:
        c0 = prob.take(rep).cost_at(starts).reshape(m, S) if scores is None else scores
        order = np.argsort(c0, axis=-1, kind="stable")[:, :keep]
        c_kept = np.take_along_axis(c0, order, -1)
        take = c_kept <= close * c_kept[:, :1]
        take[:, 0] = True
        rows = (order + S * np.arange(m)[:, None])[take]        # sorted by matrix
    else:
        rows = np.arange(m)
    group = rep[rows]
    fits = _minimise(prob.take(group), starts[rows], max_iterations, tol, group,
                     STEPS_BEFORE_PRUNING, pause_at)
    best = np.lexsort((fits.cost, group))
    best = best[np.r_[True, group[best][1:] != group[best][:-1]]]
    fits = lm.Fits(*(x[best] for x in fits))
    if free:
        _move_off_kinks(prob, fits, max_iterations, tol)
    return fits


def _finish_stragglers(prob: Problem, fits: lm.Fits, max_iterations: int, tol: float,
                       chunk: int) -> None:
    """Rows of ``fits`` PAUSED at PAUSE_AT iterations (the stragglers of every batch) go on,
    together, in batches of ``chunk``, to ``max_iterations`` in all, exactly where they
    stopped; ``fits`` is updated in place."""
    rows = np.flatnonzero(fits.status == lm.PAUSED)
    for lo in range(0, rows.size, chunk):
        r = rows[lo:lo + chunk]
        done = fits.iterations[r]
        left = max_iterations - int(done.max())
        more = _minimise(prob.take(r), fits.x[r], left, tol, damping=fits.damping[r])
        fits.x[r], fits.cost[r], fits.status[r] = more.x, more.cost, more.status
        fits.iterations[r] = done + more.iterations


def _retry_improbable(prob: Problem, fits: lm.Fits, p0, max_iterations: int, tol: float,
                      pause_at, chunk: int) -> None:
    """Fits the noise cannot explain (``_retry_threshold``), whose range is off the paper's
    by more than RETRY_RANGE_FACTOR, or nearer than RETRY_NEAR_DIAMETERS, may sit in a wrong
    basin: refit them from RETRY_GRID about the paper's estimate p0 (m, 3), keeping a refit
    where it lowers the cost. Those the noise still cannot explain are refitted once more with
    the grid's ranges replaced by RETRY_FAR_RANGES (where the paper's range is itself far off,
    its factors never reach the true basin), and those still improbable once more with headings
    all round (RETRY_TURN_GRID: the paper's heading itself far off); ``fits`` is updated in
    place."""
    threshold = _retry_threshold(fits.cost, prob.L.shape[1])
    finite = np.isfinite(fits.cost)
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.abs(np.log(fits.x[:, 0] / p0[:, 0])) > np.log(RETRY_RANGE_FACTOR)
        off |= fits.x[:, 0] < RETRY_NEAR_DIAMETERS * prob.r_min
    bad = np.flatnonzero(finite & ((fits.cost > threshold) | off))
    _refit_from(prob, fits, bad, p0, RETRY_GRID, max_iterations, tol, pause_at, chunk)
    _refit_from(prob, fits, bad[fits.cost[bad] > threshold], p0, RETRY_FAR_GRID, max_iterations,
                tol, pause_at, chunk, absolute=True)
    _refit_from(prob, fits, bad[fits.cost[bad] > threshold], p0, RETRY_TURN_GRID, max_iterations,
                tol, pause_at, chunk, absolute=True)


def _refit_from(prob: Problem, fits: lm.Fits, rows, p0, grid_of, max_iterations, tol, pause_at,
                chunk, absolute: bool = False) -> None:
    """Refit ``rows`` from the starts ``grid_of`` about p0: range factors (``absolute``: range
    in body diameters), bearing and heading offsets; keep a refit where it lowers the cost."""
    if rows.size == 0:
        return
    again = _empty_fits(rows.size)
    sub = prob.take(rows)
    for lo in range(0, rows.size, RETRY_BLOCK):
        idx = np.arange(lo, min(lo + RETRY_BLOCK, rows.size))
        grid = np.repeat(p0[rows[idx], None, :], grid_of.shape[0], axis=1)
        grid[:, :, 0] = grid_of[:, 0] * (prob.r_min if absolute else grid[:, :, 0])
        grid[:, :, 1:] += grid_of[:, 1:]
        _put(again, idx, _multistart(sub.take(idx), grid, RETRY_KEPT, np.inf, max_iterations, tol,
                                     free=False, pause_at=pause_at))
    _finish_stragglers(sub, again, max_iterations, tol, chunk)
    better = (again.cost < fits.cost[rows]) & (again.status != 0)
    sel = rows[better]
    fits.x[sel], fits.cost[sel], fits.status[sel] = (again.x[better], again.cost[better],
                                                     again.status[better])
    fits.iterations[rows] += again.iterations


def _move_off_kinks(prob: Problem, fits: lm.Fits, max_iterations: int, tol: float,
                    chunk: int = CHUNK) -> None:
    """Rows stuck on a kink (not CONVERGED, finite cost): off it by differences that straddle it
    (``_step_across_kinks``), then converged again with the exact Jacobian; ``fits`` is updated
    in place (a row that ends on the kink again is taken as converged: that kink is the
    minimum)."""
    stuck = np.flatnonzero((fits.status != lm.CONVERGED) & np.isfinite(fits.cost))
    for lo in range(0, stuck.size, chunk):
        r = stuck[lo:lo + chunk]
        sub = prob.take(r)
        off = _step_across_kinks(sub, fits.x[r], tol, UNSTICK_ITERATIONS)
        more = _minimise(sub, off.x, max_iterations, tol)
        fits.x[r], fits.cost[r] = more.x, more.cost
        fits.iterations[r] += more.iterations + off.iterations
        fits.status[r] = np.where(more.status == 0, 0, lm.CONVERGED)


def _empty_fits(m: int) -> lm.Fits:
    return lm.Fits(np.full((m, 3), np.nan), np.full(m, np.inf), np.zeros(m, np.int8),
                   np.zeros(m, np.int32), np.full((m, 2), np.nan))


def _put(fits: lm.Fits, rows, part: lm.Fits) -> None:
    for whole, x in zip(fits, part):
        whole[rows] = x


def _estimate_usable(fwd, models, L, power, ceiling, floor, max_iterations, tol, rotations,
                     retry, chunk):
    """ML for usable matrices L (m, K), in stages over the whole batch (each in batches of
    ``chunk``): the n rotation starts, the stragglers together, the chi-square retry, the rows
    stuck on a kink. Returns (R, theta, phi, cost, iterations, failed, no_signal), no_signal
    the fits that explain L no better than no signal does (``NO_SIGNAL_CHI2``)."""
    m, K = L.shape
    n = models.platform.n
    pw = power if np.unique(power).size > 1 else int(power[0])
    prob = Problem(fwd, models, L, censoring(L, ceiling, floor), pw,
                    float(models.platform.body_diameter_cm))
    R0, est0 = _paper_start(models, L.reshape(m, n, n), power)
    th0 = np.where(np.isfinite(est0.bearing), est0.bearing, 0.0)
    ph0 = np.where(np.isfinite(est0.heading), est0.heading, 0.0)
    p0 = np.stack([R0, th0, ph0], axis=-1)
    pause = PAUSE_AT if PAUSE_AT < max_iterations else None
    # the paper's estimate and the n - 1 other rotations of its heading; a runner-up within
    # STARTS_CLOSE of the best start's cost gets a head start too
    turns = 2 * np.pi * np.arange(n if rotations else 1) / n
    fits = _empty_fits(m)
    for lo in range(0, m, chunk):
        idx = np.arange(lo, min(lo + chunk, m))
        sub = prob.take(idx)
        starts = np.repeat(p0[idx, None, :], turns.size, axis=1)
        starts[:, :, 2] += turns
        scores = _rotation_scores(sub, p0[idx]) if rotations else None
        _put(fits, idx, _multistart(sub, starts, 2, STARTS_CLOSE, max_iterations, tol, scores,
                                    free=False, pause_at=pause))
    _finish_stragglers(prob, fits, max_iterations, tol, chunk)
    if retry:
        # rows stuck on a kink are moved off it after the retry, so that a wrong basin is not
        # freed first and then left
        _retry_improbable(prob, fits, p0, max_iterations, tol, pause, chunk)
    _move_off_kinks(prob, fits, max_iterations, tol, chunk)
    p, c = fits.x, fits.cost
    failed = (fits.status != lm.CONVERGED) | ~np.isfinite(c)
    no_signal = _no_signal(prob, c, p)
    return p[:, 0], p[:, 1], p[:, 2], c, fits.iterations, failed, no_signal


def _no_signal(prob: Problem, fitted_cost, p) -> np.ndarray:
    """Rows whose fitted cost is not NO_SIGNAL_CHI2 below the cost of no signal (lambda = 0 in
    every entry: what RX reads when TX never lit), a likelihood-ratio test against "not
    heard" (bool per row); near the threshold (below NO_SIGNAL_EXACT_BELOW) with the
    observation model's exact distribution when it has one. The fitted pose cannot reach
    lambda = 0 (an amplitude model's offset stays at any range), so the test is against the
    matrix itself, not a far pose. ``p``: the fitted poses (M, 3)."""
    ratio = prob.cost_of_prediction(np.zeros_like(prob.L)) - fitted_cost
    obs = getattr(prob.models, "observation", None)
    close = np.flatnonzero(np.isfinite(ratio) & (ratio < NO_SIGNAL_EXACT_BELOW))
    if close.size and hasattr(obs, "pmf"):
        zero = np.log(np.maximum(obs.pmf(np.zeros(1))[0], 1e-300))
        for lo in range(0, close.size, NO_SIGNAL_EXACT_CHUNK):
            rows = close[lo:lo + NO_SIGNAL_EXACT_CHUNK]
            sub = prob.take(rows)
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                lam = sub.fwd.evaluate(p[rows, 0], p[rows, 1], p[rows, 2], sub.power,
                                       jacobian=False)
            k = np.clip(np.rint(sub.L), 0, zero.size - 1).astype(np.intp)
            fit = np.log(np.maximum(np.take_along_axis(obs.pmf(lam), k[..., None], -1)[..., 0],
                                    1e-300))
            ratio[rows] = 2.0 * (fit.sum(axis=-1) - zero[k].sum(axis=-1))
    return ~(ratio >= NO_SIGNAL_CHI2)


def _retry_threshold(c: np.ndarray, K: int) -> float:
    """The cost above which the noise model cannot explain a fit: the chi-square (K - 3 dof)
    quantile 1 - RETRY_P, and, when the batch is large enough to tell, that quantile's multiple
    of the batch's median cost. On data whose noise the model understates (every cost inflated
    alike), the second test keeps the retry for the outliers, the wrong basins, instead of
    refitting every matrix."""
    dof = K - 3
    threshold = chdtri(dof, RETRY_P)
    finite = np.isfinite(c)
    if finite.sum() >= RETRY_MIN_BATCH:
        inflation = np.median(c[finite]) / chdtri(dof, 0.5)
        threshold *= max(1.0, float(inflation))
    return float(threshold)


# --- the estimator -----------------------------------------------------------------------------

def estimate(L, models, power=255, *, max_iterations: int = MAX_ITERATIONS,
             tolerance: float = TOLERANCE, rotations: bool = True, retry: bool = True,
             floor: float | None = FLOOR, chunk: int = CHUNK) -> MLEstimate:
    """Maximum-likelihood range (cm), bearing and heading (rad) for matrices L (..., n, n).

    ``max_iterations``: Levenberg-Marquardt iterations per start; ``tolerance``: a matrix has
    converged when its Gauss-Newton step is shorter than this many standard deviations;
    ``rotations``: also start from phi0 + 2 pi k / n (k = 1..n-1); ``retry``: refit from a grid
    about the paper's estimate when the fit's chi-square is improbable (p < RETRY_P);
    ``floor``: entries at or below it (counts) are censored below (None: exact values);
    ``chunk``: matrices per batch. A matrix that does not converge is flagged NO_CONVERGENCE;
    degenerate ones are flagged by ``common.screen``, as by every estimator.
    """
    platform = models.platform
    n = platform.n
    L = as_matrices(L, n)
    batch = L.shape[:-2]
    ceiling = getattr(models, "adc_ceiling", None)
    power = powers_for(power, batch)
    if L.size == 0:
        empty = np.full(batch, np.nan)
        none = np.full(batch, -1)
        return MLEstimate(empty, empty.copy(), empty.copy(), none, none.copy(),
                          np.zeros(batch, np.int8), empty.copy(), np.zeros(batch, np.int32))
    flag = screen(L, ceiling)

    Lf = L.reshape(-1, n * n)
    pf = power.reshape(-1)
    ff = flag.reshape(-1)
    N = Lf.shape[0]
    R = np.full(N, np.nan)
    theta = np.full(N, np.nan)
    phi = np.full(N, np.nan)
    cost = np.full(N, np.nan)
    iters = np.zeros(N, np.int32)
    good = np.flatnonzero(ff == Flag.OK)
    if good.size:
        out = _estimate_usable(PoseJacobian(models), models, Lf[good], pf[good], ceiling, floor,
                               max_iterations, tolerance, rotations, retry, max(int(chunk), 1))
        R[good], theta[good], phi[good], cost[good], iters[good], failed, no_signal = out
        ff[good[failed]] = Flag.NO_CONVERGENCE
        ff[good[no_signal & ~failed]] = Flag.NO_SIGNAL
    neg1 = np.full(batch, -1)
    est = finish(R.reshape(batch), wrap_angle(theta.reshape(batch)), wrap_angle(phi.reshape(batch)),
                 neg1, neg1, ff.reshape(batch))
    return MLEstimate(est.range_cm, est.bearing, est.heading, est.pair_sensor, est.pair_emitter,
                      est.flag, np.where(est.flag == Flag.OK, cost.reshape(batch), np.nan),
                      iters.reshape(batch))


def cost(L, models, R, theta, phi, power=255, floor: float | None = FLOOR) -> np.ndarray:
    """The objective C (dimensionless, 2 x negative log-likelihood up to a constant) of poses
    (R cm, theta, phi rad) for matrices L (..., n, n), with the entry moments at the prediction and
    censored entries (at or above the ADC ceiling, at or below ``floor``) as Tobit terms."""
    n = models.platform.n
    L = as_matrices(L, n)
    batch = np.broadcast_shapes(L.shape[:-2], np.shape(R), np.shape(theta), np.shape(phi))
    L = np.broadcast_to(L, batch + (n, n)).reshape(-1, n * n)
    p = np.stack([np.broadcast_to(np.asarray(x, dtype=float), batch).reshape(-1)
                  for x in (R, theta, phi)], axis=-1)
    pw = powers_for(power, batch).reshape(-1)
    ceiling = getattr(models, "adc_ceiling", None)
    prob = Problem(PoseJacobian(models), models, L, censoring(L, ceiling, floor), pw, 0.0)
    return prob.cost_at(p).reshape(batch)
