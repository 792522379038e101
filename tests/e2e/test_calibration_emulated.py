"""End to end: reduced emulated sweeps (rig + firmware_sim, paper-ideal world) -> fit -> the truth.

The four calibration plans at scale 0.1 with one matrix a position (896 rows) are
enough for the 2 % curve and 5 % sigma criteria in the paper-ideal world, whose
truth (the published models, Gaussian noise sigma = 2 per entry) is read here
only to score the fit.
"""

from importlib import resources

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

import rig
from analysis.models import ModelSet
from calibration import fit_runs, load_models, load_runs
from calibration.accuracy import curve_errors
from lab.cli import main

PLANS = ("sensor", "emitter", "amplitude", "amplitude-low")


@pytest.mark.heavy     # 11 s; reproduce --quick end to end fits emulated sweeps in the suite
def test_reduced_emulated_sweeps_recover_the_paper_ideal_truth(tmp_path, capsys):
    world = resources.files("droplet_data") / "worlds" / "paper-ideal.toml"
    dirs = []
    for k, plan in enumerate(PLANS):
        d = tmp_path / plan
        rc = main(["sweep", "--plan", plan, "--emulate", "--world", str(world), "--scale", "0.1",
                   "--repeats", "1", "--seed", str(40 + k), "--out", str(d)])
        assert rc == 0, capsys.readouterr().err
        dirs.append(d)
    out = tmp_path / "models.json"
    assert main(["fit", *map(str, dirs), "-o", str(out), "--no-stand-ins"]) == 0
    fitted = load_models(out)
    assert fitted.extra["provenance"]["rows_total"] > 800
    # one BLAS thread, as `droplet-rig fit` runs it: the same arithmetic, the same models
    with threadpool_limits(limits=1, user_api="blas"):
        report = fit_runs(load_runs(dirs, reader=rig.load_run), stand_ins=False)
    truth = ModelSet.published()      # paper-ideal's truth: the published models, no unit spread
    for name, err in curve_errors(report, truth).items():
        assert err < 0.02, f"{name}: {err:.4f}"
    sigma_observed = np.sqrt(2.0 ** 2 + 1 / 12)     # sigma 2 per entry, rounded to counts
    assert abs(report.noise.sigma / sigma_observed - 1) < 0.05
    assert report.models.adc_ceiling == 179.0        # ceiling 199 - ambient 20
    assert fitted.sensor_model == report.models.sensor_model
