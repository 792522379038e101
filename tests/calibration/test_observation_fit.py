"""The fit with the observation model: firmware readings recovered, the member chosen from the data.

Firmware readings come from the emulator's own pipeline (``firmware_sim.sensing``: median of 3
rounded conversions, max - min of 8 readings) on worlds whose constants, gains, ambient and
conversion noise the fit was not tuned on; the truth is read only to score the fit.
"""

import json

import numpy as np
import pytest
from matplotlib.figure import Figure

from analysis.models import FirmwareStatistic, Gaussian, ModelSet, OffsetInverseSquare, PaperEmitter, PaperSensor
from calibration import fit_report_text, fit_runs, load_models
from calibration.accuracy import curve_errors, unit_errors
from calibration.noise_figures import noise_data, noise_figures
from calibration.observation_fit import ClippedReading
from calibration.synthetic import paper_runs
from firmware_sim import sensing
from firmware_sim.world import World
from lab.cli import main
from tests.lab.commands.test_fit import write_run_dir

PAIRS = [(i, j) for i in range(6) for j in range(6) if (i + 2 * j) % 3 == 0]


def firmware_world(sigma: float, ambient: float) -> World:
    return World.from_dict({"noise": {"model": "firmware", "sigma": sigma}, "adc": {"ambient": ambient}})


def firmware_measure(world: World):
    """measure(L, rng): every noise-free matrix through the emulator's firmware pipeline."""
    def measure(L, rng):
        return np.stack([sensing.measure_matrix(world, rng, lam)[0] for lam in L])
    return measure


def truth_models(*, c4, k_s, c2, c4_e, k_e, a, r0, c, gains, skew_deg) -> ModelSet:
    base = ModelSet.published()
    return ModelSet(base.platform, PaperSensor(1.0, c4, k_s), PaperEmitter(0.9375, c2, c4_e, k_e),
                    {255: OffsetInverseSquare(a, r0, c), 250: OffsetInverseSquare(0.08 * a, r0 + 1.0, 9.0)},
                    sensor_gain=np.asarray(gains[0]), emitter_gain=np.asarray(gains[1]),
                    sensor_offset_rad=np.deg2rad(np.asarray(skew_deg)))


TRUTH = truth_models(c4=1.15, k_s=0.14, c2=0.42, c4_e=0.9, k_e=0.27, a=13000.0, r0=-0.7, c=-0.5,
                     gains=([1.04, 0.97, 1.02, 0.95, 1.03, 0.99], [0.98, 1.05, 0.96, 1.01, 1.03, 0.97]),
                     skew_deg=[1.5, -0.5, 2.0, 0.0, -1.5, 1.0])
WORLD = firmware_world(sigma=1.25, ambient=16.4)


def runs(truth, seed, measure=None):
    return paper_runs(truth, np.random.default_rng(seed), angle_step_deg=3.6, r_step_cm=0.8,
                      pairs=PAIRS, low_pairs=PAIRS, measure=measure)


@pytest.fixture(scope="module")
def firmware_runs():
    return runs(TRUTH, 21, firmware_measure(WORLD))


@pytest.fixture(scope="module")
def firmware_fit(firmware_runs):
    return fit_runs(firmware_runs, stand_ins=False)


def pipeline_sd(world, lam, n=300, seed=5):
    rng = np.random.default_rng(seed)
    x = np.array([sensing.measure_matrix(world, rng, np.full((6, 6), lam))[0] for _ in range(n)], float)
    return float(x.std())


def test_firmware_readings_recovered_within_the_targets(firmware_fit):
    rep = firmware_fit
    assert rep.observation_choice["chosen"] == "firmware" and not rep.observation_choice["forced"]
    assert isinstance(rep.models.noise, FirmwareStatistic)
    for name, err in curve_errors(rep, TRUTH).items():
        assert err < 0.02, f"{name}: {100 * err:.2f} % of the truth's peak"
    assert abs(float(rep.models.noise_sigma(50.0)) / pipeline_sd(WORLD, 50.0) - 1) < 0.10
    assert abs(rep.models.noise.sigma / WORLD.noise.sigma - 1) < 0.05
    assert abs(rep.noise.mean) < 0.05                 # residuals about the model's mean: zero mean
    errs = unit_errors(rep, TRUTH)
    assert errs["sensor_gain"] < 0.01 and errs["emitter_gain"] < 0.01
    assert errs["sensor_offset_deg"] < 0.3


def test_the_gaussian_entry_on_firmware_readings_is_biased_and_loses_on_aic(firmware_runs, firmware_fit):
    forced = fit_runs(firmware_runs, stand_ins=False, observation="gaussian")
    assert forced.observation_choice == {**forced.observation_choice, "chosen": "gaussian", "forced": True}
    assert isinstance(forced.models.noise, Gaussian)
    assert max(curve_errors(forced, TRUTH)[k] for k in ("sensor", "emitter")) > 0.03
    aic = {k: v["aic"] for k, v in firmware_fit.observation_choice["candidates"].items()}
    assert aic["firmware"] < aic["gaussian"] - 100


