"""``droplet-rig fleet calibrate``: every robot of a fleet's factors, a few minutes of rig each.

A calibration of a reference pair (models.json, with the pair's robot ids) gives the fleet's
shared shapes. Then, phase by phase, each run directories ``FLEETDIR/runs/<phase>-NN`` of the
``points`` plan (``STAGE_SHARES``: two a phase):

- ``reference``: the reference pair as mounted, the reference TX's emitter gains and skews
  fitted with the shapes and the reference RX's sensors (models.json) held: models.json has no
  emitter skews, and every RX is measured against this TX. It is the fleet's one-off cost,
  with ``REFERENCE_BUDGET`` robot phases' budget (``reference_rig_time_s``, not a robot's);
- ``<id>-rx``: robot id as RX against the reference TX, its sensors' gains and offsets fitted;
- ``<id>-tx``: the reference RX against robot id as TX, its emitters' gains and skews.

Each run's poses are chosen by the designed calibration's Fisher-information greedy design
(``calibration.fleet.choose``): the first run of a phase at the fleet's median factors, the
second at the factors the first gave, with its information as the prior; a robot's two phases
share its budget. The gantry's port stays open for every phase (``rig.session.KeptGantry``):
only the first run homes, and each run is planned from where the last one left the machine.
The reference robots' other
sides are measured against the first robot calibrated in that role. Before a phase the robots
are mounted: by the emulator itself (``EmulatorHandle.mount``), or by the operator, prompted
("mount robot 17 as RX on the left table, ..."), or by a command (``--mount-command``).

The journal ``FLEETDIR/fleet-journal.json`` holds each phase's decisions (written before it is
measured) and its fit; ``FLEETDIR/fleet.json`` the fleet (``analysis.fleet``), rewritten
atomically after every robot. A killed run resumes (``--resume``) at its phase; a robot already
done is skipped. Without ``--resume`` on an existing FLEETDIR the listed robots that are done are
refined: one more phase each, designed with what their runs hold as the prior, fitted to all.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
from threadpoolctl import threadpool_limits

from analysis.durations import format_duration
from analysis.errors import InputError
from analysis.files import write_atomic
from analysis.jsonsafe import json_safe
from analysis.models import ModelSet
from calibration import fleet as cf
from lab.rigs import open_rig
from rig.config import RigConfig
from rig.kinematics import Kinematics, MachinePos
from rig.plans import dry_run
from rig.poses import (GENERAL_RANGES_CM, SECONDS_PER_MATRIX_WITH_RETRIES, general_table,
                       machine_positions, move_times, point_table, round_plan, round_points)
from rig.runstore import load_run, summarize
from rig.session import KeptGantry, run_sweep
from rig.status import RunState, RunStatus

JOURNAL = "fleet-journal.json"
FLEET = "fleet.json"
RUNS = "runs"
BUDGET_SAFETY = 0.97
#: The rig's time beyond the dry run's is measured phase by phase: a phase is planned within
#: its budget less the largest such excess so far of the phases that started alike (homing or
#: not), or these before any. A phase that homes: the dry run counts a rapid over the travel,
#: homing seeks at $25 (the emulated rig's excess was 19-33 s a phase, about the same for 6
#: matrices as for 120). A phase on the port kept open starts where the last one ended: each
#: move's settling and the retries' spread remain.
FIRST_EXCESS_S = 30.0
FIRST_EXCESS_KEPT_S = 8.0
#: The candidates: the calibration kinds at 3 deg steps and the general poses (rig.poses).
CANDIDATE_ANGLE_STEP_DEG = 3.0
CANDIDATE_RANGES_CM = (10.0, 14.0, 18.0, 22.0, 26.0, 30.0)
CANDIDATE_AMPLITUDE_R = {255: [8.0, 10.0, 12.0, 15.0, 20.0, 25.0, 30.0],
                         250: [5.0, 6.0, 7.5, 9.0, 11.0, 14.0]}
GREEDY_STEPS = 60
#: A fit's reduced chi-square beyond this is said: with shapes that describe the parts it lies
#: within a few hundredths of 1 (thousands of entries).
MISFIT_CHI2 = 1.3
#: A phase's runs, as shares of its budget: the first designed at the fleet's median factors,
#: the last at the factors the first gave (a design at the median leaves a unit whose own
#: factors differ with little information); the last takes what the first left.
STAGE_SHARES = (0.4, 0.6)
#: The reference phase, in robot phases' budgets: every RX is fitted against the reference TX's
#: emitters, so their errors reach every robot; it is measured once for the fleet.
REFERENCE_BUDGET = 4.0


@dataclass
class Options:
    out: Path
    models: Path
    robots: list[int]
    budget_per_robot_s: float = 300.0
    resume: bool = False
    yes: bool = False
    world: str | None = None
    seed: int | None = None
    gantry: str | None = None
    droplet: str | None = None
    mount_command: str | None = None
    reference: tuple[int, int] | None = None

    @property
    def emulated(self) -> bool:
        return self.gantry is None


@dataclass
class Phase:
    key: str
    robot: int | None
    role: str
    rx: int
    tx: int


def _say(msg: str, log) -> None:
    if log is not None:
        log(msg)


def reference_pair(models_path: Path, override: tuple[int, int] | None) -> tuple[int, int]:
    """(RX id, TX id) of the pair models.json was calibrated on (its ``robots``)."""
    if override is not None:
        return override
    try:
        d = json.loads(models_path.read_text())
        r = d["robots"]
        return int(r["rx"]), int(r["tx"])
    except (OSError, ValueError, KeyError, TypeError):
        raise InputError(f"{models_path}: no robot ids of the reference pair (calibrate with "
                         "--mount rx=A,tx=B, or give --reference rx=A,tx=B)") from None


def candidate_table(kin: Kinematics) -> tuple[pd.DataFrame, np.ndarray]:
    """The phases' candidate poses within travel, and their machine positions."""
    kinds = point_table(angle_step_deg=CANDIDATE_ANGLE_STEP_DEG, ranges_cm=CANDIDATE_RANGES_CM,
                        amplitude_r=CANDIDATE_AMPLITUDE_R)
    general = general_table(angle_step_deg=15.0, ranges_cm=GENERAL_RANGES_CM)
    table = pd.concat([kinds, general], ignore_index=True)
    m = machine_positions(kin, table)
    ok = np.isfinite(m).all(axis=1)
    return table[ok].reset_index(drop=True), m[ok]


