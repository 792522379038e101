"""The paper's estimator and the firmware-2013 variant: round trips, symmetries, degenerate input."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from analysis.estimators import ESTIMATORS, Flag
from analysis.estimators import firmware2013, paper
from droplet_firmware.range_algorithms import SHIPPED
from analysis.forward import brightness
from analysis.platform import wrap_angle

from tests.conftest import models_on


def angle_error(a, b):
    return np.abs(wrap_angle(np.asarray(a) - np.asarray(b)))


def test_aligned_poses_round_trip_exactly(models_n):
    # sensor i pointing at TX's centre and emitter j at RX's: the platform's mirror symmetry
    # makes bearing and heading exact, the pair (i, j) the brightest, and the range exact.
    p = models_n.platform
    for i in range(p.n):
        for j in range(p.n):
            theta = p.angles[i]
            phi = wrap_angle(theta + np.pi - p.angles[j])
            for R in (9.0, 15.0, 27.0):
                est = paper.estimate(brightness(models_n, R, theta, phi), models_n)
                assert int(est.flag) == Flag.OK
                assert angle_error(est.bearing, theta) < 1e-9
                assert angle_error(est.heading, phi) < 1e-9
                if p.n == 12:
                    # 30 deg apart, the published E peaks off axis (c2 > 0): a neighbour of
                    # the aligned emitter is brighter, and the far-field guess is not exact
                    continue
                assert (int(est.pair_sensor), int(est.pair_emitter)) == (i, j)
                assert est.range_cm == pytest.approx(R, rel=1e-9)


def test_noise_free_errors_match_the_documented_behaviour(published):
    # With six channels the paper's estimator is biased by up to ~14 deg in
    # bearing without noise, ~5.7 deg RMS at 13 cm; the range is good to a few mm there.
    rng = np.random.default_rng(7)
    N = 4000
    theta, phi = rng.uniform(-np.pi, np.pi, N), rng.uniform(-np.pi, np.pi, N)
    est = paper.estimate(brightness(published, 13.0, theta, phi), published)
    err = np.rad2deg(angle_error(est.bearing, theta))
    assert 14.0 > err.max() > 8.0
    assert np.sqrt(np.mean(err ** 2)) == pytest.approx(5.8, abs=0.5)
    assert np.abs(est.range_cm - 13.0).max() < 2.5
    assert np.abs(est.range_cm - 13.0).mean() < 0.3


def test_refinement_beats_the_far_field_guess(published):
    # the upper bound R0 = r' + 2 rho is refined down towards the truth
    rng = np.random.default_rng(8)
    N = 500
    R = rng.uniform(7, 20, N)
    theta, phi = rng.uniform(-np.pi, np.pi, N), rng.uniform(-np.pi, np.pi, N)
    est = paper.estimate(brightness(published, R, theta, phi), published)
    assert np.median(np.abs(est.range_cm - R)) < 0.2


@settings(max_examples=30, deadline=None)
@given(R=st.floats(7.5, 30.0), theta=st.floats(-np.pi, np.pi), phi=st.floats(-np.pi, np.pi),
       n=st.sampled_from([6, 8, 12]), k=st.integers(1, 11))
def test_turning_the_pair_rotates_the_estimate(R, theta, phi, n, k):
    # turning RX by k channels rotates bearing and heading by k steps; range unchanged
    m = models_on(n)
    step = 2 * np.pi / n * k
    a = paper.estimate(brightness(m, R, theta, phi), m)
    b = paper.estimate(brightness(m, R, theta + step, phi + step), m)
    assert angle_error(b.bearing, a.bearing + step) < 1e-9
    assert angle_error(b.heading, a.heading + step) < 1e-9
    assert b.range_cm == pytest.approx(float(a.range_cm), rel=1e-9)


@pytest.mark.parametrize("method", sorted(ESTIMATORS))
def test_degenerate_input_gives_nan_and_a_reason(published, method):
    good = brightness(published, 12.0, 0.2, 2.9)
    ceiling_models = dataclasses.replace(published, adc_ceiling=180.0)
    batch = np.stack([
        np.zeros((6, 6)),                                   # no signal
        np.where(np.eye(6) > 0, -3.0, good),                # negative entries
        np.where(np.eye(6) > 0, np.nan, good),              # NaN
        np.where(np.eye(6) > 0, np.inf, good),              # infinite
        np.full((6, 6), 180.0),                             # every entry at the ceiling
        np.where(np.eye(6) > 0, 1e308, good),               # above what the ADC can report
        np.minimum(good, 180.0),                            # as the ADC reports it
    ])
    est = ESTIMATORS[method](batch, ceiling_models)
    assert list(est.flag) == [Flag.NO_SIGNAL, Flag.NEGATIVE, Flag.NOT_FINITE, Flag.NOT_FINITE,
                              Flag.SATURATED, Flag.OUT_OF_RANGE, Flag.OK]
    assert np.all(np.isnan(est.range_cm[:6])) and np.all(np.isnan(est.bearing[:6]))
    assert np.isfinite(est.range_cm[6])
    assert list(est.flag_names[:3]) == ["no_signal", "negative", "not_finite"]
    assert est.flag_names[5] == "out_of_range"


def test_intensity_no_distance_explains_is_flagged(published):
    # at low power A(r) >= 12.5, so an aligned entry of 5 counts has no distance
    p = published.platform
    L = np.zeros((6, 6))
    L[0, 3] = 5.0
    est = paper.estimate(L, published, power=250)
    assert int(est.flag) == Flag.OUT_OF_MODEL and np.isnan(est.range_cm)


def test_wrong_shape_is_an_input_error(published):
    from analysis.errors import InputError
    with pytest.raises(InputError, match="shape"):
        paper.estimate(np.zeros((5, 5)), published)


@settings(max_examples=200, deadline=None)
@given(L=hnp.arrays(np.float64, (6, 6), elements=st.one_of(
    st.floats(-1e6, 1e6), st.sampled_from([np.nan, np.inf, -np.inf, 0.0, 199.0]))))
def test_no_input_makes_an_estimator_raise(L):
    m = models_on(6)
    for f in ESTIMATORS.values():
        est = f(L, m)
        ok = int(est.flag) == Flag.OK
        assert ok == bool(np.isfinite(est.range_cm))


def test_per_power_batches(published):
    R = np.array([8.0, 8.0, 20.0])
    th = np.array([0.1, 0.1, -1.0])
    ph = np.array([3.0, 3.0, 1.0])
    power = np.array([250, 255, 255])
    L = np.stack([brightness(published, R[k], th[k], ph[k], int(p)) for k, p in enumerate([250, 250, 255])])
    est = paper.estimate(L, published, power=power)
    for k in range(3):
        one = paper.estimate(L[k], published, power=int(power[k]))
        assert est.range_cm[k] == pytest.approx(float(one.range_cm))
    # the same matrix read at the wrong power gives another range
    assert abs(est.range_cm[0] - est.range_cm[1]) > 0.5


def test_gains_are_divided_out(published):
    sg = np.array([1.3, 0.8, 1, 1, 1.1, 0.9])
    m = dataclasses.replace(published, sensor_gain=sg)
    L = brightness(m, 14.0, 0.4, 2.0)
    a = paper.estimate(L, m)
    b = paper.estimate(brightness(published, 14.0, 0.4, 2.0), published)
    assert float(a.range_cm) == pytest.approx(float(b.range_cm))
    assert float(a.bearing) == pytest.approx(float(b.bearing))


# --- the firmware-2013 variant --------------------------------------------------------------

def test_firmware_totals_wrap_in_uint8(published):
    # a close pose whose row totals pass 255: the wrapped totals move the bearing
    L = np.clip(brightness(published, 7.0, 0.3, np.pi + 0.3), 0, 199)
    assert L.sum(axis=1).max() > 255
    fw = firmware2013.estimate(L, published)
    pp = paper.estimate(L, published)
    assert angle_error(fw.bearing, pp.bearing) > np.deg2rad(5)
    # below 256 per row the two agree on bearing exactly
    L_far = brightness(published, 20.0, 0.3, np.pi + 0.3)
    assert L_far.sum(axis=1).max() < 255
    fw = firmware2013.estimate(np.round(L_far), published)
    pp = paper.estimate(np.round(L_far), published)
    # (the firmware works in float32 with its 6-digit basis table: ~1e-6 rad apart)
    assert angle_error(fw.bearing, pp.bearing) < 2e-5
    assert angle_error(fw.heading, pp.heading) < 2e-5


def test_firmware_integer_abs_uses_the_inner_branch_below_one_radian(published):
    x = np.array([0.8, -0.9, 1.2])
    got = SHIPPED.sensor(x)
    np.testing.assert_allclose(got, [1 - 0.8 ** 4, 1 - 0.9 ** 4, 1 / (8 * 1.2 ** 4)], rtol=1e-6)


def test_firmware_estimate_is_close_at_an_aligned_pose(published):
    p = published.platform
    theta = p.angles[0]
    phi = wrap_angle(theta + np.pi - p.angles[3])
    L = np.round(brightness(published, 18.0, theta, phi))
    fw = firmware2013.estimate(L, published)
    assert angle_error(fw.bearing, theta) < np.deg2rad(1)
    assert float(fw.range_cm) == pytest.approx(18.0, abs=1.0)


def test_firmware_background_pair_gives_zero_range(published):
    L = np.zeros((6, 6))
    L[1, 4] = 7.0
    L[1, 3] = 2.0
    fw = firmware2013.estimate(L, published)
    assert float(fw.range_cm) == 0.0


@pytest.mark.parametrize("method", sorted(ESTIMATORS))
def test_an_empty_batch_gives_empty_estimates(published, method):
    est = ESTIMATORS[method](np.zeros((0, 6, 6)), published)
    assert est.range_cm.shape == (0,) and est.flag.shape == (0,)


def test_large_batches_are_estimated_in_blocks_with_the_same_result(published, monkeypatch):
    rng = np.random.default_rng(31)
    N = 50
    L = brightness(published, rng.uniform(8, 25, N), rng.uniform(-3, 3, N), rng.uniform(-3, 3, N))
    L = L.reshape(5, 10, 6, 6)
    L[2, 3] = 0.0                                       # a flagged one inside a block
    power = np.full((5, 10), 255)
    whole = paper.estimate(L, published, power=power)
    monkeypatch.setattr(paper, "BLOCK", 7)
    blocks = paper.estimate(L, published, power=power)
    for f in ("range_cm", "bearing", "heading", "pair_sensor", "pair_emitter", "flag"):
        np.testing.assert_array_equal(getattr(blocks, f), getattr(whole, f))
    assert blocks.range_cm.shape == (5, 10) and int(blocks.flag[2, 3]) == Flag.NO_SIGNAL


def test_per_unit_gains_come_out_of_the_light_not_out_of_the_background():
    """Under the 2013 firmware's statistic a reading at no light is 2-5 counts. The gains are
    divided out of each entry's intensity: the matrix becomes the mean reading of the same
    pose with unit gains, background and all, so the units' row and column sums are not
    weighed by their gains' inverses."""
    from analysis.models import ModelSet
    from analysis.observation import FirmwareStatistic

    base = dataclasses.replace(ModelSet.published(), noise=FirmwareStatistic())
    rng = np.random.default_rng(11)
    sg, eg = np.exp(rng.normal(0, 0.2, 6)), np.exp(rng.normal(0, 0.2, 6))
    gains = dataclasses.replace(base, sensor_gain=sg, emitter_gain=eg)
    R, th, ph = rng.uniform(12, 30, 400), rng.uniform(-np.pi, np.pi, 400), rng.uniform(-np.pi, np.pi, 400)
    # below saturation (a saturated entry's intensity is only bounded from below)
    lit = (brightness(gains, R, th, ph).max(axis=(1, 2)) < 150) \
        & (brightness(base, R, th, ph).max(axis=(1, 2)) < 150)
    R, th, ph = R[lit], th[lit], ph[lit]
    unit = base.noise.mean(brightness(base, R, th, ph))
    read = base.noise.mean(brightness(gains, R, th, ph))
    np.testing.assert_allclose(paper._calibrated(read, gains), unit, atol=0.05)
    a, b = paper.estimate(read, gains), paper.estimate(unit, base)
    np.testing.assert_allclose(a.range_cm, b.range_cm, rtol=2e-3)
    assert np.max(np.abs(wrap_angle(a.bearing - b.bearing))) < np.radians(0.2)
    # dividing the background too weighs the dim units up: the bearing moves
    plain = read / sg[:, None] / eg[None, :]
    assert np.max(np.abs(wrap_angle(paper.bearing_and_heading(plain, base.platform)[0]
                                    - b.bearing))) > np.radians(1.0)


