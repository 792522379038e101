"""What one task of a study does, in a worker process: one emulated run (or the rounds of a
designed calibration) on a derived world, its fit, and its evaluation against the world's truth.

A task is a plain dict (it crosses to dask workers by pickle): ``method`` (``reproduce``: the
paper protocol's calibration sweeps; ``calibrate``: the designed calibration at ``budget``;
``shrunk``: the paper's plans scaled to ``budget``; ``estimate``: an estimator on fresh readings
of the world's pipeline, with the world's truth as its models), ``world_text`` (the derived
world, TOML), ``seed`` and ``settings``. It returns the task's metrics; it raises on failure
(the study records the error).

Calibration error as ``calibration.accuracy.curve_errors`` (S/S(0), E/E(0) and the aligned
S(0)E(0)A_p: the largest absolute difference over the fitted domain as a fraction of the
truth's peak there), and the noise model's sigma against the world's (the conversion sigma on
firmware worlds; on Gaussian ones the entry's sd at 50 counts, so that a fitted shot term
counts). Estimator error: RMS over poses against the RMS of the per-pose Cramer-Rao bound.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from analysis.durations import parse_duration

NOISE_AT_COUNTS = 50.0
#: the estimate method's defaults: poses a range, the ranges (cm), the power byte
ESTIMATE_DEFAULTS = {"n_poses": 200, "ranges_cm": [14.0, 20.0, 26.0], "power": 255}


def _kinematics():
    from rig.config import RigConfig
    from rig.kinematics import Kinematics

    cfg = RigConfig()
    return Kinematics(cfg.mount, cfg.gantry.settings)


def budget_seconds(budget: str, kin=None) -> float:
    """``0.1x``: that share of the paper protocol's dry-run rig time; else a duration
    (``analysis.durations.parse_duration``: ``90s``, ``6m``, ``1.5h``)."""
    from lab import calibrate as dp

    text = str(budget).strip()
    if text.endswith("x"):
        share = float(text[:-1])
        if not share > 0:
            raise ValueError(f"budget {budget!r}: the share must be > 0")
        return share * dp.paper_protocol_s(kin or _kinematics())
    return parse_duration(text)


def calibration_errors(report, truth) -> dict:
    """Per-curve errors, their largest, and the noise sigma's relative error (see above)."""
    from calibration.accuracy import curve_errors

    c = curve_errors(report, truth)
    if truth.noise.name == "gaussian":
        at = np.array([NOISE_AT_COUNTS])
        noise = abs(float(report.observation.moments(at).sd[0])
                    / float(truth.noise.moments(at).sd[0]) - 1.0)
    else:
        noise = abs(float(getattr(report.observation, "sigma", np.nan)) / float(truth.noise.sigma) - 1.0)
    out = {"curve_error": max(c.values()), "noise_error": noise,
           "observation": report.observation.name}
    out.update({f"{k.replace('.', '_')}_error": float(v) for k, v in c.items()})
    return out


def _fit(dirs):
    from threadpoolctl import threadpool_limits

    from calibration import fit_runs
    from rig.runstore import load_run

    with threadpool_limits(limits=1):       # small matrices: threads only fight the emulator
        return fit_runs([load_run(d) for d in dirs], stand_ins=False)


def _run_plans(plans, root: Path, world: Path, seed: int) -> tuple[list[Path], float]:
    from lab.rigs import run_emulated
    from rig.runstore import summarize

    dirs = []
    root.mkdir(parents=True, exist_ok=True)
    for k, plan in enumerate(plans):
        d = root / f"{k}-{plan.name}"
        run_emulated(plan, d, world=world, seed=seed + k, handle_sigint=False)
        dirs.append(d)
    return dirs, float(sum(summarize(d)["rig_time_s"] for d in dirs))


def shrunk_plans(budget_s: float, kin):
    """The paper's four plans at one --scale whose dry runs add up to about the budget."""
    from lab.calibrate import PAPER_PLANS
    from rig.plans import dry_run, make_plan

    def total(s):
        return sum(dry_run(make_plan(n, scale=s), kin).total_s for n in PAPER_PLANS)
    lo, hi = 0.01, 1.0
    for _ in range(14):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if total(mid) <= budget_s else (lo, mid)
    return [make_plan(n, scale=lo) for n in PAPER_PLANS], lo


