"""The observation model against the emulator's own pipeline, and its pieces.

``analysis.observation`` is derived from the firmware facts, not from ``firmware_sim``; here (and
only here) the emulator's pipeline (``firmware_sim.sensing.measure_matrix``) is run to check it:
mean and sd within 2 % at several intensities (near zero and near the ceiling included), conversion
sigmas, ambient levels and ceilings; the exact pmf against the sampled one; slopes against finite
differences; the models file round trip.
"""

import json

import numpy as np
import pytest

from analysis.errors import InputError
from analysis.models import ModelSet
from analysis.observation import (FirmwareStatistic, Gaussian, observation_from_dict)
from calibration import load_models, save_models
from firmware_sim.sensing import measure_matrix
from firmware_sim.world import load_world

# (conversion sigma, ambient, ADC offset, ceiling); the floor is max(0, offset - 128)
WORLDS = [(1.5, 20.0, 72, 199), (0.7, 9.3, 72, 199), (2.6, 41.55, 60, 187), (1.1, 15.2, 140, 240),
          (2.0, 120.4, 72, 199)]


def _samples(world, lams, draws, seed):
    """Entries of the emulator's pipeline, (draws, len(lams) * k): each lam fills k cells."""
    n = world.platform.n
    reps = n * n // len(lams)
    truth = np.repeat(np.asarray(lams, float), reps).reshape(n, n)
    rng = np.random.default_rng(seed)
    out = np.empty((draws, n * n))
    for t in range(draws):
        out[t] = measure_matrix(world, rng, truth)[0].ravel()
    return out.reshape(draws, len(lams), reps).transpose(1, 0, 2).reshape(len(lams), -1)


def _model_of(world):
    return FirmwareStatistic(sigma=world.noise.sigma, ambient=world.adc.ambient,
                             ceiling=world.adc.ceiling, floor=world.adc.floor)


@pytest.mark.parametrize("sigma,ambient,offset,ceiling", WORLDS)
def test_mean_sd_and_pmf_match_the_emulated_pipeline(sigma, ambient, offset, ceiling):
    world = load_world().with_overrides({"noise.sigma": sigma, "adc.ambient": ambient,
                                         "adc.offset": offset, "adc.ceiling": ceiling})
    model = _model_of(world)
    assert model.floor == max(0, offset - 128)
    top = world.adc.ceiling - ambient
    lams = np.array([0.0, 0.4, 1.5, 6.0, 37.2, top - 2.0, top - 0.4, top + 0.6, top + 30.0])
    x = _samples(world, lams, 5000, seed=int(10 * sigma))          # 20,000 entries a lam
    m = model.moments(lams)
    mc_mean, mc_sd = x.mean(axis=1), x.std(axis=1)
    np.testing.assert_allclose(m.mean, mc_mean, rtol=0.02)
    np.testing.assert_allclose(m.sd, mc_sd, rtol=0.02)
    # sharper: the bias over lam to a few standard errors of the sampled mean
    se = mc_sd / np.sqrt(x.shape[1])
    assert np.all(np.abs(m.mean - mc_mean) < 5 * se + 1e-9), (m.mean - mc_mean) / se
    # the whole distribution: total variation between the exact and the sampled pmf
    p = model.pmf(lams)
    for k in range(lams.size):
        freq = np.bincount(x[k].astype(int), minlength=model.n_values) / x.shape[1]
        assert 0.5 * np.abs(freq - p[k]).sum() < 0.02


def test_default_statistic_has_the_issue_bias_and_its_own_spread():
    """About 2-3 counts added to every entry, more near zero; sd not the conversion's sigma."""
    m = FirmwareStatistic()
    mo = m.moments(np.array([0.0, 50.0]))
    assert 2.5 < mo.mean[0] < 3.5 and 1.8 < mo.mean[1] - 50.0 < 2.3
    assert abs(mo.sd[1] - 1.5) > 0.3


@pytest.mark.parametrize("model", [FirmwareStatistic(), FirmwareStatistic(sigma=0.4, ambient=12.3),
                                   FirmwareStatistic(sigma=3.0, ambient=60.0, ceiling=187,
                                                     conversions=5, pre=1, on=4, post=3)])
