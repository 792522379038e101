"""Weighted nonlinear least squares and its statistics.

``fit_least_squares(model, y, weight_sd, ...)`` minimises the robust cost of the
whitened residuals (y - lambda) / sd. The covariance comes from the Jacobian at
the solution, scaled by the residual variance: cov = (J^T J)^-1 * chi2 / dof.

Two solvers, one objective. Small problems go to scipy.optimize.least_squares (trf);
tall ones (N * P >= LEAN_ELEMENTS: the joint fit's passes over every clean entry, about
100,000 entries by 27 parameters) to ``lean_least_squares``, the project's one bounded
Levenberg-Marquardt (``analysis.lm``) run on the normal equations, holding one Jacobian:
trf keeps about six N x P arrays at once (the first Jacobian, the current one, the augmented
matrix, the SVD's copy, U and its work space), which made the fit the peak of
``droplet-rig reproduce``'s memory (docs/performance.md). A model that groups its rows
(``grouped_jacobian``: entries that share their row of the Jacobian, a point's repeats) hands
the lean solver that Jacobian by its groups (``Grouped``), and the normal equations are summed
per group first. AIC and BIC count the noise scale as a parameter:
AIC = N ln(chi2 / N) + 2 (p + 1), BIC = N ln(chi2 / N) + (p + 1) ln N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from analysis.lm import CONVERGED, MU0, STUCK, Linear, minimise

#: Jacobians with at least this many elements go to lean_least_squares (8 MB of float64).
LEAN_ELEMENTS = 1_000_000
LOSSES = ("linear", "huber", "soft_l1")
_MU_MAX = 1e16     # the lean solver's damping past which no step lowers the cost


@dataclass
class FitResult:
    """A least-squares solution with standard errors and goodness of fit."""

    names: list[str]
    values: np.ndarray
    stderr: np.ndarray
    cov: np.ndarray
    n: int
    chi2: float
    rms_counts: float
    success: bool
    message: str
    nfev: int
    residuals: np.ndarray  # whitened, (y - lambda) / sd
    prediction: np.ndarray  # lambda, counts
    extra_params: int = 0  # parameters estimated elsewhere from the same data (held fixed here)

    @property
    def p(self) -> int:
        return len(self.values) + self.extra_params

    @property
    def dof(self) -> int:
        return max(self.n - self.p, 1)

    @property
    def reduced_chi2(self) -> float:
        return self.chi2 / self.dof

    @property
    def aic(self) -> float:
        return self.n * np.log(self.chi2 / self.n) + 2 * (self.p + 1)

    @property
    def bic(self) -> float:
        return self.n * np.log(self.chi2 / self.n) + (self.p + 1) * np.log(self.n)

    def value(self, name: str) -> float:
        return float(self.values[self.names.index(name)])

    def summary(self) -> dict:
        """Goodness of fit as plain numbers (for models.json)."""
        return {"n_entries": int(self.n), "n_params": int(self.p), "chi2": float(self.chi2),
                "dof": int(self.dof), "reduced_chi2": float(self.reduced_chi2),
                "aic": float(self.aic), "bic": float(self.bic), "rms_residual_counts": float(self.rms_counts),
                "converged": bool(self.success)}


#: A parameter whose share of a singular direction (the eigenvector's component, of unit norm)
#: is above this is undetermined; below it, a rounding error of the eigenvector.
SINGULAR_SHARE = 1e-6


def covariance(J: np.ndarray, scale: float) -> np.ndarray:
    """(J^T J)^-1 * scale, column-equilibrated. The parameters a singular direction moves get
    infinite variance (their rows and columns inf); the others keep their covariance on the
    determined directions (the pseudo-inverse), so one unidentified parameter leaves the rest's
    standard errors finite."""
    return gram_covariance(J.T @ J, max(J.shape), scale)


def gram_covariance(gram: np.ndarray, size: int, scale: float) -> np.ndarray:
    """``covariance`` from J^T J itself (``size``: the larger of J's two dimensions)."""
    norms = np.sqrt(np.maximum(np.diag(gram), 0.0))
    d = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 0.0)
    A = gram * d[:, None] * d[None, :]
    w, v = np.linalg.eigh(A)
    tol = np.finfo(float).eps * size * max(float(w.max()) if w.size else 0.0, 0.0) * 10
    kept = w > tol
    cov = (v[:, kept] / w[kept]) @ v[:, kept].T
    cov = cov * d[:, None] * d[None, :] * scale
    undetermined = (norms == 0) | np.any(np.abs(v[:, ~kept]) > SINGULAR_SHARE, axis=1)
    cov[:, undetermined] = np.inf
    cov[undetermined, :] = np.inf
    return cov


