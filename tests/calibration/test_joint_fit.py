"""The joint fit of S, E, A_p, units and noise on synthetic plan-like runs with a known truth.

Sweeps are the paper's (sensor, emitter, amplitude, amplitude-low) at half the
angular and distance resolution: 1.8 deg and 4 mm steps. Noise N(0, 2) counts,
rounded, clipped to [0, 179]. The fixture's fit chooses the observation model from the data
(the Gaussian entry wins); the other fits force it (``observation="gaussian"``), the same fit
without the firmware member's passes (tests/calibration/test_observation_fit.py covers the choice).
"""

import numpy as np
import pytest

from analysis.errors import InputError
from analysis.forward import brightness
from analysis.models import ModelSet, OffsetInverseSquare, PaperEmitter, PaperSensor
from analysis.platform import Platform
from analysis.table import intensity_columns
from calibration import fit_runs
from calibration.accuracy import curve_errors, unit_errors
from calibration.synthetic import paper_runs

SIGMA = 2.0
# rounding to integer counts adds 1/12 count^2 of variance
SIGMA_OBSERVED = np.sqrt(SIGMA ** 2 + 1.0 / 12.0)
CURVE_TOL = 0.02
SIGMA_TOL = 0.05

P = Platform.droplet()
WORLDS = {
    "broad-sensor": ModelSet(P, PaperSensor(1.0, 0.7, 0.09), PaperEmitter(1.0, 0.2, 0.8, 0.3),
                             {255: OffsetInverseSquare(20000.0, 2.0, 2.0),
                              250: OffsetInverseSquare(800.0, 3.5, 5.0)}),
    "narrow-sensor": ModelSet(P, PaperSensor(1.2, 1.4, 0.15), PaperEmitter(0.8, 0.8, 1.5, 0.2),
                              {255: OffsetInverseSquare(9000.0, 3.5, -2.0),
                               250: OffsetInverseSquare(1500.0, 4.0, 8.0)}),
}
UNITS_TRUTH = ModelSet(P, PaperSensor(), PaperEmitter(), ModelSet.published().amplitude_models,
                       sensor_gain=np.array([1.1, 0.9, 1.05, 0.95, 1.2, 0.85]),
                       emitter_gain=np.array([0.9, 1.1, 1.0, 1.15, 0.95, 0.92]),
                       sensor_offset_rad=np.deg2rad([2.5, 1.0, 3.0, 1.5, 2.0, 3.5]),
                       emitter_offset_rad=np.deg2rad([-2.0, 1.5, 0.0, 3.0, -1.0, 2.5]))


def runs_for(truth, seed):
    return paper_runs(truth, np.random.default_rng(seed), sigma=SIGMA, angle_step_deg=1.8, r_step_cm=0.4)


@pytest.fixture(scope="module")
def published_fit():
    truth = ModelSet.published()
    frames = runs_for(truth, 11)
    return truth, frames, fit_runs(frames)


def assert_close_to_truth(report, truth):
    errs = curve_errors(report, truth)
    assert set(errs) == {"sensor", "emitter", "amplitude.250", "amplitude.255"}
    for name, err in errs.items():
        assert err < CURVE_TOL, f"{name}: {err:.4f} of the peak"
    assert abs(report.noise.sigma / SIGMA_OBSERVED - 1) < SIGMA_TOL


def test_published_truth_recovered(published_fit):
    truth, _, report = published_fit
    assert_close_to_truth(report, truth)
    assert report.fit.success
    assert 0.9 < report.fit.reduced_chi2 < 1.1
    assert report.noise.model == "constant"
    assert report.noise.p_value > 1e-3          # zero mean not rejected
    # the derived breakpoints are the published ones within a few standard errors
    bp = report.derived["sensor.breakpoint"]
    assert abs(bp["value"] - 0.6186) < max(5 * bp["stderr"], 0.005)
    bp = report.derived["emitter.breakpoint"]
    assert abs(bp["value"] - 0.7205) < max(5 * bp["stderr"], 0.005)


