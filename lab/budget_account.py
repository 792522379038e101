"""The rig time ``calibrate`` plans its rounds with: the same account with or without kills.

The rig time a round really took depends on the process's history: a session homes from
wherever the gantry was (the last point of the round before, or where a restarted emulator
powered up), and a killed session's unwritten rows are lost with their time. Planning the
next round with what is left of the real time would make its decisions depend on where a
kill landed. The account charges instead what the round's measured points cost in the
plan's order, from their rows' own clock (``t_virtual_s``):

    account = per run directory, the homing an uninterrupted process would make (stock
              GRBL's cycle from the last point measured before it, or from home)
              + sum over measured points j of  dt_j - move(prev -> j) + move(pred(j) -> j)

where dt_j is the time from the end of the point the same session measured before j (or
from the session's ``rig_ready`` clock, recorded by the engine once it has homed) to the
end of j's last row, prev is that point (or home), pred(j) is j's predecessor in the plan
(or home for the first point), and move() is the kinematic rapid-move time. Between points a
session measured in plan order the moves cancel and the point costs its measured dt; a
session's first point costs its measured matrices and the move from its plan predecessor,
as in an uninterrupted session. A point with no clock (given up) and the one after it cost
the dry run's move and matrices. A run directory with no ``rig_ready`` event (a rig without a clock: hardware)
has no account: the caller charges its real rig time.

This account is only for deciding (the budget left, the pace); the hard limit on the rig
time really spent stays on the real time (``lab.calibrate``).
"""

from __future__ import annotations

import math
import threading
from pathlib import Path
from typing import Any, Callable

import pyarrow as pa
import pyarrow.parquet as pq

from rig.kinematics import Kinematics, MachinePos
from rig.plans import plan_from_params
from rig.poses import SECONDS_PER_MATRIX_WITH_RETRIES, round_plan
from rig.runstore import META_SESSION, part_files, read_events, read_start, summarize

#: The account's cut comes this much before the budget, so that it, not the real rig time's
#: hard limit, ends an uninterrupted process's last round (they differ by the sessions'
#: start-up reads, a fraction of a second each).
ACCOUNT_MARGIN_S = 2.0
#: A round's charge is rounded to this step before it plans anything: a session begun mid-round
#: (after a kill) measures its first point some 10 ms off what a session that ran on through
#: it measures (the console's idle credit, the kinematic move model against the rig's), and the
#: greedy design can turn on less than that.
CHARGE_STEP_S = 5.0


def homing_time_s(settings: dict[int, float], at: MachinePos) -> float:
    """Stock GRBL's homing cycle from machine position ``at`` (limits.c) under the
    controller's ``settings``: Z, then X and Y together, each seeking its switch at $25,
    pulling off $27 and locating it at $24, with the $26 debounce; the switches are at
    machine zero."""
    s = settings
    seek, locate = s.get(25, 500.0) / 60.0, s.get(24, 25.0) / 60.0
    pull, debounce = s.get(27, 1.0), s.get(26, 250.0) / 1000.0
    t = [abs(c) / seek + pull / seek + 2 * pull / locate + 3 * debounce for c in at.as_tuple()]
    return t[2] + max(t[0], t[1])


def run_settings(run_dir: Path, kin: Kinematics) -> dict[int, float]:
    """The controller's settings (``$$``) a run recorded in its start.json, over ``kin``'s."""
    got = (read_start(run_dir).get("config") or {}).get("gantry", {}).get("settings") or {}
    out = dict(kin.settings)
    for k, v in got.items():
        try:
            out[int(k)] = float(v)
        except (TypeError, ValueError):
            continue
    return out


def _positions(plan, kin: Kinematics) -> dict[int, tuple[MachinePos, int]]:
    """Each point of ``plan``: its machine position and repeats, in plan order."""
    return {pt.index: (kin.place(pt.pose).machine, pt.repeats) for pt in plan.points()}


def plan_positions(run_dir: Path, kin: Kinematics) -> dict[int, tuple[MachinePos, int]]:
    """Each point of the plan ``run_dir`` recorded: its machine position and repeats."""
    start = read_start(run_dir)
    return _positions(plan_from_params(start["plan"]["name"], start["plan"]["params"]), kin)


def last_position(run_dir: str | Path, kin: Kinematics) -> MachinePos | None:
    """Where an uninterrupted session of ``run_dir`` left the gantry: its last measured
    point in plan order (None: nothing measured)."""
    run_dir = Path(run_dir)
    done = [j for times in _point_ends(run_dir).values() for j in times]
    return plan_positions(run_dir, kin)[max(done)][0] if done else None


