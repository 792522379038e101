"""The flexible curves in the joint fit and the held-out choice (calibration.flexible)."""

import dataclasses
import json

import numpy as np
import pytest

from analysis.curves import AmplitudeCurve, AngularCurve
from analysis.forward import brightness
from analysis.models import ModelSet
from calibration import fit_report_text, fit_runs, save_models
from analysis.errors import InputError
from calibration.families import (ANGLE_KNOTS_DEG, CurveComponent, amplitude_component,
                                  amplitude_knots, branches_meet, curve_component_like,
                                  emitter_component, knot_support, sensor_component)
from calibration.flexible import position_folds
from calibration.synthetic import paper_runs

PAIRS = [(0, 0), (1, 3), (2, 5), (3, 1), (4, 4), (5, 2)]


def curve_truth() -> ModelSet:
    """A world in none of the paper's families: a Gaussian-ish S, a two-lobe E, an A that
    saturates softly close in (a / r^2 compressed towards a top level), with per-unit gains and
    sensor offsets."""
    m = ModelSet.published()
    ka = np.concatenate([np.arange(0, 90, 3.0), np.arange(90, 181, 6.0)])
    S = AngularCurve(ka, np.exp(-0.5 * (ka / 38.0) ** 2))
    E = AngularCurve(ka, 0.55 * np.exp(-0.5 * (ka / 18.0) ** 2)
                     + 0.5 * np.exp(-0.5 * ((ka - 48.0) / 16.0) ** 2) + 0.01)
    kr = np.arange(3.0, 45.0, 0.7)

    def soft(a, top):
        x = a / kr ** 2
        return top * x / (top + x)

    return dataclasses.replace(
        m, sensor_model=S, emitter_model=E,
        amplitude_models={255: AmplitudeCurve(kr, soft(60000.0, 3000.0)),
                          250: AmplitudeCurve(kr, soft(5000.0, 600.0))},
        sensor_gain=np.array([1.05, 0.97, 1.0, 1.02, 0.96, 1.0]),
        emitter_gain=np.array([0.98, 1.03, 1.0, 0.99, 1.01, 0.99]),
        sensor_offset_rad=np.deg2rad([2.0, -1.5, 0.5, -1.0, 1.0, -1.0]))


def small_runs(truth, seed):
    return paper_runs(truth, np.random.default_rng(seed), angle_step_deg=5.4, r_step_cm=0.8,
                      pairs=PAIRS, low_pairs=PAIRS)


