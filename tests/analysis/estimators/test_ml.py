"""The maximum-likelihood estimator: Jacobian, efficiency against the Cramer-Rao bound, starts,
censoring, other platforms, degenerate input, the CLI."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from analysis.crlb import bound
from analysis.estimators import ESTIMATORS, Flag, ml, ml_objective, paper
from analysis.forward import brightness
from analysis.jacobian import PoseJacobian, brightness_and_jacobian
from analysis.models import (Cosine, CosinePower, Exponential, ModelSet, OffsetInverseSquare,
                             PaperEmitter, PaperSensor, SqrtCosine, complex_step)
from analysis.platform import Platform, wrap_angle
from analysis.table import frame_from_matrices, write_table
from lab.cli import main

SIGMA = 2.0
RANGES = (8.0, 11.0, 14.0, 17.0, 20.0, 23.0, 26.0)
POSES = 1000


@pytest.fixture(scope="module")
def published():
    return ModelSet.published()


def _poses(rng, n, r):
    return np.full(n, float(r)), rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


# --- the Jacobian ------------------------------------------------------------------------------

def _difference_errors(models, R, th, ph, J, h=1e-6):
    """Per pose coordinate (R, theta, phi): |central difference - J| relative to max(1, |J|)."""
    for k in range(3):
        up = [R.copy(), th.copy(), ph.copy()]
        down = [R.copy(), th.copy(), ph.copy()]
        up[k] += h
        down[k] -= h
        fd = (brightness(models, *up) - brightness(models, *down)) / (2 * h)
        yield np.abs(fd - J[..., k]) / np.maximum(1.0, np.abs(J[..., k]))


def test_jacobian_matches_central_differences(published):
    rng = np.random.default_rng(11)
    R, th, ph = rng.uniform(7.5, 30, 400), rng.uniform(-np.pi, np.pi, 400), rng.uniform(-np.pi, np.pi, 400)
    lam, J = brightness_and_jacobian(published, R, th, ph)
    np.testing.assert_allclose(lam, brightness(published, R, th, ph), rtol=1e-12, atol=1e-10)
    for err in _difference_errors(published, R, th, ph, J):
        # exact but where a difference straddles a model breakpoint (slopes jump there)
        assert np.median(err) < 1e-8
        assert np.mean(err < 1e-5) > 0.999


def test_jacobian_with_units_and_other_families():
    """Per-unit gains and sensor and emitter offsets, a complex-step family, and n = 8."""
    plat = Platform.regular(8)
    models = ModelSet(plat, SqrtCosine(1.0), CosinePower(0.9, 2.0), {255: Exponential(800.0, 6.0)},
                      sensor_gain=np.linspace(0.8, 1.2, 8), emitter_gain=np.linspace(1.1, 0.9, 8),
                      sensor_offset_rad=np.deg2rad(np.linspace(-3, 3, 8)),
                      emitter_offset_rad=np.deg2rad(np.linspace(4, -2, 8)))
    rng = np.random.default_rng(12)
    R, th, ph = rng.uniform(6, 25, 200), rng.uniform(-np.pi, np.pi, 200), rng.uniform(-np.pi, np.pi, 200)
    lam, J = brightness_and_jacobian(models, R, th, ph)
    np.testing.assert_allclose(lam, brightness(models, R, th, ph), rtol=1e-12, atol=1e-12)
    for err in _difference_errors(models, R, th, ph, J):
        assert np.mean(err < 1e-5) > 0.995


@pytest.mark.parametrize("model", [PaperSensor(), PaperEmitter(), PaperSensor(0.9, 1.3, 0.1),
                                   OffsetInverseSquare(), OffsetInverseSquare(1100.0, 4.0, 12.5),
                                   Cosine(0.8)])
def test_closed_form_slopes_match_complex_step(model):
    x = np.linspace(-3.0, 3.0, 2001) if model.kind == "angular" else np.linspace(4.5, 40.0, 2001)
    v, d = model.value_and_slope(x)
    v2, d2 = complex_step(model, x)
    np.testing.assert_allclose(v, v2, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(d, d2, rtol=1e-10, atol=1e-10)


def test_turns_are_emitter_permutations():
    """evaluate_turns (one evaluation, columns permuted) equals evaluating every heading
    phi + 2 pi k / n, with per-unit gains and sensor offsets; None off an even spacing."""
    for plat in (Platform.droplet(), Platform.regular(8)):
        n = plat.n
        rng = np.random.default_rng(13 + n)
        models = dataclasses.replace(ModelSet.published(), platform=plat,
                                     sensor_gain=rng.uniform(0.8, 1.2, n),
                                     emitter_gain=rng.uniform(0.8, 1.2, n),
                                     sensor_offset_rad=rng.normal(0, 0.05, n))
        fwd = PoseJacobian(models)
        R, th, ph = rng.uniform(8, 30, 50), rng.uniform(-np.pi, np.pi, 50), rng.uniform(-np.pi, np.pi, 50)
        turned = fwd.evaluate_turns(R, th, ph)
        assert turned.shape == (50, n, n * n)
        for k in range(n):
            np.testing.assert_allclose(turned[:, k], fwd.evaluate(R, th, ph + 2 * np.pi * k / n,
                                                                  jacobian=False), rtol=1e-9)
    uneven = Platform(3, 2.0, (0.0, 1.0, 2.5), 4.4)
    models = ModelSet(uneven, PaperSensor(), PaperEmitter(), {255: OffsetInverseSquare()})
    assert PoseJacobian(models).evaluate_turns(np.array([10.0]), np.zeros(1), np.zeros(1)) is None


def test_paused_stragglers_resume_exactly(published, monkeypatch):
    """Pausing the slow rows of a batch and finishing them together changes nothing: the same
    estimates, costs and iterations as letting every row run on."""
    rng = np.random.default_rng(25)
    R, th, ph = rng.uniform(7.5, 30, 600), rng.uniform(-np.pi, np.pi, 600), rng.uniform(-np.pi, np.pi, 600)
    L = np.maximum(brightness(published, R, th, ph) + rng.normal(0, SIGMA, (600, 6, 6)), 0)
    paused = ml.estimate(L, published, chunk=256)
    monkeypatch.setattr(ml, "PAUSE_AT", ml.MAX_ITERATIONS + 1)
    straight = ml.estimate(L, published, chunk=256)
    assert np.sum(paused.iterations > 12) > 20       # the pause was taken
    np.testing.assert_array_equal(paused.flag, straight.flag)
    np.testing.assert_array_equal(paused.iterations, straight.iterations)
    for a, b in ((paused.range_cm, straight.range_cm), (paused.bearing, straight.bearing),
                 (paused.heading, straight.heading), (paused.cost, straight.cost)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_chunk_size_does_not_change_estimates(published):
    rng = np.random.default_rng(26)
    R, th, ph = rng.uniform(8, 26, 300), rng.uniform(-np.pi, np.pi, 300), rng.uniform(-np.pi, np.pi, 300)
    L = np.maximum(brightness(published, R, th, ph) + rng.normal(0, SIGMA, (300, 6, 6)), 0)
    a, b = ml.estimate(L, published, chunk=64), ml.estimate(L, published, chunk=4096)
    np.testing.assert_array_equal(a.flag, b.flag)
    np.testing.assert_allclose(a.range_cm, b.range_cm, rtol=1e-12)
    np.testing.assert_allclose(a.cost, b.cost, rtol=1e-12)


# --- efficiency on paper-ideal matrices --------------------------------------------------------

@pytest.fixture(scope="module")
def monte_carlo(published):
    """Per range: truth, noisy matrices (Gaussian sigma = 2 added to brightness, then clipped at
    0 as readings are: the estimators flag negative entries), ML and paper estimates, bound."""
    rng = np.random.default_rng(2013)
    out = {}
    for r in RANGES:
        R, th, ph = _poses(rng, POSES, r)
        L = np.maximum(brightness(published, R, th, ph) + rng.normal(0.0, SIGMA, (POSES, 6, 6)), 0)
        out[r] = (R, th, ph, L, ml.estimate(L, published), paper.estimate(L, published),
                  bound(published, R, th, ph))
    return out


def _errors(est, R, th, ph):
    return (est.range_cm - R, wrap_angle(est.bearing - th), wrap_angle(est.heading - ph))


@pytest.mark.parametrize("r", RANGES)
def test_ml_reaches_the_bound(monte_carlo, r):
    """RMS error over 1000 seeded poses <= 1.10 x the RMS of the per-pose bounds (the square root
    of the mean bound squared), in range, bearing and heading."""
    R, th, ph, L, est, _, b = monte_carlo[r]
    assert np.all(est.flag == Flag.OK)
    for err, sd in zip(_errors(est, R, th, ph), (b.range_cm, b.bearing, b.heading)):
        assert _rms(err) <= 1.10 * _rms(sd)


@pytest.mark.parametrize("r", RANGES)
def test_ml_far_better_than_the_paper(monte_carlo, r):
    R, th, ph, L, est, pap, _ = monte_carlo[r]
    for e_ml, e_paper in zip(_errors(est, R, th, ph), _errors(pap, R, th, ph)):
        assert _rms(e_ml) < 0.85 * _rms(e_paper)
        if r <= 14:
            assert _rms(e_ml) < _rms(e_paper) / 3


def test_design_quick_check_at_13_cm(published):
    """The quick check: at 13 cm, paper ~5.7 deg RMS bearing, ML ~0.5 deg, the bound ~0.56 deg."""
    rng = np.random.default_rng(13)
    R, th, ph = _poses(rng, 400, 13.0)
    L = np.maximum(brightness(published, R, th, ph) + rng.normal(0.0, SIGMA, (400, 6, 6)), 0)
    ml_deg = np.rad2deg(_rms(wrap_angle(ml.estimate(L, published).bearing - th)))
    paper_deg = np.rad2deg(_rms(wrap_angle(paper.estimate(L, published).bearing - th)))
    bound_deg = np.rad2deg(_rms(bound(published, R, th, ph).bearing))
    assert 4.0 < paper_deg < 8.0
    assert 0.4 < bound_deg < 0.75
    assert 0.4 < ml_deg < 1.1 * bound_deg


@pytest.mark.parametrize("r", (8.0, 17.0, 26.0))
def test_ml_never_worse_than_its_start(monte_carlo, published, r):
    """The objective at the ML estimate is at most the objective at the paper's estimate."""
    R, th, ph, L, est, pap, _ = monte_carlo[r]
    c_ml = ml.cost(L, published, est.range_cm, est.bearing, est.heading)
    c_paper = ml.cost(L, published, pap.range_cm, pap.bearing, pap.heading)
    np.testing.assert_allclose(c_ml, est.cost, rtol=1e-9)
    assert np.all(c_ml <= c_paper * (1 + 1e-12))


