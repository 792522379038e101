"""`droplet-rig reproduce`: every sweep of the paper, the fit, the evaluation and the report.

Order (the data flows one way, DESIGN.md 2): the calibration sweeps ``sensor``,
``emitter``, ``amplitude``, ``amplitude-low`` at the paper's counts, the fit of
S, E, A and the noise model (``calibration``) into ``DIR/models.json``, the
validation sweeps ``range``, ``bearing``, ``heading``, the evaluation of every
estimator against the rig's ground truth (``analysis.evaluation``), and the
report ``DIR/report/index.html`` with ``DIR/summary.json``. Runs go to
``DIR/runs/<plan>/``.

``DIR/reproduce.json`` records the options and the progress. A DIR holding an
earlier incomplete reproduce with the same options is continued (complete runs
are kept, a partial run is resumed, the fit, evaluation and report are redone);
any other non-empty DIR is an error unless ``force``, which removes this
command's own outputs (runs/, report/, models.json, summary.json,
reproduce.json) and nothing else.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable

import pandas as pd

from analysis.errors import InputError
from rig.config import RigConfig
from rig.engine import EngineError, Progress, run_sweep
from rig.kinematics import Kinematics
from rig.plans import dry_run, format_duration, make_plan
from rig.runstore import load_run, summarize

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

MANIFEST = "reproduce.json"
OWN_OUTPUTS = ("runs", "report", "models.json", "summary.json", MANIFEST)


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

    @property
    def emulated(self) -> bool:
        return self.gantry is None

    def identity(self) -> dict[str, Any]:
        """The options a resumed reproduce must share with the first session."""
        world = str(Path(self.world).resolve()) if self.world else None
        return {"quick": self.quick, "seed": self.seed, "world": world,
                "emulated": self.emulated, "gantry": self.gantry, "droplet": self.droplet}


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


# -- progress ----------------------------------------------------------------------

class Reporter:
    """Progress on stderr: a tqdm bar per sweep when stderr is a terminal, plain lines
    (about every 10 % of a sweep, and stage messages) otherwise."""

    def __init__(self, stream=None, tty: bool | None = None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self._bar = None
        self._next_pct = 0

    def line(self, msg: str) -> None:
        if self._bar is not None:
            self._bar.write(msg, file=self.stream)
        else:
            print(msg, file=self.stream, flush=True)

    def start_sweep(self, name: str, positions: int, measurements: int) -> None:
        self.close()
        self._name = name
        self._next_pct = 10
        if self.tty:
            from tqdm import tqdm
            self._bar = tqdm(total=measurements, unit="meas", desc=name, file=self.stream,
                             dynamic_ncols=True, leave=True)

    def sweep(self, p: Progress) -> None:
        if self._bar is not None:
            self._bar.n = p.measurements_done
            self._bar.set_postfix_str(f"pos {p.positions_done}/{p.positions_total} "
                                      f"rig {format_duration(p.rig_time_s)}", refresh=False)
            self._bar.refresh()
            return
        pct = 100.0 * p.positions_done / max(1, p.positions_total)
        if pct >= self._next_pct or p.positions_done == p.positions_total:
            while self._next_pct <= pct:
                self._next_pct += 10
            print(f"  {self._name}: {p.positions_done}/{p.positions_total} positions, "
                  f"{p.measurements_done}/{p.measurements_total} measurements, "
                  f"{p.failed} failed, {p.spurious} spurious, rig time "
                  f"{format_duration(p.rig_time_s)}, wall {format_duration(p.wall_s)}",
                  file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


# -- the output directory -------------------------------------------------------------

def _read_manifest(out: Path) -> dict | None:
    p = out / MANIFEST
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{p}: unreadable ({exc}); use --force to start over") from None


def _write_manifest(out: Path, manifest: dict) -> None:
    tmp = out / f".{MANIFEST}.tmp"
    tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    tmp.replace(out / MANIFEST)


def prepare_out(opts: Options) -> tuple[dict, bool]:
    """Check DIR and return (manifest, resuming). Never overwrites silently."""
    out = opts.out
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a directory")
    if not out.parent.is_dir():
        raise InputError(f"{out.parent}: no such directory")
    manifest = _read_manifest(out) if out.is_dir() else None
    nonempty = out.is_dir() and any(out.iterdir())
    if opts.force and nonempty:
        for name in OWN_OUTPUTS:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
        manifest, nonempty = None, False
    if manifest is not None:
        if manifest.get("status") == "complete":
            raise InputError(f"{out}: holds a complete reproduction; choose another --out "
                             "or use --force to redo it")
        mine, theirs = opts.identity(), manifest.get("options", {})
        diff = [k for k in mine if mine[k] != theirs.get(k)]
        if diff:
            k = diff[0]
            raise InputError(f"{out}: holds an incomplete reproduction with {k} = {theirs.get(k)!r}, "
                             f"not {mine[k]!r}; repeat its options to continue it, or use --force")
        manifest["sessions"] = int(manifest.get("sessions", 1)) + 1
        manifest["status"] = "running"
        return manifest, True
    if nonempty:
        raise InputError(f"{out}: exists and is not empty (not a reproduce directory); "
                         "choose another --out or use --force")
    out.mkdir(exist_ok=True)
    manifest = {"format": 1, "status": "running", "options": opts.identity(), "sessions": 1,
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "stages": {}}
    _write_manifest(out, manifest)
    return manifest, False


# -- the sweeps ------------------------------------------------------------------------

def plan_for(name: str, quick: bool):
    """The plan at the paper's counts, or scaled down for --quick."""
    if not quick:
        return make_plan(name)
    scale, per_position = QUICK[name]
    return make_plan(name, scale=scale, repeats=max(1, math.ceil(per_position / scale - 1e-9)))


