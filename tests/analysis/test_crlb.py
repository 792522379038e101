"""The Cramer-Rao bound: against a direct computation, shapes, scaling, singular information,
the censored normal's information."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from analysis.crlb import CRLB, bound, bound_from_information, entry_information, fisher_information
from analysis.forward import brightness
from analysis.models import Gaussian, InverseSquare, ModelSet


@pytest.fixture(scope="module")
def published():
    return ModelSet.published()


def _direct_information(models, R, theta, phi, h=1e-6):
    """J^T W J with J from central differences of analysis.forward.brightness and the Gaussian
    entry's information w = (1 + 2 (d sigma / d lambda)^2) / sigma^2 (sigma's slope by differences)."""
    p = np.array([R, theta, phi], dtype=float)
    cols = []
    for k in range(3):
        up, down = p.copy(), p.copy()
        up[k] += h
        down[k] -= h
        cols.append(((brightness(models, *up) - brightness(models, *down)) / (2 * h)).reshape(-1))
    J = np.stack(cols, axis=-1)
    lam = brightness(models, *p).reshape(-1)
    sigma = models.noise_sigma(lam)
    slope = (models.noise_sigma(lam + 1e-4) - models.noise_sigma(np.maximum(lam - 1e-4, 0))) / (
        lam + 1e-4 - np.maximum(lam - 1e-4, 0))
    w = (1 + 2 * slope ** 2) / sigma ** 2
    return J.T @ (J * w[:, None])


@pytest.mark.parametrize("pose", [(9.0, 0.3, -1.0), (13.0, -2.0, 2.5), (25.0, 1.2, 0.1)])
def test_information_against_direct_computation(published, pose):
    F = fisher_information(published, *pose)
    np.testing.assert_allclose(F, _direct_information(published, *pose), rtol=1e-5)
    b = bound(published, *pose)
    np.testing.assert_allclose([b.range_cm, b.bearing, b.heading],
                               np.sqrt(np.diag(np.linalg.inv(F))), rtol=1e-9)


def test_shot_noise_weights_at_the_prediction(published):
    models = dataclasses.replace(published, noise=Gaussian(1.5, 0.4))
    pose = (12.0, 0.7, -0.2)
    np.testing.assert_allclose(fisher_information(models, *pose), _direct_information(models, *pose),
                               rtol=1e-5)


def test_vectorised_over_poses_and_power(published):
    rng = np.random.default_rng(3)
    R = rng.uniform(8, 26, (3, 4))
    th, ph = rng.uniform(-np.pi, np.pi, (3, 4)), rng.uniform(-np.pi, np.pi, 4)
    b = bound(published, R, th, ph)
    assert b.range_cm.shape == b.bearing.shape == b.heading.shape == (3, 4)
    for i in (0, 2):
        for j in (1, 3):
            one = bound(published, R[i, j], th[i, j], ph[j])
            assert one.bearing.shape == ()
            np.testing.assert_allclose(one.bearing, b.bearing[i, j], rtol=1e-12)
    low = bound(published, R, th, ph, power=np.full((3, 4), 250))
    assert not np.allclose(low.range_cm, b.range_cm)
    np.testing.assert_allclose(bound(published, R[0, 0], th[0, 0], ph[0], power=250).range_cm,
                               low.range_cm[0, 0], rtol=1e-12)


def test_bound_scales_with_sigma_and_grows_with_range(published):
    pose = (np.array([10.0, 15.0, 20.0, 25.0]), 0.4, -0.3)
    b2 = bound(published, *pose)
    b4 = bound(dataclasses.replace(published, noise=Gaussian(4.0)), *pose)
    for a, b in zip((b2.range_cm, b2.bearing, b2.heading), (b4.range_cm, b4.bearing, b4.heading)):
        np.testing.assert_allclose(b, 2 * a, rtol=1e-12)
        assert np.all(np.diff(a) > 0)


def test_singular_information_gives_inf_not_an_exception():
    b = bound_from_information(np.diag([4.0, 1.0, 0.0]))
    assert (b.range_cm, b.bearing) == (0.5, 1.0) and b.heading == np.inf
    # theta and phi seen only through their sum: R is still bounded, the angles are not
    F = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0], [0.0, 1.0, 1.0]])
    b = bound_from_information(F)
    assert b.range_cm == pytest.approx(1.0) and np.isinf(b.bearing) and np.isinf(b.heading)
    b = bound_from_information(np.stack([np.zeros((3, 3)), np.eye(3), np.full((3, 3), np.nan)]))
    assert np.all(np.isinf([b.range_cm[0], b.bearing[0], b.heading[0]]))
    np.testing.assert_allclose([b.range_cm[1], b.bearing[1], b.heading[1]], 1.0)
    assert np.all(np.isnan([b.range_cm[2], b.bearing[2], b.heading[2]]))


def test_no_light_means_no_bound(published):
    dark = dataclasses.replace(published, amplitude_models={255: InverseSquare(0.0)})
    b = bound(dark, np.array([10.0, 20.0]), 0.0, 0.0)
    assert isinstance(b, CRLB)
    assert np.all(np.isinf(b.range_cm)) and np.all(np.isinf(b.bearing)) and np.all(np.isinf(b.heading))


def test_censored_entry_information_matches_quadrature():
    """The censored normal's information about its mean: the variance of the score."""
    sigma, c = 2.0, 199.0
    for lam in (190.0, 197.0, 199.0, 201.0, 205.0):
        x = np.linspace(lam - 12 * sigma, c, 200001)
        pdf = np.exp(-0.5 * ((x - lam) / sigma) ** 2) / (sigma * np.sqrt(2 * np.pi))
        score = (x - lam) / sigma ** 2
        y = pdf * score ** 2
        inside = np.sum((y[1:] + y[:-1]) / 2 * np.diff(x))
        from scipy.special import ndtr
        z = (c - lam) / sigma
        tail = 1 - ndtr(z)
        score_c = np.exp(-0.5 * z * z) / (np.sqrt(2 * np.pi) * sigma * tail)
        expected = inside + tail * score_c ** 2
        np.testing.assert_allclose(entry_information(lam, sigma, c), expected, rtol=1e-6)
    assert entry_information(50.0, 2.0, 199.0) == pytest.approx(0.25)
    assert entry_information(400.0, 2.0, 199.0) == pytest.approx(0.0, abs=1e-12)
    assert entry_information(50.0, 2.0) == pytest.approx(0.25)


