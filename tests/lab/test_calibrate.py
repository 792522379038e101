"""lab.calibrate's bookkeeping: the rig time it reports counts every round directory."""

import shutil

import pytest

from lab.calibrate import RUNS, rig_time_s
from lab.rigs import run_emulated
from rig.plans import make_plan


def test_rig_time_counts_a_round_the_budget_stopped_before_its_first_row(tmp_path):
    # a round the budget stops before any row is dropped from the journal, but its session
    # (homing, moves) spent rig time: the summary's total must hold it
    out = tmp_path / "cal"
    first = out / RUNS / "round-00"
    first.parent.mkdir(parents=True)
    run_emulated(make_plan("grid", grid={"range_cm": [14.0], "repeats": 2}), first, seed=3,
                 handle_sigint=False)
    shutil.copytree(first, out / RUNS / "round-01")
    one = rig_time_s(out, 1)
    assert one > 0
    assert rig_time_s(out) == pytest.approx(2 * one)
    assert rig_time_s(out, 5) == rig_time_s(out)        # rounds not there count nothing