def _calibration(task: dict, world_path: Path, scratch: Path) -> tuple[object, float, dict]:
    """(FitReport, rig time s, extra columns) of a calibration method."""
    from lab import calibrate as dp
    from lab.reproduce import CALIBRATION_PLANS, plan_for
    from rig.plans import make_plan

    method, seed, settings = task["method"], int(task["seed"]), task.get("settings", {})
    if method == "reproduce":
        if settings.get("scale") is not None:
            plans = [make_plan(n, scale=float(settings["scale"])) for n in CALIBRATION_PLANS]
        else:
            plans = [plan_for(n, bool(settings.get("quick", False))) for n in CALIBRATION_PLANS]
        dirs, rig_s = _run_plans(plans, scratch / "runs", world_path, seed)
        return _fit(dirs), rig_s, {}
    kin = _kinematics()
    budget_s = budget_seconds(task["budget"], kin)
    if method == "shrunk":
        plans, scale = shrunk_plans(budget_s, kin)
        dirs, rig_s = _run_plans(plans, scratch / "runs", world_path, seed)
        return _fit(dirs), rig_s, {"budget_s": budget_s, "scale": scale}
    out = scratch / "designed"
    summary = dp.calibrate(dp.Options(out=out, budget_s=budget_s, world=str(world_path), seed=seed))
    rep = _fit([out / f"runs/round-{k:02d}" for k in range(summary["rounds"])])
    return rep, float(summary["rig_time_s"]), {
        "budget_s": budget_s, "rounds": int(summary["rounds"]),
        "fit_precision": float(summary["precision"])}


def _rms(x) -> float:
    return float(np.sqrt(np.nanmean(np.square(x))))


def _estimate(task: dict, world) -> dict:
    """RMS of an estimator over fresh readings at the settings' ranges, against the RMS bound."""
    from analysis import crlb
    from analysis.estimators import ESTIMATORS
    from analysis.platform import wrap_angle
    from lab.worlds import readings, world_models

    settings = {**ESTIMATE_DEFAULTS, **task.get("settings", {})}
    models = world_models(world)
    est_fn = ESTIMATORS[task["estimator"]]
    n, power = int(settings["n_poses"]), int(settings["power"])
    errs = {"range": [], "bearing": [], "heading": []}
    bounds = {"range": [], "bearing": [], "heading": []}
    failed = 0
    for R0 in settings["ranges_cm"]:
        rng = np.random.default_rng([int(task["seed"]), int(round(10 * float(R0)))])
        R = np.full(n, float(R0))
        th, ph = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
        L, _ = readings(world, R, th, ph, rng, power=power)
        e = est_fn(L, models, power=power)
        b = crlb.bound(models, R, th, ph, power)
        errs["range"].append(e.range_cm - R)
        errs["bearing"].append(wrap_angle(e.bearing - th))
        errs["heading"].append(wrap_angle(e.heading - ph))
        bounds["range"].append(b.range_cm)
        bounds["bearing"].append(b.bearing)
        bounds["heading"].append(b.heading)
        failed += int(np.sum(~np.isfinite(e.range_cm)))
    out = {"failed_poses": failed, "poses": n * len(settings["ranges_cm"])}
    for k in errs:
        rms, bnd = _rms(np.concatenate(errs[k])), _rms(np.concatenate(bounds[k]))
        scale = 1.0 if k == "range" else float(np.rad2deg(1.0))
        out[f"rms_{k}"] = rms * scale
        out[f"bound_{k}"] = bnd * scale
        out[f"rms_over_bound_{k}"] = rms / bnd
    return out


def run_task(task: dict) -> dict:
    """Run one task (see the module docstring); its metrics and wall time. Raises on failure."""
    from firmware_sim.world import load_world
    from lab.worlds import world_models

    t0 = time.perf_counter()
    scratch = Path(tempfile.mkdtemp(prefix="droplet-study-"))
    try:
        world_path = scratch / "world.toml"
        world_path.write_text(task["world_text"])
        world = load_world(world_path)
        if task["method"] == "estimate":
            metrics = _estimate(task, world)
        else:
            report, rig_s, extra = _calibration(task, world_path, scratch)
            metrics = {"rig_time_s": rig_s, **extra,
                       **calibration_errors(report, world_models(world))}
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    metrics["task_s"] = time.perf_counter() - t0
    return metrics
