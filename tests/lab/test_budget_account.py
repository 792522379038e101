"""The planning account of lab.budget_account: the same for a round measured in one session
and for the same round killed and resumed, though the real rig time differs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lab import budget_account as ba
from rig.config import RigConfig
from rig.kinematics import Kinematics, MachinePos
from rig.poses import SECONDS_PER_MATRIX_WITH_RETRIES


def _kin() -> Kinematics:
    cfg = RigConfig()
    return Kinematics(cfg.mount, cfg.gantry.settings)


def _plan(seed: int = 2, n: int = 8) -> dict:
    rng = np.random.default_rng(seed)
    return {j: (MachinePos(float(-rng.uniform(0, 250)), float(-rng.uniform(0, 700)),
                           float(-rng.uniform(0, 700))), int(rng.integers(1, 9)))
            for j in range(n)}


def _session(kin, plan, points, ready, matrix_s, start=None):
    """Point ends of one session that begins at ``ready`` at ``start`` (home) and measures
    ``points`` in order, the gantry moving exactly as the kinematic model says."""
    t, at, ends = ready, start or kin.home, {}
    for j in points:
        pos, reps = plan[j]
        t += kin.move_time(at, pos) + reps * matrix_s[j]
        ends[j], at = t, pos
    return ends


def test_a_killed_and_resumed_round_is_charged_what_an_uninterrupted_one_is():
    kin, plan = _kin(), _plan()
    matrix_s = {j: 1.0 + 0.1 * j for j in plan}          # retries: each point its own cost
    straight = {"a": _session(kin, plan, range(8), 261.1, matrix_s)}
    # killed after point 2 (point 3's rows lost with its time), resumed on a fresh rig whose
    # clock began elsewhere, homing from home, then killed again after point 5
    killed = {"a": _session(kin, plan, [0, 1, 2], 261.1, matrix_s),
              "b": _session(kin, plan, [3, 4, 5], 7.25, matrix_s),
              "c": _session(kin, plan, [6, 7], 1e4 + 0.5, matrix_s)}
    one = ba._costs(plan, straight, {"a": 261.1}, kin)
    three = ba._costs(plan, killed, {"a": 261.1, "b": 7.25, "c": 1e4 + 0.5}, kin)
    assert sum(c for _, c in one) == pytest.approx(sum(c for _, c in three), abs=1e-9)
    assert sorted(k for k, _ in one) == sorted(k for k, _ in three)
    # the real rig time differs (each resumed session moved from home to its first point)
    real_killed = sum(max(e.values()) - r for e, r in
                      zip(killed.values(), (261.1, 7.25, 1e4 + 0.5)))
    assert abs(real_killed - (max(straight["a"].values()) - 261.1)) > 1.0


def test_the_account_follows_what_the_points_really_cost():
    """A point whose matrices took a second longer is charged a second more, in whichever
    session it was measured: the account measures, it does not only predict."""
    kin, plan = _kin(), _plan(5)
    base = {j: 1.2 for j in plan}
    slow = dict(base)
    slow[4] = 1.2 + 1.0 / plan[4][1]
    for split in ([range(8)], [range(4), range(4, 8)]):
        def total(m):
            ends = {str(i): _session(kin, plan, list(pts), 50.0 * i, m)
                    for i, pts in enumerate(split)}
            return sum(c for _, c in ba._costs(plan, ends, {str(i): 50.0 * i
                                                            for i in range(len(split))}, kin))
        assert total(slow) - total(base) == pytest.approx(1.0, abs=1e-9)


def test_a_point_without_a_clock_costs_the_dry_runs_estimate():
    kin, plan = _kin(), _plan(3, 3)
    ends = {"a": {0: 10.0, 1: math.nan, 2: 30.0}}
    costs = ba._costs(plan, ends, {}, kin)          # no rig_ready: nothing to measure from
    want = sum(kin.move_time(p, plan[j][0]) + plan[j][1] * SECONDS_PER_MATRIX_WITH_RETRIES
               for j, p in zip(range(3), [kin.home, plan[0][0], plan[1][0]]))
    assert sum(c for _, c in costs) == pytest.approx(want)


def test_homing_time_is_grbls_cycle_z_then_x_and_y():
    s = {24: 100.0, 25: 1000.0, 26: 250.0, 27: 1.0}
    per_axis = [d / (1000 / 60) + 1 / (1000 / 60) + 2 / (100 / 60) + 0.75
                for d in (260.0, 510.3, 100.0)]
    got = ba.homing_time_s(s, MachinePos(-260.0, -510.3, -100.0))
    assert got == pytest.approx(per_axis[2] + max(per_axis[0], per_axis[1]))
    assert ba.homing_time_s(s, MachinePos(0.0, 0.0, 0.0)) < got


def test_the_next_point_is_predicted_as_the_engine_predicts_it():
    assert ba.next_cost_s([], 2.0, 3) == pytest.approx(2.0 + 3 * SECONDS_PER_MATRIX_WITH_RETRIES)
    costs = [(2, 10.0), (2, 30.0)]                       # mean 10 s a matrix; one point 10 over
    assert ba.next_cost_s(costs, 1.0, 4) == pytest.approx(1.0 + 40.0 + 10.0)


def test_a_rounds_charge_is_rounded_to_its_step(monkeypatch):
    monkeypatch.setattr(ba, "chain_s", lambda dirs, kin, at=None: (288.84 + 1e-11, None))
    monkeypatch.setattr(ba, "last_position", lambda d, kin: None)
    one = ba.round_charge_s([], [], _kin())
    monkeypatch.setattr(ba, "chain_s", lambda dirs, kin, at=None: (288.83, None))
    assert one == ba.round_charge_s([], [], _kin()) == 290.0
