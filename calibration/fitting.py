"""Weighted nonlinear least squares (scipy.optimize.least_squares) and its statistics.

``fit_least_squares(model, y, weight_sd, ...)`` minimises the robust cost of the
whitened residuals (y - lambda) / sd. The covariance comes from the Jacobian at
the solution, scaled by the residual variance: cov = (J^T J)^-1 * chi2 / dof.
AIC and BIC count the noise scale as a parameter:
AIC = N ln(chi2 / N) + 2 (p + 1), BIC = N ln(chi2 / N) + (p + 1) ln N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares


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


def covariance(J: np.ndarray, scale: float) -> np.ndarray:
    """(J^T J)^-1 * scale, column-equilibrated; a singular direction gets infinite variance."""
    norms = np.sqrt(np.einsum("ij,ij->j", J, J))
    d = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 0.0)
    A = (J.T @ J) * d[:, None] * d[None, :]
    w, v = np.linalg.eigh(A)
    tol = np.finfo(float).eps * max(J.shape) * max(float(w.max()) if w.size else 0.0, 0.0) * 10
    inv = np.where(w > tol, 1.0 / np.where(w > tol, w, 1.0), np.inf)
    with np.errstate(invalid="ignore"):
        cov = (v * inv) @ v.T
    cov = cov * d[:, None] * d[None, :]
    cov[:, norms == 0] = np.inf
    cov[norms == 0, :] = np.inf
    return cov * scale


def fit_least_squares(model, y: np.ndarray, weight_sd: np.ndarray, x0=None, loss: str = "linear",
                      f_scale: float = 1.0, max_nfev: int = 200, extra_params: int = 0) -> FitResult:
    """Fit ``model`` (predict, jacobian, names, x0, lower, upper) to counts ``y`` with sd ``weight_sd``."""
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

    def jac(th):
        J = model.jacobian(th)
        np.divide(J, w[:, None], out=J)        # in place: the Jacobian is the fit's largest array
        np.negative(J, out=J)
        if not held:
            held.append(J)
        elif held[0].shape == J.shape:
            held[0][...] = J
            return held[0]
        return J

    res = least_squares(fun, start, jac=jac, bounds=(model.lower, model.upper), method="trf",
                        loss=loss, f_scale=f_scale, x_scale="jac", max_nfev=max_nfev,
                        xtol=1e-10, ftol=1e-10, gtol=1e-10)
    r = res.fun
    lam = y - r * w
    chi2 = float(r @ r)
    dof = max(y.size - res.x.size - extra_params, 1)
    J = res.jac if loss == "linear" else jac(res.x)
    cov = covariance(J, chi2 / dof)
    with np.errstate(invalid="ignore"):
        se = np.sqrt(np.diag(cov))
    return FitResult(list(model.names), res.x, se, cov, int(y.size), chi2,
                     float(np.sqrt(np.mean((y - lam) ** 2))), bool(res.success), str(res.message),
                     int(res.nfev), r, lam, extra_params)