def test_standard_errors_cover_the_truth(published_fit):
    _, _, report = published_fit
    truth = {"amplitude.255.r0": 3.0, "amplitude.255.a": 14000.0, "sensor.k": 0.125, "emitter.k": 0.25}
    for name, value in truth.items():
        k = report.fit.names.index(name)
        assert abs(report.fit.values[k] - value) < 5 * report.fit.stderr[k], name
    assert np.all(np.isfinite(report.fit.stderr))
    assert report.fit.cov.shape == (report.fit.p, report.fit.p)


# narrow-sensor (7 s) is heavy: broad-sensor keeps a generic-start fit in the README's suite
@pytest.mark.parametrize("world", [pytest.param(w, marks=pytest.mark.heavy)
                                   if w == "narrow-sensor" else w for w in sorted(WORLDS)])
def test_other_worlds_recovered_from_generic_starts(world):
    truth = WORLDS[world]
    report = fit_runs(runs_for(truth, 3), stand_ins=False, observation="gaussian")
    assert_close_to_truth(report, truth)


def test_per_unit_gains_and_offsets_recovered():
    report = fit_runs(runs_for(UNITS_TRUTH, 5), stand_ins=False, observation="gaussian")
    assert_close_to_truth(report, UNITS_TRUTH)
    errs = unit_errors(report, UNITS_TRUTH)
    assert errs["sensor_gain"] < 0.01
    assert errs["emitter_gain"] < 0.01
    assert errs["sensor_offset_deg"] < 0.25
    assert errs["emitter_offset_deg"] < 0.25
    g = report.models.sensor_gain
    assert abs(np.exp(np.mean(np.log(g))) - 1) < 1e-9       # the gauge
    loaded = ModelSet.from_dict(report.models.to_dict())
    np.testing.assert_allclose(loaded.sensor_offset_rad, report.models.sensor_offset_rad, atol=1e-12)
    np.testing.assert_allclose(loaded.emitter_offset_rad, report.models.emitter_offset_rad, atol=1e-12)


def test_mean_zero_offset_gauge_sums_to_zero():
    offsets = UNITS_TRUTH.sensor_offset_rad - UNITS_TRUTH.sensor_offset_rad.mean()
    e_offsets = UNITS_TRUTH.emitter_offset_rad - UNITS_TRUTH.emitter_offset_rad.mean()
    truth = ModelSet(P, UNITS_TRUTH.sensor_model, UNITS_TRUTH.emitter_model, UNITS_TRUTH.amplitude_models,
                     sensor_gain=UNITS_TRUTH.sensor_gain, emitter_gain=UNITS_TRUTH.emitter_gain,
                     sensor_offset_rad=offsets, emitter_offset_rad=e_offsets)
    report = fit_runs(runs_for(truth, 6), stand_ins=False, offset_gauge="mean-zero",
                      observation="gaussian")
    assert abs(report.models.sensor_offset_rad.sum()) < 1e-12
    assert abs(report.models.emitter_offset_rad.sum()) < 1e-12
    errs = unit_errors(report, truth)
    assert errs["sensor_offset_deg"] < 0.25 and errs["emitter_offset_deg"] < 0.25
    assert_close_to_truth(report, truth)


def test_saturation_cut_and_reported(published_fit):
    truth, _, report = published_fit
    cuts = report.provenance["cuts"]
    assert cuts["ceiling"]["ceiling"] == 179.0
    assert report.models.adc_ceiling == 179.0
    full = cuts["saturation"]["255"]
    assert full["entries"] > 100
    # aligned at full power the truth reaches the ceiling near R = 15.8 cm (r = 11.8 cm)
    assert 14.0 < full["saturates_below_R_cm"] < 17.0
    s = report.samples
    assert not np.any(s.y[report.used] >= 179.0 - 0.05 * 179.0)
    assert np.all(s.y[report.cut["saturated"]].max() >= 170)


def test_stand_ins_are_worse(published_fit):
    _, _, report = published_fit
    fams = {(s.factor, s.family) for s in report.stand_ins}
    assert fams == {("sensor", "cos"), ("sensor", "sqrt-cos"), ("sensor", "cos-power"),
                    ("emitter", "cos"), ("emitter", "sqrt-cos"), ("emitter", "cos-power"),
                    ("amplitude", "inverse-square"), ("amplitude", "exp")}
    for s in report.stand_ins:
        assert s.delta_aic > 100, (s.factor, s.family)
        assert s.delta_rms_counts > 0.5, (s.factor, s.family)
    # sqrt(cos) is zero behind and wrong in front: worse than a fitted cos^m
    assert report.stand_in("sensor", "sqrt-cos").delta_aic > report.stand_in("sensor", "cos-power").delta_aic


