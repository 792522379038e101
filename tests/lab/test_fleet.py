"""lab.fleet (the phases, the swaps, the journal's bookkeeping), lab.commands.fleet's input
checks, analysis.fleet (the fleet file and per-row factors) and the report's outliers."""

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from analysis.errors import InputError
from analysis.fleet import (UNKNOWN_RX, UNKNOWN_TX, fleet_document, fleet_estimate, load_fleet)
from analysis.models import ModelSet
from lab import fleet as lf
from lab.commands.fleet import parse_robots
from lab.fleet_report import outliers, report_text


def test_phases_reference_first_and_reference_robots_against_another():
    ph = lf._phases([1, 5, 2, 7], (1, 2))
    keys = [p.key for p in ph]
    assert keys == ["reference", "5-rx", "5-tx", "7-rx", "7-tx", "1-tx", "2-rx"]
    by = {p.key: p for p in ph}
    assert (by["5-rx"].rx, by["5-rx"].tx) == (5, 2)        # as RX against the reference TX
    assert (by["5-tx"].rx, by["5-tx"].tx) == (1, 5)        # as TX against the reference RX
    assert (by["1-tx"].rx, by["1-tx"].tx) == (5, 1)        # the reference RX's emitters: robot 5
    assert (by["2-rx"].rx, by["2-rx"].tx) == (2, 5)
    with pytest.raises(InputError, match="list at least one robot besides"):
        lf._phases([1, 2], (1, 2))


def test_mounter_prompts_for_what_changes_and_runs_a_command(tmp_path):
    asked = []
    opts = lf.Options(out=tmp_path, models=tmp_path / "m.json", robots=[3], gantry="g",
                      droplet="d")
    m = lf._Mounter(opts, None, asked.append, None)
    m(1, 2)
    m(1, 2)                    # nothing changes: no prompt
    m(7, 2)
    assert asked == ["mount robot 1 as RX on the left table, then press Enter",
                     "mount robot 2 as TX on the right table, then press Enter",
                     "mount robot 7 as RX on the left table, then press Enter"]
    log = tmp_path / "mounts.txt"
    opts = dataclasses.replace(opts, yes=True,
                               mount_command=f"sh -c 'echo {{rx}} {{tx}} >> {log}'")
    m = lf._Mounter(opts, None, lambda s: pytest.fail("prompted"), None)
    m(3, 2)
    m(1, 3)
    assert log.read_text().split() == ["3", "2", "1", "3"]
    bad = lf._Mounter(dataclasses.replace(opts, mount_command="false"), None, None, None)
    with pytest.raises(InputError, match="mount-command"):
        bad(4, 2)


class _Handle:
    def __init__(self):
        self.calls = []

    def mount(self, rx, tx):
        self.calls.append((rx, tx))


def test_mounter_swaps_the_emulator_itself(tmp_path):
    h = _Handle()
    m = lf._Mounter(lf.Options(out=tmp_path, models=tmp_path, robots=[3]), h,
                    lambda s: pytest.fail("prompted"), None)
    m(3, 2)
    m(1, 3)
    assert h.calls == [(3, 2), (1, 3)]


def test_real_rig_yes_needs_a_mount_command_and_models_need_the_pair(tmp_path):
    opts = lf.Options(out=tmp_path / "f", models=tmp_path / "m.json", robots=[3], yes=True,
                      gantry="/dev/null", droplet="/dev/null")
    with pytest.raises(InputError, match="--mount-command"):
        lf.fleet_calibrate(opts)
    p = tmp_path / "m.json"
    p.write_text(json.dumps(ModelSet.published().to_dict()))
    with pytest.raises(InputError, match="no robot ids of the reference pair"):
        lf.reference_pair(p, None)
    assert lf.reference_pair(p, (4, 9)) == (4, 9)
    d = json.loads(p.read_text())
    d["robots"] = {"rx": 4, "tx": 9}
    p.write_text(json.dumps(d))
    assert lf.reference_pair(p, None) == (4, 9)