def fit_least_squares(model, y: np.ndarray, weight_sd: np.ndarray, x0=None, loss: str = "linear",
                      f_scale: float = 1.0, max_nfev: int = 200, extra_params: int = 0,
                      lean: bool | None = None, gain_tol: float = 0.0) -> FitResult:
    """Fit ``model`` (predict, jacobian, names, x0, lower, upper) to counts ``y`` with sd ``weight_sd``;
    ``lean``: True or False forces the solver (None: by the Jacobian's size, LEAN_ELEMENTS);
    ``gain_tol``: the lean solver also stops at a step predicted to lower chi2 by less (scipy's
    trf has no such rule and ignores it)."""
    y = np.asarray(y, dtype=float)
    w = np.asarray(weight_sd, dtype=float)
    start = model.x0 if x0 is None else np.clip(np.asarray(x0, float), model.lower, model.upper)
    if start.size == 0:
        lam = model.predict(start)
        r = (y - lam) / w
        return FitResult([], start, start, np.zeros((0, 0)), y.size, float(r @ r),
                         float(np.sqrt(np.mean((y - lam) ** 2))), True, "no free parameters", 1, r, lam,
                         extra_params)

    def fun(th):
        return (y - model.predict(th)) / w

    held = []    # one (N, P) buffer for every Jacobian: scipy keeps a reference to the first
    minus_w = -w[:, None]

    def weighted(J):
        if held and held[0].shape == J.shape:     # weighted and negated on its way in: one pass
            return np.divide(J, minus_w, out=held[0])
        np.divide(J, minus_w, out=J)            # in place: the Jacobian is the fit's largest array
        if not held:
            held.append(J)
        return J

    is_lean = (y.size * start.size >= LEAN_ELEMENTS if lean is None else lean) and loss in LOSSES
    # the lean solver takes the rows a group of entries shares once (``Grouped``)
    by_groups = getattr(model, "grouped_jacobian", None) if is_lean else None
    minus_inv_w = -1.0 / w

    def jac(th):
        if by_groups is None:
            return weighted(model.jacobian(th))
        G, inv = by_groups(th)
        return weighted(G) if inv is None else Grouped(G, inv, minus_inv_w)

    if is_lean:
        res = lean_least_squares(fun, jac, start, model.lower, model.upper, loss=loss,
                                 f_scale=f_scale, max_nfev=max_nfev, gain_tol=gain_tol)
    else:
        res = least_squares(fun, start, jac=jac, bounds=(model.lower, model.upper), method="trf",
                            loss=loss, f_scale=f_scale, x_scale="jac", max_nfev=max_nfev,
                            xtol=1e-10, ftol=1e-10, gtol=1e-10)
    r = res.fun
    lam = y - r * w
    chi2 = float(r @ r)
    dof = max(y.size - res.x.size - extra_params, 1)
    if isinstance(res, LeanResult):         # its J^T J is never scaled by the robust loss
        cov = gram_covariance(res.gram, max(y.size, res.x.size), chi2 / dof)
    else:                                   # trf's jac is, but for the linear loss
        cov = covariance(res.jac if loss == "linear" else jac(res.x), chi2 / dof)
    with np.errstate(invalid="ignore"):
        se = np.sqrt(np.diag(cov))
    return FitResult(list(model.names), res.x, se, cov, int(y.size), chi2,
                     float(np.sqrt(np.mean((y - lam) ** 2))), bool(res.success), str(res.message),
                     int(res.nfev), r, lam, extra_params)


@dataclass
class LeanResult:
    """What ``lean_least_squares`` found (the fields of scipy's OptimizeResult that are used)."""

    x: np.ndarray
    fun: np.ndarray       # residuals at x
    gram: np.ndarray      # J^T J of their Jacobian at x (unweighted by the loss)
    nfev: int
    success: bool
    message: str


@dataclass
class Grouped:
    """A tall Jacobian (N, P) held by its groups of rows equal up to a factor: row e is
    ``scale[e] * G[inv[e]]`` (a point's repeats share their geometry, so their rows of the
    joint model's Jacobian). The normal equations are summed per group first, so they cost
    what G's U rows do, not N."""

    G: np.ndarray
    inv: np.ndarray
    scale: np.ndarray

    def normal(self, d, r) -> tuple[np.ndarray, np.ndarray]:
        """(J^T D J, J^T D r) for the loss's weights d (None: all 1) and residuals r (N,)."""
        ds = self.scale if d is None else d * self.scale
        U = self.G.shape[0]
        a = np.bincount(self.inv, weights=ds * self.scale, minlength=U)
        b = np.bincount(self.inv, weights=ds * r, minlength=U)
        Gs = self.G * np.sqrt(a)[:, None]
        return Gs.T @ Gs, self.G.T @ b


def _loss_weights(r: np.ndarray, loss: str, f_scale: float):
    """(cost, rho') of residuals r under ``loss`` with scale ``f_scale`` (scipy's convention:
    cost = 1/2 f_scale^2 sum rho((r / f_scale)^2))."""
    z = (r / f_scale) ** 2
    if loss == "linear":
        return 0.5 * float(r @ r), np.ones_like(r)
    if loss == "huber":
        big = z > 1
        rho = np.where(big, 2 * np.sqrt(z) - 1, z)
        d = np.where(big, 1 / np.sqrt(np.where(big, z, 1.0)), 1.0)
    elif loss == "soft_l1":
        t = np.sqrt(1 + z)
        rho, d = 2 * (t - 1), 1 / t
    else:
        raise ValueError(f"loss must be one of {LOSSES}")
    return 0.5 * f_scale ** 2 * float(rho.sum()), d