# --- starts ------------------------------------------------------------------------------------

def test_rotations_recover_a_heading_one_emitter_off(published):
    """A start whose heading is half a turn (n/2 emitters) off often ends in a wrong minimum on
    its own; with the n rotations of it among the starts, ML finds the truth."""
    rng = np.random.default_rng(21)
    R, th, ph = _poses(rng, 200, 8.0)
    L = np.maximum(brightness(published, R, th, ph) + rng.normal(0, SIGMA, (200, 6, 6)), 0)
    L = np.maximum(L, 0.0)
    prob = ml_objective.Problem(PoseJacobian(published), published, L.reshape(200, 36),
                       ml_objective.censoring(L.reshape(200, 36), None, 0.0), 255,
                       published.platform.body_diameter_cm)
    off = np.stack([R, th, ph + np.pi], axis=-1)[:, None, :]
    alone, c_alone, _, _, _ = ml._multistart(prob, off, 2, ml.STARTS_CLOSE, 50, 1e-3)
    turns = np.repeat(off, 6, axis=1)
    turns[:, :, 2] += 2 * np.pi * np.arange(6) / 6
    rotated, c_rot, status, _, _ = ml._multistart(prob, turns, 2, ml.STARTS_CLOSE, 50, 1e-3)
    assert np.all(status == ml.CONVERGED)
    assert np.all(np.abs(wrap_angle(rotated[:, 2] - ph)) < 0.1)
    assert np.mean(np.abs(wrap_angle(alone[:, 2] - ph)) > 0.3) > 0.3
    assert np.all(c_rot <= c_alone + 1e-6)


