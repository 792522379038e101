"""calibration.fitting: the lean Levenberg-Marquardt agrees with scipy's trf, bounds included,
and fit_least_squares gives the same fit through either."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from calibration import fitting
from calibration.fitting import fit_least_squares, lean_least_squares


class Decay:
    """lambda = a exp(-x / b) + c over x (cm): three parameters with bounds."""

    names = ["a", "b", "c"]

    def __init__(self, x, lower=(0.0, 0.1, -50.0), upper=(1e4, 100.0, 50.0)):
        self.x = x
        self.x0 = np.array([500.0, 5.0, 0.0])
        self.lower, self.upper = np.array(lower), np.array(upper)

    def predict(self, th):
        a, b, c = th
        return a * np.exp(-self.x / b) + c

    def jacobian(self, th):
        a, b, c = th
        e = np.exp(-self.x / b)
        return np.stack([e, a * e * self.x / b ** 2, np.ones_like(self.x)], axis=-1)


def _data(seed, n=40_000, outliers=0.0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 30, n)
    y = 800.0 * np.exp(-x / 7.0) + 12.0 + rng.normal(0, 2.0, n)
    bad = rng.random(n) < outliers
    y[bad] += rng.uniform(30, 200, bad.sum())
    return x, y


def _problem(model, y, sd=2.0):
    def fun(th):
        return (y - model.predict(th)) / sd

    def jac(th):
        return -model.jacobian(th) / sd
    return fun, jac


@pytest.mark.parametrize("loss, f_scale, outliers", [("linear", 1.0, 0.0), ("huber", 3.0, 0.05),
                                                     ("soft_l1", 5.0, 0.05)])
def test_lean_agrees_with_trf(loss, f_scale, outliers):
    x, y = _data(1, outliers=outliers)
    model = Decay(x)
    fun, jac = _problem(model, y)
    lean = lean_least_squares(fun, jac, model.x0, model.lower, model.upper, loss=loss, f_scale=f_scale)
    ref = least_squares(fun, model.x0, jac=jac, bounds=(model.lower, model.upper), loss=loss,
                        f_scale=f_scale, x_scale="jac", xtol=1e-10, ftol=1e-10, gtol=1e-10)
    assert lean.success
    se = np.sqrt(np.diag(np.linalg.inv(ref.jac.T @ ref.jac)))
    assert np.all(np.abs(lean.x - ref.x) < 1e-3 * se)
    np.testing.assert_allclose(lean.fun, ref.fun, atol=1e-6)
    if outliers == 0.0:
        np.testing.assert_allclose(lean.x, [800.0, 7.0, 12.0], rtol=0.02)


def test_a_bound_active_at_the_solution():
    """c is held at its upper bound 5 (the truth is 12); a and b are fitted with it held."""
    x, y = _data(2)
    model = Decay(x, upper=(1e4, 100.0, 5.0))
    fun, jac = _problem(model, y)
    lean = lean_least_squares(fun, jac, model.x0, model.lower, model.upper)
    ref = least_squares(fun, model.x0, jac=jac, bounds=(model.lower, model.upper), x_scale="jac",
                        xtol=1e-10, ftol=1e-10, gtol=1e-10)
    assert lean.x[2] == pytest.approx(5.0)
    np.testing.assert_allclose(lean.x, ref.x, rtol=1e-6)
    assert lean.nfev <= 200


def test_fit_least_squares_same_fit_through_either_solver(monkeypatch):
    x, y = _data(3, n=5000)
    sd = np.full(y.size, 2.0)
    monkeypatch.setattr(fitting, "LEAN_ELEMENTS", 10 ** 12)
    by_trf = fit_least_squares(Decay(x), y, sd)
    monkeypatch.setattr(fitting, "LEAN_ELEMENTS", 0)
    by_lean = fit_least_squares(Decay(x), y, sd)
    np.testing.assert_allclose(by_lean.values, by_trf.values, rtol=1e-7)
    np.testing.assert_allclose(by_lean.stderr, by_trf.stderr, rtol=1e-5)
    assert by_lean.chi2 == pytest.approx(by_trf.chi2, rel=1e-9)
    assert by_lean.success and by_trf.success


def test_no_step_can_leave_the_box():
    """From a start on the lower bound with every gradient pointing out: held, and done."""
    x, y = _data(4, n=2000)
    model = Decay(x, lower=(900.0, 9.0, 20.0), upper=(1e4, 100.0, 50.0))
    fun, jac = _problem(model, y)
    lean = lean_least_squares(fun, jac, model.lower, model.lower, model.upper)
    assert np.all(lean.x >= model.lower) and np.all(lean.x <= model.upper)
    assert lean.success


def test_gain_tol_stops_once_a_step_would_gain_less():
    """With gain_tol the lean solver stops sooner, its chi2 within gain_tol of the full fit's and
    its parameters well inside their standard errors (the refit at the curves' own noise)."""
    x, y = _data(4)
    model = Decay(x)
    fun, jac = _problem(model, y)
    start = np.array([700.0, 6.0, 8.0])
    full = lean_least_squares(fun, jac, start, model.lower, model.upper)
    early = lean_least_squares(fun, jac, start, model.lower, model.upper, gain_tol=0.5)
    assert early.success and early.nfev < full.nfev
    chi2_full, chi2_early = float(full.fun @ full.fun), float(early.fun @ early.fun)
    assert chi2_full <= chi2_early <= chi2_full + 0.5
    se = np.sqrt(np.diag(np.linalg.inv(full.gram)))
    assert np.all(np.abs(early.x - full.x) < 0.5 * se)


def test_covariance_is_infinite_only_for_the_parameters_a_singular_direction_moves():
    """Columns 1 and 2 are the same: their variances are infinite, column 0's stays finite and
    equals the fit's with the pair's sum alone; a zero column is infinite too."""
    rng = np.random.default_rng(5)
    a, b = rng.normal(size=500), rng.normal(size=500)
    cov = fitting.covariance(np.stack([a, b, b, np.zeros(500)], axis=-1), 2.0)
    alone = fitting.covariance(np.stack([a, b], axis=-1), 2.0)
    assert np.isfinite(cov[0, 0]) and cov[0, 0] == pytest.approx(alone[0, 0], rel=1e-9)
    assert np.all(np.isinf(np.diag(cov)[1:]))
    assert not np.isnan(cov).any()
    full = fitting.covariance(np.stack([a, b], axis=-1), 2.0)
    np.testing.assert_allclose(full, 2.0 * np.linalg.inv(np.stack([a, b], -1).T @ np.stack([a, b], -1)),
                               rtol=1e-10)


class GroupedDecay(Decay):
    """Decay at x drawn from few distinct values (a point's repeats), its Jacobian by groups."""

    def grouped_jacobian(self, th):
        xs, inv = np.unique(self.x, return_inverse=True)
        return Decay(xs).jacobian(th), inv.reshape(-1)


@pytest.mark.parametrize("loss, f_scale", [("linear", 1.0), ("soft_l1", 5.0), ("huber", 3.0)])
def test_a_jacobian_held_by_groups_fits_as_the_whole_one_does(loss, f_scale):
    rng = np.random.default_rng(8)
    x = np.repeat(rng.uniform(0, 30, 3000), rng.integers(1, 6, 3000))
    y = 800.0 * np.exp(-x / 7.0) + 12.0 + rng.normal(0, 2.0, x.size)
    y[rng.random(x.size) < 0.03] += 80.0
    sd = rng.uniform(1.5, 2.5, x.size)                 # a weight of its own for every entry
    whole = fit_least_squares(Decay(x), y, sd, loss=loss, f_scale=f_scale, lean=True)
    grouped = fit_least_squares(GroupedDecay(x), y, sd, loss=loss, f_scale=f_scale, lean=True)
    np.testing.assert_allclose(grouped.values, whole.values, rtol=1e-9)
    np.testing.assert_allclose(grouped.stderr, whole.stderr, rtol=1e-9)
    assert grouped.chi2 == pytest.approx(whole.chi2, rel=1e-12)


def test_grouped_normal_equations_are_the_whole_jacobians():
    rng = np.random.default_rng(9)
    G, inv = rng.normal(size=(50, 4)), rng.integers(0, 50, 700)
    scale, d, r = rng.uniform(-2, -0.5, 700), rng.uniform(0.1, 1, 700), rng.normal(size=700)
    J = scale[:, None] * G[inv]
    A, b = fitting.Grouped(G, inv, scale).normal(d, r)
    np.testing.assert_allclose(A, J.T @ (d[:, None] * J), rtol=1e-12)
    np.testing.assert_allclose(b, J.T @ (d * r), rtol=1e-12)
    A1, b1 = fitting.Grouped(G, inv, scale).normal(None, r)
    np.testing.assert_allclose(A1, J.T @ J, rtol=1e-12)
    np.testing.assert_allclose(b1, J.T @ r, rtol=1e-12)