def test_pmf_sums_to_one_and_cdf_ends_at_one(model):
    lam = np.array([0.0, 0.13, 3.7, 80.0, model.ceiling - model.ambient - 0.3, 400.0])
    p = model.pmf(lam)
    assert p.shape == (lam.size, model.ceiling - model.floor + 1)
    assert np.all(p >= 0)
    np.testing.assert_allclose(p.sum(axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(model.cdf(lam)[:, -1], 1.0, atol=1e-12)
    np.testing.assert_allclose(model.pmf_slope(lam).sum(axis=-1), 0.0, atol=1e-10)


@pytest.mark.parametrize("model,slope_tol", [(FirmwareStatistic(), 1e-3),
                                             (FirmwareStatistic(sigma=0.6, ambient=30.4), 1e-2)])
def test_tabulated_moments_match_the_exact_ones_between_the_nodes(model, slope_tol):
    """Cubic Hermite between exact nodes: values to 1e-3 counts, slopes to ``slope_tol`` (a
    small sigma leaves sharp rounding ripples in lam)."""
    lam = np.random.default_rng(3).uniform(0.0, model.saturation + 5.0, 300)
    tab, ex = model.moments(lam), model.exact_moments(lam)
    for name, a, b in zip(tab._fields, tab, ex):
        np.testing.assert_allclose(a, b, atol=slope_tol if "slope" in name else 1e-3, err_msg=name)


@pytest.mark.parametrize("model", [FirmwareStatistic(), FirmwareStatistic(sigma=0.8, ambient=5.5),
                                   Gaussian(2.0, 0.3)])
def test_slopes_are_the_derivatives(model):
    lam = np.concatenate([np.linspace(0.2, 190.0, 200), [0.9, 2.0, 177.7, 178.6]])
    h = 1e-5
    lo, hi, mid = model.moments(lam - h), model.moments(lam + h), model.moments(lam)
    np.testing.assert_allclose(mid.mean_slope, (hi.mean - lo.mean) / (2 * h), atol=1e-5)
    np.testing.assert_allclose(mid.sd_slope, (hi.sd - lo.sd) / (2 * h), atol=1e-5)
    np.testing.assert_array_equal(model.mean(lam), mid.mean)       # the one-quantity paths
    np.testing.assert_array_equal(model.sd(lam), mid.sd)
    if isinstance(model, FirmwareStatistic):       # the exact pmf's slope, too
        p_lo, p_hi = model.pmf(lam[:20] - h), model.pmf(lam[:20] + h)
        np.testing.assert_allclose(model.pmf_slope(lam[:20]), (p_hi - p_lo) / (2 * h), atol=1e-6)


def test_fisher_information_is_the_variance_of_the_score():
    m = FirmwareStatistic()
    lam = np.array([0.5, 2.0, 60.0, 178.5, 178.4])          # grid nodes, and one between
    p, dp = m.pmf(lam), m.pmf_slope(lam)
    keep = p > 1e-12
    score = np.where(keep, dp / np.where(keep, p, 1), 0)
    exact = np.sum(p * score ** 2, axis=-1)
    np.testing.assert_allclose(m.information(lam[:4]), exact[:4], rtol=1e-6)
    np.testing.assert_allclose(m.information(lam[4]), exact[4], rtol=0.02)
    mo = m.moments(lam)
    # at least the information of the mean alone (Cramer-Rao for one entry)
    assert np.all(m.information(lam) >= 0.999 * mo.mean_slope ** 2 / mo.sd ** 2)


def test_below_zero_and_beyond_saturation_are_flat():
    m = FirmwareStatistic()
    mo = m.moments(np.array([-5.0, 0.0, m.saturation + 1.0, 1e4]))
    assert mo.mean[0] == mo.mean[1] and mo.mean[2] == mo.mean[3]
    assert mo.mean_slope[0] == 0 and mo.mean_slope[3] == 0 and mo.sd_slope[3] == 0
    assert m.information(1e4) == 0


def test_order_of_the_readings_does_not_matter_only_their_counts():
    a = FirmwareStatistic(baseline=1, pre=2, post=2)
    b = FirmwareStatistic(baseline=0, pre=5, post=0)
    np.testing.assert_allclose(a.pmf(np.array([4.0])), b.pmf(np.array([4.0])), atol=1e-15)
    c = FirmwareStatistic(pre=3, post=1, on=2)
    assert not np.allclose(a.pmf(np.array([4.0])), c.pmf(np.array([4.0])))


def test_a_truncating_adc_is_a_rounding_one_half_a_count_lower():
    """floor(x) = round(x - 1/2): the same entries as a rounding ADC at ambient - 1/2."""
    lam = np.array([0.0, 0.7, 3.0, 90.0, 178.8])
    trunc = FirmwareStatistic(ambient=20.3, rounding="truncate")
    np.testing.assert_allclose(trunc.pmf(lam), FirmwareStatistic(ambient=19.8).pmf(lam), atol=1e-15)
    # and it is not the rounding ADC at the same ambient (the fractional level matters at small
    # sigma, the saturation point always)
    assert not np.allclose(trunc.moments(lam).mean, FirmwareStatistic(ambient=20.3, sigma=1.5).moments(lam).mean,
                           atol=1e-3)
    assert trunc.saturation == pytest.approx(FirmwareStatistic(ambient=19.8).saturation)
    assert observation_from_dict(trunc.to_dict()) == trunc


def test_gaussian_member_is_the_old_noise_model():
    g = Gaussian(2.0, 0.5)
    lam = np.array([0.0, 8.0, 100.0])
    mo = g.moments(lam)
    np.testing.assert_allclose(mo.mean, lam)
    np.testing.assert_allclose(mo.mean_slope, 1.0)
    np.testing.assert_allclose(mo.sd, np.sqrt(4 + 0.5 * lam))
    assert g(8.0) == pytest.approx(np.sqrt(8.0))


@pytest.mark.parametrize("d,key", [
    ({"model": "firmware-statistic", "sigma": -1}, "sigma"),
    ({"model": "firmware-statistic", "sigma": "x"}, "sigma"),
    ({"model": "firmware-statistic", "ambient": 250}, "ambient"),
    ({"model": "firmware-statistic", "ceiling": 199.5}, "ceiling"),
    ({"model": "firmware-statistic", "floor": 300}, "floor"),
    ({"model": "firmware-statistic", "conversions": 4}, "conversions"),
    ({"model": "firmware-statistic", "on": 0}, "on"),
    ({"model": "firmware-statistic", "baseline": 0, "pre": 0, "post": 0}, "baseline"),
    ({"model": "firmware-statistic", "gain": 2}, "gain"),
    ({"model": "firmware-statistic", "rounding": "up"}, "rounding"),
    ({"model": "firmware-statistic", "rounding": ["nearest"]}, "rounding"),
    ({"model": "gaussian", "sigma": 0}, "sigma"),
    ({"model": "gaussian", "shot": float("nan")}, "shot"),
    ({"model": "poisson"}, "model"),
    ("gaussian", "table"),
])
def test_bad_parameters_are_one_line_input_errors_naming_the_key(d, key):
    with pytest.raises(InputError) as exc:
        observation_from_dict(d)
    msg = str(exc.value)
    assert key in msg and "\n" not in msg and msg.startswith("observation")


def test_models_file_round_trip_and_old_files(tmp_path):
    fw = FirmwareStatistic(sigma=1.7, ambient=23.25, ceiling=190, floor=2, conversions=3)
    m = ModelSet(ModelSet.published().platform, ModelSet.published().sensor_model,
                 ModelSet.published().emitter_model, ModelSet.published().amplitude_models, noise=fw)
    path = save_models(m, tmp_path / "models.json")
    d = json.loads(path.read_text())
    assert d["observation"] == fw.to_dict() and "noise" not in d
    back = load_models(path)
    assert back.observation == fw
    lam = np.array([0.0, 10.0, 170.0])
    np.testing.assert_allclose(back.entry_moments(lam).mean, fw.moments(lam).mean)
    np.testing.assert_allclose(back.noise_sigma(lam), fw.sd(lam))
    np.testing.assert_allclose(back.entry_mean(lam), fw.mean(lam))
    # a file with only the old "noise" table loads as the Gaussian member
    old = ModelSet.published()
    assert old.observation == Gaussian(2.0, 0.0)
    np.testing.assert_allclose(old.entry_mean(lam), lam)
    g = save_models(old, tmp_path / "g.json")
    gd = json.loads(g.read_text())
    assert gd["observation"] == {"model": "gaussian", "sigma": 2.0, "shot": 0.0}
    assert gd["noise"] == {"model": "constant", "sigma": 2.0, "shot": 0.0}
    for obs, key in (({"model": "firmware-statistic", "sigma": 0}, "sigma"),
                     ({"model": "firmware-statistic", "conversions": 2}, "conversions"),
                     ({"model": "firmware-statistic", "baseline": 0, "pre": 0, "post": 0}, "baseline")):
        (tmp_path / "bad.json").write_text(json.dumps(dict(d, observation=obs)))
        with pytest.raises(InputError, match=f"^models file bad.json: observation: {key}"):
            load_models(tmp_path / "bad.json")


def test_ml_reaches_the_bound_on_firmware_readings_only_with_the_observation_model():
    """Fresh readings of the default world's firmware pipeline at 20 cm: ML under the firmware
    statistic sits at the bound (under it) in range, bearing and heading; ML that takes an entry
    for lambda + Gaussian noise of the same sd does not (the issue's 2-3 count offset)."""
    import dataclasses

    from analysis import crlb
    from analysis.estimators import ml, paper
    from analysis.platform import wrap_angle
    from benchmarks.observation import readings, world_models

    world = load_world()
    models = world_models(world)
    assert isinstance(models.observation, FirmwareStatistic)
    rng = np.random.default_rng(20)
    N = 150
    R = np.full(N, 20.0)
    th, ph = rng.uniform(-np.pi, np.pi, N), rng.uniform(-np.pi, np.pi, N)
    L, _ = readings(world, R, th, ph, rng)
    b = crlb.bound(models, R, th, ph)

    def ratios(m):
        e = ml.estimate(L, m)
        errs = (e.range_cm - R, wrap_angle(e.bearing - th), wrap_angle(e.heading - ph))
        return [np.sqrt(np.mean(x ** 2)) / np.sqrt(np.mean(s ** 2))
                for x, s in zip(errs, (b.range_cm, b.bearing, b.heading))], errs

    good, errs = ratios(models)
    assert max(good) < 1.3, good
    pp = paper.estimate(L, models)
    for x, y in zip(errs, (pp.range_cm - R, wrap_angle(pp.bearing - th), wrap_angle(pp.heading - ph))):
        assert np.sqrt(np.mean(x ** 2)) < np.sqrt(np.mean(y ** 2))
    gauss = dataclasses.replace(models, noise=Gaussian(float(models.noise_sigma(50.0))))
    bad, _ = ratios(gauss)
    assert bad[0] > 1.5, bad


def test_integral_floats_are_integers_and_others_are_refused():
    m = FirmwareStatistic(ceiling=199.0, floor=np.int64(0), sigma=np.float32(1.5))
    assert m == FirmwareStatistic() and isinstance(m.ceiling, int)
    with pytest.raises(InputError, match="observation: ceiling must be an integer"):
        FirmwareStatistic(ceiling=198.5)
    with pytest.raises(InputError, match="observation: sigma"):
        FirmwareStatistic(sigma=float("nan"))


@pytest.mark.parametrize("model", [FirmwareStatistic(), FirmwareStatistic(sigma=0.8, ambient=5.5),
                                   Gaussian(2.0, 0.3)])
def test_intensity_inverts_the_mean(model):
    lam = np.linspace(0.5, 150.0, 400)          # below the ceiling, where the mean still rises
    np.testing.assert_allclose(model.intensity(model.mean(lam)), lam, atol=0.02)
    below = float(model.mean(np.zeros(1))[0]) - 1.0
    assert float(model.intensity(np.array([below]))[0]) == 0.0 or isinstance(model, Gaussian)