def test_without_rotations_and_retry_still_converges(published):
    rng = np.random.default_rng(22)
    R, th, ph = _poses(rng, 300, 15.0)
    L = np.maximum(brightness(published, R, th, ph) + rng.normal(0, SIGMA, (300, 6, 6)), 0)
    a = ml.estimate(L, published)
    b = ml.estimate(L, published, rotations=False, retry=False)
    assert np.all(b.flag == Flag.OK)
    assert np.all(a.cost <= b.cost * (1 + 1e-12))


def test_batch_equals_one_at_a_time_and_shapes(published):
    rng = np.random.default_rng(23)
    R, th, ph = rng.uniform(8, 26, 6), rng.uniform(-np.pi, np.pi, 6), rng.uniform(-np.pi, np.pi, 6)
    L = np.maximum(brightness(published, R, th, ph) + rng.normal(0, SIGMA, (6, 6, 6)), 0)
    whole = ml.estimate(L.reshape(2, 3, 6, 6), published, chunk=4)
    assert whole.range_cm.shape == (2, 3) and whole.flag.shape == (2, 3)
    for k in range(6):
        one = ml.estimate(L[k], published)
        assert one.range_cm.shape == ()
        np.testing.assert_allclose(one.range_cm, whole.range_cm.reshape(-1)[k], rtol=1e-12)
        np.testing.assert_allclose(one.heading, whole.heading.reshape(-1)[k], rtol=1e-12, atol=1e-15)