def phase_estimate(points: list, kin: Kinematics, start=None) -> float:
    """The dry run's rig seconds of a phase's points: after homing (``rig.plans.dry_run``), or,
    with ``start`` (a machine position: the port kept open since the last phase), from there
    without homing: the moves along the points and the matrices with their retries."""
    dr = dry_run(round_plan(points), kin)
    if start is None:
        return dr.total_s
    pos = MachinePos(*map(float, start))
    move_s = 0.0
    for pt in round_plan(points).points():
        place = kin.place(pt.pose).machine
        move_s += kin.move_time(pos, place)
        pos = place
    return dr.total_s - dr.move_s + move_s


def plan_phase(models: ModelSet, kin: Kinematics, cands, *, sensor, emitter, role: str,
               budget_s: float, prior=None, start=None) -> tuple[list, float, dict]:
    """A phase's points (tour order), its dry-run rig time and predicted standard errors;
    ``start``: the machine position it starts at without homing (None: it homes)."""
    table, machine = cands
    origin = np.zeros(3) if start is None else np.asarray(start, float)

    def move_from(i, idx):
        return move_times(kin, origin if i is None else machine[i], machine[idx])

    block = max(1, int(round(budget_s / SECONDS_PER_MATRIX_WITH_RETRIES / GREEDY_STEPS)))
    budget = budget_s
    for _ in range(5):
        reps = cf.choose(models, table, sensor=sensor, emitter=emitter, role=role,
                         budget_s=budget, seconds_per_matrix=SECONDS_PER_MATRIX_WITH_RETRIES,
                         move_from=move_from, block=block, prior=prior)
        sel = reps > 0
        if not sel.any():
            raise InputError(f"--budget-per-robot: {format_duration(budget_s)} a role leaves no "
                             "rig time for a matrix after the run's fixed cost")
        points = round_points(kin, table[sel].assign(repeats=reps[sel]), start)
        est = phase_estimate(points, kin, start)
        if est <= budget_s:
            break
        budget -= est - budget_s + 1.0          # the tour's moves and homing: a fixed excess
    pred = cf.predicted_se(models, table, reps, sensor=sensor, emitter=emitter, role=role,
                           prior=prior)
    return points, est, pred