def _sweep(name: str, opts: Options, ports: tuple[str, str], config: RigConfig,
           reporter: Reporter, extra: dict) -> str:
    """Run (or resume, or skip when complete) one plan into DIR/runs/<name>; its status."""
    run_dir = opts.out / "runs" / name
    kin = Kinematics(config.mount, config.gantry.settings)
    if run_dir.exists() and (run_dir / "start.json").is_file():
        s = summarize(run_dir)
        if s["state"] == "complete":
            reporter.line(f"sweep {name}: complete on disk ({s['ok']} ok, {s['failed']} failed), kept")
            return "complete"
        plan, resume = None, True
        reporter.line(f"sweep {name}: resuming ({s['missing']} measurements to go)")
        total = (s["positions_planned"] or 0, s["measurements_planned"] or 0)
    else:
        if run_dir.exists():          # a run killed before its start.json: nothing to keep
            shutil.rmtree(run_dir)
        plan, resume = plan_for(name, opts.quick), False
        est = dry_run(plan, kin)
        reporter.line(f"sweep {name}: {est.positions} positions, {est.measurements} measurements "
                      f"(the real rig: about {format_duration(est.total_s)})")
        total = (est.positions, est.measurements)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    reporter.start_sweep(name, *total)
    try:
        res = run_sweep(plan, ports[0], ports[1], run_dir, config=None if resume else config,
                        seed=opts.seed, progress=reporter.sweep, resume=resume, extra=extra)
    finally:
        reporter.close()
    c = res.counts
    reporter.line(f"sweep {name}: {res.status}; {c.ok} ok, {c.failed} failed, {c.spurious} spurious, "
                  f"{c.retries} retries")
    return res.status


# -- world and configuration for the report -------------------------------------------

def world_table(world: str | None) -> dict:
    """The world profile as a dict (the default world when None)."""
    try:
        if world is None:
            text = (resources.files("droplet_data") / "worlds" / "droplet-2013.toml").read_text()
        else:
            text = Path(world).read_text()
        return tomllib.loads(text)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"cannot read the world profile {world or 'droplet-2013.toml'}: {exc}") from None