def test_registered_with_the_common_signature(published):
    assert ESTIMATORS["ml"] is ml.estimate
    est = ESTIMATORS["ml"](brightness(published, 15.0, 0.3, -0.4), published, power=255)
    assert est.flag == Flag.OK
    assert abs(est.range_cm - 15.0) < 1e-4
    assert est.pair_sensor == -1 and est.pair_emitter == -1


def test_per_matrix_power(published):
    """Rows at the low-power byte use the near-range amplitude model."""
    rng = np.random.default_rng(24)
    R, th, ph = rng.uniform(9, 14, 40), rng.uniform(-np.pi, np.pi, 40), rng.uniform(-np.pi, np.pi, 40)
    power = np.where(np.arange(40) % 2 == 0, 250, 255)
    L = np.where(power[:, None, None] == 250, brightness(published, R, th, ph, 250),
                 brightness(published, R, th, ph, 255))
    est = ml.estimate(L, published, power=power)
    np.testing.assert_allclose(est.range_cm, R, atol=1e-4)


# --- other platforms and units -----------------------------------------------------------------

@pytest.mark.parametrize("n", [8, 12])
def test_other_platforms(published, n):
    models = dataclasses.replace(published, platform=Platform.regular(n))
    rng = np.random.default_rng(30 + n)
    R, th, ph = rng.uniform(8, 26, 150), rng.uniform(-np.pi, np.pi, 150), rng.uniform(-np.pi, np.pi, 150)
    exact = ml.estimate(brightness(models, R, th, ph), models)
    np.testing.assert_allclose(exact.range_cm, R, atol=1e-4)
    np.testing.assert_allclose(wrap_angle(exact.bearing - th), 0, atol=1e-4)
    np.testing.assert_allclose(wrap_angle(exact.heading - ph), 0, atol=1e-4)
    R, th, ph = _poses(rng, 400, 16.0)
    L = np.maximum(brightness(models, R, th, ph) + rng.normal(0, SIGMA, (400, n, n)), 0)
    est = ml.estimate(L, models)
    b = bound(models, R, th, ph)
    for err, sd in zip(_errors(est, R, th, ph), (b.range_cm, b.bearing, b.heading)):
        assert _rms(err) <= 1.2 * _rms(sd)


def test_per_unit_gains_and_offsets(published):
    models = dataclasses.replace(published, sensor_gain=np.array([0.8, 1.1, 1.0, 0.95, 1.2, 0.9]),
                                 emitter_gain=np.array([1.1, 0.9, 1.05, 1.0, 0.85, 1.15]),
                                 sensor_offset_rad=np.deg2rad([2.0, -3.0, 1.0, 0.0, -1.5, 2.5]))
    rng = np.random.default_rng(40)
    R, th, ph = rng.uniform(8, 26, 200), rng.uniform(-np.pi, np.pi, 200), rng.uniform(-np.pi, np.pi, 200)
    est = ml.estimate(brightness(models, R, th, ph), models)
    np.testing.assert_allclose(est.range_cm, R, atol=1e-4)
    np.testing.assert_allclose(wrap_angle(est.bearing - th), 0, atol=1e-4)
    # the same matrices under the nominal models are explained worse
    plain = ml.estimate(brightness(models, R, th, ph), published)
    assert np.median(plain.cost) > 100 * np.median(est.cost) + 1


def test_signal_dependent_noise(published):
    """With shot noise the weights follow the predicted intensity; still near the bound."""
    from analysis.models import Gaussian
    models = dataclasses.replace(published, noise=Gaussian(1.0, 0.5))
    rng = np.random.default_rng(41)
    R, th, ph = _poses(rng, 600, 14.0)
    lam = brightness(models, R, th, ph)
    L = np.maximum(lam + rng.normal(0, 1, lam.shape) * models.noise_sigma(lam), 0)
    est = ml.estimate(L, models)
    b = bound(models, R, th, ph)
    assert np.all(est.flag == Flag.OK)
    for err, sd in zip(_errors(est, R, th, ph), (b.range_cm, b.bearing, b.heading)):
        assert _rms(err) <= 1.2 * _rms(sd)


# --- a reported entry whose mean is not the noise-free intensity ---------------------------------

OFFSET, DECAY = 3.0, 20.0     # mean = lam + OFFSET exp(-lam / DECAY): more offset near zero


@dataclasses.dataclass(frozen=True)
class _OffsetEntries(ModelSet):
    """The published models with a reported entry offset from lam (as a max - min statistic is)
    and an sd that grows with it: mean = lam + 3 exp(-lam / 20), sd = sigma (1 + 0.1 sqrt(lam))."""

    def entry_moments(self, lam):
        lam = np.asarray(lam, dtype=float)
        bump = OFFSET * np.exp(-lam / DECAY)
        root = np.sqrt(np.maximum(lam, 0.0))
        sd = self.noise.sigma * (1 + 0.1 * root)
        with np.errstate(divide="ignore"):
            sd_slope = np.where(lam > 0, self.noise.sigma * 0.05 / np.where(lam > 0, root, 1.0), 0.0)
        return ModelSet.EntryMoments(lam + bump, 1 - bump / DECAY, sd, sd_slope)

    def noise_sigma(self, lam):
        return self.entry_moments(lam).sd