def _phases(robots: list[int], ref: tuple[int, int]) -> list[Phase]:
    """The phases in order: the reference pair, then each robot's RX and TX phase (the
    reference robots' own last, against the first other robot)."""
    rx0, tx0 = ref
    out = [Phase("reference", None, "tx", rx0, tx0)]
    others = [r for r in robots if r not in ref]
    order = others + [r for r in robots if r in ref]
    helper = others[0] if others else None
    for r in order:
        if r != rx0:
            partner = tx0 if r != tx0 else helper
            if partner is None:
                raise InputError(f"robot {r} is the reference TX: its sensors need another "
                                 "robot as TX; list at least one robot besides the reference pair")
            out.append(Phase(f"{r}-rx", r, "rx", r, partner))
        if r != tx0:
            partner = rx0 if r != rx0 else helper
            if partner is None:
                raise InputError(f"robot {r} is the reference RX: its emitters need another "
                                 "robot as RX; list at least one robot besides the reference pair")
            out.append(Phase(f"{r}-tx", r, "tx", partner, r))
    return out


def _load_json(path: Path, what: str) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        raise InputError(f"{path}: not a readable {what}") from None


def _save(out: Path, journal: dict) -> None:
    write_atomic(out / JOURNAL, json.dumps(json_safe(journal), indent=2, sort_keys=True) + "\n")


class _Mounter:
    """Puts robots (rx, tx) on the rig: the emulator swaps by itself; a real rig asks."""

    def __init__(self, opts: Options, handle, prompt: Callable[[str], str] | None, log):
        self.opts, self.handle, self.prompt, self.log = opts, handle, prompt or input, log
        self.current: tuple[int, int] | None = None

    def __call__(self, rx: int, tx: int) -> None:
        if self.current == (rx, tx):
            return
        if self.handle is not None and hasattr(self.handle, "mount"):
            self.handle.mount(rx, tx)
        elif self.opts.mount_command:
            cmd = self.opts.mount_command.format(rx=rx, tx=tx)
            res = subprocess.run(shlex.split(cmd), capture_output=True, text=True)
            if res.returncode != 0:
                raise InputError(f"--mount-command {cmd!r} failed (exit {res.returncode}): "
                                 f"{(res.stderr or res.stdout).strip()[:200]}")
        else:
            before = self.current or (None, None)
            for role, rid, side in (("RX", rx, "left"), ("TX", tx, "right")):
                if rid != {"RX": before[0], "TX": before[1]}[role]:
                    self.prompt(f"mount robot {rid} as {role} on the {side} table, then press Enter")
        _say(f"fleet: robots on the rig: RX {rx}, TX {tx}", self.log)
        self.current = (rx, tx)


def _fit_phase(models, out: Path, runs: list[str], *, sensor, emitter, role, log_gain_mean=None):
    frame = pd.concat([load_run(out / r) for r in runs], ignore_index=True)
    return cf.fit_factors(models, frame, sensor=sensor, emitter=emitter, role=role,
                          log_gain_mean=log_gain_mean)


def _prior(models, cands_table, points_list, *, sensor, emitter, role):
    """The information the phase's earlier runs hold (the design's prior when refining)."""
    if not points_list:
        return None
    pts = pd.DataFrame([p for pts in points_list for p in pts],
                       columns=["range_cm", "theta_deg", "phi_deg", "power", "repeats", "kind"])
    info = cf.information(models, pts, sensor=sensor, emitter=emitter, role=role)
    return info.matrix(pts["repeats"].to_numpy(float))