def test_gaussian_readings_choose_the_gaussian_member_and_keep_its_fit():
    truth = truth_models(c4=0.85, k_s=0.11, c2=0.55, c4_e=1.1, k_e=0.22, a=15000.0, r0=-1.2, c=-1.5,
                         gains=([1.0] * 6, [1.0] * 6), skew_deg=[0.0] * 6)
    frames = runs(truth, 4)
    auto = fit_runs(frames, stand_ins=False)
    assert auto.observation_choice["chosen"] == "gaussian"
    forced = fit_runs(frames, stand_ins=False, observation="gaussian")
    np.testing.assert_array_equal(auto.fit.values, forced.fit.values)
    assert auto.models.noise == forced.models.noise
    cand = auto.observation_choice["candidates"]
    assert cand["firmware"]["aic"] > cand["gaussian"]["aic"] + 100
    assert cand["firmware"]["observation"]["model"] == "firmware-statistic"


def test_observation_model_in_the_models_file_and_the_report(tmp_path, firmware_runs, firmware_fit):
    dirs = []
    for f in firmware_runs:
        d = tmp_path / "runs" / f["run"].iloc[0]
        write_run_dir(d, f)
        dirs.append(str(d))
    out = tmp_path / "models.json"
    assert main(["fit", *dirs, "-o", str(out), "--no-stand-ins", "--observation", "firmware"]) == 0
    d = json.loads(out.read_text())
    assert d["observation"]["model"] == "firmware-statistic"
    assert d["observation_choice"]["chosen"] == "firmware" and d["observation_choice"]["forced"]
    loaded = load_models(out)
    assert loaded.noise == firmware_fit.models.noise
    np.testing.assert_allclose(loaded.entry_mean(50.0), firmware_fit.models.entry_mean(50.0))
    text = fit_report_text(firmware_fit)
    assert "Observation model" in text and "firmware: chosen by AIC" in text


def test_an_unknown_observation_choice_is_a_one_line_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["fit", str(tmp_path), "-o", str(tmp_path / "m.json"), "--observation", "poisson"])
    assert exc.value.code == 2
    assert "--observation" in capsys.readouterr().err


def test_noise_figures_per_power(firmware_fit):
    figs = noise_figures(firmware_fit)
    assert sorted(figs) == ["noise-250", "noise-255"]
    for fig in figs.values():
        assert isinstance(fig, Figure)
        entry, qq = fig.axes[:2]
        assert entry.lines and entry.collections       # data, mean line, sd band
        x, y = qq.lines[0].get_data()                  # quantiles of the standardised residuals
        assert x.size == y.size > 100 and np.all(np.diff(y) >= 0)
    for p in (250, 255):                               # the residuals the QQ plot shows: mean 0, sd 1
        d = noise_data(firmware_fit, p)
        z = (d["y"] - d["mean"]) / d["sd"]
        assert abs(z.mean()) < 0.1 and abs(z.std() - 1) < 0.1


def test_calibration_figures_keep_their_legends_off_the_data(firmware_fit):
    from calibration.figures import figure_4a, figure_4b, figure_4c
    from tests.conftest import legends_clear_of_axes
    figs = {"4a": figure_4a(firmware_fit), "4b": figure_4b(firmware_fit),
            "4c": figure_4c(firmware_fit), **noise_figures(firmware_fit)}
    for key, fig in figs.items():
        assert fig.axes[0].get_legend() is not None, key
        assert legends_clear_of_axes(fig) == [], key


@pytest.mark.heavy          # a minute of fits on 2 cores; the rules it rests on are unit-tested
def test_firmware_readings_of_curves_no_family_fits_choose_the_statistic_on_the_curves():
    """A world in none of the families through the firmware's pipeline: the family's misfit stops
    the statistic's passes at the family stage, so the Gaussian member is chosen there; once the
    curves win, the member is chosen again on them, and the statistic wins. The curves then
    predict the noise-free entries close to the truth, tails included (behind a unit, where
    every entry was cut, nothing is held)."""
    from tests.calibration.test_flexible import curve_truth, worst_error
    truth = curve_truth()
    rep = fit_runs(paper_runs(truth, np.random.default_rng(3), angle_step_deg=5.4, r_step_cm=0.8,
                              pairs=PAIRS, low_pairs=PAIRS, measure=firmware_measure(WORLD)),
                   stand_ins=False)
    choice = rep.observation_choice
    assert choice["on"] == "the chosen curves" and choice["families"]["chosen"] == "gaussian"
    assert choice["chosen"] == "firmware"
    assert isinstance(rep.models.noise, FirmwareStatistic)
    assert set(rep.model_choice.chosen.values()) == {"flexible"}
    assert worst_error(rep.models, truth) < 0.02
    assert abs(float(rep.models.noise_sigma(50.0)) / pipeline_sd(WORLD, 50.0) - 1) < 0.10


def test_the_clipped_readings_mean_and_slope_are_those_of_the_rounded_clipped_normal():
    c = ClippedReading(2.0)
    lam = np.array([0.0, 1.0, 2.0, 3.0, 6.0, 40.0])
    y = np.maximum(0.0, np.rint(lam[:, None] + np.random.default_rng(9).normal(0, 2.0, (6, 400_000))))
    m = c.moments(lam)
    np.testing.assert_allclose(m.mean, y.mean(axis=1), atol=0.01)     # 0.79 at no light
    assert m.mean[0] > 0.75 and abs(m.mean[-1] - 40.0) < 1e-12
    h = 1e-5
    np.testing.assert_allclose(m.mean_slope, (c.mean(lam + h) - c.mean(lam - h)) / (2 * h), atol=1e-7)
    assert np.all(np.diff(m.mean) > 0) and 0.49 < m.mean_slope[0] < 0.51