def left_at(dirs: list[Path], kin: Kinematics) -> MachinePos | None:
    """Where the last of ``dirs`` (measured one after another) to measure anything left the
    gantry (None: none did)."""
    return next((p for p in (last_position(d, kin) for d in reversed(dirs)) if p is not None),
                None)


def _ready_clocks(run_dir: Path) -> dict[str, float]:
    out: dict[str, float] = {}
    for e in read_events(run_dir):
        if e.get("event") == "rig_ready" and e.get("session") and e.get("clock_s") is not None:
            out[str(e["session"])] = float(e["clock_s"])
    return out


def _point_ends(run_dir: Path) -> dict[str, dict[int, float]]:
    """Per session: each point's latest row clock (NaN when none of its rows has one)."""
    ends: dict[str, dict[int, float]] = {}
    for part in part_files(run_dir):
        try:
            session = (pq.read_schema(part).metadata or {}).get(META_SESSION, b"").decode()
            df = pq.read_table(part, columns=["point", "t_virtual_s"]).to_pandas()
        except (pa.ArrowException, OSError, KeyError, UnicodeDecodeError):
            continue
        mine = ends.setdefault(session, {})
        for point, t in df.groupby("point")["t_virtual_s"].max().items():
            t = float(t) if t is not None else math.nan
            old = mine.get(int(point), math.nan)
            mine[int(point)] = t if math.isnan(old) else max(old, t) if not math.isnan(t) else old
    return ends


def _costs(plan: dict[int, tuple[MachinePos, int]], ends: dict[str, dict[int, float]],
           ready: dict[str, float], kin: Kinematics) -> list[tuple[int, float]]:
    """(repeats, account) of every point measured (module docstring), sessions in turn."""
    pred: dict[int, MachinePos] = {}
    at = kin.home
    for j in sorted(plan):
        pred[j], at = at, plan[j][0]
    out = []
    for session, times in ends.items():
        prev_t = ready.get(session)
        prev_pos = kin.home
        for j, t in sorted(times.items()):     # a session measures in plan order
            pos, reps = plan[j]
            own = kin.move_time(pred[j], pos)
            if prev_t is None or math.isnan(t):
                out.append((reps, own + reps * SECONDS_PER_MATRIX_WITH_RETRIES))
            else:
                out.append((reps, (t - prev_t) - kin.move_time(prev_pos, pos) + own))
            prev_t = None if math.isnan(t) else t
            prev_pos = pos
    return out


def run_account_s(run_dir: str | Path, kin: Kinematics,
                  start_from: MachinePos | None = None) -> float | None:
    """The account of one run directory (module docstring) whose uninterrupted session would
    begin at ``start_from`` (None: home); None when it has no ``rig_ready`` clock, 0.0 when
    nothing is measured."""
    run_dir = Path(run_dir)
    ready = _ready_clocks(run_dir)
    ends = _point_ends(run_dir)
    if not any(ends.values()):
        return 0.0
    if not ready:
        return None
    costs = _costs(plan_positions(run_dir, kin), ends, ready, kin)
    home = homing_time_s(run_settings(run_dir, kin), kin.home if start_from is None else start_from)
    return float(home + sum(c for _, c in costs))


def charged(r: dict) -> float | None:
    """A fitted round's charge for planning (``charged_s``; a journal from before the account:
    its real ``rig_time_s``)."""
    return r.get("charged_s", r.get("rig_time_s"))


def chain_s(dirs: list[Path], kin: Kinematics, start_from: MachinePos | None = None
            ) -> tuple[float, MachinePos | None]:
    """The account of run directories measured one after another (each homing from where the
    one before left the gantry; a directory with no rig clock: its real rig time), and where
    the last left it."""
    at, total = start_from, 0.0
    for d in dirs:
        acc = run_account_s(d, kin, start_from=at)
        total += summarize(d)["rig_time_s"] if acc is None else acc
        at = last_position(d, kin) or at
    return float(total), at


def round_charge_s(before: list[Path], dirs: list[Path], kin: Kinematics) -> float:
    """A round's charge for planning: ``chain_s`` of its run directories ``dirs``, the first
    homing from where ``before`` (every earlier round's directories, in order) left it."""
    at = left_at(before, kin)
    return CHARGE_STEP_S * round(chain_s(dirs, kin, at)[0] / CHARGE_STEP_S)