def _offset_models(published):
    return _OffsetEntries(**{f.name: getattr(published, f.name) for f in dataclasses.fields(published)})


def test_entry_moments_of_the_gaussian_entry(published):
    """The paper's entry: mean lam, slope 1, sd noise_sigma(lam), sd slope its derivative."""
    from analysis.models import Gaussian
    lam = np.array([[0.0, 0.5, 12.0], [80.0, 150.0, 999.0]])
    for noise in (Gaussian(2.0, 0.0), Gaussian(1.0, 0.5)):
        models = dataclasses.replace(published, noise=noise)
        m = models.entry_moments(lam)
        assert isinstance(m, ModelSet.EntryMoments)
        for x in m:
            assert np.shape(x) == lam.shape
        np.testing.assert_array_equal(m.mean, lam)
        np.testing.assert_array_equal(m.mean_slope, 1.0)
        np.testing.assert_array_equal(m.sd, models.noise_sigma(lam))
        h = 1e-6
        inner = lam > h
        fd = (models.noise_sigma(lam + h) - models.noise_sigma(lam - h)) / (2 * h)
        np.testing.assert_allclose(m.sd_slope[inner], fd[inner], rtol=1e-6, atol=1e-9)


def test_the_jacobian_chains_the_entry_mean(published):
    """With a mean other than lam, weigh's J = -de/dp matches central differences of the
    residuals (weights held), for exact and censored entries."""
    models = dataclasses.replace(_offset_models(published), adc_ceiling=150.0)
    rng = np.random.default_rng(44)
    R, th, ph = rng.uniform(8, 26, 50), rng.uniform(-np.pi, np.pi, 50), rng.uniform(-np.pi, np.pi, 50)
    L = np.clip(brightness(published, R, th, ph) + rng.normal(0, SIGMA, (50, 6, 6)), 0, 150).reshape(50, 36)
    prob = ml_objective.Problem(PoseJacobian(models), models, L, ml_objective.censoring(L, 150.0, 0.0), 255, 4.0)
    p = np.stack([R, th, ph], -1) + rng.normal(0, 0.05, (50, 3))
    lam, d = prob.predict(p)
    sigma = prob.sigma(lam)
    _, J, _ = prob.weigh(lam, d, sigma)
    h = 1e-6
    for k in range(3):
        step = np.zeros_like(p)
        step[:, k] = h
        fd = (prob.residuals(prob.predict(p - step)[0], sigma)
              - prob.residuals(prob.predict(p + step)[0], sigma)) / (2 * h)
        err = np.abs(fd - J[k]) / np.maximum(1.0, np.abs(J[k]))
        assert np.median(err) < 1e-6 and np.mean(err < 1e-4) > 0.99


def test_ml_fits_the_entry_mean_not_lam(published):
    """Entries whose mean is lam + an offset: ML with that entry model converges everywhere, is
    unbiased in range and its cost is chi-square-like (K - 3 = 33 dof); ML that takes the
    entry's mean to be lam explains them far worse."""
    models = _offset_models(published)
    rng = np.random.default_rng(45)
    R, th, ph = _poses(rng, 400, 26.0)
    lam = brightness(published, R, th, ph)
    mom = models.entry_moments(lam)
    L = np.maximum(mom.mean + rng.normal(0, 1, lam.shape) * mom.sd, 0)
    right = ml.estimate(L, models)
    wrong = ml.estimate(L, published)
    assert np.all(right.flag == Flag.OK)
    assert abs(np.mean(right.range_cm - R)) < 0.1
    assert 30 < np.median(right.cost) < 37
    ok = wrong.flag == Flag.OK
    assert np.median(wrong.cost[ok]) > 2.5 * np.median(right.cost)
    np.testing.assert_allclose(ml.cost(L, models, right.range_cm, right.bearing, right.heading),
                               right.cost, rtol=1e-9)


# --- censoring at the ADC ceiling --------------------------------------------------------------