def test_ceiling_loosens_the_bound_at_near_range(published):
    censored = dataclasses.replace(published, adc_ceiling=199.0)
    R = np.array([9.0, 12.0, 30.0])
    plain, clipped = bound(published, R, 0.2, 0.1), bound(censored, R, 0.2, 0.1)
    assert np.all(clipped.range_cm[:2] > 2 * plain.range_cm[:2])
    assert clipped.range_cm[2] == pytest.approx(plain.range_cm[2], rel=1e-9)
    np.testing.assert_allclose(bound(censored, R, 0.2, 0.1, censored=False).range_cm, plain.range_cm)


def test_design_quick_check_bound_at_13_cm(published):
    rng = np.random.default_rng(7)
    th, ph = rng.uniform(-np.pi, np.pi, 2000), rng.uniform(-np.pi, np.pi, 2000)
    rms_deg = np.rad2deg(np.sqrt(np.mean(bound(published, 13.0, th, ph).bearing ** 2)))
    assert 0.45 < rms_deg < 0.7


def test_firmware_statistic_information_is_the_exact_pmf_information(published):
    """Under the firmware statistic each entry's weight is its discrete distribution's Fisher
    information, the ADC's clipping included (so the models' adc_ceiling is not applied again)."""
    from analysis.observation import FirmwareStatistic

    fw = FirmwareStatistic(sigma=1.5, ambient=20.0)
    models = dataclasses.replace(published, noise=fw, adc_ceiling=179.0)
    pose = (10.5, 0.4, 2.9)                       # near range: some entries clip at the ceiling
    lam = brightness(models, *pose).reshape(-1)
    assert lam.max() > 180
    p, dp = fw.pmf(lam), fw.pmf_slope(lam)
    keep = p > 1e-12
    w = np.sum(np.where(keep, dp ** 2 / np.where(keep, p, 1.0), 0.0), axis=-1)
    gauss = _direct_information(dataclasses.replace(published, noise=Gaussian(1.0)), *pose)
    F = fisher_information(models, *pose)
    # J^T diag(w) J, J recovered from the unit-sigma Gaussian information's construction
    h = 1e-6
    cols = []
    for k in range(3):
        up, down = np.array(pose, float), np.array(pose, float)
        up[k] += h
        down[k] -= h
        cols.append(((brightness(models, *up) - brightness(models, *down)) / (2 * h)).reshape(-1))
    J = np.stack(cols, axis=-1)
    np.testing.assert_allclose(F, J.T @ (J * w[:, None]), rtol=2e-2)
    np.testing.assert_allclose(gauss, J.T @ J, rtol=1e-5)
    # the saturated entries carry (almost) nothing, unlike an uncensored normal of the same sd
    sd_only = dataclasses.replace(published, noise=Gaussian(float(fw.sd(60.0))), adc_ceiling=None)
    assert bound(models, *pose).range_cm > 1.2 * bound(sd_only, *pose).range_cm


class _DoubledEntries(ModelSet):
    """An entry whose mean grows twice as fast as lambda (same sd): four times the information."""

    def entry_moments(self, lam):
        lam = np.asarray(lam, dtype=float)
        sd = np.full_like(lam, 2.0)
        return ModelSet.EntryMoments(2 * lam, np.full_like(lam, 2.0), sd, np.zeros_like(lam))


def test_the_bound_asks_the_models_for_the_entry_moments(published):
    doubled = _DoubledEntries(**{f.name: getattr(published, f.name)
                                 for f in dataclasses.fields(published)})
    pose = (15.0, 0.3, -2.0)
    np.testing.assert_allclose(fisher_information(doubled, *pose), 4 * fisher_information(published, *pose),
                               rtol=1e-12)
    np.testing.assert_allclose(bound(doubled, *pose).range_cm, 0.5 * bound(published, *pose).range_cm)