def fleet_calibrate(opts: Options, *, log=None, starter=None, prompt=None,
                    kin: Kinematics | None = None) -> dict:
    """Run the fleet calibration into ``opts.out`` (module docstring); fleet.json's content."""
    from analysis.fleet import fleet_document
    if (opts.gantry is None) != (opts.droplet is None):
        raise InputError("give both --gantry PORT and --droplet PORT (or --emulate)")
    if not opts.robots:
        raise InputError("--robots: give at least one robot id")
    if not opts.emulated and opts.yes and not opts.mount_command:
        raise InputError("--yes on a real rig needs --mount-command CMD (it swaps the robots "
                         "instead of the operator)")
    models = ModelSet.load(opts.models)
    n = models.platform.n
    ref = reference_pair(Path(opts.models), opts.reference)
    out = opts.out
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a directory")
    if not out.parent.is_dir():
        raise InputError(f"{out.parent}: no such directory")
    cfg = RigConfig()
    kin = kin or Kinematics(cfg.mount, cfg.gantry.settings)
    jpath = out / JOURNAL
    if jpath.is_file():
        journal = _load_json(jpath, "fleet journal")
        if journal.get("reference") != list(ref):
            raise InputError(f"{out}: was calibrated against reference pair "
                             f"{journal.get('reference')}, not {list(ref)}")
    elif opts.resume:
        raise InputError(f"{out}: no {JOURNAL} to resume")
    else:
        if out.is_dir() and any(out.iterdir()):
            raise InputError(f"{out}: exists and is not empty (and holds no fleet calibration)")
        out.mkdir(exist_ok=True)
        journal = {"format": 1, "reference": list(ref), "models": str(Path(opts.models).resolve()),
                   "phases": {}, "sides": {}, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        _save(out, journal)
    sides = journal.setdefault("sides", {})
    if f"{ref[0]}.sensor" not in sides:      # the reference RX's sensors: the calibration's
        sides[f"{ref[0]}.sensor"] = cf.side_to_dict(cf.Side(
            np.asarray(models.sensor_gain if models.sensor_gain is not None else np.ones(n), float),
            np.asarray(models.sensor_offset_rad if models.sensor_offset_rad is not None
                       else np.zeros(n), float)))
    phases = _phases(opts.robots, ref)
    refine = {r for r in opts.robots if not opts.resume and str(r) in journal.get("done", {})}
    budget_phase = opts.budget_per_robot_s / 2.0 * BUDGET_SAFETY
    cands = candidate_table(kin)
    world = str(Path(opts.world).resolve()) if opts.world else None
    extra_emu = {"world": world, "seed": opts.seed} if opts.emulated else None

    def side(robot: int, which: str) -> cf.Side:
        d = journal["sides"].get(f"{robot}.{which}")
        if d is not None:
            return cf.side_from_dict(d, n, f"{JOURNAL}: {robot}.{which}")
        if (robot, which) == (ref[1], "emitter"):
            return cf.Side(np.asarray(models.emitter_gain if models.emitter_gain is not None
                                      else np.ones(n), float),
                           np.asarray(models.emitter_offset_rad if models.emitter_offset_rad
                                      is not None else np.zeros(n), float))
        known = [cf.side_from_dict(v, n, JOURNAL) for k, v in journal["sides"].items()
                 if k.endswith("." + which)]
        return cf.median_side(known, n)

    def phase_budget(ph: Phase) -> float:
        """Rig seconds for ``ph``: half the robot's budget, or for its second phase what its
        first left of the whole (both phases measured in this calibration, not a refinement)."""
        if ph.key == "reference":
            return REFERENCE_BUDGET * budget_phase
        other = journal["phases"].get(f"{ph.robot}-{'tx' if ph.role == 'rx' else 'rx'}", {})
        if ph.robot in refine or other.get("status") != "fitted":
            return budget_phase
        return max(0.5 * budget_phase, 2 * budget_phase - float(other.get("rig_time_s", 0.0)))

    def run(ports, clock, handle, keep):
        mounter = _Mounter(opts, handle, prompt, log)
        for ph in phases:
            rec = journal["phases"].setdefault(ph.key, {"runs": [], "points": [], "robot": ph.robot,
                                                        "role": ph.role, "mount": [ph.rx, ph.tx]})
            done = rec.get("status") == "fitted"
            wants = ph.robot in refine and not rec.get("refined_now")
            if done and not wants:
                continue
            if rec.get("goal") is None or done:     # a fresh phase: its stages; a refinement: one
                shares = (1.0,) if done else STAGE_SHARES
                rec["goal"] = {"runs": len(rec["runs"]) + len(shares), "shares": list(shares),
                               "rig_time_s": float(rec.get("rig_time_s", 0.0))}
            goal = rec["goal"]
            while len(rec["runs"]) < goal["runs"]:
                status = measure_stage(ph, rec, goal, mounter, ports, clock, keep)
                if status != RunStatus.COMPLETE:
                    return status
            rec.update(status="fitted", goal=None, refined_now=ph.robot in refine)
            _save(out, journal)
            _say(f"fleet: {ph.key}: fitted ({rec['entries']} entries, rig time "
                 f"{format_duration(rec['rig_time_s'])})", log)
            _finish_robots(journal, opts.robots, ref)
            _save(out, journal)
            doc = fleet_document(models, journal, n)
            write_atomic(out / FLEET, json.dumps(json_safe(doc), indent=2, sort_keys=True) + "\n")
        return RunStatus.COMPLETE

    def measure_stage(ph, rec, goal, mounter, ports, clock, keep):
        """One run of a phase: designed at the factors fitted so far (the fleet's median
        before any) with what its earlier runs hold as the prior, measured, and all the
        phase's runs fitted again."""
        sensor, emitter = side(ph.rx, "sensor"), side(ph.tx, "emitter")
        pending = rec.get("pending")
        if pending is None:
            stage = len(goal["shares"]) - (goal["runs"] - len(rec["runs"]))
            whole = phase_budget(ph)
            spent = float(rec.get("rig_time_s", 0.0)) - goal["rig_time_s"]
            last = stage == len(goal["shares"]) - 1
            start = None if keep.position is None else list(keep.position.as_tuple())
            excess = excess_s(journal, homes=start is None)
            budget = (whole - spent if last else goal["shares"][stage] * whole) - excess
            if budget <= 0:
                raise InputError(f"--budget-per-robot: {format_duration(2 * budget_phase)} "
                                 f"is below the rig's fixed cost of two phases "
                                 f"({format_duration(2 * excess)} and more)")
            prior = _prior(models, cands[0], rec["points"], sensor=sensor, emitter=emitter,
                           role=ph.role)
            pts, est, pred = plan_phase(models, kin, cands, sensor=sensor, emitter=emitter,
                                        role=ph.role, budget_s=budget, prior=prior, start=start)
            run_rel = f"{RUNS}/{ph.key}-{len(rec['runs']):02d}"
            # the phase's last run is held to what is left (the robot's second phase: of the
            # robot's whole budget): a burst of retries stops it before a point that would cross
            limit = (whole - spent + (1.0 - BUDGET_SAFETY) * opts.budget_per_robot_s / 2.0
                     if last else None)
            pending = {"run": run_rel, "points": pts, "predicted_rig_s": est,
                       "predicted": pred, "start": start, "rig_time_limit_s": limit}
            rec["pending"] = pending
            rec["status"] = "measuring"
            _save(out, journal)
            _say(f"fleet: {ph.key}: {len(pts)} positions, {sum(p[4] for p in pts)} matrices, "
                 f"about {format_duration(est)} of rig time", log)
        mounter(ph.rx, ph.tx)
        d = out / pending["run"]
        resume = (d / "start.json").is_file()
        if resume and (summarize(d)["state"] == RunState.COMPLETE or _stopped_by_budget(d)):
            status = RunStatus.COMPLETE
        else:
            (out / RUNS).mkdir(exist_ok=True)
            extra = {"rx_robot": ph.rx, "tx_robot": ph.tx, "fleet": {"phase": ph.key}}
            if extra_emu is not None:
                extra["emulator"] = extra_emu
            if pending.get("start") is None or resume:
                keep.position = None      # planned to home (a resume: a new process)
            limit = pending.get("rig_time_limit_s")
            if limit is not None and resume:      # what the killed sessions spent counts
                limit -= float(summarize(d)["rig_time_s"] or 0.0)
            res = run_sweep(None if resume else round_plan(pending["points"]), ports[0],
                            ports[1], d, resume=resume, seed=opts.seed, extra=extra,
                            handle_sigint=True, rig_clock=clock, keep=keep,
                            rig_time_limit_s=limit)
            status = RunStatus.COMPLETE if _stopped_by_budget(d) else res.status
        if status != RunStatus.COMPLETE:
            return status
        rec["runs"].append(pending["run"])
        rec["points"].append(pending["points"])
        spent = float(summarize(d)["rig_time_s"])
        rec["rig_time_s"] = float(rec.get("rig_time_s", 0.0)) + spent
        if not resume:                   # a resumed run's sessions each started anew
            journal.setdefault("pace", []).append(
                [spent, pending["predicted_rig_s"], pending.get("start") is None])
        fit = _fit_phase(models, out, rec["runs"], sensor=sensor, emitter=emitter, role=ph.role,
                         log_gain_mean=float(np.mean(np.log(sensor.gain))))
        if ph.role in ("rx", "pair"):
            journal["sides"][f"{ph.rx}.sensor"] = cf.side_to_dict(fit.sensor)
        if ph.role in ("tx", "pair"):
            journal["sides"][f"{ph.tx}.emitter"] = cf.side_to_dict(fit.emitter)
        rec.update(pending=None, entries=fit.entries, outlier_rows=fit.outlier_rows,
                   reduced_chi2=fit.reduced_chi2)
        _save(out, journal)
        if fit.reduced_chi2 > MISFIT_CHI2:
            _say(f"fleet: {ph.key}: reduced chi-square {fit.reduced_chi2:.2f}: the shapes do not "
                 "describe these readings, and the factors take on their error", log)
        return RunStatus.COMPLETE

    # the fits and the design are small dense problems: more BLAS threads only contend
    keep = KeptGantry()      # one gantry port for every phase: homed once, swaps do not move it
    with threadpool_limits(limits=1), open_rig(
            gantry=opts.gantry, droplet=opts.droplet, world=opts.world, seed=opts.seed,
            starter=starter, mount=ref if opts.emulated else None) as r:
        try:
            status = run(r.ports, r.clock, r.handle, keep)
        finally:
            keep.close()
    for rec in journal["phases"].values():
        rec.pop("refined_now", None)
    _save(out, journal)
    if status != RunStatus.COMPLETE:
        return {"status": status}
    return json.loads((out / FLEET).read_text())


def _stopped_by_budget(run_dir: Path) -> bool:
    """The run stopped before a point that would have crossed its rig-time limit: done."""
    try:
        return json.loads((run_dir / "stop.json").read_text()).get("stopped") == "budget"
    except (OSError, ValueError):
        return False


def excess_s(journal: dict, homes: bool = True) -> float:
    """The largest rig time beyond the dry run's estimate of the phases so far that started
    alike (``homes``: with homing; an entry without the flag did)."""
    done = [e for e in journal.get("pace") or [] if (len(e) < 3 or bool(e[2])) == homes]
    if not done:
        return FIRST_EXCESS_S if homes else FIRST_EXCESS_KEPT_S
    return float(max(0.0, max(e[0] - e[1] for e in done)))


def _finish_robots(journal: dict, robots: list[int], ref: tuple[int, int]) -> None:
    """Mark a robot done once both its sides are fitted (``journal["done"]``: id -> rig time of
    its phases)."""
    done = journal.setdefault("done", {})
    ph = journal["phases"]
    for r in set(robots) | set(ref):
        keys = [k for k in (f"{r}-rx", f"{r}-tx") if k in ph]
        if r in ref:
            keys.append("reference")
        sides = journal["sides"]
        if f"{r}.sensor" in sides and f"{r}.emitter" in sides and all(
                ph.get(k, {}).get("status") == "fitted" for k in keys):
            own = [k for k in keys if k != "reference"]
            done[str(r)] = float(sum(ph[k].get("rig_time_s", 0.0) for k in own))