def test_pace_and_robot_bookkeeping():
    assert lf.excess_s({}) == lf.FIRST_EXCESS_S
    assert lf.excess_s({"pace": [[120.0, 100.0], [130.0, 100.0]]}) == pytest.approx(30.0)
    assert lf.excess_s({"pace": [[50.0, 100.0]]}) == 0.0
    kept = {"pace": [[120.0, 100.0, True], [104.0, 100.0, False], [101.0, 100.0, False]]}
    assert lf.excess_s(kept, homes=False) == pytest.approx(4.0)
    assert lf.excess_s(kept, homes=True) == pytest.approx(20.0)
    assert lf.excess_s({"pace": [[120.0, 100.0, True]]}, homes=False) == lf.FIRST_EXCESS_KEPT_S
    side = {"gain": [1.0] * 6, "offset_deg": [0.0] * 6, "gain_se": None, "offset_se_deg": None}
    j = {"phases": {"reference": {"status": "fitted", "rig_time_s": 400.0},
                    "5-rx": {"status": "fitted", "rig_time_s": 140.0},
                    "5-tx": {"status": "measuring"}},
         "sides": {"1.sensor": side, "2.emitter": side, "5.sensor": side}}
    lf._finish_robots(j, [5], (1, 2))
    assert j["done"] == {}
    j["phases"]["5-tx"] = {"status": "fitted", "rig_time_s": 150.0}
    j["sides"]["5.emitter"] = side
    lf._finish_robots(j, [5], (1, 2))
    assert j["done"] == {"5": 290.0}


def test_parse_robots():
    assert parse_robots("3, 4,0x10") == [3, 4, 16]
    for bad, msg in [("", "give the robots"), ("3,x", "not a robot id"), ("70000", "not a robot"),
                     ("3,3", "twice")]:
        with pytest.raises(InputError, match=msg):
            parse_robots(bad)


def _fleet_file(tmp_path, robots):
    models = ModelSet.published()
    sides = {}
    for rid, (g, o) in robots.items():
        for side in ("sensor", "emitter"):
            sides[f"{rid}.{side}"] = {"gain": list(g), "offset_deg": list(o), "gain_se": [0.01] * 6,
                                      "offset_se_deg": [0.1] * 6}
    j = {"reference": [1, 2], "sides": sides, "done": {str(r): 200.0 for r in robots},
         "phases": {"reference": {"rig_time_s": 500.0}}}
    doc = fleet_document(models, j, 6)
    p = tmp_path / "fleet.json"
    p.write_text(json.dumps(doc))
    return p


def test_fleet_file_pair_models_and_unknown_robots(tmp_path):
    p = _fleet_file(tmp_path, {1: ([1.0] * 6, [0.0] * 6), 2: ([1.2] * 6, [1.0] * 6),
                               3: ([0.9] * 6, [2.0] * 6)})
    fleet = load_fleet(p)
    assert sorted(fleet.robots) == [1, 2, 3]
    assert json.loads(p.read_text())["reference_rig_time_s"] == 500.0
    m, flag = fleet.pair_models(2, 3)
    assert flag == 0
    np.testing.assert_allclose(m.sensor_gain, 1.2)
    np.testing.assert_allclose(m.emitter_gain, 0.9)
    np.testing.assert_allclose(np.degrees(m.sensor_offset_rad), 1.0)
    m, flag = fleet.pair_models(99, "x")
    assert flag == UNKNOWN_RX | UNKNOWN_TX
    np.testing.assert_allclose(m.sensor_gain, 1.0)        # the median of 1, 1.2, 0.9