def worst_error(models, truth, n=3000, seed=2):
    """Largest |predicted - true| noise-free entry over 10-30 cm, every bearing and heading,
    as a fraction of the largest true entry there."""
    rng = np.random.default_rng(seed)
    R, th, ph = rng.uniform(10, 30, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    Lt = brightness(truth, R, th, ph)
    return float(np.max(np.abs(brightness(models, R, th, ph) - Lt)) / np.max(Lt))


@pytest.fixture(scope="module")
def curve_fit():
    truth = curve_truth()
    return truth, fit_runs(small_runs(truth, 11), stand_ins=False, observation="gaussian")


def test_the_flexible_curves_win_where_no_family_fits(curve_fit):
    truth, report = curve_fit
    choice = report.model_choice
    assert choice.chosen == {"sensor": "flexible", "emitter": "flexible",
                             "amplitude.250": "flexible", "amplitude.255": "flexible"}
    for label, c in choice.heldout.items():
        assert c["flexible_mean_z2"] < c["family_mean_z2"] and c["z"] > 2.0, label
    assert report.models.sensor_model.family == "curve-angular"
    assert report.models.amplitude_models[255].family == "curve-amplitude"
    # the noise is refitted at the chosen models: sigma 2 and the rounding's 1/12
    assert float(report.models.noise.sd(np.array([50.0]))[0]) == pytest.approx(np.sqrt(4 + 1 / 12),
                                                                                rel=0.05)
    flexible = worst_error(report.models, truth)
    assert flexible < 0.06      # these sweeps are coarse; the full ones: the long test below


def test_the_family_misses_that_world(curve_fit):
    truth, report = curve_fit
    S, E, A = report.model_choice.family_models     # the family fit the curves were compared with
    family = dataclasses.replace(report.models, sensor_model=S, emitter_model=E, amplitude_models=A,
                                 **report.model_choice.family_units)
    assert worst_error(family, truth) > 2 * worst_error(report.models, truth)


def test_the_families_alone_refuse_a_family_whose_branches_never_meet():
    # that world's best paper sensor has c0^2 < 4 c4 k: no breakpoint, which models.json
    # refuses; the fit says so (and what to do) instead of returning a model it cannot write
    with pytest.raises(InputError, match="sensor family .* never meet.*--no-flexible"):
        fit_runs(small_runs(curve_truth(), 11), stand_ins=False, observation="gaussian",
                 flexible=False)


def test_branches_meet_tells_a_model_of_the_family_from_one_that_is_none():
    S, E = sensor_component(), emitter_component()
    assert branches_meet(S, S.start) and branches_meet(E, E.start)
    c4 = 1.0
    assert branches_meet(S, [c4, 0.25 * (1 - 1e-6)])        # c0^2 = 4 c4 k: they touch
    assert not branches_meet(S, [c4, 0.25 * (1 + 1e-6)])
    A = amplitude_component(255)
    assert branches_meet(A, A.start)                         # no branches to meet
    curve = curve_component_like(S.build(S.start), "sensor", np.linspace(0, np.pi, 50))
    assert branches_meet(curve, curve.start)


def test_the_family_stays_on_family_data():
    truth = ModelSet.published()
    report = fit_runs(small_runs(truth, 12), stand_ins=False, observation="gaussian")
    assert set(report.model_choice.chosen.values()) == {"family"}
    assert report.models.sensor_model.family == "paper-sensor"
    # families only: the file is version 2 for its emitter offsets alone
    assert report.models.to_dict()["version"] == 2
    assert dataclasses.replace(report.models, emitter_offset_rad=None).to_dict()["version"] == 1


def test_choice_in_models_json_and_report(curve_fit, tmp_path):
    _, report = curve_fit
    p = save_models(report, tmp_path / "m.json")
    d = json.loads(p.read_text())
    assert d["version"] == 2
    mc = d["model_choice"]
    assert mc["chosen"]["emitter"] == "flexible"
    assert set(mc["components"]["sensor"]) >= {"family_mean_z2", "flexible_mean_z2", "z", "winner"}
    assert mc["residual_maps"]["sensor"]["x_unit"] == "deg"
    assert len(mc["residual_maps"]["amplitude.255"]["flexible"][0]) == \
        len(mc["residual_maps"]["amplitude.255"]["x_edges"]) - 1
    text = fit_report_text(report)
    assert "Model choice" in text and "flexible" in text
    loaded = ModelSet.load(p)
    assert loaded.emitter_model == report.models.emitter_model


def test_choice_figures(curve_fit):
    from calibration.choice_figures import choice_figures
    figs = choice_figures(curve_fit[1])
    assert set(figs) == {"4d", "4e"}
    assert len(figs["4d"].axes) >= 8


def test_folds_hold_out_whole_positions(curve_fit):
    _, report = curve_fit
    s = report.samples
    fold, position = position_folds(s)
    for p in np.unique(position)[:200]:
        assert np.unique(fold[position == p]).size == 1
    counts = np.bincount(fold)
    assert counts.size == 5 and counts.min() > 0.5 * counts.max()


def test_curve_component_shape_and_jacobian():
    m = ModelSet.published()
    x = np.random.default_rng(0).uniform(8.0, 30.0, 20000)
    c = curve_component_like(m.amplitude_models[255], "amplitude", x, 255)
    assert c.knots == amplitude_knots(float(x.min()), float(np.quantile(x, 0.98)))
    assert c.knots[-1] <= np.quantile(x, 0.98) < c.knots[-1] + 3.0   # the tail takes the rest
    assert all(c.free_mask)
    v = np.asarray(c.start) * 1.1
    model = c.build(v)
    r = np.linspace(5, 40, 400)
    assert np.all(np.diff(model(r)) <= 1e-9)
    J = c.param_jacobian(v, x)
    for k in (0, 5, len(v) - 1):
        h = 1e-4 * max(v[k], 1.0)
        up = v.copy()
        up[k] += h
        assert np.allclose(J[:, k], (c.build(up)(x) - model(x)) / h, atol=1e-6 * np.abs(model(x)).max())
    a = np.random.default_rng(1).uniform(-np.pi / 2, np.pi / 2, 2000)
    s = curve_component_like(m.sensor_model, "sensor", a)
    assert s.build(s.start)(np.array([0.0]))[0] == 1.0       # S(0) = 1 held
    assert not all(s.free_mask)                              # knots behind the data are held
    sup = knot_support(np.deg2rad(ANGLE_KNOTS_DEG), np.abs(a))
    assert sup[0] > 0 and sup[-1] == 0


def test_amplitude_knots_end_at_or_below_the_data():
    assert amplitude_knots(8.2, 30.0) == (8.0, 8.5, 9.0, 9.5, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0,
                                          16.0, 18.0, 20.0, 22.0, 24.0, 26.0, 29.0)
    assert amplitude_knots(8.2, 28.9)[-1] == 26.0
    assert amplitude_knots(8.2, 8.3) == (8.0, 8.5, 9.0, 9.5)          # four knots at least


def test_the_angle_knots_follow_a_pattern_that_ends_past_90_degrees():
    """A lens or the shell moves a pattern's edge past the package's 90 deg: the curves' knots
    resolve its last degrees (a lensed S at 10 % at 90 deg and 0 from 100 deg)."""
    table = AngularCurve([0, 30, 60, 85, 90, 100, 120, 180], [1.0, 0.83, 0.39, 0.13, 0.10, 0, 0, 0])
    a = np.random.default_rng(4).uniform(-np.radians(100), np.radians(100), 20000)
    s = curve_component_like(table, "sensor", a).build(curve_component_like(table, "sensor", a).start)
    x = np.radians(np.linspace(85, 110, 101))
    assert np.abs(s(x) - table(x)).max() < 2e-3


def test_held_angles_past_the_data_hold_no_light():
    """A family's branch past the angles the entries see was never fitted: a curve started from
    it holds 0 there, and the family's values where the entries are; where the pattern still
    shines at the last knot the entries see, the knot past it is free, from 0 (the roughness
    prior carries the curve there), and where it is dark there, held."""
    m = ModelSet.published()
    a = np.random.default_rng(3).uniform(-np.radians(70), np.radians(70), 4000)
    s = curve_component_like(m.sensor_model, "sensor", a)
    knots = np.radians(s.knots[1:])
    supported = knot_support(np.radians(s.knots), np.abs(a))[1:] >= 20
    edge = int(np.flatnonzero(supported)[-1]) + 1          # the first knot no entry set sees
    free, values = np.asarray(s.free_mask), np.asarray(s.params)
    assert supported[:8].all() and m.sensor_model(knots[edge - 1]) > 0.02     # still lit there
    assert free[:edge + 1].all() and not free[edge + 1:].any()
    assert np.all(values[edge:] == 0.0)
    np.testing.assert_allclose(values[:edge], m.sensor_model(knots[:edge]), rtol=1e-12)
    assert np.any(m.sensor_model(knots[edge:]) > 0)       # the family's tail is not zero
    dark = AngularCurve([0, 30, 60, 67.5, 75, 180], [1.0, 0.5, 0.05, 0.01, 0.0, 0.0])
    d = curve_component_like(dark, "sensor", a)
    assert not np.asarray(d.free_mask)[edge:].any()       # dark at the last knot seen: held


def test_roughness_is_zero_on_a_straight_line():
    k = ANGLE_KNOTS_DEG
    c = CurveComponent("sensor", k, tuple(1.0 - 0.004 * np.asarray(k[1:])), (True,) * (len(k) - 1),
                       at_zero=1.0)
    D, off = c.roughness()
    val = D @ np.asarray(c.start) + off
    assert np.allclose(val[1:], 0.0, atol=1e-12)        # straight away from 0
    assert val[0] < 0                                     # mirrored through 0: a peak there


@pytest.mark.long
def test_full_sweeps_predict_within_one_percent_of_the_peak():
    truth = curve_truth()
    frames = paper_runs(truth, np.random.default_rng(1), angle_step_deg=1.8, r_step_cm=0.4)
    report = fit_runs(frames, stand_ins=False)
    assert set(report.model_choice.chosen.values()) == {"flexible"}
    assert worst_error(report.models, truth, n=4000) < 0.012


@pytest.mark.parametrize("role", ["sensor", "amplitude"])
def test_jacobian_into_writes_the_weighted_block_at_its_rows_only(role):
    """The block a joint fit writes (rows of one power, inside a padded column-major
    Jacobian) is param_jacobian's, times the weights, at those rows, and 0 at the others."""
    m = ModelSet.published()
    rng = np.random.default_rng(3)
    if role == "sensor":
        x = rng.uniform(-np.pi / 2, np.pi / 2, 3000)
        c = curve_component_like(m.sensor_model, "sensor", x)
        assert not all(c.free_mask)                   # held knots drop out of the block
    else:
        x = rng.uniform(6.0, 34.0, 3000)
        c = curve_component_like(m.amplitude_models[255], "amplitude", x, 255)
    v = np.asarray(c.start) * rng.uniform(0.8, 1.2, len(c.start))
    rows = np.sort(rng.choice(5000, x.size, replace=False))
    w = rng.uniform(0.5, 2.0, x.size)
    J = np.full((5000 + 7, len(v) + 3), np.nan, order="F")        # 7 pad rows, 3 other columns
    c.jacobian_into(v, x, w, J[:5000, 2:2 + len(v)], rows)
    block = J[:5000, 2:2 + len(v)]
    assert np.array_equal(block[rows], c.param_jacobian(v, x) * w[:, None])
    others = np.ones(5000, dtype=bool)
    others[rows] = False
    assert np.all(block[others] == 0.0)
    assert np.isnan(J[5000:]).all() and np.isnan(J[:, :2]).all() and np.isnan(J[:, 2 + len(v):]).all()
    with pytest.raises(ValueError, match="column-major"):
        c.jacobian_into(v, x, w, np.zeros((x.size, len(v))), None)