def _inject(frames, rng, fraction=0.02):
    """Spurious rows (background only, or another pose's matrix) and failed rows, in place."""
    cols = intensity_columns()
    injected = set()
    for f in frames:
        k = rng.choice(len(f), size=max(4, int(len(f) * fraction)), replace=False)
        half = len(k) // 2
        f.loc[k[:half], cols] = rng.integers(0, 9, size=(half, len(cols)))
        f.loc[k[half:], cols] = f.loc[rng.choice(len(f), len(k) - half), cols].to_numpy()
        injected |= {(f["run"].iloc[0], int(p)) for p in f["point"].iloc[k]}
        failed = rng.choice(np.setdiff1d(np.arange(len(f)), k), size=3, replace=False)
        f.loc[failed, "status"] = "failed"
        f.loc[failed, cols] = 0
    return injected


@pytest.mark.heavy     # 10 s of fitting; CI runs it after the README's suite
def test_outliers_reported_and_not_biasing():
    truth = ModelSet.published()
    rng = np.random.default_rng(21)
    frames = runs_for(truth, 21)
    injected = _inject(frames, rng)
    report = fit_runs(frames, stand_ins=False, observation="gaussian")
    assert_close_to_truth(report, truth)
    found = {(r["run"], int(r["point"])) for r in report.provenance["outlier_rows"]["listed"]}
    assert found <= injected                                  # no clean row called an outlier
    # every injected row is either reported or caught entry by entry
    rows = report.samples.rows
    flagged_entries = report.cut["outlier_entries"]
    caught = found | {(rows["run"].iloc[k], int(rows["point"].iloc[k]))
                      for k in np.unique(report.samples.row[flagged_entries])}
    assert len(caught & injected) >= 0.9 * len(injected) - 2 * len(frames)
    assert report.provenance["rows_dropped"]["failed"] == 3 * len(frames)


def test_clean_runs_have_no_outliers(published_fit):
    _, _, report = published_fit
    assert report.provenance["outlier_rows"]["count"] == 0
    assert report.provenance["cuts"]["outlier_entries"] <= 1


def test_rig_flagged_spurious_rows_are_dropped():
    truth = ModelSet.published()
    frames = runs_for(truth, 4)
    frames[0].loc[:9, "spurious"] = True
    report = fit_runs(frames, stand_ins=False, observation="gaussian")
    assert report.provenance["rows_dropped"]["spurious"] == 10


def test_nothing_usable_is_an_input_error():
    truth = ModelSet.published()
    frames = runs_for(truth, 4)[:1]
    frames[0]["status"] = "failed"
    with pytest.raises(InputError, match="no usable rows"):
        fit_runs(frames)


def test_explicit_ceiling_overrides_the_estimate():
    truth = ModelSet.published()
    frames = runs_for(truth, 8)
    report = fit_runs(frames, stand_ins=False, adc_ceiling=150.0, observation="gaussian")
    assert report.models.adc_ceiling == 150.0
    assert report.samples.y[report.used].max() < 150.0 - 0.05 * 150.0


def test_the_lean_solver_gives_the_same_fit(published_fit, monkeypatch):
    """Every pass on calibration.fitting's lean Levenberg-Marquardt (at the paper's size only the
    tall passes use it): the truth is recovered as well, its cost is no higher than scipy trf's,
    and the parameters agree with trf's to 0.05 standard errors (both stop within 1e-7 of the
    cost, where the emitter's shape and the emitter offsets trade along a flat valley) and their
    standard errors to 1 %."""
    from calibration import fitting

    truth, frames, by_trf = published_fit
    monkeypatch.setattr(fitting, "LEAN_ELEMENTS", 0)
    lean = fit_runs(frames, observation="gaussian")
    assert_close_to_truth(lean, truth)
    assert lean.fit.success
    assert lean.fit.names == by_trf.fit.names
    chi2_lean, chi2_trf = lean.fit.summary()["chi2"], by_trf.fit.summary()["chi2"]
    assert chi2_lean <= chi2_trf * (1 + 1e-7)
    assert np.all(np.abs(lean.fit.values - by_trf.fit.values) < 0.05 * by_trf.fit.stderr)
    np.testing.assert_allclose(lean.fit.stderr, by_trf.fit.stderr, rtol=1e-2)