class _Tall:
    """One tall least-squares problem as the single row of ``analysis.lm.minimise``: residuals
    ``fun(x)`` (N,), their Jacobian ``jac(x)`` ((N, P), or ``Grouped``), the robust loss's
    weights rho' (iteratively reweighted: the fixed point is the robust minimum). The row's cost
    is twice scipy's, f_scale^2 sum rho((r / f_scale)^2)."""

    def __init__(self, fun, jac, loss: str, f_scale: float):
        self.fun, self.jac, self.loss, self.f_scale = fun, jac, loss, f_scale
        # the last linearisation's point, residuals, Jacobian and the weights' roots it carries
        self.x = self.r = self.J = self.sd = None
        self._trial = None

    def take(self, rows):
        return self

    def _linear(self, x, r, cost, d):
        J = self.jac(x)
        if isinstance(J, Grouped):
            A, Jr = J.normal(None if self.loss == "linear" else d, r)
            self.x, self.r, self.J, self.sd = x, r, J, None
            return Linear(np.array([cost]), A[None], -Jr[None])
        if self.loss == "linear":
            A, g, sd = J.T @ J, -(J.T @ r), None      # g: minus half the gradient of the cost
        else:
            sd = np.sqrt(d)
            J *= sd[:, None]                  # in place: jac may hand back one buffer each call
            A, g = J.T @ J, -(J.T @ (sd * r))
        self.x, self.r, self.J, self.sd = x, r, J, sd
        return Linear(np.array([cost]), A[None], g[None])

    def gram(self):
        """J^T J of the residuals' own Jacobian at the last linearisation (the loss's weights
        taken out)."""
        if isinstance(self.J, Grouped):
            return self.J.normal(None, self.r)[0]
        if self.sd is not None:
            self.J /= self.sd[:, None]
            self.sd = None
        return self.J.T @ self.J

    def _cost(self, r):
        cost, d = _loss_weights(r, self.loss, self.f_scale)
        return (2.0 * cost if np.isfinite(cost) else np.inf), d

    def linearise(self, x):
        r = self.fun(x[0])
        return self._linear(x[0], r, *self._cost(r))

    def trial(self, x):
        r = self.fun(x[0])
        cost, d = self._cost(r)
        self._trial = x[0], r, cost, d
        return np.array([cost])

    def accept(self, rows):
        return self._linear(*self._trial)

    def cost(self, x):
        return np.array([self._cost(self.fun(x[0]))[0]])


def lean_least_squares(fun, jac, x0, lower, upper, loss: str = "linear", f_scale: float = 1.0,
                       max_nfev: int = 200, ftol: float = 1e-10, xtol: float = 1e-10,
                       mu0: float = MU0, gain_tol: float = 0.0) -> LeanResult:
    """Minimise the robust cost of ``fun(x)`` (N residuals) for lower <= x <= upper.

    ``analysis.lm.minimise`` on one tall row: Levenberg-Marquardt on the normal equations
    (J^T D J + mu diag) delta = -J^T D r, with D the loss's weights rho' (iteratively
    reweighted: the fixed point is the robust minimum) and Nielsen's damping update; a step is
    projected onto the bounds, and a parameter on a bound whose gradient points out of the box
    is held there for the step. ``jac(x)`` may return the same array each call (it is scaled in
    place), or a ``Grouped`` Jacobian. Stops when a step changes the cost by less than ``ftol``
    relative or x by less than ``xtol`` relative, or after ``max_nfev`` residual evaluations."""
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}")
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    row = _Tall(fun, jac, loss, f_scale)
    fit = minimise(row, np.asarray(x0, float)[None, :], max_iterations=max(max_nfev - 1, 0),
                   ftol=ftol, xtol=xtol, gain_tol=gain_tol, lower=lower, upper=upper, mu0=mu0,
                   mu_max=_MU_MAX)
    nfev = 1 + int(fit.iterations[0])
    status = int(fit.status[0])
    x = fit.x[0]
    if row.x is None or not np.array_equal(row.x, x):
        row.r, row.J, row.sd = fun(x), jac(x), None
    if status == CONVERGED:
        message = "converged: the cost or the parameters stopped changing (ftol, xtol), a step " \
                  "would gain less than gain_tol, or every parameter is held on a bound"
    elif status == STUCK:
        message = "no step lowers the cost: a minimum"
    elif nfev >= max_nfev:
        message = f"the number of residual evaluations reached {max_nfev}"
    else:
        message = "the normal equations are singular"
    return LeanResult(x, row.r, row.gram(), nfev, status in (CONVERGED, STUCK), message)
