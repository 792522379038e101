"""Levenberg-Marquardt with Nielsen's damping, batched: many small least-squares problems at once
(one a row, each with its own damping, dropping out as it finishes) or one tall one.

Each row minimises a cost C(x) = sum e^2 of weighted residuals e over parameters x (P,). The
solver sees a row only through its normal equations at the current x, A = J^T J and g = J^T e
with J = -de/dx (so g is minus half the gradient of C), and takes the damped Gauss-Newton step

    (A + mu diag A) delta = g

(Marquardt's scaling: the step is the same in any units of x). A trial x + delta (projected
onto the bounds) is kept when it lowers the cost; then mu shrinks by Nielsen's factor
max(1/3, 1 - (2 rho - 1)^3), rho the ratio of the actual to the predicted decrease
2 delta.g - delta^T A delta, and nu = 2; a rejected trial multiplies mu by nu and doubles nu
(H. B. Nielsen, "Damping parameter in Marquardt's method", IMM-REP-1999-05).

A row stops as
  - CONVERGED: a step shorter than ``step_tol`` standard deviations (delta^T A delta, the
    Fisher metric of whitened residuals) with light damping (mu < 1), or, after a kept step,
    a relative change of the cost below ``ftol`` or of x below ``xtol``, or every parameter
    held on a bound;
  - STUCK: no damping up to ``mu_max`` lowers the cost, or only heavy damping made the step
    short (a kink of a piecewise model, or a minimum that the steps cannot resolve);
  - PAUSED: still iterating at iteration ``pause_at``; ``minimise`` from its x with its
    ``damping`` goes on exactly where it stopped;
  - 0: out of iterations, or a step that is not finite even with damping ``mu_max``.

A parameter on a bound whose descent direction points out of the box is held there for the
step. With ``group`` (rows that are starts of the same problem, sorted), after ``prune_at``
iterations only the least-cost row of each group goes on.

What a problem gives the solver (``Rows``): ``linearise(x)`` (cost, A, g at x, weights
refreshed), ``trial(x)`` (the cost at x with the weights held, as iteratively reweighted least
squares compares a step), ``accept(rows)`` (the normal equations at the last trial's points of
those rows, weights refreshed there), ``cost(x)`` and ``take(rows)`` (the subset, with its
weights).
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np

CONVERGED, STUCK, PAUSED = 1, 2, 3    # row status
MU0 = 1e-3                # initial damping (relative to the diagonal of A)
MU_MAX = 1e10             # damping past which no step can lower the cost
SMALL_P = 4               # up to this many parameters, the factorisation is unrolled over rows


class Linear(NamedTuple):
    """The normal equations of rows at their current x: cost (M,), A (M, P, P), g (M, P)."""

    cost: np.ndarray
    A: np.ndarray
    g: np.ndarray


class Rows(Protocol):
    """A batch of least-squares problems, one a row (see the module's docstring)."""

    def take(self, rows) -> "Rows": ...

    def linearise(self, x) -> Linear: ...

    def trial(self, x) -> np.ndarray: ...

    def accept(self, rows) -> Linear: ...

    def cost(self, x) -> np.ndarray: ...


class Fits(NamedTuple):
    """Per row: x (M, P), cost, status (0, CONVERGED, STUCK, PAUSED), iterations (trial
    evaluations), and damping (M, 2): the (mu, nu) a PAUSED row resumes with."""

    x: np.ndarray
    cost: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    damping: np.ndarray


def normal_equations(J, e) -> tuple[np.ndarray, np.ndarray]:
    """A = J^T J (M, P, P) and g = J^T e (M, P) from columns J (P arrays (M, K)) and e (M, K)."""
    P, M = len(J), e.shape[0]
    A = np.empty((M, P, P))
    for i in range(P):
        for k in range(i, P):
            A[:, i, k] = A[:, k, i] = np.einsum("mk,mk->m", J[i], J[k])
    g = np.stack([np.einsum("mk,mk->m", J[i], e) for i in range(P)], axis=-1)
    return A, g


def damped_step(A, g, mu, held=None):
    """The step delta (M, P) of (A + mu diag A) delta = g, row by row, with delta.g and
    delta^T A delta (M,). ``held`` (M, P) bool: parameters kept where they are (delta 0).
    A row whose damped matrix is not positive definite gets a non-finite step."""
    A, g = np.asarray(A, dtype=float), np.asarray(g, dtype=float)
    M, P = g.shape
    if held is not None and held.any():
        free = ~held
        A = A * (free[:, :, None] & free[:, None, :])
        g = np.where(free, g, 0.0)
    # scale to a unit diagonal so that the Cholesky factorisation is well conditioned
    s = 1.0 / np.sqrt(np.maximum(np.diagonal(A, axis1=1, axis2=2), 1e-300))      # (M, P)
    mu = np.broadcast_to(np.asarray(mu, dtype=float), (M,))
    if P <= SMALL_P:
        x, dg, dAd = _cholesky_rows(A, g, s, mu)
    else:
        x, dg, dAd = _cholesky_lapack(A, g, s, mu)
    return x * s, dg, dAd


def _cholesky_rows(A, g, s, mu):
    """``damped_step`` for few parameters: the factorisation unrolled, each operation over all
    rows at once (M long vectors, no per-row call)."""
    P = g.shape[1]
    b = [[A[:, i, k] * s[:, i] * s[:, k] for k in range(P)] for i in range(P)]
    gs = [g[:, i] * s[:, i] for i in range(P)]
    d = [b[i][i] * (1.0 + mu) + 1e-12 for i in range(P)]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        L = [[None] * P for _ in range(P)]
        for k in range(P):
            acc = d[k]
            for j in range(k):
                acc = acc - L[k][j] * L[k][j]
            L[k][k] = np.sqrt(acc)
            for i in range(k + 1, P):
                acc = b[i][k]
                for j in range(k):
                    acc = acc - L[i][j] * L[k][j]
                L[i][k] = acc / L[k][k]
        y = [None] * P
        for i in range(P):
            acc = gs[i]
            for j in range(i):
                acc = acc - L[i][j] * y[j]
            y[i] = acc / L[i][i]
        x = [None] * P
        for i in reversed(range(P)):
            acc = y[i]
            for j in range(i + 1, P):
                acc = acc - L[j][i] * x[j]
            x[i] = acc / L[i][i]
        dg = x[0] * gs[0]
        for i in range(1, P):
            dg = dg + x[i] * gs[i]
        dAd = sum(b[i][k] * x[i] * x[k] for i in range(P) for k in range(P))
    return np.stack(x, axis=-1), dg, dAd


def _cholesky_lapack(A, g, s, mu):
    """``damped_step`` for many parameters: LAPACK, one row at a time (one row in practice)."""
    M, P = g.shape
    B = A * s[:, :, None] * s[:, None, :]
    gs = g * s
    x = np.full((M, P), np.nan)
    for m in range(M):
        D = B[m] + np.diag(np.diagonal(B[m]) * mu[m] + 1e-12)
        try:
            Lm = np.linalg.cholesky(D)
        except np.linalg.LinAlgError:
            continue
        x[m] = np.linalg.solve(Lm.T, np.linalg.solve(Lm, gs[m]))
    with np.errstate(invalid="ignore", over="ignore"):
        dg = np.einsum("mp,mp->m", x, gs)
        dAd = np.einsum("mp,mpq,mq->m", x, B, x)
    return x, dg, dAd


def nielsen_shrink(mu, rho):
    """The damping after a kept step whose gain ratio is rho (nu goes back to 2)."""
    return mu * np.clip(1 - (2 * rho - 1) ** 3, 1 / 3, None)


def minimise(rows: Rows, x0, *, max_iterations: int, step_tol: float = 0.0,
             gain_tol: float = 0.0, ftol: float = 0.0, xtol: float = 0.0, lower=None, upper=None,
             mu0=MU0, mu_max: float = MU_MAX, damping=None, pause_at=None, group=None,
             prune_at: int = 0) -> Fits:
    """Levenberg-Marquardt from x0 (M, P), all rows at once (stopping rules: module docstring;
    ``gain_tol``: a step predicted to lower the cost by less than this also counts as short).

    ``mu0``: the initial damping: a number, or a function of the rows' initial costs (M,);
    ``damping`` (M, 2): the (mu, nu) of PAUSED rows to resume with (instead of ``mu0``);
    ``lower``, ``upper``: bounds (P,) on x (None: none); ``max_iterations``: iterations at most
    (one trial evaluation each)."""
    x0 = np.asarray(x0, dtype=float)
    M, P = x0.shape
    lo = np.full(P, -np.inf) if lower is None else np.asarray(lower, dtype=float)
    hi = np.full(P, np.inf) if upper is None else np.asarray(upper, dtype=float)
    bounded = lower is not None or upper is not None
    x = np.clip(x0, lo, hi) if bounded else x0.copy()
    cost = np.full(M, np.inf)
    status = np.zeros(M, np.int8)
    iters = np.zeros(M, np.int32)
    damping_out = np.full((M, 2), np.nan)
    if M == 0:
        return Fits(x, cost, status, iters, damping_out)
    lin = rows.linearise(x)
    cost[:] = lin.cost
    live = np.flatnonzero(np.isfinite(lin.cost))     # rows still iterating
    sub = rows.take(live)
    A, g, xl, cl = lin.A[live], lin.g[live], x[live], lin.cost[live]
    if damping is None:
        mu_start = mu0(cl) if callable(mu0) else mu0
        mul = np.array(np.broadcast_to(np.asarray(mu_start, dtype=float), (live.size,)))
        nul = np.full(live.size, 2.0)
    else:
        mul, nul = damping[live, 0].copy(), damping[live, 1].copy()
    tol2 = step_tol * step_tol
    last = np.full((M, P), np.nan)

    def drop(keep):
        nonlocal live, xl, cl, mul, nul, A, g, sub
        live, xl, cl, mul, nul, A, g = (live[keep], xl[keep], cl[keep], mul[keep], nul[keep],
                                        A[keep], g[keep])
        sub = sub.take(np.flatnonzero(keep))

    for it in range(max_iterations + 1):
        if live.size == 0:
            break
        held = None
        if bounded:
            held = ((xl <= lo) & (g < 0)) | ((xl >= hi) & (g > 0))
            boxed = held.all(axis=1)
            if boxed.any():     # every parameter held on a bound: nothing left to move
                status[live[boxed]] = CONVERGED
                drop(~boxed)
                held = held[~boxed]
                if live.size == 0:
                    break
        delta, dg, dAd = damped_step(A, g, mul, held)
        # a step shorter than step_tol standard deviations: a minimum when the damping is light
        # (the step is close to Gauss-Newton's), a kink when only heavy damping made it short
        # (more damping would only shorten it). Decided before the trial evaluation, which it saves.
        small = dAd < tol2 if step_tol > 0 else np.zeros(live.size, bool)
        if gain_tol > 0:
            small = small | (2 * dg - dAd < gain_tol)
        converged = small & (mul < 1.0)
        status[live[converged]] = CONVERGED
        status[live[small & ~converged]] = STUCK
        if converged.any():   # its last step, taken below without the Jacobian
            last[live[converged]] = xl[converged] + delta[converged]
        finite = np.isfinite(dAd)
        stop = small
        if group is not None and it == prune_at:
            # each problem keeps its best start: drop every row but the group's least cost
            order = np.lexsort((cost, group))
            first = np.r_[True, group[order][1:] != group[order][:-1]]
            loser = np.ones(M, bool)
            loser[order[first]] = False
            stop = stop | loser[live]
        if it == max_iterations:
            break
        if it == pause_at:
            going = live[~stop]
            status[going] = PAUSED
            damping_out[going, 0], damping_out[going, 1] = mul[~stop], nul[~stop]
            break
        # a step that is not finite: damp harder, no evaluation; past mu_max the row gives up
        bad = ~finite & ~stop
        if bad.any():
            mul[bad] *= nul[bad]
            nul[bad] *= 2.0
            stop = stop | (bad & (mul > mu_max))
        if stop.any():
            keep = ~stop
            delta, dg, dAd, bad = delta[keep], dg[keep], dAd[keep], bad[keep]
            drop(keep)
            if live.size == 0:
                break
        trial = np.where(bad[:, None], xl, xl + delta) if bad.any() else xl + delta
        if bounded:
            trial = np.clip(trial, lo, hi)
        ct = sub.trial(trial)                           # weights held for the comparison
        ok = (ct < cl) & ~bad
        iters[live[~bad]] += 1
        if ok.any():
            acc = np.flatnonzero(ok)
            new = sub.accept(acc)                       # weights refreshed at the new point
            with np.errstate(invalid="ignore", divide="ignore"):
                rho = (cl[acc] - ct[acc]) / (2 * dg[acc] - dAd[acc])
            mul[acc] = nielsen_shrink(mul[acc], rho)
            nul[acc] = 2.0
            done = np.zeros(acc.size, bool)
            if ftol > 0:
                done |= cl[acc] - new.cost <= ftol * cl[acc]
            if xtol > 0:
                moved = np.linalg.norm(trial[acc] - xl[acc], axis=1)
                done |= moved <= xtol * (xtol + np.linalg.norm(xl[acc], axis=1))
            xl[acc], cl[acc], A[acc], g[acc] = trial[acc], new.cost, new.A, new.g
            x[live[acc]], cost[live[acc]] = xl[acc], cl[acc]
            if done.any():
                status[live[acc[done]]] = CONVERGED
        rej = ~ok & ~bad
        mul[rej] *= nul[rej]
        nul[rej] *= 2.0
        finished = (mul > mu_max) & (status[live] == 0)     # no damping lowers the cost
        status[live[finished]] = STUCK
        finished |= status[live] == CONVERGED
        if finished.any():
            drop(~finished)
    # the converged rows' last (Gauss-Newton, shorter than step_tol) step: kept where it lowers the cost
    done = np.flatnonzero(np.isfinite(last[:, 0]))
    if done.size:
        q = last[done]
        if bounded:
            q = np.clip(q, lo, hi)
        cq = rows.take(done).cost(q)
        better = cq <= cost[done]
        x[done[better]], cost[done[better]] = q[better], cq[better]
    return Fits(x, cost, status, iters, damping_out)