def next_cost_s(costs: list[tuple[int, float]], move_s: float, repeats: int) -> float:
    """The next point's account, predicted as the engine predicts its rig time
    (``rig.engine.Engine._would_cross_limit``): its move, its matrices at the mean account a
    matrix of the points so far (the plan's estimate if higher), and the largest excess any
    point so far had over that mean."""
    per = SECONDS_PER_MATRIX_WITH_RETRIES
    excess = 0.0
    if costs:
        per = max(per, sum(c for _, c in costs) / max(1, sum(k for k, _ in costs)))
        excess = max(0.0, max(c - k * per for k, c in costs))
    return move_s + repeats * per + excess


class AccountCut:
    """A session's progress callback that stops the round before a point that would take
    the account past ``budget_s - ACCOUNT_MARGIN_S`` (``halt`` set, reason "budget"), so a
    round the budget ends is cut where the account says, whatever the process's history.
    The real rig time keeps its own hard limit in the engine; the margin makes this cut come
    first when the account and the real time agree (an uninterrupted process).

    ``before``: the run directories measured before this one, in order; ``charged``: (the
    charges of the rounds before this one, as they were planned with (``round_charge_s``,
    rounded: the same with or without kills), how many rounds, how many of ``before`` they
    are); the directories after those (earlier parts of this round) count their account, and
    the limit comes half a ``CHARGE_STEP_S`` earlier for each round charged, so that the
    rounding cannot take the account's cut past the real time's. None: every directory of
    ``before`` counts its account."""

    def __init__(self, run_dir: Path, kin: Kinematics, points: list, *,
                 before: list[Path], budget_s: float, halt: threading.Event,
                 signal_stop: threading.Event | None = None,
                 progress: Callable[[Any], None] | None = None,
                 charged: tuple[float, int, int] | None = None) -> None:
        self.run_dir, self.kin, self.halt, self.progress = Path(run_dir), kin, halt, progress
        self.signal_stop = signal_stop
        self.limit_s = budget_s - ACCOUNT_MARGIN_S
        self.plan = _positions(round_plan(points), kin)
        if charged is None:
            self.before_s, self.start_from = chain_s(before, kin)
        else:
            rounds_s, rounds, n = charged
            own_s, self.start_from = chain_s(before[n:], kin, left_at(before[:n], kin))
            self.before_s = float(rounds_s) + own_s
            self.limit_s -= rounds * CHARGE_STEP_S / 2
        started = (self.run_dir / "start.json").is_file()
        self.ends = _point_ends(self.run_dir) if started else {}   # earlier sessions' points
        self.ready = _ready_clocks(self.run_dir) if started else {}
        self.session: str | None = None
        self.clock0: float | None = None
        self.home_s = 0.0           # the homing charged the run directory (at session start)
        self._rows = 0

    def _session_start(self) -> None:
        """This session's id and clocks (its rig_clock and rig_ready events)."""
        clock0 = None
        for e in read_events(self.run_dir):
            if e.get("event") == "rig_clock" and e.get("session"):
                self.session, clock0 = str(e["session"]), float(e.get("clock_s") or 0.0)
            elif e.get("event") == "rig_ready" and str(e.get("session")) == self.session:
                self.ready[self.session] = float(e["clock_s"])
        self.clock0 = clock0
        self.ends.setdefault(self.session or "", {})
        self.home_s = homing_time_s(run_settings(self.run_dir, self.kin),
                                    self.kin.home if self.start_from is None else self.start_from)

    def crosses(self) -> bool:
        """Whether the next plan point not measured would take the account past the limit."""
        done = {j for times in self.ends.values() for j in times}
        todo = [j for j in sorted(self.plan) if j not in done]
        if not todo:
            return False
        costs = _costs(self.plan, self.ends, self.ready, self.kin)
        j = todo[0]
        prev = max((i for i in done if i < j), default=None)
        at = self.kin.home if prev is None else self.plan[prev][0]
        nxt = next_cost_s(costs, self.kin.move_time(at, self.plan[j][0]), self.plan[j][1])
        spent = self.before_s + self.home_s + sum(c for _, c in costs)
        return spent + nxt > self.limit_s

    def __call__(self, tally) -> None:
        if self.progress is not None:
            self.progress(tally)
        if self.signal_stop is not None and self.signal_stop.is_set():
            self.halt.set()
        if tally.rows <= self._rows:        # a point an earlier session measured
            return
        self._rows = tally.rows
        if self.session is None:
            self._session_start()
        if self.clock0 is None or self.session not in self.ready:
            return
        self.ends[self.session][int(tally.point)] = self.clock0 + float(tally.rig_time_s)
        if self.crosses():
            self.halt.reason = "budget"
            self.halt.set()