@pytest.mark.parametrize("r", [10.0, 12.0])
def test_censored_entries_keep_ml_unbiased(published, r):
    """Data clipped at 199 counts: ML with the ceiling (Tobit terms) is unbiased in range;
    treating the clipped values as exact is biased by centimetres."""
    ceiling = 199.0
    censored = dataclasses.replace(published, adc_ceiling=ceiling)
    rng = np.random.default_rng(50 + int(r))
    R, th, ph = _poses(rng, 500, r)
    L = np.clip(brightness(published, R, th, ph) + rng.normal(0, SIGMA, (500, 6, 6)), 0, ceiling)
    assert np.mean(np.any(L >= ceiling, axis=(1, 2))) > 0.9
    tobit = ml.estimate(L, censored)
    exact = ml.estimate(L, published)
    assert np.all(tobit.flag == Flag.OK)
    assert abs(np.mean(tobit.range_cm - R)) < 0.15
    assert abs(np.median(tobit.range_cm - R)) < 0.02
    assert np.mean(exact.range_cm - R) > 1.0
    assert _rms(tobit.range_cm - R) < 0.5 * _rms(exact.range_cm - R)


def test_fully_saturated_is_flagged(published):
    censored = dataclasses.replace(published, adc_ceiling=199.0)
    est = ml.estimate(np.full((6, 6), 199.0), censored)
    assert est.flag == Flag.SATURATED and np.isnan(est.range_cm)


# --- degenerate input --------------------------------------------------------------------------

def test_degenerate_matrices_are_flagged_not_raised(published):
    good = brightness(published, 15.0, 0.2, 0.1)
    nan = good.copy()
    nan[2, 3] = np.nan
    neg = good.copy()
    neg[0, 0] = -3.0
    zero = good.copy()
    zero[5, 5] = 0.0                # a reading at the floor: censored, not a fault
    inf = good.copy()
    inf[1, 1] = np.inf
    L = np.stack([good, nan, neg, np.zeros((6, 6)), zero, inf])
    est = ml.estimate(L, published)
    assert est.flag.tolist() == [Flag.OK, Flag.NOT_FINITE, Flag.NEGATIVE, Flag.NO_SIGNAL, Flag.OK, Flag.NOT_FINITE]
    assert np.all(np.isnan(est.range_cm[1:4])) and np.isnan(est.cost[1])
    assert np.all(est.pair_sensor == -1)


def test_no_convergence_is_flagged(published):
    rng = np.random.default_rng(60)
    R, th, ph = _poses(rng, 50, 9.0)
    L = np.maximum(brightness(published, R, th, ph) + rng.normal(0, SIGMA, (50, 6, 6)), 0)
    est = ml.estimate(L, published, max_iterations=1)
    assert np.any(est.flag == Flag.NO_CONVERGENCE)
    assert np.all(np.isnan(est.range_cm[est.flag == Flag.NO_CONVERGENCE]))


def test_empty_batch_and_bad_shape(published):
    est = ml.estimate(np.zeros((0, 6, 6)), published)
    assert est.range_cm.shape == (0,)
    from analysis.errors import InputError
    with pytest.raises(InputError):
        ml.estimate(np.zeros((5, 5)), published)


# --- the CLI -----------------------------------------------------------------------------------

def test_cli_ml_with_crlb(tmp_path, published, capsys):
    rng = np.random.default_rng(70)
    R, th, ph = np.array([10.0, 15.0, 22.0]), np.array([0.1, 1.0, -2.0]), np.array([0.3, -1.0, 2.5])
    L = np.maximum(brightness(published, R, th, ph) + rng.normal(0, SIGMA, (3, 6, 6)), 0)
    L = np.concatenate([L, np.zeros((1, 6, 6))])
    df = frame_from_matrices(L)
    df["label"] = ["a", "b", "c", "d"]
    src = tmp_path / "in.csv"
    write_table(df, src)
    dst = tmp_path / "out.csv"
    assert main(["estimate", str(src), "--method", "ml", "--crlb", "-o", str(dst),
                 "--adc-ceiling", "1e6"]) == 0          # the forward model's unclipped intensities
    out = pd.read_csv(dst)
    assert out["label"].tolist() == ["a", "b", "c", "d"]
    assert out["est_flag"].tolist() == ["ok", "ok", "ok", "no_signal"]
    b = bound(published, R, th, ph)
    for k in range(3):
        assert abs(out["est_range_cm"][k] - R[k]) < 6 * b.range_cm[k] + 1e-3
        assert abs(wrap_angle(np.deg2rad(out["est_bearing_deg"][k]) - th[k])) < 6 * b.bearing[k]
    for col in ("crlb_range_cm", "crlb_bearing_deg", "crlb_heading_deg"):
        assert np.all(np.isfinite(out[col][:3])) and np.all(out[col][:3] > 0)
        assert np.isnan(out[col][3])
    np.testing.assert_allclose(out["crlb_bearing_deg"][:3],
                               np.rad2deg(bound(published, out["est_range_cm"][:3],
                                                np.deg2rad(out["est_bearing_deg"][:3]),
                                                np.deg2rad(out["est_heading_deg"][:3])).bearing),
                               rtol=1e-9)
    # without --crlb there are no bound columns; a bad models file is a one-line error
    assert main(["estimate", str(src), "--method", "ml"]) == 0
    assert "crlb_range_cm" not in capsys.readouterr().out.splitlines()[0]
    bad = tmp_path / "models.json"
    bad.write_text("{not json")
    assert main(["estimate", str(src), "--method", "ml", "--models", str(bad)]) == 2
    assert "droplet-rig: error:" in capsys.readouterr().err