def test_fleet_estimate_uses_each_rows_pair(tmp_path):
    from analysis.estimators import ESTIMATORS
    from analysis.forward import brightness
    p = _fleet_file(tmp_path, {1: ([1.0] * 6, [0.0] * 6), 2: ([1.3] * 6, [0.0] * 6),
                               3: ([0.8] * 6, [0.0] * 6)})
    fleet = load_fleet(p)
    pairs = [(2, 3), (3, 2), (2, 77)]
    L = np.stack([brightness(fleet.pair_models(a, b)[0], 15.0, 0.3, 2.0) for a, b in pairs])
    frame = pd.DataFrame({"rx_robot": [a for a, _ in pairs], "tx_robot": [b for _, b in pairs]})
    est, flag = fleet_estimate(fleet, frame, L, 255, ESTIMATORS["ml"])
    np.testing.assert_allclose(est.range_cm, 15.0, atol=1e-3)
    assert flag.tolist() == [0, 0, UNKNOWN_TX]
    with pytest.raises(InputError, match="rx_robot column"):
        fleet_estimate(fleet, frame.drop(columns="rx_robot"), L, 255, ESTIMATORS["ml"])


def test_fleet_pairs_carry_the_tx_emitter_skews(tmp_path):
    p = _fleet_file(tmp_path, {1: ([1.0] * 6, [0.0] * 6), 2: ([1.0] * 6, [2.5] * 6)})
    m, _ = load_fleet(p).pair_models(1, 2)
    np.testing.assert_allclose(np.degrees(m.emitter_offset_rad), 2.5)
    np.testing.assert_allclose(np.degrees(m.sensor_offset_rad), 0.0, atol=1e-12)


def test_predict_fleet_uses_each_rows_pair(tmp_path, capsys):
    from analysis.forward import brightness
    from analysis.table import intensity_columns
    from lab.cli import main
    p = _fleet_file(tmp_path, {1: ([1.0] * 6, [0.0] * 6), 2: ([1.3] * 6, [1.0] * 6),
                               3: ([0.8] * 6, [-2.0] * 6)})
    fleet = load_fleet(p)
    poses = pd.DataFrame({"range_cm": [15.0, 15.0, 20.0], "theta_deg": [10.0, 10.0, -40.0],
                          "phi_deg": [170.0, 170.0, 90.0], "rx_robot": [2, 3, 2],
                          "tx_robot": [3, 2, 99]})
    src = tmp_path / "pairs.csv"
    poses.to_csv(src, index=False)
    out = tmp_path / "expected.csv"
    assert main(["predict", "--fleet", str(p), str(src), "-o", str(out)]) == 0
    got = pd.read_csv(out)
    cols = intensity_columns(6)
    for k, (a, b) in enumerate([(2, 3), (3, 2), (2, 99)]):
        want = brightness(fleet.pair_models(a, b)[0], poses.range_cm[k],
                          np.radians(poses.theta_deg[k]), np.radians(poses.phi_deg[k]))
        np.testing.assert_allclose(got.loc[k, cols].to_numpy(float), want.reshape(-1), rtol=1e-12)
    assert got["fleet_flag"].tolist() == ["ok", "ok", "unknown_tx"]
    assert not np.allclose(got.loc[0, cols].to_numpy(float), got.loc[1, cols].to_numpy(float))
    assert main(["predict", "--fleet", str(p), "--models", str(p), str(src)]) == 2
    assert "leave out --models" in capsys.readouterr().err


def test_load_fleet_refuses_bad_files(tmp_path):
    p = tmp_path / "f.json"
    p.write_text("{}")
    with pytest.raises(InputError, match="not a fleet file"):
        load_fleet(p)
    good = json.loads(_fleet_file(tmp_path, {1: ([1.0] * 6, [0.0] * 6)}).read_text())
    good["robots"]["1"]["sensor_gain"] = [1.0, -1.0, 1, 1, 1, 1]
    p.write_text(json.dumps(good))
    with pytest.raises(InputError, match=r"robots.1: sensor_gain must be 6 finite numbers > 0"):
        load_fleet(p)


