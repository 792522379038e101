"""The designed calibration's round loop (``droplet-rig calibrate``): rounds, journal, summary.

Round 0 is a coarse space-filling design that makes the joint fit identifiable with no prior
beyond the model families (``rig.poses.first_round``: the four calibration plans' kinds of
points at coarse steps, one matrix each). After every round all rounds so far are fitted
(``calibration.fit_runs``) and the next round is chosen by ``calibration.design.greedy`` over
``rig.poses.candidates`` (the same kinds of points at finer steps than the paper's plans, and general
poses: both tables turned freely, on a 15 deg grid), under that fit, with the cost of a pose
its matrices (the firmware's time a matrix and its retries) plus the gantry's move to it
(``rig.kinematics`` move times); the chosen poses are visited in a short order
(``rig.poses.tour``). What the design knows and predicts between rounds is
``calibration.design_state``.
Each round is a run directory ``DIR/runs/round-NN`` of the ``points`` plan, measured by the run
engine, so it is journaled and resumable; its decisions are written to ``DIR/design.json``
(atomically) before it is measured. It stops at the budget or when the fit's predicted
precision reaches the target. The budget is a hard limit on the rig time really spent (every
session's, killed ones included: each round's engine limit); rounds are planned and cut by an
account of it that is the same with or without kills (``lab.budget_account``: each measured
point's cost from its rows' own clock, in the plan's order, the homing an uninterrupted
process makes, rounded to 5 s), so a resumed calibrate decides as an uninterrupted one.
Round 0 on a rig too slow for it is thinned at a checkpoint into a part of its own
(``lab.round0``: ``DIR/runs/round-00-part-01``, recorded in the journal before it is measured).
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from threadpoolctl import threadpool_limits

from analysis.durations import format_duration
from analysis.errors import InputError
from analysis.files import write_atomic
from analysis.jsonsafe import json_safe

from calibration import design
from calibration.design_state import State, achieved, fitted_state, predicted, table_for
from calibration import fit_runs, save_models
from lab import round0, stopping
from lab.budget_account import AccountCut, charged, round_charge_s
from lab.design_page import write_page
from lab.outputs import locked_output_dir
from lab.rigs import open_rig
from rig.config import RigConfig
from rig.session import run_sweep
from rig.kinematics import Kinematics
from rig.plans import dry_run, make_plan
from rig.locks import LOCK_NAME
from rig.runstore import load_run, read_stop, summarize
from rig.poses import (SECONDS_PER_MATRIX_WITH_RETRIES, candidates, first_round,
                       machine_positions, move_times, round_plan, round_points)
from rig.recovery import EngineError
from rig.status import RunState, RunStatus

DESIGN = "design.json"
SUMMARY = "summary.json"
MODELS = "models.json"
HTML = "design.html"
RUNS = "runs"
PAPER_PLANS = ("sensor", "emitter", "amplitude", "amplitude-low")
#: Later rounds: each spends about this share of what is left (the last one all of it).
ROUND_SHARE = 0.5
LAST_ROUND_BELOW = 0.3        # what is left, as a share of the budget, that the last round spends
MIN_ROUND_S = 60.0            # a round shorter than this is not worth a fit
MAX_ROUNDS = 6
#: The dry run's estimate of a round is a few per cent off the rig's own time: plan within this.
BUDGET_SAFETY = 0.97
GREEDY_STEPS = 100            # picks a round (the block of repeats follows from the budget)


# -- durations and precisions -----------------------------------------------------------

def parse_precision(text: str) -> float:
    """``0.25%`` or ``0.0025`` -> a fraction of the peak in (0, 1)."""
    t = str(text).strip()
    try:
        v = float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
    except ValueError:
        raise InputError(f"--target: expected a precision such as 0.25% (of the peak), "
                         f"got {text!r}") from None
    if not (math.isfinite(v) and 0 < v < 1):
        raise InputError(f"--target: must be between 0 and 100 %, got {text!r}")
    return v


def paper_protocol_s(kin: Kinematics) -> float:
    """The paper's calibration plans' rig time on this rig (their dry runs)."""
    return sum(dry_run(make_plan(n), kin).total_s for n in PAPER_PLANS)


def choose(state: State, *, budget_s: float, kin: Kinematics, target: float | None) -> dict:
    """The next round under ``state`` within ``budget_s``: its points (tour order), predicted
    rig time and precision, and why (the criterion's drop by kind of point)."""
    matrices = max(1.0, budget_s / SECONDS_PER_MATRIX_WITH_RETRIES)
    block = max(1, int(round(matrices / GREEDY_STEPS)))
    m = state.machine

    def move_from(i, idx):
        return move_times(kin, np.zeros(3) if i is None else m[i], m[idx])

    budget = budget_s
    shortlists: dict = {}     # the same prior and block on every try: one shortlist
    for _ in range(4):   # the tour's moves are longer than the nearest-pose estimate: shrink
        ch = design.greedy(prior=state.held, info=state.info, preds=state.preds, budget_s=budget,
                           seconds_per_matrix=SECONDS_PER_MATRIX_WITH_RETRIES, move_from=move_from,
                           block=block, target=target, balance=bool(np.any(state.held)),
                           shortlists=shortlists)
        if not ch.picks:
            return {"points": [], "predicted_rig_s": 0.0, "stopped": ch.stopped}
        points = round_points(kin, table_for(state, ch.repeats))
        est = dry_run(round_plan(points), kin).total_s
        if est <= budget_s * 1.02:
            break
        budget *= budget_s / est * 0.98
    kinds = state.table["kind"].to_numpy()
    gain_by_kind: dict[str, float] = {}
    for pk in ch.picks:
        gain_by_kind[kinds[pk.index]] = gain_by_kind.get(kinds[pk.index], 0.0) + pk.gain
    total = sum(gain_by_kind.values()) or 1.0
    return {"points": points, "predicted_rig_s": est, "stopped": ch.stopped,
            "criterion": "I-optimal: mean variance of S/S(0), E/E(0), S(0)E(0)A_p over the "
                         "informative range, relative to each curve's peak",
            "why": {k: v / total for k, v in sorted(gain_by_kind.items())},
            "matrices": int(ch.repeats.sum()), "positions": int((ch.repeats > 0).sum()),
            "block": block, "added": ch.added}


# -- the command's work ------------------------------------------------------------------

@dataclass
class Options:
    out: Path
    budget_s: float | None = None
    target: float | None = None
    world: str | None = None
    seed: int | None = None
    gantry: str | None = None
    droplet: str | None = None
    resume: bool = False
    observation: str | None = None
    mount: tuple[int, int] | None = None      # the robots on the emulated rig (RX id, TX id)

    @property
    def emulated(self) -> bool:
        return self.gantry is None

    def identity(self) -> dict:
        world = str(Path(self.world).resolve()) if self.world else None
        return {"budget_s": self.budget_s, "target": self.target, "world": world, "seed": self.seed,
                "emulated": self.emulated, "gantry": self.gantry, "droplet": self.droplet,
                "observation": self.observation}


def _say(msg: str, log: Callable[[str], None] | None) -> None:
    if log is not None:
        log(msg)


def _save(out: Path, journal: dict) -> None:
    write_atomic(out / DESIGN, json.dumps(json_safe(journal), indent=2, sort_keys=True) + "\n")


def _rel(k: int) -> str:
    return f"{RUNS}/round-{k:02d}"


def round_dirs(out: Path, k: int) -> list[Path]:
    """Round ``k``'s run directories with a start.json: its own, then its parts
    (``lab.round0.part_run``), in order."""
    own = out / _rel(k)
    dirs = [own] + sorted((out / RUNS).glob(f"round-{k:02d}-part-*"))
    return [d for d in dirs if (d / "start.json").is_file()]


def _fit(out: Path, rounds: int, *, stand_ins: bool, observation: str, log):
    frames = [load_run(d) for k in range(rounds) for d in round_dirs(out, k)]
    with threadpool_limits(limits=1):
        return fit_runs(frames, stand_ins=stand_ins, observation=observation, progress=None)


def rig_time_s(out: Path, rounds: int | None = None) -> float:
    """The rig's time over the first ``rounds`` rounds' run directories (None: every round
    directory there, a round the budget stopped before its first row included): every
    session, a killed one's up to the last row it wrote (``rig.runstore.summarize``)."""
    if rounds is None:
        rounds = len(list((out / RUNS).glob("round-[0-9][0-9]")))
    return float(sum(summarize(d)["rig_time_s"] for k in range(rounds)
                     for d in round_dirs(out, k)))


def _too_little(budget: float, k: int, out: Path, exc: BaseException) -> EngineError:
    """A round cut short by the budget can leave too little to fit (round 0's coarse design
    is what makes the fit identifiable)."""
    return EngineError(f"calibrate: the budget ({format_duration(budget)}) ran out in round {k} "
                       f"after {_round_rows(out, k)} matrices: too little to fit "
                       f"({type(exc).__name__}: {exc})")


def _dirs_before(out: Path, k: int, rel: str | None = None) -> tuple[list[Path], list[Path]]:
    """The run directories measured before round ``k`` (its part ``rel``), in order: the
    earlier rounds', and round ``k``'s own before ``rel``."""
    mine = round_dirs(out, k)
    cut = mine.index(out / rel) if rel and out / rel in mine else len(mine) if rel else 0
    return [d for i in range(k) for d in round_dirs(out, i)], mine[:cut]


def _round_rows(out: Path, k: int) -> int:
    return sum(len(load_run(d)) for d in round_dirs(out, k))


def measured_rows(out: Path) -> int:
    """Rows on disk over every round of the calibrate in ``out`` (0 when there are none)."""
    runs = out / RUNS
    if not runs.is_dir():
        return 0
    total = 0
    for d in sorted(runs.glob("round-*")):
        if (d / "start.json").is_file():
            try:
                total += len(load_run(d))
            except (InputError, OSError):
                continue
    return total


def _measure(out: Path, k: int, points, *, ports, resume: bool, log, seed, extra,
             rig_clock=None, limit_s: float | None = None, progress=None, rel: str | None = None,
             checkpoint: tuple[Kinematics, float] | None = None,
             account: tuple[Kinematics, float, float] | None = None):
    """Measure round ``k`` (or resume it; ``rel``: one of its parts) within ``limit_s`` rig
    seconds: its status, why it stopped ("budget" when the limit stopped it, "thinned" when
    a checkpoint did, else None), and the checkpoint's decision. ``checkpoint``: (the rig's
    kinematics, the budget): project the round's end every few points
    (``lab.round0.Checkpoint``). ``account``: (the rig's kinematics, the budget, what the
    rounds before were charged): cut the round where the budget account says
    (``lab.budget_account.AccountCut``)."""
    d = out / (rel or _rel(k))
    resume = resume and (d / "start.json").is_file()
    if resume:
        if summarize(d)["state"] == RunState.COMPLETE:
            return RunStatus.COMPLETE, None, None
    elif d.exists():
        raise InputError(f"{d}: exists without a start.json; move it away to measure round {k}")
    (out / RUNS).mkdir(exist_ok=True)
    _say(f"calibrate: round {k}: measuring {len(points)} positions"
         + (f" ({Path(rel).name})" if rel else "") + (" (resumed)" if resume else ""), log)
    if progress is not None:
        progress.start(f"round {k}")
    watch = None
    try:
        with stopping.deferred() as stop:   # the command line's SIGINT/SIGTERM: after a point
            halt, prog = stop, progress
            if checkpoint is not None:
                halt = threading.Event()
                watch = round0.Checkpoint(
                    checkpoint[0], points, budget_s=checkpoint[1], halt=halt, signal_stop=stop,
                    spent_before_s=rig_time_s(out, k + 1), progress=progress)
                prog = watch
            if account is not None:     # (kinematics, budget, charged before): the account's cut
                halt = threading.Event() if halt is stop else halt
                earlier, mine = _dirs_before(out, k, rel)
                prog = AccountCut(d, account[0], points, before=earlier + mine,
                                  budget_s=account[1], halt=halt, signal_stop=stop,
                                  progress=prog, charged=(account[2], k, len(earlier)))
                if resume and prog.crosses():       # decided before a kill: cut again
                    return RunStatus.INTERRUPTED, "budget", None
            res = run_sweep(None if resume else round_plan(points), ports[0], ports[1], d,
                            resume=resume, seed=seed, extra=extra, handle_sigint=stop is None,
                            stop=halt, rig_clock=rig_clock, rig_time_limit_s=limit_s,
                            progress=prog)
    finally:
        if progress is not None:
            progress.close()
    if stopping.requested():
        return RunStatus.INTERRUPTED, None, None
    stopped = (read_stop(d) or {}).get("stopped")
    if res.status == RunStatus.INTERRUPTED and stopped == "budget":
        return res.status, "budget", None
    if res.status == RunStatus.INTERRUPTED and watch is not None and watch.decision:
        return res.status, "thinned", watch.decision
    return res.status, None, None


def _provenance(o: dict) -> dict:
    """Version, command line, the emulated world's hash (as loaded) and the seed."""
    from firmware_sim.world import load_world
    from lab.provenance import provenance
    world = load_world(o.get("world")).to_dict() if o.get("emulated", True) else None
    return provenance(world=world, seeds={"seed": o.get("seed")})


def prepare(opts: Options) -> dict:
    """Check DIR; a new journal, or the existing one when resuming (same options)."""
    out = opts.out
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a directory")
    if not out.parent.is_dir():
        raise InputError(f"{out.parent}: no such directory")
    path = out / DESIGN
    if opts.resume:
        if not path.is_file():
            raise InputError(f"{out}: no {DESIGN} to resume")
        try:
            journal = json.loads(path.read_text())
            theirs = journal["options"]
        except (OSError, ValueError, KeyError, TypeError):
            raise InputError(f"{path}: not a calibrate journal") from None
        mine = opts.identity()
        for key in ("budget_s", "target", "world", "seed", "observation"):
            if mine[key] is not None and mine[key] != theirs.get(key):
                raise InputError(f"{out}: was started with {key} = {theirs.get(key)!r}, not "
                                 f"{mine[key]!r}; leave it out to continue")
        return journal
    if out.is_dir() and any(p.name != LOCK_NAME for p in out.iterdir()):
        raise InputError(f"{out}: exists and is not empty (use --resume to continue a calibrate)")
    out.mkdir(exist_ok=True)
    journal = {"format": 1, "options": opts.identity(), "status": "running", "rounds": [],
               "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    _save(out, journal)
    return journal


def pace(rounds: list[dict]) -> float:
    """The rounds' charges (``lab.budget_account``: their rig time, the same with or without
    kills) over the dry run's estimate on the rounds measured so far (1 before any):
    retries for unheard requests and the firmware's diagnostics cost what the estimate cannot
    know; a later round's dry run is held to its share of the budget over this. Clipped to
    0.5-2."""
    done = [r for r in rounds if charged(r) and r.get("predicted_rig_s")]
    if not done:
        return 1.0
    ratio = sum(charged(r) for r in done) / sum(r["predicted_rig_s"] for r in done)
    return float(np.clip(ratio, 0.5, 2.0))


def round_spend(k: int, budget_left: float, budget: float) -> float:
    """The rig time round ``k`` (>= 1) may spend: ``ROUND_SHARE`` of what is left, or all of it
    less the dry run's margin (``BUDGET_SAFETY``) for the last round (a small share left, or
    ``MAX_ROUNDS`` reached)."""
    if budget_left / budget <= LAST_ROUND_BELOW or k >= MAX_ROUNDS:
        return BUDGET_SAFETY * budget_left
    return ROUND_SHARE * budget_left


def candidate_positions(kin: Kinematics):
    """The candidate poses (``rig.poses.candidates``) and their machine positions on ``kin``."""
    table = candidates()
    return table, machine_positions(kin, table)


def _plan_round(k, state, *, budget_left, budget, kin, target, rig_pace: float = 1.0
                ) -> dict | None:
    """Round ``k``'s decisions (round 0: the space-filling design), or None when the budget left
    is not worth a round. ``rig_pace``: the rig's time over the dry run's so far (``pace``)."""
    if k == 0:
        tbl = first_round()
        points = round_points(kin, tbl)
        est = dry_run(round_plan(points), kin).total_s
        if est > budget_left:
            raise InputError(f"--budget {format_duration(budget)} is below the first round's "
                             f"{format_duration(est)} (the coarse design that makes the fit "
                             "identifiable)")
        return {"round": 0, "run": _rel(0), "points": points, "predicted_rig_s": est,
                "criterion": "space-filling: the four calibration kinds at coarse steps",
                "why": {kind: float((tbl["kind"] == kind).sum() / len(tbl))
                        for kind in sorted(tbl["kind"].unique())},
                "positions": len(points), "matrices": int(tbl["repeats"].sum())}
    spend = round_spend(k, budget_left, budget)
    if spend < MIN_ROUND_S:
        return None
    ch = choose(state, budget_s=spend / rig_pace, kin=kin, target=target)
    if not ch["points"]:
        return None
    ch["pace"] = rig_pace
    pred = predicted(state, ch.pop("added"))
    return {"round": k, "run": _rel(k), **ch, "predicted_before": predicted(state),
            "predicted": pred}


def calibrate(opts: Options, **kwargs: Any) -> dict:
    """``_calibrate`` holding DIR's one-writer lock (``lab.outputs.locked_output_dir``, the
    lock of a sweep's run): a second calibrate of DIR is refused, naming the pid."""
    with locked_output_dir(opts.out, "calibration"):
        try:
            return _calibrate(opts, **kwargs)
        except KeyboardInterrupt:        # stopped between points (a fit, a move): say so
            if (opts.out / DESIGN).is_file():
                journal = json.loads((opts.out / DESIGN).read_text())
                journal["status"] = RunStatus.INTERRUPTED
                _save(opts.out, journal)
            raise


def _calibrate(opts: Options, *, log: Callable[[str], None] | None = None,
               starter: Callable[..., Any] | None = None, kin: Kinematics | None = None,
               ports: tuple[str, str] | None = None,
               rig_clock: Callable[[], float | None] | None = None,
               emulator: dict[str, Any] | None = None, progress=None) -> dict:
    """Run the designed calibration into ``opts.out`` (see the module docstring); the summary.
    ``progress``: the rounds' sweep progress (a ``lab.progress.Progress``), or None.
    ``ports``: (gantry, droplet) of a rig already running (``reproduce``'s emulator), with its
    ``rig_clock`` (virtual seconds; ``EmulatorHandle.clock``) and ``emulator`` (its world and
    seed, recorded in each round's start.json) when it is emulated."""
    cfg = RigConfig()
    kin = kin or Kinematics(cfg.mount, cfg.gantry.settings)
    if (opts.gantry is None) != (opts.droplet is None):
        raise InputError("give both --gantry PORT and --droplet PORT (or --emulate)")
    if opts.world is not None and not Path(opts.world).is_file():
        raise InputError(f"{opts.world}: no such world file")
    journal = prepare(opts)
    if journal.get("status") == RunStatus.COMPLETE and (opts.out / SUMMARY).is_file():
        _say(f"calibrate: {opts.out} is complete; nothing to resume", log)
        return json.loads((opts.out / SUMMARY).read_text())
    o = journal["options"]
    cands = candidate_positions(kin)
    budget = float(o["budget_s"] if o.get("budget_s") else paper_protocol_s(kin) / 10.0)
    o["budget_s"] = budget
    target = o.get("target")
    observation = o.get("observation") or "auto"
    out = opts.out
    extra = {"calibrate": {"design": DESIGN}}

    def measure(k, rnd, ports, rig_clock):
        """Round ``k`` measured (resumed): its status and why it stopped. Round 0 is watched
        by checkpoints and, when the pace projects it past the budget, what is left of it is
        thinned into a part of its own (``lab.round0``), recorded before it is measured."""
        while True:
            parts = rnd.get("parts", [])
            part = parts[-1] if parts else rnd
            watch = (kin, budget) if k == 0 and len(parts) + 1 < round0.MAX_PARTS else None
            limit = budget - rig_time_s(out, k + 1)     # this round's earlier sessions too
            status, cut, decision = _measure(
                out, k, part["points"], ports=ports, resume=True, log=log, seed=o.get("seed"),
                extra=extra, rig_clock=rig_clock, limit_s=limit, progress=progress,
                rel=part["run"] if parts else None, checkpoint=watch,
                account=(kin, budget, sum(charged(r) or 0.0 for r in journal["rounds"][:k])))
            if cut != "thinned":
                return status, ("budget" if parts and status == RunStatus.COMPLETE else cut)
            nxt = round0.next_part(kin, out, k, rnd, decision,
                                   budget_left_s=budget - rig_time_s(out, k + 1))
            _say(f"calibrate: round {k}: at {decision['pace']:.1f}x its dry run's time "
                 f"({decision['s_per_point']:.1f} s a point) the round would end at "
                 f"{format_duration(decision['projected_s'])}, past the budget "
                 f"({format_duration(budget)}): the {nxt['of']} positions left are thinned to "
                 f"{len(nxt['points'])} (every kind kept), about "
                 f"{format_duration(nxt['predicted_rig_s'])}", log)
            if not nxt["points"]:
                return status, "budget"
            rnd["parts"] = parts + [nxt]
            _save(out, journal)                 # the decision, before measuring it

    def run(ports, rig_clock=None):
        state, report = None, None
        k = 0
        while True:
            rounds = journal["rounds"]
            if k < len(rounds):
                rnd = rounds[k]
            else:
                spent = sum(charged(r) or 0.0 for r in rounds[:k])   # the account, not real
                rnd = _plan_round(k, state, budget_left=budget - spent, budget=budget,
                                  kin=kin, target=target, rig_pace=pace(rounds))
                if rnd is None:
                    journal["stopped"] = "budget"
                    break
                rounds.append(rnd)
                _save(out, journal)            # the decisions, before measuring them
                _say(f"calibrate: round {k}: {rnd['positions']} positions, {rnd['matrices']} "
                     f"matrices, about {format_duration(rnd['predicted_rig_s'])} of rig time", log)
            status, cut = measure(k, rnd, ports, rig_clock)
            if cut == "budget":
                journal["stopped"] = "budget"
                how = ("thinned to the budget" if status == RunStatus.COMPLETE else
                       "stopped before a point that would cross the budget")
                _say(f"calibrate: round {k}: {how} ({format_duration(budget)}): "
                     f"{_round_rows(out, k)} of its {rnd['matrices']} matrices measured", log)
                if not _round_rows(out, k):
                    journal["rounds"] = rounds[:k]      # nothing measured: not a round
                    _save(out, journal)
                    break
            elif status != RunStatus.COMPLETE:
                return status
            if cut == "budget" and rnd.get("status") == "cut by the budget":
                break                                   # fitted before a resume
            try:
                report = _fit(out, k + 1, stand_ins=False, observation=observation, log=log)
                state = fitted_state(report, *cands)
            except (ValueError, IndexError, ArithmeticError, np.linalg.LinAlgError) as exc:
                if cut != "budget":
                    raise
                raise _too_little(budget, k, out, exc) from exc
            rnd["achieved"] = achieved(report, state)
            rnd["rig_time_s"] = rig_time_s(out, k + 1) - rig_time_s(out, k)
            rnd["charged_s"] = round_charge_s(_dirs_before(out, k)[0], round_dirs(out, k), kin)
            rnd["status"] = "cut by the budget" if cut == "budget" else "measured"
            _save(out, journal)
            _say(f"calibrate: round {k}: precision {100 * rnd['achieved']['precision']:.3f} % of "
                 f"the peak (rig time so far {format_duration(rig_time_s(out, k + 1))})", log)
            if cut == "budget":
                break
            k += 1
            if target is not None and rnd["achieved"]["precision"] <= target:
                journal["stopped"] = "target"
                break
            if k >= MAX_ROUNDS + 1:
                journal["stopped"] = "rounds"
                break
        return "complete"

    if ports is not None:
        if emulator is not None:        # an emulator's ptys are new each session: a resume
            extra["emulator"] = emulator   # of a round is not checked against their paths
        status = run(ports, rig_clock)
    else:
        if opts.emulated:
            extra["emulator"] = {"world": o.get("world"), "seed": o.get("seed")}
        if opts.mount is not None:
            extra["rx_robot"], extra["tx_robot"] = opts.mount
        with open_rig(gantry=opts.gantry, droplet=opts.droplet, world=o.get("world"),
                      seed=o.get("seed"), starter=starter, mount=opts.mount) as r:
            status = run(r.ports, r.clock)
    if status != RunStatus.COMPLETE:
        journal["status"] = status
        _save(out, journal)
        return {"status": status}
    n = len(journal["rounds"])
    if n == 0:
        raise EngineError(f"calibrate: the budget ({format_duration(budget)}) ran out before "
                          "the first point of round 0: nothing was measured")
    try:
        final = _fit(out, n, stand_ins=True, observation=observation, log=log)
        state = fitted_state(final, *cands)
        # written only if it loads back: a family fitted to too little data can have branches
        # that never meet (no breakpoint), and such a models.json could not be read
        save_models(final, out / MODELS, force=True)
    except (ValueError, IndexError, ArithmeticError, np.linalg.LinAlgError) as exc:
        if journal.get("stopped") != "budget":
            raise
        raise _too_little(budget, n - 1, out, exc) from exc
    if opts.mount is not None:          # which pair this calibration is of (fleet calibrate)
        doc = json.loads((out / MODELS).read_text())
        doc["robots"] = {"rx": int(opts.mount[0]), "tx": int(opts.mount[1])}
        write_atomic(out / MODELS, json.dumps(doc, indent=2) + "\n")
    summary = {"status": "complete", "stopped": journal.get("stopped"),
               "rig_time_s": rig_time_s(out), "budget_s": budget, "target": target,
               "rounds": n, "matrices": sum(r["matrices"] for r in journal["rounds"]),
               "positions": sum(r["positions"] for r in journal["rounds"]),
               "measured_matrices": measured_rows(out), **achieved(final, state)}
    summary["predicted"] = journal["rounds"][-1].get("predicted")
    summary["target_met"] = None if target is None else bool(summary["precision"] <= target)
    warning = None
    if journal.get("stopped") == "budget" and any(r.get("status") == "cut by the budget"
                                                   for r in journal["rounds"]):
        r = next(r for r in journal["rounds"] if r.get("status") == "cut by the budget")
        cut = r["round"]
        part = (r.get("parts") or [None])[-1]
        how = (f"at {part['pace']:.1f}x its dry run's time it would have ended at "
               f"{format_duration(part['projected_s'])}, so the {part['of']} positions left "
               f"were thinned to {part['positions']} (every kind kept, sized to the budget left)"
               if part else
               "it was stopped before a point that would cross it")
        warning = (f"the budget ran out during round {cut}: {how}; {_round_rows(out, cut)} of "
                   f"its {r['matrices']} matrices were measured"
                   + (" (round 0 is the coarse design: the fit rests on part of it)"
                      if cut == 0 else ""))
    if summary["target_met"] is False:
        warning = (f"the budget ran out before the target: precision "
                   f"{100 * summary['precision']:.3f} % of the peak, target "
                   f"{100 * target:.3f} %" + (f"; {warning}" if warning else ""))
    summary["warning"] = warning
    summary["provenance"] = _provenance(o)
    write_atomic(out / SUMMARY, json.dumps(json_safe(summary), indent=2, sort_keys=True) + "\n")
    journal["status"] = "complete"
    _save(out, journal)
    write_page(out, journal, summary)
    return summary

