"""calibrate's round 0 thinned at a checkpoint, end to end on a fast clean emulated rig: a
small round 0 under a budget below its rig time (the start's check of the budget against
round 0's dry run told a smaller one). The decision is in design.json before its part is
measured, the part measures what was recorded and nothing twice, round 0's own run says why
it stopped."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from lab import calibrate as dp
from lab import round0
from rig.kinematics import Kinematics
from rig.poses import first_round, round_plan, round_points
from rig.runstore import load_run, read_stop


def _small_first_round():
    t = first_round()          # every fourth pose of each kind: 42 poses
    keep = np.concatenate([np.flatnonzero(t["kind"].to_numpy() == k)[::4]
                           for k in sorted(t["kind"].unique())])
    return t.iloc[np.sort(keep)].reset_index(drop=True)


def test_a_round_0_too_slow_for_its_budget_is_thinned_and_recorded_first(tmp_path, monkeypatch):
    monkeypatch.setattr(dp, "first_round", _small_first_round)
    monkeypatch.setattr(round0, "CHECK_EVERY", 6)
    real_dry = dp.dry_run
    monkeypatch.setattr(dp, "dry_run", lambda plan, kin: dataclasses.replace(
        real_dry(plan, kin), move_s=0.0, measure_s=1.0, retry_s=0.0))
    kin = Kinematics()
    est = real_dry(round_plan(round_points(kin, _small_first_round())), kin).total_s
    seen = {}
    real_measure = dp._measure

    def spy(out, k, points, **kw):       # what design.json held when each part began
        seen[kw.get("rel") or dp._rel(k)] = json.loads((out / dp.DESIGN).read_text())
        return real_measure(out, k, points, **kw)

    monkeypatch.setattr(dp, "_measure", spy)
    out = tmp_path / "cal"
    budget = 0.7 * est
    opts = dp.Options(out=out, budget_s=budget, seed=5)
    try:
        dp.calibrate(opts)
    except dp.EngineError as exc:          # a few clean points may be too few to fit: the
        assert "too little to fit" in str(exc)      # journal is what this test is about
    journal = json.loads((out / dp.DESIGN).read_text())
    r0 = journal["rounds"][0]
    part = r0["parts"][0]
    assert part["run"] == round0.part_run(0, 1) and part["after_points"] == 6
    assert 0.8 < part["pace"] < 1.5 and 0 < len(part["points"]) < len(r0["points"]) - 6
    # recorded before its part was measured, and the part measured exactly those points
    assert seen[part["run"]]["rounds"][0]["parts"][0]["points"] == part["points"]
    rows = load_run(out / part["run"])
    assert set(rows["point"]) <= set(range(len(part["points"])))
    assert not rows.duplicated(["point", "repeat"]).any()
    assert read_stop(out / r0["run"])["stopped"] == "thinned"
    first = load_run(out / r0["run"])
    assert len(first) == 6                                  # stopped at the checkpoint
    kept = {tuple(p) for p in part["points"]}
    assert not kept & {tuple(r0["points"][i]) for i in first["point"]}    # none measured twice
    kinds = {p[5] for p in r0["points"]}
    assert {p[5] for p in part["points"][:len(kinds)]} >= kinds - {
        r0["points"][i][5] for i in first["point"]}
    assert np.isfinite(part["projected_s"]) and part["projected_s"] > budget
    assert dp.rig_time_s(out) <= budget
