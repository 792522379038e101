"""`droplet-rig calibrate` end to end on the emulator: a small budget, its own predicted precision,
and a kill (at a fit and in the middle of a round) then --resume with the same decisions.

The first round is made coarser here (fewer angles and distances) so that a run takes about
twenty minutes of rig time (the first round takes 8.5 of them, and with less after it the
prediction for the last round is made under a fit whose emitter is still 9 % uncertain): the
design's steps are the same.
"""

import json
import math
from importlib import resources

import numpy as np
import pytest

import rig.engine
import rig.kinematics
from analysis.models import ModelSet
from calibration import load_models
from calibration.accuracy import curve_errors
from lab import calibrate as dp
from calibration import design_state
from rig import poses
from lab.cli import main

WORLD = str(resources.files("droplet_data") / "worlds" / "paper-ideal.toml")
BUDGET_S = 1200.0
SEED = 21


def _smaller(mp):
    """A coarser first round and candidate grid (the same design, fewer points to weigh)."""
    mp.setattr(poses, "FIRST_ANGLE_STEP_DEG", 30.0)
    mp.setattr(poses, "FIRST_RANGES_CM", (16.0,))
    mp.setattr(poses, "FIRST_AMPLITUDE_R_CM", {255: (12.0, 18.0, 30.0), 250: (5.0, 8.0, 14.0)})
    mp.setattr(poses, "CANDIDATE_ANGLE_STEP_DEG", 3.0)
    mp.setattr(poses, "CANDIDATE_RANGES_CM", (12.0, 20.0, 28.0))
    mp.setattr(poses, "CANDIDATE_R_STEP_CM", 0.5)
    mp.setattr(poses, "GENERAL_ANGLE_STEP_DEG", 30.0)
    mp.setattr(poses, "GENERAL_RANGES_CM", {255: (12.0, 20.0), 250: (6.0, 10.0)})
    # three adaptive rounds: the coarse first round leaves E unidentified, the first adaptive
    # round goes to it, and a last round planned under a fit that still has A_250 at 35 %
    # overshoots its prediction (2.8x measured); the product's design has six
    mp.setattr(dp, "MAX_ROUNDS", 3)


@pytest.fixture(autouse=True)
def small_design(monkeypatch):
    _smaller(monkeypatch)


def _opts(out, resume=False):
    return dp.Options(out=out, budget_s=BUDGET_S, world=WORLD, seed=SEED, resume=resume)


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """One uninterrupted calibrate (module-scoped: the kill test compares with it)."""
    mp = pytest.MonkeyPatch()
    _smaller(mp)
    out = tmp_path_factory.mktemp("cal") / "straight"
    try:
        summary = dp.calibrate(_opts(out))
    finally:
        mp.undo()
    return out, summary


@pytest.mark.slow
def test_calibrate_spends_its_budget_and_reaches_its_predicted_precision(straight, monkeypatch):
    out, summary = straight
    # it stops at the budget or after its last round (MAX_ROUNDS here), the budget spent
    assert summary["status"] == "complete" and summary["stopped"] in ("budget", "rounds")
    assert 0.9 * BUDGET_S <= summary["rig_time_s"] <= BUDGET_S          # a hard limit
    journal = json.loads((out / "design.json").read_text())
    rounds = journal["rounds"]
    assert len(rounds) >= 2 and all(r["status"] == "measured" for r in rounds[:-1])
    assert rounds[-1]["status"] in ("measured", "cut by the budget")
    for k, r in enumerate(rounds):
        assert r["run"] == f"runs/round-{k:02d}" and (out / r["run"] / "stop.json").is_file()
        assert r["points"] and r["why"] and r["achieved"]["precision"] > 0
    assert sum(r["rig_time_s"] for r in rounds) == pytest.approx(summary["rig_time_s"])
    # the fit reaches the precision the design predicted for it (made under the previous round's
    # fit, whose own uncertainty moves it: at worst about twice)
    last = rounds[-1]
    for curve, pred in last["predicted"]["curves"].items():
        got = last["achieved"]["curves"][curve]
        assert got < 2.0 * pred, (curve, got, pred)
    # under the final fit, the information the design predicts for the rounds it measured is the
    # fit's: the curves' standard errors agree (the design's safety margin below the ceiling off:
    # the fit's own cuts)
    from calibration import design
    monkeypatch.setattr(design, "CEILING_SAFETY", 0.0)
    report = dp._fit(out, len(rounds), stand_ins=False, observation="auto", log=None)
    kin = rig.kinematics.Kinematics()
    state = design_state.fitted_state(report, *dp.candidate_positions(kin))
    M = sum(design_state.round_information(state, r["points"])[0] for r in rounds)
    pred = state.preds.standard_errors(design.covariance(M))
    got = state.preds.standard_errors(report.fit.cov)
    for curve in got:
        assert 0.7 < got[curve] / pred[curve] < 1.4, (curve, got[curve], pred[curve])
    # and the fitted curves are that close to the truth (paper-ideal: the published models)
    models = load_models(out / "models.json")
    errs = curve_errors(report, ModelSet.published())
    for curve, err in errs.items():
        assert err < 4 * summary["curves"][curve], (curve, err, summary["curves"][curve])
    assert models.sensor_model == report.models.sensor_model
    s = json.loads((out / "summary.json").read_text())
    assert s["rig_time_s"] == summary["rig_time_s"] and "units.log_sensor_gain.0" in s["parameters"]
    assert s["noise_sigma"]["stderr"] > 0
    html = (out / "design.html").read_text()
    assert html.count("data:image/png;base64,") == 3 and "round" in html
    prov = s["provenance"]
    assert prov["version"] == rig.__version__ and len(prov["world_sha256"]) == 64
    assert "Provenance" in html and prov["world_sha256"] in html and f"seed {SEED}" in html