def sweeps_table(out: Path, plans=PLANS) -> pd.DataFrame:
    """Per run directory: positions, measurements, failed, spurious, attempts, rig time
    (virtual seconds over every session), wall time, and the dry run's estimate."""
    from rig.plans import plan_from_params
    from rig.runstore import read_start

    rows = []
    for name in plans:
        d = out / "runs" / name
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

def fit_models(out: Path, reporter: Reporter):
    """Fit S, E, A and the noise to the calibration runs; write DIR/models.json. Returns
    (ModelSet, dict of report pieces: fits, fit_stats, fit_text, noise, calibration_figures)."""
    from calibration import fit_runs, save_models

    frames = [load_run(out / "runs" / name) for name in CALIBRATION_PLANS]
    rep = fit_runs(frames, progress=reporter.line)
    save_models(rep, out / "models.json", force=True)
    return rep.models, calibration_parts(rep)


_GROUP_TITLES = {
    "sensor": "sensor model S(\u03b1) (eq. 19 family)",
    "emitter": "emitter model E(\u03b2) (eq. 20 family)",
    "units.sensor_gain": "per-sensor gain g_i",
    "units.emitter_gain": "per-emitter gain h_j",
    "units.sensor_offset_deg": "per-sensor angular offset o_i",
}


def _group_of(name: str) -> str:
    parts = name.split(".")
    key = parts[0] if parts[0] in ("sensor", "emitter") else ".".join(parts[:2])
    if key.startswith("amplitude."):
        p = key.split(".")[1]
        return f"amplitude model A(r), power {p}" + (" (eq. 21 family)" if p == "255" else "")
    return _GROUP_TITLES.get(key, key)


def fit_tables(rep) -> dict[str, pd.DataFrame]:
    """Model name -> (parameter, value, stderr, unit): the fitted parameters of S, E and each
    A_p, the derived breakpoints, and the per-unit gains and offsets (derived, natural units)."""
    rows = [(n, float(v), float(e), "") for n, v, e in zip(rep.fit.names, rep.fit.values,
                                                          rep.fit.stderr)
            if not n.startswith("units.")]
    for n, d in rep.derived.items():
        if isinstance(d, dict) and "value" in d and (n.startswith("units.") or "breakpoint" in n):
            rows.append((n, float(d["value"]), float(d.get("stderr", float("nan"))),
                         str(d.get("unit", ""))))
    out: dict[str, list] = {}
    for n, v, e, u in rows:
        out.setdefault(_group_of(n), []).append({"parameter": n, "value": v, "stderr": e, "unit": u})
    return {k: pd.DataFrame(v) for k, v in out.items()}


def calibration_parts(rep) -> dict:
    """The report's fit tables with standard errors, goodness of fit and stand-ins, the text
    fit report, the noise model and Figs. 4a-4c (calibration.figures)."""
    from calibration import fit_report_text
    from calibration.figures import figures as figure_4

    stats = {"joint fit": rep.fit.summary()}
    for s in rep.stand_ins:
        stats[f"stand-in for {s.factor}: {s.family}"] = {
            "delta AIC": s.delta_aic, "delta BIC": s.delta_bic,
            "delta rms (counts)": s.delta_rms_counts}
    return {"fits": fit_tables(rep), "fit_stats": stats, "noise": rep.noise.to_dict(),
            "fit_text": fit_report_text(rep), "calibration_figures": figure_4(rep)}


def _close_figures(data) -> None:
    import matplotlib.pyplot as plt

    for fig in [*data.calibration_figures.values(), *data.error_figures.values()]:
        if hasattr(fig, "savefig"):
            plt.close(fig)


# -- the whole thing -------------------------------------------------------------------