def test_a_common_skew_turns_the_ring_and_the_units_own_skews_are_averaged():
    """The sensors all turned by 3 deg turn the bearing's errors with them: with the offsets in
    the models, the errors are those of the unturned ring. Each unit's own offset enters eqs.
    5-18 as the set's mean (``paper.ring_rotation``)."""
    from analysis.models import ModelSet

    base = ModelSet.published()
    rng = np.random.default_rng(12)
    n = 4000
    R, th, ph = rng.uniform(12, 30, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    turned = dataclasses.replace(base, sensor_offset_rad=np.full(6, np.radians(3.0)))
    L = brightness(turned, R, th, ph)
    # the sawtooth's mean over these poses is known to about 0.2 deg: the turn is 3 deg
    err_turned = np.degrees(np.mean(wrap_angle(paper.estimate(L, turned).bearing - th)))
    err_base = np.degrees(np.mean(wrap_angle(paper.estimate(brightness(base, R, th, ph),
                                                            base).bearing - th)))
    plain = np.degrees(np.mean(wrap_angle(paper.estimate(L, base).bearing - th)))
    assert abs(err_turned - err_base) < 0.5
    assert 2.4 < abs(plain - err_base) < 3.6           # without the offsets, the turn is an error
    own = np.radians([1.0, -2.0, 3.0, 0.5, -1.5, 2.0])
    skewed = dataclasses.replace(base, sensor_offset_rad=own)
    L = brightness(skewed, R, th, ph)
    mean = dataclasses.replace(base, sensor_offset_rad=np.full(6, own.mean()))
    np.testing.assert_array_equal(paper.estimate(L, skewed).bearing, paper.estimate(L, mean).bearing)
    assert paper.ring_rotation(None) is None