def test_unheard_rows_are_found_and_do_not_bias_the_noise():
    """A request TX never heard, taken for heard because background noise alone reached the
    firmware's threshold (largest entry >= 7), is a matrix of background at a known pose. Rows
    where the fit expects signal are found by the likelihood ratio (provenance "unheard_rows"),
    no heard row is called unheard, and the noise sd is the pipeline's."""
    truth = ModelSet.published()
    rng = np.random.default_rng(33)
    sigma = 3.0
    frames = paper_runs(truth, rng, sigma=sigma, angle_step_deg=1.8, r_step_cm=0.4)
    cols = intensity_columns()
    injected, expect_found = set(), set()
    for f in frames:
        k = rng.choice(len(f), size=int(0.015 * len(f)), replace=False)
        bg = np.clip(np.rint(rng.normal(0.0, sigma, (len(k), len(cols)))), 0, 179)
        bg[:, 0] = np.maximum(bg[:, 0], 7)             # what the firmware lets through
        lam = np.stack([brightness(truth, f["range_cm"].iloc[i], np.deg2rad(f["theta_deg"].iloc[i]),
                                   np.deg2rad(f["phi_deg"].iloc[i]), int(f["power"].iloc[i])).ravel()
                        for i in k])
        f.loc[k, cols] = bg.astype(np.int64)
        keys = list(zip(f["run"].iloc[k], f["point"].iloc[k].astype(int), f["repeat"].iloc[k].astype(int)))
        injected |= set(keys)
        expect_found |= {key for key, top in zip(keys, lam.max(axis=1)) if top >= 30.0}
    report = fit_runs(frames, stand_ins=False, observation="gaussian")
    rows = report.samples.rows
    assert len(expect_found) > 20
    assert report.provenance["unheard_rows"] >= len(expect_found)
    bad = {(rows["run"].iloc[k], int(rows["point"].iloc[k]), int(rows["repeat"].iloc[k]))
           for k in report.outlier_rows}
    assert expect_found <= bad
    assert bad <= injected
    observed = np.sqrt(sigma ** 2 + 1 / 12)
    assert abs(float(report.noise.sd_at(50.0)) / observed - 1) < 0.03
    for name, err in curve_errors(report, truth).items():
        assert err < 0.01, f"{name}: {err:.4f} of the peak"


def test_the_fit_tables_carry_units_and_breakpoints_in_degrees(published_fit):
    from calibration.report import fit_tables
    _, _, report = published_fit
    rows = {r["parameter"]: r for t in fit_tables(report).values() for r in t.to_dict("records")}
    assert rows["amplitude.255.a"]["unit"] == "counts cm^2"
    assert rows["amplitude.255.r0"]["unit"] == "cm" and rows["amplitude.255.c"]["unit"] == "counts"
    assert rows["sensor.k"]["unit"] == "rad^4" and rows["sensor.c4"]["unit"] == "rad^-4"
    bp = rows["sensor.breakpoint"]
    assert bp["unit"] == "deg"
    assert bp["value"] == pytest.approx(np.rad2deg(report.derived["sensor.breakpoint"]["value"]))
    assert rows["units.sensor_gain.0"]["unit"] == "1"
    assert rows["units.emitter_offset_deg.3"]["unit"] == "deg"
    assert all(r["unit"] for r in rows.values())


def test_fig_4_draws_the_expected_reading_beside_the_noise_free_model(published_fit):
    from calibration.figures import figures
    _, _, report = published_fit
    figs = figures(report)
    for key in ("4a", "4b", "4c"):
        labels = [line.get_label() for line in figs[key].axes[0].get_lines()]
        assert any(lab.startswith("expected reading") for lab in labels), (key, labels)
        assert any("noise-free" in lab for lab in labels), (key, labels)
    top = figs["4c"].axes[0].child_axes          # the paper's R above r
    assert any("$R$ (cm)" in a.get_xlabel() for a in top)