def test_outliers_find_a_bad_channel(tmp_path):
    rng = np.random.default_rng(3)
    robots = {r: (np.exp(rng.normal(0, 0.02, 6)), rng.normal(0, 0.5, 6)) for r in range(1, 10)}
    g = robots[4][0].copy()
    g[2] *= 0.6                                       # a bad LED
    robots[4] = (g, robots[4][1])
    fleet = load_fleet(_fleet_file(tmp_path, robots))
    found = {(o["robot"], o["factor"], o["channel"]) for o in outliers(fleet)}
    assert (4, "sensor_gain", 2) in found and (4, "emitter_gain", 2) in found
    assert {o for o in found if o[1].endswith("gain")} == {(4, "sensor_gain", 2),
                                                           (4, "emitter_gain", 2)}
    assert "robot 4: sensor gain, channel 2" in report_text(fleet, outliers(fleet), None)


def test_runs_are_found_by_their_robots(tmp_path):
    from lab.catalog import find_runs
    for name, rx, tx in (("a", 7, 2), ("b", 3, 7), ("c", None, None)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "start.json").write_text(json.dumps(
            {"format": 1, "plan": {"name": "range", "params": {}}, "rx_robot": rx,
             "tx_robot": tx, "md": {"batch": 1}}))
    assert [p.name for p in find_runs(tmp_path, rx_robot=7)] == ["a"]
    assert [p.name for p in find_runs(tmp_path, tx_robot="7")] == ["b"]
    assert [p.name for p in find_runs(tmp_path, batch=1)] == ["a", "b", "c"]


def test_start_json_robot_ids_from_the_user_or_get_id():
    from rig.session import _robot_ids
    assert _robot_ids({"rx_robot": 5, "tx_robot": 9}, {"id": "4A3B"}) == {"rx_robot": 5,
                                                                          "tx_robot": 9}
    assert _robot_ids(None, {"id": "4A3B"}) == {"rx_robot": 0x4A3B, "tx_robot": None}
    assert _robot_ids({}, {"id": None}) == {"rx_robot": None, "tx_robot": None}


def test_a_phase_on_the_kept_port_is_estimated_from_where_the_last_ended_without_homing():
    from rig.kinematics import Kinematics
    from rig.plans import dry_run
    from rig.poses import machine_positions, round_plan, round_points
    kin = Kinematics()
    table = pd.DataFrame({"range_cm": [12.0, 20.0, 28.0], "theta_deg": [0.0, 90.0, -150.0],
                          "phi_deg": [30.0, -60.0, 120.0], "power": 255, "repeats": [2, 3, 1],
                          "kind": "general"})
    m = machine_positions(kin, table)
    homed = lf.phase_estimate(round_points(kin, table), kin)
    assert homed == pytest.approx(dry_run(round_plan(round_points(kin, table)), kin).total_s)
    # from the last point's position: the tour starts there, no homing, no move to the first
    pts = round_points(kin, table, start=m[2])
    assert pts[0][:3] == [28.0, -150.0, 120.0]
    kept = lf.phase_estimate(pts, kin, start=m[2])
    matrices = dry_run(round_plan(pts), kin)
    assert kept == pytest.approx(matrices.measure_s + matrices.retry_s
                                 + kin.move_time(*[kin.place(p.pose).machine for p in
                                                   list(round_plan(pts).points())[:2]])
                                 + kin.move_time(*[kin.place(p.pose).machine for p in
                                                   list(round_plan(pts).points())[1:]]))
    assert kept < homed


def test_a_run_stopped_by_its_rig_time_limit_is_done(tmp_path):
    assert not lf._stopped_by_budget(tmp_path)                 # no stop.json
    (tmp_path / "stop.json").write_text(json.dumps({"status": "interrupted", "stopped": "budget"}))
    assert lf._stopped_by_budget(tmp_path)
    (tmp_path / "stop.json").write_text(json.dumps({"status": "interrupted"}))   # a Ctrl-C
    assert not lf._stopped_by_budget(tmp_path)
