"""Round 0 on a rig slower than its dry run: checkpoints, and the rest thinned to the budget.

Round 0 is the coarse design that makes the joint fit identifiable; its tour visits the
kinds of point in the order its moves are shortest, so a round cut by the budget part way
through can miss a kind or a power altogether (the amplitude-low poses, say) and leave
nothing to fit. So while round 0 is measured, every ``CHECK_EVERY`` points of a session the
rig time so far projects the round's end (``Checkpoint``): every point left at its dry-run
cost times the session's pace (its points' rig time over their dry-run cost: line noise,
retries, recoveries, moves sent again, which the dry run cannot know), plus a new session's
start (its homing) where one is needed. When that end is past the budget the
session stops after the point, and the points not yet measured are thinned (``thin``) to a
subset that keeps every kind (and so both powers), every kind at each of its distances, then
the kinds in the design's proportions, spread over their ranges and angles (farthest point
first; a kind with nothing yet from its nearest pose), sized to ``THIN_SHARE`` of the budget
left at that cost, and toured in tiers by that priority, one after the other (the first of
about one point a kind, then ``TIER_POINTS``): the rig's time a matrix wanders
(homings after alarms, reconnects), and when the engine's limit stops the part before a point
that would cross the budget, what was measured is still every kind in proportion, spread.
That subset is a part of round 0 of its own (``part_run``: a run directory of its own,
recorded in design.json before it is measured, so a resume reads the recorded decision);
round 0 is thinned once (a new session homes again, which at these fault rates costs more
than a tier). A rig on pace never stops at a checkpoint: its round 0 is the design's, in one
session.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from rig.kinematics import Kinematics, MachinePos
from rig.plans import PSI_DEG, dry_run
from rig.poses import SECONDS_PER_MATRIX_WITH_RETRIES, round_plan, round_points
from rig.runstore import load_run

#: Points measured in a session between checkpoints.
CHECK_EVERY = 8
#: The thinned rest is sized to this share of the budget left, at the pace measured (it
#: wanders; the engine's own limit stops a part before a point that would cross the budget).
THIN_SHARE = 1.0
#: A thinned part is toured in tiers of this many points of its priority, one after the other
#: (three of each kind a tier, about).
TIER_POINTS = 12
#: Round 0 in at most this many parts (run directories): thinned once.
MAX_PARTS = 2


def part_run(k: int, j: int) -> str:
    """The run directory of part ``j`` (>= 1) of round ``k`` (part 0 is the round's own)."""
    return f"runs/round-{k:02d}-part-{j:02d}"


def estimate_s(kin: Kinematics, points: list) -> float:
    """The dry run's rig time of ``points`` in their order, from the gantry's home."""
    return dry_run(round_plan(points), kin).total_s if points else 0.0


def point_costs(kin: Kinematics, points: list) -> np.ndarray:
    """The dry run's rig time of each of ``points`` in their order (the move to it from the
    one before, the first from the gantry's home, and its matrices; the homing not counted)."""
    pos = MachinePos(0.0, 0.0, 0.0)
    out = np.zeros(len(points))
    for k, pt in enumerate(round_plan(points).points()) if points else ():
        place = kin.place(pt.pose).machine
        out[k] = kin.move_time(pos, place) + pt.repeats * SECONDS_PER_MATRIX_WITH_RETRIES
        pos = place
    return out


class Checkpoint:
    """A part's progress callback: at every ``CHECK_EVERY``-th point measured in the session
    it projects the round's end from the session's own costs, and when that crosses
    ``budget_s`` it records why (``decision``) and sets ``halt`` (the session stops after the
    point). A point's rig time is the rig clock's advance between two progress calls; the
    pace is the session's points' rig time over their dry-run cost (``point_costs``), the
    first point left out: it holds the session's start (its homing, ``start_s``: what it took
    beyond its cost at the pace).

    ``points``: the part's plan; ``spent_before_s``: the calibrate's rig time before this
    session (every round and part, this directory's earlier sessions included)."""

    def __init__(self, kin: Kinematics, points: list, *, spent_before_s: float,
                 budget_s: float, halt: threading.Event,
                 signal_stop: threading.Event | None = None,
                 progress: Callable[[Any], None] | None = None) -> None:
        self.kin, self.points = kin, points
        self.spent_before_s, self.budget_s = spent_before_s, budget_s
        self.halt, self.signal_stop, self.progress = halt, signal_stop, progress
        self.decision: dict | None = None
        self._dry = point_costs(kin, points)
        self._rows = 0                  # the rows this session had written at the last call
        self._t = 0.0                   # the session's rig time at the last call
        self._costs: list[tuple[float, float]] = []   # (rig time, dry cost) a point measured

    def __call__(self, tally) -> None:
        if self.progress is not None:
            self.progress(tally)
        if self.signal_stop is not None and self.signal_stop.is_set():
            self.halt.set()
        measured_here = tally.rows > self._rows     # not a point an earlier session measured
        done = int(tally.positions_done)
        if measured_here and 0 < done <= len(self.points):
            self._costs.append((float(tally.rig_time_s) - self._t, float(self._dry[done - 1])))
        self._rows, self._t = tally.rows, float(tally.rig_time_s)
        if (self.decision is not None or not measured_here or len(self._costs) < 2
                or done % CHECK_EVERY or done >= len(self.points)):
            return
        took, dry = (sum(c[i] for c in self._costs[1:]) for i in (0, 1))
        pace = took / max(dry, 1e-9)
        start = max(self._costs[0][0] - pace * self._costs[0][1], 0.0)
        spent = self.spent_before_s + tally.rig_time_s
        projected = spent + pace * float(self._dry[done:].sum())
        if projected > self.budget_s:
            self.decision = {"after_points": done, "pace": float(pace), "start_s": float(start),
                             "s_per_point": took / (len(self._costs) - 1),
                             "spent_s": float(spent), "projected_s": float(projected)}
            self.halt.reason = "thinned"      # stop.json "stopped": the rest is another part
            self.halt.set()


#: The spread's weights: a table angle over the circle, and its phase in the ring of sensors.
W_ANGLE, W_PHASE = 2.0, 1.0


def _distance(a: list, B: list[list], span_cm: float) -> np.ndarray:
    """Between point ``a`` and each of ``B`` (points plan rows of one kind): the range
    difference over the kind's span, and the two table angles' over 180 deg (which sensor
    faces which emitter) and their phases in the ring of sensors (the angle modulo 360/n over
    half of that: a matrix sees the curve at every 360/n from the angle, so two poses a ring
    step apart sample the same angles of it), weighted ``W_ANGLE`` and ``W_PHASE``."""
    if not B:
        return np.full(0, np.inf)
    b = np.asarray([[p[0], p[1], p[2]] for p in B], dtype=float)
    step = 360.0 / len(PSI_DEG)

    def circ(x, period):
        return np.abs((x + period / 2) % period - period / 2) / (period / 2)

    d = np.abs(b[:, 0] - a[0]) / span_cm
    for col in (1, 2):
        d = d + W_ANGLE * circ(b[:, col] - a[col], 360.0) + W_PHASE * circ(b[:, col] - a[col], step)
    return d


def priority(design: list, measured: list, rest: list) -> list[int]:
    """The points of ``rest`` (indices) in the order they are worth keeping. First every
    (kind, distance) of ``design`` that ``measured`` lacks, once (an amplitude curve's three
    constants need three distances, a sensor's two ranges pin its gain), of the kind with the
    smallest share of its distances met; then the rest, of the kind furthest below its share
    of ``design`` (counting ``measured`` and those already taken; every kind has a share, so a
    kind not yet measured comes first). Of that kind, the point furthest from the kind's
    measured and taken points."""
    kinds = sorted({p[5] for p in design})
    share = {k: sum(1 for p in design if p[5] == k) / len(design) for k in kinds}
    have: dict[str, list] = {k: [p for p in measured if p[5] == k] for k in kinds}
    left: dict[str, list[int]] = {k: [i for i, p in enumerate(rest) if p[5] == k] for k in kinds}
    span = {}
    for k in kinds:
        rs = [p[0] for p in design if p[5] == k]
        span[k] = max(max(rs) - min(rs), 1.0)
    met = {(p[5], p[0]) for p in measured}
    dists = {k: {p[0] for p in design if p[5] == k} for k in kinds}
    order: list[int] = []
    while any(left.values()):
        lack = {k: [i for i in left[k] if (k, rest[i][0]) not in met] for k in kinds}
        if any(lack.values()):  # the kind with the least of its distances met, then as below
            pool = lack
            key = lambda k: (1.0 - len({rest[i][0] for i in lack[k]}) / len(dists[k]),  # noqa: E731
                             len(have[k]) / share[k], k)
        else:
            pool, key = left, lambda k: (len(have[k]) / share[k], k)                          # noqa: E731
        kind = min((k for k in kinds if pool[k]), key=key)
        cands = pool[kind]
        if have[kind]:
            far = [float(np.min(_distance(rest[i], have[kind], span[kind]))) for i in cands]
            pick = cands[int(np.argmax(far))]
        else:                   # nothing of the kind yet: its nearest pose, the most counts
            pick = min(cands, key=lambda i: (rest[i][0], i))
        order.append(pick)
        left[kind].remove(pick)
        have[kind].append(rest[pick])
        met.add((kind, rest[pick][0]))
    return order


def _toured(kin: Kinematics, pts: list) -> list:
    table = pd.DataFrame([p[:6] for p in pts],
                         columns=["range_cm", "theta_deg", "phi_deg", "power", "repeats", "kind"])
    return round_points(kin, table)


def tiered(kin: Kinematics, rest: list, order: list[int], first: int = TIER_POINTS) -> list:
    """``rest``'s points ``order`` (by priority) in tiers, each toured: the first of ``first``
    points, the others of ``TIER_POINTS``."""
    cuts = [0] + list(range(min(first, len(order)), len(order), TIER_POINTS)) + [len(order)]
    out: list = []
    for a, b in zip(cuts, cuts[1:]):
        if b > a:
            out += _toured(kin, [rest[i] for i in sorted(order[a:b])])
    return out


def thin(kin: Kinematics, design: list, measured: list, rest: list, *, budget_s: float,
         pace: float, start_s: float) -> list:
    """The most of ``rest`` (by ``priority``) that a session of ``start_s`` and the tiered tour
    (``tiered``) at ``pace`` times its dry-run cost holds in ``budget_s``, in that order;
    empty when not one point fits."""
    order = priority(design, measured, rest)
    kinds = len({p[5] for p in design})         # the first tier: one point a kind, about
    lo, hi, best = 1, len(order), []
    while lo <= hi:             # the time grows with the points kept: bisect their count
        m = (lo + hi) // 2
        pts = tiered(kin, rest, order[:m], first=kinds)
        if start_s + pace * float(point_costs(kin, pts).sum()) <= budget_s:
            best, lo = pts, m + 1
        else:
            hi = m - 1
    return best


def next_part(kin: Kinematics, out: Path, k: int, rnd: dict, decision: dict, *,
              budget_left_s: float) -> dict:
    """The part that follows a checkpoint's ``decision`` in round ``k`` (its journal entry
    ``rnd``, whose last part, or itself, the checkpoint stopped): the points its run
    directories have no row of, thinned to ``THIN_SHARE`` of ``budget_left_s`` at the costs
    measured; the decision and the budget it was sized to, recorded with it."""
    parts = rnd.get("parts", [])
    runs = [rnd] + parts
    measured, done = [], set()
    for r in runs:
        done = set(load_run(out / r["run"])["point"].tolist())
        measured += [r["points"][i] for i in sorted(done)]
    rest = [p for i, p in enumerate(runs[-1]["points"]) if i not in done]
    pts = thin(kin, rnd["points"], measured, rest, budget_s=THIN_SHARE * budget_left_s,
               pace=decision["pace"], start_s=decision["start_s"])
    return {"run": part_run(k, len(parts) + 1), "points": pts,
            "predicted_rig_s": decision["start_s"] + decision["pace"] * float(
                point_costs(kin, pts).sum()),
            "dry_run_s": estimate_s(kin, pts), "budget_left_s": float(budget_left_s),
            "of": len(rest), "positions": len(pts),
            "matrices": int(sum(p[4] for p in pts)), **decision}