@pytest.mark.heavy     # 25 s; tests/e2e/test_kill_identity.py kills calibrate too (heavy)
def test_kill_and_resume_gives_the_same_decisions_and_models(straight, tmp_path, monkeypatch):
    ref_out, ref = straight
    ref_journal = json.loads((ref_out / "design.json").read_text())
    out = tmp_path / "killed"

    # kill 1: at the first fit (round 0 measured, round 1 not yet decided)
    real_fit = dp._fit

    def dying_fit(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(dp, "_fit", dying_fit)
    with pytest.raises(KeyboardInterrupt):
        dp.calibrate(_opts(out))
    monkeypatch.setattr(dp, "_fit", real_fit)
    assert len(json.loads((out / "design.json").read_text())["rounds"]) == 1

    # kill 2: in the middle of round 1's measurements
    real_sweep = dp.run_sweep

    def dying_sweep(plan, g, d, out_dir, **kw):
        if str(out_dir).endswith("round-01") and not kw.get("resume"):
            def progress(p):
                if p.measurements_done >= 20:
                    raise KeyboardInterrupt
            kw["progress"] = progress
        return real_sweep(plan, g, d, out_dir, **kw)

    monkeypatch.setattr(dp, "run_sweep", dying_sweep)
    with pytest.raises(KeyboardInterrupt):
        dp.calibrate(_opts(out, resume=True))
    journal = json.loads((out / "design.json").read_text())
    assert journal["rounds"][1]["points"] == ref_journal["rounds"][1]["points"]

    # resume to the end
    summary = dp.calibrate(_opts(out, resume=True))
    from rig.runstore import summarize
    assert summarize(out / "runs/round-00")["sessions"] == 1      # a complete round is not redone
    assert summarize(out / "runs/round-01")["sessions"] == 2      # the killed one was resumed
    journal = json.loads((out / "design.json").read_text())
    for a, b in zip(journal["rounds"][:2], ref_journal["rounds"][:2]):
        assert a["points"] == b["points"]
    # the same models, to within their standard errors: the killed round's readings after the
    # kill are new readings, and the rounds planned under them may differ, so the two fits
    # differ by at most what two independent estimates do (sd sqrt(se^2 + se_ref^2))
    p_ref, p = ref["parameters"], summary["parameters"]
    for name in p_ref:
        se = math.hypot(p_ref[name]["stderr"], p[name]["stderr"])
        assert abs(p[name]["value"] - p_ref[name]["value"]) < 4 * se, name
    # a complete calibrate resumed is left as it is
    before = (out / "models.json").read_bytes()
    assert dp.calibrate(_opts(out, resume=True))["rig_time_s"] == summary["rig_time_s"]
    assert (out / "models.json").read_bytes() == before


def test_dry_run_says_what_a_budget_buys(capsys):
    assert main(["calibrate", "--dry-run", "--budget", "20m"]) == 0
    text = capsys.readouterr().out
    assert "round 0:" in text and "rig time:" in text and "predicted precision:" in text


def test_reproduce_designed_fits_the_rounds(tmp_path):
    from lab.reproduce import CALIBRATION_DIR, Options, calibration_dirs

    for k in (1, 0, 2):
        (tmp_path / CALIBRATION_DIR / "runs" / f"round-{k:02d}").mkdir(parents=True)
    got = calibration_dirs(tmp_path, "designed")
    assert [p.name for p in got] == ["round-00", "round-01", "round-02"]
    assert [p.name for p in calibration_dirs(tmp_path)] == ["sensor", "emitter", "amplitude",
                                                            "amplitude-low"]
    assert "calibration" not in Options(out=tmp_path).identity()          # old manifests resume
    assert Options(out=tmp_path, calibration="designed").identity()["calibration"] == "designed"

