"""`droplet-rig fleet calibrate` on the emulated rig: a fleet on droplet-2013.toml's shapes, the
reference pair's models, one more robot; resume, refine, estimate --fleet and the report."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from benchmarks.fleet import fleet_world_text
from benchmarks.observation import world_models
from calibration import fleet as cf
from calibration.modelfile import save_models
from firmware_sim.world import load_world
from lab import fleet as lf
from lab.cli import main
from lab.fleet_report import pair_errors, truth_factors, truth_fleet

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def fleet_setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet")
    world = d / "fleet.toml"
    world.write_text(fleet_world_text(ROOT / "data/worlds/droplet-2013.toml", 3, seed=12))
    w = load_world(world).mounted(1, 2)
    tf = truth_factors(w)
    # the reference pair's calibration: the world's shapes, robot 1's sensors, robot 2's emitters
    m = dataclasses.replace(world_models(w), sensor_gain=tf[1][0], emitter_gain=tf[2][2],
                            sensor_offset_rad=np.radians(tf[1][1]))
    save_models(m, d / "models.json")
    doc = json.loads((d / "models.json").read_text())
    doc["robots"] = {"rx": 1, "tx": 2}
    (d / "models.json").write_text(json.dumps(doc))
    out = d / "out"
    argv = ["fleet", "calibrate", "--emulate", "--world", str(world), "--seed", "3",
            "--models", str(d / "models.json"), "--robots", "3,1", "--out", str(out),
            "--budget-per-robot", "90s"]
    assert main(argv) == 0
    return d, world, out, tf, argv


def test_fleet_json_holds_the_robot_within_its_budget(fleet_setup):
    d, world, out, tf, _ = fleet_setup
    doc = json.loads((out / "fleet.json").read_text())
    assert doc["kind"] == "droplet-fleet" and doc["reference"] == {"rx": 1, "tx": 2}
    assert "units" not in doc["shapes"]
    r = doc["robots"]["3"]
    assert 0 < r["rig_time_s"] <= 90.0
    g = np.r_[r["sensor_gain"], r["emitter_gain"]]
    gt = np.r_[tf[3][0], tf[3][2]]
    assert np.sqrt(np.mean((g / gt - 1) ** 2)) < 0.05       # 90 s: a few per cent
    gse = np.r_[r["sensor_gain_se"], r["emitter_gain_se"]]
    assert np.all(np.abs(g - gt) < 5 * gse)                  # the errors the fit reports
    s = np.r_[r["sensor_offset_deg"], r["emitter_skew_deg"]]
    sse = np.r_[r["sensor_offset_se_deg"], r["emitter_skew_se_deg"]]
    assert np.all(np.abs(s - np.r_[tf[3][1], tf[3][3]]) < 5 * sse)
    # every run records the robots on the rig
    starts = {p.parent.name: json.loads(p.read_text()) for p in (out / "runs").glob("*/start.json")}
    mounts = {"reference": (1, 2), "3-rx": (3, 2), "3-tx": (1, 3), "1-tx": (3, 1)}
    assert {k: (v["rx_robot"], v["tx_robot"]) for k, v in starts.items()} == {
        f"{k}-{i:02d}": m for k, m in mounts.items() for i in range(len(lf.STAGE_SHARES))}
    # one gantry port for the whole calibration: only its first run homes
    homed = {k for k in starts if '"event": "home"' in (out / "runs" / k / "events.jsonl").read_text()}
    assert homed == {"reference-00"}
    assert sorted(doc["robots"]) == ["1", "3"]        # 1: the calibration's sensors, its emitters
    np.testing.assert_allclose(doc["robots"]["1"]["sensor_gain"], tf[1][0])


def test_resume_skips_and_a_rerun_refines_that_robot_only(fleet_setup, capsys):
    d, world, out, tf, argv = fleet_setup
    before = json.loads((out / "fleet.json").read_text())
    assert main(argv + ["--resume"]) == 0
    first = sorted(p.name for p in (out / "runs").iterdir())
    assert first == sorted(f"{k}-{i:02d}" for k in ("1-tx", "3-rx", "3-tx", "reference")
                           for i in range(len(lf.STAGE_SHARES)))
    assert json.loads((out / "fleet.json").read_text())["robots"] == before["robots"]
    i = argv.index("--robots")
    assert main(argv[:i + 1] + ["3"] + argv[i + 2:]) == 0     # again on robot 3: refined
    runs = sorted(p.name for p in (out / "runs").iterdir())
    k = len(lf.STAGE_SHARES)
    assert runs == sorted(first + [f"3-rx-{k:02d}", f"3-tx-{k:02d}"])   # one run a role
    doc = json.loads((out / "fleet.json").read_text())
    assert doc["robots"]["1"] == before["robots"]["1"]
    after = doc["robots"]["3"]
    assert after["rig_time_s"] > before["robots"]["3"]["rig_time_s"]
    # the refinement is designed to cut the summed variance of the criterion (gains' relative
    # errors, offsets' over OFFSET_PER_GAIN): that sum falls, and no factor's error grows beyond
    # what the misfit's scale of the covariance can add
    def errors(r):
        off = np.radians(np.r_[r["sensor_offset_se_deg"], r["emitter_skew_se_deg"]])
        return np.r_[r["sensor_gain_se"], r["emitter_gain_se"], off / cf.OFFSET_PER_GAIN]
    now, was = errors(after), errors(before["robots"]["3"])
    assert np.sum(now ** 2) < 0.9 * np.sum(was ** 2)
    assert np.all(now < 1.05 * was)


def test_estimate_with_the_fleet_and_the_report(fleet_setup, tmp_path):
    d, world, out, tf, _ = fleet_setup
    run = out / "runs" / "3-rx-00"
    est = tmp_path / "est.csv"
    assert main(["estimate", str(run), "--fleet", str(out / "fleet.json"), "--method", "ml",
                 "--crlb", "-o", str(est)]) == 0
    df = pd.read_csv(est)
    assert set(df["fleet_flag"]) == {"unknown_tx"}      # robot 2 (the reference TX) is not listed
    assert df["est_flag"].eq("ok").mean() > 0.9
    assert main(["fleet", "report", str(out), "--world", str(world)]) == 0
    rep = out / "report"
    assert {p.name for p in rep.glob("*.png")} == {f"channel-{k}.png" for k in range(6)} | {
        "pair-errors.png"}
    text = (rep / "report.txt").read_text()
    assert "fleet factors / shared factors / the truth's factors" in text and "outliers" in text


def test_the_reports_truth_column_is_the_worlds_factors(fleet_setup):
    d, world, out, tf, _ = fleet_setup
    from analysis.fleet import load_fleet
    truth = truth_fleet(load_fleet(out / "fleet.json"), load_world(world))
    m, _ = truth.pair_models(3, 1)
    np.testing.assert_allclose(m.sensor_gain, tf[3][0])
    np.testing.assert_allclose(np.degrees(m.emitter_offset_rad), tf[1][3])
    errs = pair_errors(truth, str(world), seed=2, pairs=2, poses=10)
    for method in ("paper", "ml"):
        rms = errs["rms"][method]
        assert rms["fleet"] == rms["truth"] != rms["shared"]      # a fleet of the truth's factors


def test_bad_input_is_one_line(fleet_setup, capsys):
    d, world, out, tf, argv = fleet_setup
    tmp = d / "bad"
    assert main(["fleet", "calibrate", "--emulate", "--models", str(d / "models.json"),
                 "--robots", "3,x", "--out", str(tmp)]) == 2
    err = capsys.readouterr().err
    assert "not a robot id" in err and len(err.strip().splitlines()) == 1
    assert not tmp.exists()


def test_ml_with_the_fleet_against_the_bound_under_the_truth(fleet_setup, tmp_path):
    from benchmarks.fleet import ml_against_bound
    d, world, out, tf, _ = fleet_setup
    r = ml_against_bound(out / "fleet.json", world, tmp_path / "ml", pairs=2, poses=15, seed=4)
    assert r["rows"] == 30 and r["ml_ok"] >= 27
    assert set(pd.read_csv(tmp_path / "ml" / "pairs.csv")["rx_robot"]) <= {1, 3}
    for q in ("range_cm", "bearing_deg", "heading_deg"):
        v = r["quantities"][q]
        assert 0 < v["bound_rms"] and 0.5 < v["ratio"] < 2.0      # near the bound, not at 0