def test_the_retry_adapts_to_noise_the_model_understates():
    # costs of fits whose noise is twice what the model says (every chi-square x4), plus a
    # few wrong basins: only those are refitted, not the whole batch
    from analysis.estimators.ml import _retry_threshold

    def picked(c):
        return np.flatnonzero(c > _retry_threshold(c, K))
    rng = np.random.default_rng(21)
    K = 36
    c = 4.0 * rng.chisquare(K - 3, 2000)
    c[[5, 50, 500]] = 40.0 * (K - 3)
    assert {5, 50, 500} <= set(picked(c).tolist())
    assert picked(c).size < 20
    # a well-modelled batch keeps the plain chi-square test (about 0.1 % picked)
    c = rng.chisquare(K - 3, 20000)
    assert 0 < picked(c).size < 60
    # a small batch is judged by the chi-square alone: inflated costs are all retried
    assert picked(4.0 * rng.chisquare(K - 3, 10) + 200).size == 10


def test_a_wrong_basin_the_paper_start_cannot_leave_is_found_from_far_ranges():
    """At close range the paper's estimate (and every factor of it the first retry tries) can
    sit near contact while the truth is twice as far: the fit's cost is thousands of times
    what the noise explains there. The second retry starts from ranges across the sensing
    range and finds the true basin. (A table world of the parts' datasheets, 10 cm.)"""
    from pathlib import Path
    from firmware_sim.world import load_world
    from lab.worlds import readings, world_models
    world = load_world(Path(__file__).parents[3] / "data" / "worlds" / "droplet-datasheet.toml")
    truth = world_models(world)
    n = 300
    rng = np.random.default_rng([5, 100])
    R = np.full(n, 10.0)
    th, ph = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    L, _ = readings(world, R, th, ph, rng)
    rows = [123, 237]                # near contact before: 4.4 and 4.6 cm for 10 cm
    e = ml.estimate(L[rows], truth)
    np.testing.assert_allclose(e.range_cm, 10.0, atol=0.6)
    assert np.all(ml.cost(L[rows], truth, e.range_cm, e.bearing, e.heading)
                  <= ml.cost(L[rows], truth, R[rows], th[rows], ph[rows]) + 1e-6)


def test_wrong_basins_both_range_retries_miss_are_found_with_headings_all_round(monkeypatch):
    """Where the paper's heading is far off (robots with wide patterns), neither retry's
    +-30 deg about it reaches the true basin: fits at 4.4-5.2 cm for 10 and 12 cm, costs
    40,000-69,000 against 30-50 at the truth. The third retry's headings go all round."""
    from pathlib import Path
    from firmware_sim.world import load_world
    from lab.worlds import readings, world_models
    world = load_world(Path(__file__).parents[3] / "data" / "worlds" / "droplet-datasheet.toml")
    truth = world_models(world)
    cases = []
    for R0, rows in ((10.0, [226, 305, 1690]), (12.0, [119])):
        rng = np.random.default_rng([11, int(R0)])
        th, ph = rng.uniform(-np.pi, np.pi, 2000), rng.uniform(-np.pi, np.pi, 2000)
        L, _ = readings(world, np.full(2000, R0), th, ph, rng)
        cases.append((R0, L[rows], th[rows], ph[rows]))

    def errors():
        out = []
        for R0, L, th, ph in cases:
            e = ml.estimate(L, truth)
            cost = ml.cost(L, truth, e.range_cm, e.bearing, e.heading)
            at_truth = ml.cost(L, truth, np.full(len(L), R0), th, ph)
            out.append((np.abs(e.range_cm - R0), cost - at_truth))
        return np.concatenate([a for a, _ in out]), np.concatenate([b for _, b in out])

    err, excess = errors()
    assert np.all(err < 0.6) and np.all(excess <= 1e-6)
    monkeypatch.setattr(ml, "RETRY_TURN_GRID", ml.RETRY_FAR_GRID)     # no third retry
    err, excess = errors()
    assert np.sum(err > 2.0) >= 3 and excess.max() > 1e4


