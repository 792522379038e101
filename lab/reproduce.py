"""`droplet-rig reproduce`: every sweep of the paper, the fit, the evaluation and the report.

Order (the data flows one way: docs/architecture.md): the calibration sweeps ``sensor``,
``emitter``, ``amplitude``, ``amplitude-low`` at the paper's counts, the fit of
S, E, A and the noise model (``calibration``) into ``DIR/models.json``, the
validation sweeps ``range``, ``bearing``, ``heading``, the evaluation of every
estimator against the rig's ground truth (``analysis.evaluation``), and the
report ``DIR/report/index.html`` with ``DIR/summary.json``. Runs go to
``DIR/runs/<plan>/``.

``DIR/reproduce.json`` records the options, the progress and every output this
command wrote (``lab.outputs``: claimed before it is written, its SHA-256 after; for a
run directory, every file its run store wrote, each with its SHA-256; format 2, and a
format-1 manifest, which recorded a run by its start.json only, still loads).
``DIR/.lock`` is its one-writer lock (``rig.locks.lock_dir``, as a sweep's).
A DIR holding an earlier incomplete reproduce with the same options is continued
(complete runs are kept, a partial run is resumed, the fit, evaluation and
report are redone); any other non-empty DIR is an error unless ``force``, which
removes the outputs the manifest records, each verified unchanged, and nothing
else: a file of the user's where an output goes (``models.json``, ``runs/range``,
...) is an error, never deleted.

The world table of the report is the emulator's world as it loads it
(``firmware_sim.world.load_world``, the emulator's own loader and validation:
every key with its value, defaults included), read before DIR is touched, so a
bad world is a one-line error naming the key, not a failed emulator start.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import pandas as pd
from threadpoolctl import threadpool_limits

from analysis.allocator import release_freed_memory
from analysis.durations import format_duration
from analysis.errors import InputError
from analysis.evaluation import evaluate
from analysis.files import write_atomic
from analysis.report import ReportData, figure_files, validation_parts, write_report
from calibration import fit_runs, save_models
from calibration.report import calibration_parts
from firmware_sim.world import WorldError, load_world
from lab import calibrate as designed, stopping
from lab.outputs import KINDS as OUTPUT_KINDS, Outputs, locked_output_dir
from lab.progress import Progress
from lab.provenance import provenance
from lab.rigs import check_rig_options, open_rig
from rig.config import RigConfig
from rig.recovery import EngineError
from rig.kinematics import Kinematics
from rig.plans import dry_run, make_plan, plan_from_params
from rig.locks import LOCK_NAME
from rig.runstore import load_run, read_start, summarize
from rig.session import run_sweep
from rig.status import RunState, RunStatus

CALIBRATION_PLANS = ("sensor", "emitter", "amplitude", "amplitude-low")
VALIDATION_PLANS = ("range", "bearing", "heading")
PLANS = CALIBRATION_PLANS + VALIDATION_PLANS

#: --quick: per plan (scale of the swept axis, measurements a position). Kept large enough
#: that every fit is determined and every claim can be decided (36 heading positions
#: resolve harmonics up to the 12th; 5 range positions at R <= 12 cm).
QUICK = {
    "sensor": (0.1, 1),
    "emitter": (0.1, 1),
    "amplitude": (0.1, 1),
    "amplitude-low": (0.2, 1),
    "range": (0.5, 10),
    "bearing": (1 / 3, 8),
    "heading": (0.5, 6),
}

#: --calibration: the paper's plans (default: the paper's figures stay reproducible) or the
#: designed calibration (``lab.calibrate``: a tenth of their rig time) into DIR/calibration.
CALIBRATIONS = ("paper", "designed")
CALIBRATION_DIR = "calibration"

MANIFEST = "reproduce.json"
MODELS = "models.json"
REPORT_DIR = "report"
REPORT = f"{REPORT_DIR}/index.html"
SUMMARY = "summary.json"
RUNS = "runs"


def _run_rel(name: str) -> str:
    return f"{RUNS}/{name}"


#: Where this command writes inside DIR (besides its manifest): a user's file at any of
#: these paths is never overwritten or deleted.
OUTPUT_PATHS = tuple(_run_rel(n) for n in PLANS) + (MODELS, REPORT, SUMMARY, CALIBRATION_DIR)


@dataclass
class Options:
    """What the command was asked to do (the part that must match to resume)."""

    out: Path
    world: str | None = None
    quick: bool = False
    seed: int | None = None
    gantry: str | None = None
    droplet: str | None = None
    force: bool = False
    calibration: str = "paper"

    @property
    def emulated(self) -> bool:
        return self.gantry is None

    def identity(self) -> dict[str, Any]:
        """The options a resumed reproduce must share with the first session."""
        world = str(Path(self.world).resolve()) if self.world else None
        out = {"quick": self.quick, "seed": self.seed, "world": world,
               "emulated": self.emulated, "gantry": self.gantry, "droplet": self.droplet}
        if self.calibration != "paper":
            out["calibration"] = self.calibration
        return out


@dataclass
class Result:
    """Where everything went and how it ended ("complete", "interrupted" or "error")."""

    out: Path
    status: str
    report: Path | None = None
    summary: Path | None = None
    models: Path | None = None
    claims: list = field(default_factory=list)
    message: str = ""


# -- the output directory -------------------------------------------------------------

def _read_manifest(out: Path) -> dict | None:
    p = out / MANIFEST
    if not p.is_file():
        return None
    try:
        m = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"{p}: unreadable ({exc}); move it away or choose another --out") from None
    bad = _manifest_fault(m)
    if bad:
        raise InputError(f"{p}: not a reproduce manifest ({bad}); move it away or choose "
                         "another --out")
    m.setdefault("stages", {})
    m.setdefault("outputs", {})
    return m


def _manifest_fault(m: Any) -> str | None:
    """What is wrong with a manifest's shape (None: nothing)."""
    if not isinstance(m, dict):
        return "not a JSON object"
    if not isinstance(m.get("options"), dict):
        return "options: missing or not an object"
    for key, kind in (("stages", dict), ("outputs", dict), ("sessions", int)):
        if key in m and not isinstance(m[key], kind):
            return f"{key}: not {'an object' if kind is dict else 'an integer'}"
    for rel, rec in m.get("outputs", {}).items():
        if (not isinstance(rec, dict) or rec.get("kind") not in OUTPUT_KINDS
                or not isinstance(rec.get("sha256"), (str, type(None)))):
            return f"outputs.{rel}: not an output record"
    return None


