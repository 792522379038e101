"""What a ``calibrate`` budget buys (``calibrate --dry-run``): the rounds the design would
choose under the published models as the prior, their rig time and predicted precision,
with no rig and no refit between rounds."""

from __future__ import annotations

from analysis.durations import format_duration
from analysis.errors import InputError
from calibration.design_state import predicted, prior_state, round_information
from lab.calibrate import MAX_ROUNDS, MIN_ROUND_S, candidate_positions, choose, round_spend
from rig.kinematics import Kinematics
from rig.plans import dry_run
from rig.poses import first_round, round_plan, round_points


def dry_run_budget(*, budget_s: float, target: float | None, kin: Kinematics) -> dict:
    """What a budget buys under the published models as the prior: the rounds' rig time and
    predicted standard errors (no refit between rounds: the prior stays the published models)."""
    state = prior_state(*candidate_positions(kin))
    rounds = []
    pts0 = round_points(kin, first_round())
    est0 = dry_run(round_plan(pts0), kin).total_s
    if est0 > budget_s:
        raise InputError(f"--budget {format_duration(budget_s)} is below the first round's "
                         f"{format_duration(est0)}")
    M0, n0 = round_information(state, pts0)
    state.held = state.held + M0
    state.noise_held += n0
    rounds.append({"round": 0, "predicted_rig_s": est0, "positions": len(pts0),
                   "predicted": predicted(state)})
    spent = est0
    k = 1
    while k <= MAX_ROUNDS:
        spend = round_spend(k, budget_s - spent, budget_s)
        if spend < MIN_ROUND_S:
            break
        ch = choose(state, budget_s=spend, kin=kin, target=target)
        if not ch["points"]:
            break
        Madd, nadd = round_information(state, ch["points"])
        state.held = state.held + Madd
        state.noise_held += nadd
        spent += ch["predicted_rig_s"]
        rounds.append({"round": k, "predicted_rig_s": ch["predicted_rig_s"],
                       "positions": ch["positions"], "why": ch["why"], "predicted": predicted(state)})
        k += 1
        if target is not None and rounds[-1]["predicted"]["precision"] <= target:
            break
    return {"budget_s": budget_s, "rig_time_s": spent, "rounds": rounds,
            "predicted": rounds[-1]["predicted"]}