def reproduce(opts: Options, reporter: Reporter | None = None,
              starter: Callable[..., Any] | None = None) -> Result:
    """Run every sweep, fit, evaluate and write the report (see the module docstring)."""
    reporter = reporter or Reporter()
    if (opts.gantry is None) != (opts.droplet is None):
        raise InputError("give both --gantry PORT and --droplet PORT (or neither, to emulate)")
    if opts.world is not None and not Path(opts.world).is_file():
        raise InputError(f"{opts.world}: no such world file")
    if opts.world is not None and not opts.emulated:
        raise InputError("--world is for the emulated rig; leave it out with real ports")
    world = world_table(opts.world) if opts.emulated else {}
    manifest, resuming = prepare_out(opts)
    out = opts.out
    t0 = time.monotonic()
    reporter.line(f"reproduce: {'continuing' if resuming else 'writing'} {out}"
                  + (" (quick: scaled-down sweeps)" if opts.quick else ""))
    config = RigConfig()
    extra = {"reproduce": {"quick": opts.quick}}

    def run_all(ports):
        for name in PLANS:
            status = _sweep(name, opts, ports, config, reporter, extra)
            manifest["stages"][name] = status
            _write_manifest(out, manifest)
            if status != "complete":
                return status
        return "complete"

    try:
        if opts.emulated:
            if starter is None:
                try:
                    from firmware_sim import start_emulator as starter
                except ImportError:
                    raise InputError("the emulator (firmware_sim.start_emulator) is not available") from None
            reporter.line("reproduce: starting the embedded emulator on ptys")
            extra["emulator"] = {"world": opts.world, "seed": opts.seed}
            with starter(world=opts.world, seed=opts.seed) as emu:
                status = run_all((emu.gantry_port, emu.droplet_port))
        else:
            status = run_all((opts.gantry, opts.droplet))
    except (EngineError, KeyboardInterrupt) as exc:
        manifest["status"] = "error" if isinstance(exc, EngineError) else "interrupted"
        _write_manifest(out, manifest)
        if isinstance(exc, KeyboardInterrupt):
            raise
        return Result(out, "error", message=f"{exc}; run the same command again to continue")
    if status != "complete":
        manifest["status"] = status
        _write_manifest(out, manifest)
        return Result(out, status, message="stopped; run the same command again to continue")

    result = analyse(out, quick=opts.quick, seed=opts.seed, world=world, rig=config.snapshot(),
                     source=("emulated rig (firmware_sim on ptys)" if opts.emulated
                             else f"real rig: gantry {opts.gantry}, droplet {opts.droplet}"),
                     reporter=reporter)
    manifest["stages"].update({"fit": "complete", "evaluate": "complete", "report": "complete"})
    manifest["status"] = "complete"
    manifest["wall_s_last_session"] = time.monotonic() - t0
    _write_manifest(out, manifest)
    return result


def analyse(out: Path, *, quick: bool, seed: int | None, world: dict, rig: dict, source: str,
            reporter: Reporter) -> Result:
    """From the run directories in DIR/runs: fit (DIR/models.json), evaluate every estimator,
    and write DIR/report/index.html and DIR/summary.json."""
    from analysis.allocator import release_freed_memory
    from analysis.evaluation import evaluate
    from analysis.report import ReportData, validation_parts, write_report

    reporter.line("reproduce: fitting the sensor, emitter, amplitude and noise models")
    release_freed_memory()      # what the sweeps freed
    models, cal = fit_models(out, reporter)
    release_freed_memory()      # the fit's million-entry arrays: not the evaluation's to carry
    reporter.line("reproduce: evaluating the estimators on the validation sweeps")
    runs = {name: load_run(out / "runs" / name) for name in VALIDATION_PLANS}
    ev = evaluate(runs, models)
    sweeps = sweeps_table(out)
    data = ReportData(
        source=source, quick=quick, seed=seed, world=world, rig=rig, sweeps=sweeps,
        notes=list(ev.notes),
        wall_time_s=float(sweeps["wall_time_s"].sum()) if len(sweeps) else None,
        **cal, **validation_parts(ev, models.platform))
    html_path, summary_path = write_report(data, out / "report" / "index.html", out / "summary.json")
    _close_figures(data)
    held = sum(c.holds for c in data.claims)
    reporter.line(f"reproduce: claims: {held} of {len(data.claims)} hold for "
                  f"{data.claims[0].estimator if data.claims else 'the paper'}")
    return Result(out, "complete", html_path, summary_path, out / "models.json", data.claims)