def test_background_only_matrices_are_flagged_no_signal_and_weak_real_ones_are_not():
    """A background-only matrix (TX never lit; the firmware prints it when noise alone reaches
    its not-heard threshold) is explained no better by any pose than by lambda = 0: the
    likelihood-ratio test flags it no_signal. Real matrices at the far end of the rig's range
    (26-32 cm), weaker than any the paper's sweeps take, keep their pose."""
    from benchmarks.observation import readings, world_models
    from firmware_sim.sensing import measure_matrix
    from firmware_sim.world import load_world

    world = load_world()
    models = world_models(world)
    rng = np.random.default_rng(44)
    background = np.stack([measure_matrix(world, rng, None)[0] for _ in range(400)]).astype(float)
    assert background.max() >= 7           # some would pass the firmware's not-heard check
    est = ml.estimate(background, models)
    assert np.all(est.flag != Flag.OK), np.unique(est.flag, return_counts=True)
    assert np.mean(est.flag == Flag.NO_SIGNAL) > 0.95
    R = np.repeat([26.0, 32.0], 100)
    th, ph = rng.uniform(-np.pi, np.pi, R.size), rng.uniform(-np.pi, np.pi, R.size)
    L, _ = readings(world, R, th, ph, rng)
    real = ml.estimate(L, models)
    assert np.sum(real.flag == Flag.NO_SIGNAL) <= 2
    ok = real.flag == Flag.OK
    assert np.sqrt(np.mean((real.range_cm[ok] - R[ok]) ** 2)) < 1.0
    # the threshold: 2 x the log-likelihood ratio at chi-square (3 dof) p = 1e-6
    assert ml.NO_SIGNAL_CHI2 == pytest.approx(30.66, abs=0.01)


def test_a_lone_background_entry_is_judged_by_the_exact_distribution(monkeypatch):
    """A background-only matrix (the default world's validation sweep, seed 7) whose one entry
    of 8 is 5.6 sds above zero intensity's mean under the normal of the statistic's moments, far
    less improbable under the statistic's own distribution: no signal by the exact ratio, a
    pose at 47 cm by the normal one."""
    from benchmarks.observation import world_models
    from firmware_sim.world import load_world

    models = world_models(load_world())
    L = np.array([[3, 3, 3, 3, 2, 2], [3, 2, 4, 2, 4, 4], [4, 4, 2, 3, 3, 4],
                  [8, 3, 4, 3, 3, 5], [2, 5, 4, 4, 3, 3], [3, 3, 3, 4, 2, 3]], float)
    assert ml.estimate(L[None], models).flag.tolist() == [Flag.NO_SIGNAL]
    monkeypatch.setattr(ml, "NO_SIGNAL_EXACT_BELOW", 0.0)
    assert ml.estimate(L[None], models).flag.tolist() == [Flag.OK]



def test_head_on_wrong_basins_near_contact_are_retried(monkeypatch):
    """At the range sweep's head-on poses (theta 0, phi 180 deg, low power) a second basin lies
    near contact, at a rotated heading, and a short start leads into it: the paper's, when the
    per-unit gains are divided out of the readings' background too and each unit's skew turns
    its direction (as before ``paper._calibrated`` and ``paper.ring_rotation``; the paper's
    start no longer goes there). Fits nearer than
    RETRY_NEAR_DIAMETERS are retried from the grid (whose ranges reach 1.6x the paper's): fewer
    fits end above the truth's cost by more than chance allows."""
    from analysis.estimators import paper
    from benchmarks.observation import readings, world_models
    from firmware_sim.world import load_world

    def short(L, models):          # the gains divided out of the whole reading
        return L / np.asarray(models.sensor_gain)[:, None] / np.asarray(models.emitter_gain)[None, :]
    monkeypatch.setattr(paper, "_calibrated", short)
    monkeypatch.setattr(paper, "ring_rotation", lambda offsets: offsets)
    world = load_world()
    models = world_models(world)
    rng = np.random.default_rng(67)
    R = np.repeat([8.4, 9.6, 10.2], 1500)
    th, ph = np.zeros(R.size), np.full(R.size, np.pi)
    L, _ = readings(world, R, th, ph, rng, power=250)
    truth_cost = ml.cost(L, models, R, th, ph, 250)

    def wrong_basins():
        e = ml.estimate(L, models, 250)
        return int(np.sum((np.abs(e.range_cm - R) > 1.0) & (e.cost > truth_cost + 9.0)))

    now = wrong_basins()
    monkeypatch.setattr(ml, "RETRY_NEAR_DIAMETERS", 0.0)
    monkeypatch.setattr(ml, "RETRY_GRID", ml.RETRY_GRID[ml.RETRY_GRID[:, 0] < 1.5])
    assert now <= 1 < wrong_basins()