def _write_manifest(out: Path, manifest: dict) -> None:
    write_atomic(out / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def outputs_of(out: Path, manifest: dict) -> Outputs:
    """The outputs the manifest records, saved into it on every change."""
    return Outputs(out, manifest.setdefault("outputs", {}),
                   save=lambda: _write_manifest(out, manifest))


def prepare_out(opts: Options) -> tuple[dict, bool]:
    """Check DIR and return (manifest, resuming). Never overwrites silently; ``force``
    removes only this command's own outputs, verified (see the module docstring)."""
    out = opts.out
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a directory")
    if not out.parent.is_dir():
        raise InputError(f"{out.parent}: no such directory")
    manifest = _read_manifest(out) if out.is_dir() else None
    nonempty = out.is_dir() and any(p.name != LOCK_NAME for p in out.iterdir())
    if opts.force and nonempty:
        own = Outputs(out, dict((manifest or {}).get("outputs", {})))
        doomed = set(own.removable())          # verified before anything goes
        for rel in OUTPUT_PATHS + (RUNS, REPORT_DIR):
            p = out / rel
            shared_dir = rel in (RUNS, REPORT_DIR) and p.is_dir() and not p.is_symlink()
            if (p.exists() or p.is_symlink()) and rel not in doomed and not shared_dir:
                raise InputError(f"{p}: not written by reproduce (or changed since), so --force "
                                 "leaves it; move it away or choose another --out")
        own.remove()
        manifest = None
    elif manifest is not None:
        if manifest.get("status") == RunStatus.COMPLETE:
            raise InputError(f"{out}: holds a complete reproduction; choose another --out "
                             "or use --force to redo it")
        mine, theirs = opts.identity(), manifest["options"]
        diff = [k for k in mine if mine[k] != theirs.get(k)]
        if diff:
            k = diff[0]
            raise InputError(f"{out}: holds an incomplete reproduction with {k} = {theirs.get(k)!r}, "
                             f"not {mine[k]!r}; repeat its options to continue it, or use --force")
        manifest["sessions"] = int(manifest.get("sessions", 1)) + 1
        manifest["status"] = "running"
        return manifest, True
    elif nonempty:
        raise InputError(f"{out}: exists and is not empty (not a reproduce directory); "
                         "choose another --out or use --force")
    out.mkdir(exist_ok=True)
    manifest = {"format": 2, "status": "running", "options": opts.identity(), "sessions": 1,
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "stages": {}, "outputs": {}}
    _write_manifest(out, manifest)
    return manifest, False


# -- the sweeps ------------------------------------------------------------------------

def plan_for(name: str, quick: bool):
    """The plan at the paper's counts, or scaled down for --quick."""
    if not quick:
        return make_plan(name)
    scale, per_position = QUICK[name]
    return make_plan(name, scale=scale, repeats=max(1, math.ceil(per_position / scale - 1e-9)))


def _sweep(name: str, *, opts: Options, ports: tuple[str, str], config: RigConfig,
           rig_clock=None,
           reporter: Progress, extra: dict, outputs: Outputs) -> str:
    """Run (or resume, or skip when complete) one plan into DIR/runs/<name>; its status."""
    rel = _run_rel(name)
    run_dir = opts.out / rel
    kin = Kinematics(config.mount, config.gantry.settings)
    if run_dir.exists() and (run_dir / "start.json").is_file():
        if not outputs.owns(rel):       # claimed before its start.json existed: not ours
            raise InputError(f"{run_dir}: exists and was not written by reproduce; "
                             "move it away or choose another --out")
        outputs.adopt(rel, check="start.json")      # ours, from an earlier session
        s = summarize(run_dir)
        if s["state"] == RunState.COMPLETE:
            reporter.line(f"sweep {name}: complete on disk ({s['ok']} ok, {s['failed']} failed), kept")
            return "complete"
        plan, resume = None, True
        reporter.line(f"sweep {name}: resuming ({s['missing']} measurements to go)")
        planned = s["measurements_planned"] or 0
        total = {"measurements": planned, "done": planned - (s["missing"] or 0)}
    else:
        if run_dir.exists():
            if not outputs.owns(rel):
                raise InputError(f"{run_dir}: exists and was not written by reproduce; "
                                 "move it away or choose another --out")
            shutil.rmtree(run_dir)      # ours, killed before its start.json: nothing to keep
        outputs.claim(RUNS, kind="dir")
        outputs.claim(rel, kind="tree", check="start.json")
        plan, resume = plan_for(name, opts.quick), False
        est = dry_run(plan, kin)
        reporter.line(f"sweep {name}: {est.positions} positions, {est.measurements} measurements "
                      f"(the real rig: about {format_duration(est.total_s)})")
        total = {"measurements": est.measurements}
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    reporter.start(name, **total)
    try:
        with stopping.deferred() as stop:     # SIGINT/SIGTERM: stop after the current point
            res = run_sweep(plan, ports[0], ports[1], run_dir, config=None if resume else config,
                            seed=opts.seed, progress=reporter, resume=resume, extra=extra,
                            rig_clock=rig_clock, stop=stop, handle_sigint=stop is None)
    finally:
        reporter.close()
        if (run_dir / "start.json").is_file():
            outputs.written(rel)
    c = res.tally
    reporter.line(f"sweep {name}: {res.status}; {c.ok} ok, {c.failed} failed, {c.spurious} spurious, "
                  f"{c.retries} retries")
    return res.status


def _designed(*, opts: Options, ports: tuple[str, str], reporter: Progress,
              outputs: Outputs, rig_clock=None) -> str:
    """The designed calibration (``droplet-rig calibrate``) into DIR/calibration on the running
    rig, continued when an earlier session started it; its status."""
    d = opts.out / CALIBRATION_DIR
    outputs.claim(CALIBRATION_DIR, kind="tree", check=designed.SUMMARY)
    try:
        summary = designed.calibrate(
            designed.Options(out=d, world=opts.world, seed=opts.seed,
                             resume=(d / designed.DESIGN).is_file()),
            ports=ports, rig_clock=rig_clock, log=reporter.line, progress=reporter,
            emulator={"world": opts.world, "seed": opts.seed} if opts.emulated else None)
    finally:
        outputs.written(CALIBRATION_DIR)
    return summary.get("status", "error")


def calibration_dirs(out: Path, calibration: str = "paper") -> list[Path]:
    """The run directories the calibration step fits."""
    if calibration == "designed":
        return sorted((out / CALIBRATION_DIR / "runs").glob("round-[0-9][0-9]"))
    return [out / RUNS / name for name in CALIBRATION_PLANS]


# -- world and configuration for the report -------------------------------------------

def emulated_world(world: str | None) -> dict:
    """The world the embedded emulator runs, as it loads it (``firmware_sim.world``: the
    same loader and validation; every key, defaults included); the default world when None.
    A bad profile is an InputError naming the file and the key."""
    try:
        return load_world(world).to_dict()
    except WorldError as exc:
        msg = str(exc)
        raise InputError(msg if world is None or msg.startswith(str(Path(world)))
                         else f"{world}: {msg}") from None


def sweeps_table(out: Path, plans=PLANS) -> pd.DataFrame:
    """Per run directory: positions, measurements, failed, spurious, attempts, rig time
    (virtual seconds over every session), wall time, and the dry run's estimate."""
    rows = []
    for name in plans:
        d = out / RUNS / name
        if not (d / "start.json").is_file():
            continue
        s = summarize(d)
        df = load_run(d)
        start = read_start(d)
        est = float("nan")
        try:
            plan = plan_from_params(start["plan"]["name"], start["plan"]["params"])
            cfg = RigConfig()
            est = dry_run(plan, Kinematics(cfg.mount, cfg.gantry.settings)).total_s
        except (KeyError, TypeError, InputError):
            pass
        rows.append({"run": name, "positions": s["positions_measured"], "measurements": s["ok"],
                     "failed": s["failed"], "spurious": s["spurious"],
                     "attempts": int(df["attempts"].sum()) if len(df) else 0,
                     "rig_time_s": s["rig_time_s"], "wall_time_s": s["wall_s"],
                     "rig_estimate_s": est, "sessions": s["sessions"]})
    return pd.DataFrame(rows)


# -- calibration --------------------------------------------------------------------

def fit_models(out: Path, *, reporter: Progress, outputs: Outputs | None = None,
               calibration: str = "paper"):
    """Fit S, E, A and the noise to the calibration runs (one BLAS thread: the fit's
    matrices are small, and threads only fight the emulator); write DIR/models.json.
    Returns (ModelSet, the ReportData fields of the fit: calibration.report)."""
    frames = [load_run(d) for d in calibration_dirs(out, calibration)]
    with threadpool_limits(limits=1):
        rep = fit_runs(frames, progress=reporter.line)
    if outputs is not None:
        outputs.claim(MODELS, kind="file")
    save_models(rep, out / MODELS, force=True)
    if outputs is not None:
        outputs.written(MODELS)
    return rep.models, calibration_parts(rep)


# -- the whole thing -------------------------------------------------------------------

def reproduce(opts: Options, *, reporter: Progress | None = None,
              starter: Callable[..., Any] | None = None) -> Result:
    """Run every sweep, fit, evaluate and write the report (see the module docstring)."""
    reporter = reporter or Progress()
    if opts.calibration not in CALIBRATIONS:
        raise InputError(f"--calibration must be one of {', '.join(CALIBRATIONS)}, "
                         f"got {opts.calibration!r}")
    if (opts.gantry is None) != (opts.droplet is None):   # no --emulate: no ports emulates
        raise InputError("give both --gantry PORT and --droplet PORT (or neither, to emulate)")
    check_rig_options(emulate=opts.emulated, gantry=opts.gantry, droplet=opts.droplet,
                      world=opts.world, seed=opts.seed)
    world = emulated_world(opts.world) if opts.emulated else {}
    with locked_output_dir(opts.out, "reproduction"):   # one writer, before anything is
        return _reproduce(opts, world, reporter=reporter, starter=starter)   # read or removed


def _reproduce(opts: Options, world: dict, *, reporter: Progress,
               starter: Callable[..., Any] | None) -> Result:
    manifest, resuming = prepare_out(opts)
    out = opts.out
    outputs = outputs_of(out, manifest)
    t0 = time.monotonic()
    reporter.line(f"reproduce: {'continuing' if resuming else 'writing'} {out}"
                  + (" (quick: scaled-down sweeps)" if opts.quick else ""))
    config = RigConfig()
    extra = {"reproduce": {"quick": opts.quick}}

    def run_all(ports, rig_clock=None):
        if opts.calibration == "designed":
            status = _designed(opts=opts, ports=ports, reporter=reporter, outputs=outputs,
                               rig_clock=rig_clock)
            manifest["stages"]["calibration"] = status
            _write_manifest(out, manifest)
            if status != RunStatus.COMPLETE:
                return status
            if stopping.requested():
                return RunStatus.INTERRUPTED
        for name in (VALIDATION_PLANS if opts.calibration == "designed" else PLANS):
            status = _sweep(name, opts=opts, ports=ports, config=config, reporter=reporter,
                            extra=extra, outputs=outputs, rig_clock=rig_clock)
            manifest["stages"][name] = status
            _write_manifest(out, manifest)
            if status != RunStatus.COMPLETE:
                return status
            if stopping.requested():
                return RunStatus.INTERRUPTED
        return "complete"

    try:
        if opts.emulated:
            reporter.line("reproduce: starting the embedded emulator on ptys")
            extra["emulator"] = {"world": opts.world, "seed": opts.seed}
        with open_rig(gantry=opts.gantry, droplet=opts.droplet, world=opts.world,
                      seed=opts.seed, starter=starter) as r:
            status = run_all(r.ports, rig_clock=r.clock)
    except (EngineError, KeyboardInterrupt) as exc:
        manifest["status"] = RunStatus.ERROR if isinstance(exc, EngineError) else RunStatus.INTERRUPTED
        _write_manifest(out, manifest)
        if isinstance(exc, KeyboardInterrupt):
            raise
        return Result(out, "error", message=f"{exc}; run the same command again to continue")
    if status != RunStatus.COMPLETE:
        manifest["status"] = status
        _write_manifest(out, manifest)
        return Result(out, status, message="stopped; run the same command again to continue")
    if stopping.requested():    # a signal after the last sweep's last point: stop before the fit
        manifest["status"] = RunStatus.INTERRUPTED
        _write_manifest(out, manifest)
        return Result(out, RunStatus.INTERRUPTED,
                      message="stopped; run the same command again to continue")

    result = analyse(out, quick=opts.quick, seed=opts.seed, world=world, rig=config.snapshot(),
                     source=("emulated rig (firmware_sim on ptys)" if opts.emulated
                             else f"real rig: gantry {opts.gantry}, droplet {opts.droplet}"),
                     reporter=reporter, outputs=outputs, calibration=opts.calibration)
    manifest["stages"].update({"fit": "complete", "evaluate": "complete", "report": "complete"})
    manifest["status"] = "complete"
    manifest["wall_s_last_session"] = time.monotonic() - t0
    _write_manifest(out, manifest)
    return result


def _seeds(out: Path, seed: int | None) -> dict:
    """The seed given, and each run directory's recorded seed (start.json)."""
    seeds: dict = {"seed": seed}
    for d in sorted((out / RUNS).glob("*")):
        if (d / "start.json").is_file():
            start = read_start(d)
            emu = start.get("emulator") if isinstance(start.get("emulator"), dict) else {}
            seeds[f"{RUNS}/{d.name}"] = start.get("seed", emu.get("seed"))
    return seeds


def analyse(out: Path, *, quick: bool, seed: int | None, world: dict, rig: dict, source: str,
            reporter: Progress, outputs: Outputs | None = None, calibration: str = "paper") -> Result:
    """From the run directories in DIR/runs: fit (DIR/models.json), evaluate every estimator,
    and write DIR/report/index.html and DIR/summary.json (recorded in ``outputs``, if given)."""
    reporter.line("reproduce: fitting the sensor, emitter, amplitude and noise models")
    release_freed_memory()      # what the sweeps freed
    models, cal = fit_models(out, reporter=reporter, outputs=outputs, calibration=calibration)
    release_freed_memory()      # the fit's million-entry arrays: not the evaluation's to carry
    reporter.line("reproduce: evaluating the estimators on the validation sweeps")
    runs = {name: load_run(out / RUNS / name) for name in VALIDATION_PLANS}
    ev = evaluate(runs, models)
    sweeps = sweeps_table(out)
    data = ReportData(
        source=source, quick=quick, seed=seed, world=world, rig=rig, sweeps=sweeps,
        notes=list(ev.notes),
        wall_time_s=float(sweeps["wall_time_s"].sum()) if len(sweeps) else None,
        provenance=provenance(world=world or None, seeds=_seeds(out, seed)),
        **cal, **validation_parts(ev, platform=models.platform))
    figures = [f"{REPORT_DIR}/{name}" for name in figure_files(data)]
    if outputs is not None:
        for rel, kind in ((REPORT_DIR, "dir"), (REPORT, "file"), (SUMMARY, "file"),
                          *((f, "file") for f in figures)):
            outputs.claim(rel, kind=kind)
    html_path, summary_path = write_report(data, out / REPORT, summary_path=out / SUMMARY)
    if outputs is not None:
        for rel in (REPORT, SUMMARY, *figures):
            outputs.written(rel)
    held = sum(c.holds for c in data.claims)
    reporter.line(f"reproduce: claims: {held} of {len(data.claims)} hold for "
                  f"{data.claims[0].estimator if data.claims else 'the paper'}")
    return Result(out, "complete", html_path, summary_path, out / MODELS, data.claims)
