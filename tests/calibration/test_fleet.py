"""calibration.fleet: one robot's factors with the shapes held, and the design of its poses."""

import numpy as np
import pandas as pd
import pytest

from analysis.errors import InputError
from analysis.models import Gaussian, ModelSet
from analysis.table import intensity_columns
from calibration import fleet as cf


@pytest.fixture(autouse=True)
def _one_blas_thread():
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=1):
        yield


def _models():
    import dataclasses
    return dataclasses.replace(ModelSet.published(), noise=Gaussian(1.0), adc_ceiling=190.0)


def _poses(rng, k):
    return pd.DataFrame({"range_cm": rng.uniform(9.0, 20.0, k),
                         "theta_deg": rng.uniform(-180, 180, k),
                         "phi_deg": rng.uniform(-180, 180, k), "power": 255})


def _frame(models, poses, x, rng, sd=1.0):
    lam = cf.pair_brightness(models, np.asarray(poses.range_cm), np.radians(poses.theta_deg),
                             np.radians(poses.phi_deg), 255, x)
    y = lam + rng.normal(0.0, sd, lam.shape)
    df = poses.assign(status="ok").reset_index(drop=True)
    return pd.concat([df, pd.DataFrame(y.reshape(len(df), -1), columns=intensity_columns(6))],
                     axis=1)


def _truth(rng):
    s = cf.Side(np.exp(rng.normal(0, 0.08, 6)), np.radians(rng.normal(0, 2.0, 6)))
    e = cf.Side(np.exp(rng.normal(0, 0.08, 6)), np.radians(rng.normal(0, 2.0, 6)))
    return s, e


@pytest.mark.parametrize("role", ["rx", "tx"])
def test_fit_recovers_one_side_with_the_other_known(role):
    rng = np.random.default_rng(4)
    models = _models()
    s, e = _truth(rng)
    df = _frame(models, _poses(rng, 250), cf.pack(s, e), rng)
    start_s = cf.Side.nominal(6) if role == "rx" else s
    start_e = e if role == "rx" else cf.Side.nominal(6)
    fit = cf.fit_factors(models, df, sensor=start_s, emitter=start_e, role=role)
    got, want = (fit.sensor, s) if role == "rx" else (fit.emitter, e)
    assert np.sqrt(np.mean((got.gain / want.gain - 1) ** 2)) < 0.01
    assert np.degrees(np.abs(got.offset_rad - want.offset_rad)).max() < 0.5
    # the known side is untouched, the fitted one has standard errors that cover the errors
    kept = fit.emitter if role == "rx" else fit.sensor
    np.testing.assert_allclose(kept.gain, (e if role == "rx" else s).gain)
    z = (got.gain - want.gain) / got.gain_se
    assert np.all(np.abs(z) < 5)
    assert 0.7 < fit.reduced_chi2 < 1.4


def test_fit_with_wrong_shapes_is_seen_in_chi2():
    import dataclasses
    rng = np.random.default_rng(5)
    models = _models()
    s, e = _truth(rng)
    df = _frame(models, _poses(rng, 200), cf.pack(s, e), rng)
    other = dataclasses.replace(models, sensor_model=dataclasses.replace(models.sensor_model,
                                                                         c4=2.0))
    fit = cf.fit_factors(other, df, sensor=cf.Side.nominal(6), emitter=e, role="rx")
    assert fit.reduced_chi2 > 2.0


def test_pair_holds_the_mean_log_gain():
    rng = np.random.default_rng(6)
    models = _models()
    s, e = _truth(rng)
    s.gain = s.gain / np.exp(np.mean(np.log(s.gain)))
    df = _frame(models, _poses(rng, 250), cf.pack(s, e), rng)
    fit = cf.fit_factors(models, df, sensor=cf.Side.nominal(6), emitter=cf.Side.nominal(6),
                         role="pair", log_gain_mean=0.0)
    assert abs(np.mean(np.log(fit.sensor.gain))) < 1e-4
    assert np.sqrt(np.mean((fit.emitter.gain / e.gain - 1) ** 2)) < 0.015


def test_unusable_rows_are_left_out_and_too_few_refused():
    rng = np.random.default_rng(7)
    models = _models()
    s, e = _truth(rng)
    df = _frame(models, _poses(rng, 5), cf.pack(s, e), rng)
    df.loc[[0, 1, 2], "status"] = "failed"
    with pytest.raises(InputError, match="usable rows"):
        cf.fit_factors(models, df, sensor=cf.Side.nominal(6), emitter=e, role="rx")


