"""lab.round0: round 0's checkpoints and thinning on a rig slower than its dry run. A rig on
pace is never stopped; a slow one is stopped at a checkpoint, and what is left of the round
is thinned to the budget left, keeping every kind (both powers), spread, toured in tiers;
the fit of such a cut round 0 works."""

from __future__ import annotations

import threading
from collections import Counter
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from analysis.models import ModelSet
from lab import round0
from rig.kinematics import Kinematics
from rig.poses import first_round, machine_positions, round_points
from tests.synthetic_runs import make_run

KIN = Kinematics()


@pytest.fixture(scope="module")
def design():
    return round_points(KIN, first_round())


def _tally(points_done: int, rig_time_s: float):
    return SimpleNamespace(rows=points_done, positions_done=points_done,
                           measurements_done=points_done, rig_time_s=rig_time_s)


def _watch(design, budget_s):
    halt = threading.Event()
    return halt, round0.Checkpoint(KIN, design, spent_before_s=0.0, budget_s=budget_s,
                                   halt=halt)


def test_a_rig_on_pace_is_never_stopped(design):
    halt, watch = _watch(design, budget_s=1.02 * round0.estimate_s(KIN, design))
    for k in range(1, len(design)):       # each point at its dry run's time
        watch(_tally(k, round0.estimate_s(KIN, design[:k])))
    assert watch.decision is None and not halt.is_set()


def test_a_slow_rig_is_stopped_at_its_first_checkpoint_with_the_projection(design):
    halt, watch = _watch(design, budget_s=600.0)
    pace, homing = 5.0, 40.0                 # the rig at the 1e-2 faults: 5x its dry run
    dry = round0.point_costs(KIN, design)
    for k in range(1, round0.CHECK_EVERY):
        watch(_tally(k, homing + pace * dry[:k].sum()))
        assert not halt.is_set()
    n = round0.CHECK_EVERY
    watch(_tally(n, homing + pace * dry[:n].sum()))
    d = watch.decision
    assert halt.is_set() and halt.reason == "thinned" and d["after_points"] == n
    assert d["pace"] == pytest.approx(pace) and d["start_s"] == pytest.approx(homing)
    assert d["projected_s"] == pytest.approx(homing + pace * dry.sum())
    # a point an earlier session measured (no row this session) is not a checkpoint
    halt2, w2 = _watch(design, budget_s=600.0)
    w2(SimpleNamespace(rows=0, positions_done=round0.CHECK_EVERY, measurements_done=8,
                       rig_time_s=500.0))
    assert w2.decision is None


def test_the_rest_is_thinned_to_the_budget_keeping_every_kind_spread_in_tiers(design):
    measured = design[:8]
    rest = design[8:]
    assert {p[5] for p in measured} != {p[5] for p in design}     # the tour's first: one kind
    kw = {"pace": 3.0, "start_s": 40.0}
    kept = round0.thin(KIN, design, measured, rest, budget_s=500.0, **kw)
    again = round0.thin(KIN, design, measured, rest, budget_s=500.0, **kw)
    assert kept == again                                            # deterministic
    cost = lambda pts: 40.0 + 3.0 * round0.point_costs(KIN, pts).sum()     # noqa: E731
    assert cost(kept) <= 500.0
    more = round0.thin(KIN, design, measured, rest, budget_s=560.0, **kw)
    assert len(more) > len(kept) and cost(more) > 500.0                 # the most that fit
    assert all(p in rest for p in kept) and len({tuple(p) for p in kept}) == len(kept)
    kinds = Counter(p[5] for p in measured + kept)
    assert set(kinds) == {p[5] for p in design} and {p[3] for p in kept} == {250, 255}
    # each tier (the order a part cut short keeps) holds the kinds the measured lack
    lacking = {p[5] for p in design} - {p[5] for p in measured}
    assert {p[5] for p in kept[:len({p[5] for p in design})]} >= lacking    # one a kind first
    assert {p[5] for p in kept[:round0.TIER_POINTS]} >= lacking
    order = round0.priority(design, measured, rest)
    first_low = next(rest[i] for i in order if rest[i][5] == "amplitude-low")  # nearest first
    assert first_low[0] == min(p[0] for p in design if p[5] == "amplitude-low")
    # spread: the amplitude kinds' distances are all met, the angles over the circle
    for kind in ("amplitude", "amplitude-low"):
        want = {p[0] for p in design if p[5] == kind}
        assert {p[0] for p in measured + kept if p[5] == kind} == want
    thetas = np.asarray([p[1] for p in kept if p[5] == "sensor"])
    apart = np.abs((thetas[:, None] - thetas[None, :] + 180.0) % 360.0 - 180.0)
    assert len(thetas) >= 2                     # none closer than half an even spacing
    assert apart[~np.eye(len(thetas), dtype=bool)].min() >= 180.0 / len(thetas)
    assert round0.thin(KIN, design, measured, rest, budget_s=42.0, **kw) == []


def test_the_fit_of_a_thinned_round_0_works(design):
    from calibration import fit_runs
    from calibration.design_state import achieved, fitted_state
    # what a 10-minute budget measures at every fault at 1e-2: 8 points, then about 30
    measured = design[:8]
    kept = round0.thin(KIN, design, measured, design[8:], budget_s=500.0, pace=3.0,
                       start_s=40.0)
    pts = measured + kept
    assert 25 <= len(pts) <= 45
    models = ModelSet.published()
    frames = [make_run("points", models, [(p[0], p[1], p[2]) for p in pts if p[3] == power], 1,
                       seed=3 + power, power=power) for power in (250, 255)]
    report = fit_runs(frames, stand_ins=False, flexible=False, observation="gaussian")
    table = first_round()
    state = fitted_state(report, table, machine_positions(KIN, table))
    got = achieved(report, state)
    assert np.isfinite(got["precision"]) and got["precision"] > 0
    assert set(report.models.amplitude_models) == {250, 255}