def test_design_spends_the_budget_and_more_information_lowers_the_predicted_error():
    rng = np.random.default_rng(8)
    models = _models()
    table = _poses(rng, 150)
    e = cf.Side.nominal(6)
    moves = lambda i, idx: np.full(len(idx), 2.0)  # noqa: E731
    reps = cf.choose(models, table, sensor=cf.Side.nominal(6), emitter=e, role="rx",
                     budget_s=60.0, seconds_per_matrix=0.8, move_from=moves, block=2)
    positions = int((reps > 0).sum())
    assert reps.sum() * 0.8 + positions * 2.0 <= 60.0 + 1e-9
    assert reps.sum() >= 40
    one = cf.predicted_se(models, table, reps, sensor=cf.Side.nominal(6), emitter=e, role="rx")
    prior = cf.information(models, table, sensor=cf.Side.nominal(6), emitter=e,
                           role="rx").matrix(reps)
    two = cf.predicted_se(models, table, reps, sensor=cf.Side.nominal(6), emitter=e, role="rx",
                          prior=prior)
    assert two["gain"] == pytest.approx(one["gain"] / np.sqrt(2), rel=1e-6)
    # the design beats the same number of matrices at random poses
    rand = np.zeros(len(table))
    rand[rng.choice(len(table), positions, replace=False)] = reps.sum() / positions
    worse = cf.predicted_se(models, table, rand, sensor=cf.Side.nominal(6), emitter=e, role="rx")
    assert one["gain"] < worse["gain"]


def test_sides_round_trip_and_median():
    s = cf.Side(np.array([1.0, 1.1, 0.9, 1.0, 1.0, 1.2]), np.radians(np.arange(6.0)),
                np.full(6, 0.01), np.full(6, 0.002))
    back = cf.side_from_dict(cf.side_to_dict(s), 6, "x")
    np.testing.assert_allclose(back.gain, s.gain)
    np.testing.assert_allclose(back.offset_rad, s.offset_rad)
    with pytest.raises(InputError, match="6 finite"):
        cf.side_from_dict({"gain": [1.0] * 5, "offset_deg": [0] * 6}, 6, "robot 3")
    med = cf.median_side([s, cf.Side.nominal(6), cf.Side.nominal(6)], 6)
    np.testing.assert_allclose(med.gain, 1.0)


def test_a_start_in_the_mirror_of_an_offset_is_left():
    rng = np.random.default_rng(9)
    models = _models()
    s, e = _truth(rng)
    s.offset_rad[0] = np.radians(3.0)
    df = _frame(models, _poses(rng, 250), cf.pack(s, e), rng)
    start = cf.Side(np.ones(6), np.where(np.arange(6) == 0, -np.radians(3.0), 0.0))
    fit = cf.fit_factors(models, df, sensor=start, emitter=e, role="rx")
    assert abs(np.degrees(fit.sensor.offset_rad[0]) - 3.0) < 0.5


def test_the_design_considers_every_candidate_not_a_shortlist_by_curve():
    # a robot far from the design's start (skews of 4 deg): with a short shortlist, ranked by
    # curve (all gains one curve), some unit's factors are left with little information
    rng = np.random.default_rng(21)
    models = _models()
    table = _poses(rng, 400)
    truth = cf.Side(np.exp(rng.normal(0.0, 0.08, 6)), np.radians(rng.choice([-4.0, 4.0], 6)))
    e = cf.Side.nominal(6)
    moves = lambda i, idx: np.full(len(idx), 2.0)  # noqa: E731
    kw = dict(sensor=truth, emitter=e, role="rx", budget_s=50.0, seconds_per_matrix=0.8,
              move_from=moves, block=2)
    every = cf.choose(models, table, **kw)
    short = cf.choose(models, table, max_candidates=12, **kw)
    assert np.count_nonzero(short) <= 12 < len(table) == every.size
    se_every = cf.predicted_se(models, table, every, sensor=truth, emitter=e, role="rx")
    se_short = cf.predicted_se(models, table, short, sensor=truth, emitter=e, role="rx")
    assert se_every["gain"] < se_short["gain"] and se_every["offset_deg"] < se_short["offset_deg"]
