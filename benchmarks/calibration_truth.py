"""Issue 15's calibration targets: the fit on firmware readings against the world's truth.

Each world is an emulated world (firmware_sim's own world and noise pipeline, called directly:
``sensing.measure_matrix`` on the noise-free matrices of the truth) measured along the paper's
four calibration sweeps (sensor, emitter, amplitude, amplitude-low; a quarter of the plans'
poses, two matrices a pose), then fitted by ``calibration.fit_runs`` from generic starts, with
the observation model chosen from the data, and again with the Gaussian entry forced (what the
fit did before the observation model), in the same run. Figures per world and seed: S, E and
A_p errors (largest over the fitted domain, % of the truth's peak; target <= 2 %), the fitted
sd of a reported entry at 50 counts against the pipeline's (target within 10 %), the residual
mean about the model's mean, the chosen member and the fit time.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from benchmarks.common import Results
from benchmarks.observation import FIRMWARE_WORLDS, GAUSSIAN_WORLDS, world_models

ANGLE_STEP_DEG = 1.8
R_STEP_CM = 0.4
REPEATS = 2


def _pipeline(world):
    """The world's own noise pipeline on noise-free matrices L (M, n, n)."""
    from firmware_sim.sensing import measure_matrix

    def measure(L, rng):
        return np.stack([measure_matrix(world, rng, lam)[0] for lam in L])
    return measure


def protocol_frames(world, truth, rng):
    """The four calibration sweeps of ``truth`` through the world's pipeline as ``reproduce``
    plans them (``rig.plans``: every pose, 5 matrices a sensor or emitter pose, 3 an
    amplitude pose): what ``fit`` is given after a reproduction."""
    import pandas as pd

    from calibration.synthetic import simulate
    from rig.plans import make_plan

    measure = _pipeline(world)
    frames = []
    for name in ("sensor", "emitter", "amplitude", "amplitude-low"):
        points = list(make_plan(name))
        poses = pd.DataFrame([{"sweep": p.metadata["sweep"], "range_cm": p.pose.range_cm,
                               "theta_deg": np.degrees(p.pose.theta),
                               "phi_deg": np.degrees(p.pose.phi), "power": p.power,
                               **{k: v for k, v in p.metadata.items() if k != "sweep"}}
                              for p in points])
        f = simulate(truth, poses, rng, repeats=points[0].repeats, measure=measure)
        f["run"] = name
        frames.append(f)
    return frames


def write_runs(frames, where) -> list:
    """``frames`` (run frames, as ``protocol_frames`` makes them) written as run directories
    under ``where`` (``rig.runstore``), named by their run; the paths, for ``droplet-rig fit``."""
    from rig.runstore import BASE_COLUMNS, RunStore

    paths = []
    for f in frames:
        name = str(f["run"].iloc[0])
        store = RunStore.create(Path(where) / name, {"plan": {"name": name, "params": {}}})
        for row in f.drop(columns=["run"]).to_dict("records"):
            store.add({**{c: None for c in BASE_COLUMNS}, **row})
        store.flush()
        store.finish("complete", {"rows": len(f)})
        store.close()
        paths.append(Path(where) / name)
    return paths


def calibration_frames(world, truth, rng):
    """The four calibration sweeps of ``truth`` through the world's pipeline (run frames)."""
    from calibration.synthetic import amplitude_poses, emitter_poses, sensor_poses, simulate

    measure = _pipeline(world)
    psi = np.rad2deg(truth.platform.angles)
    poses = [("sensor", sensor_poses(psi, step_deg=ANGLE_STEP_DEG)),
             ("emitter", emitter_poses(psi, step_deg=ANGLE_STEP_DEG)),
             ("amplitude", amplitude_poses(psi, step_cm=R_STEP_CM)),
             ("amplitude-low", amplitude_poses(psi, 8.4, 14.0, R_STEP_CM, None, 250, "amplitude-low"))]
    frames = []
    for name, p in poses:
        f = simulate(truth, p, rng, repeats=REPEATS, measure=measure)
        f["run"] = name
        frames.append(f)
    return frames


def score(report, truth) -> dict:
    """S, E, A_p errors (% of the truth's peak), sd and mean of an entry at 50 counts (fit and
    truth), the residual mean about the model's mean (counts)."""
    from calibration.accuracy import curve_errors

    errs = {k: 100 * v for k, v in curve_errors(report, truth).items()}
    fit50, true50 = report.models.entry_moments(50.0), truth.entry_moments(50.0)
    return {"errors_pct": errs, "worst_pct": max(errs.values()),
            "sd50": float(fit50.sd), "sd50_truth": float(true50.sd),
            "mean50": float(fit50.mean), "mean50_truth": float(true50.mean),
            "residual_mean": float(report.noise.mean),
            "chosen": report.observation_choice["chosen"]}


def _report(res: Results, label: str, s: dict, before: dict | None, seconds: float, firmware: bool):
    if before is not None and "invalid" in before:
        note = f"Gaussian entry forced: unusable ({before['invalid']})"
        res.add(f"{label}: Gaussian entry forced", float("nan"), "", note=note)
        before = None
    worst = max(s["errors_pct"], key=s["errors_pct"].get)
    note = ", ".join(f"{k} {v:.2f}" for k, v in s["errors_pct"].items())
    if before is not None:
        note += f"; Gaussian entry forced: worst {before['worst_pct']:.2f} % ({max(before['errors_pct'], key=before['errors_pct'].get)})"
    res.add(f"{label}: worst S/E/A error", s["worst_pct"], "% of peak", "<= 2", bool(s["worst_pct"] <= 2.0),
            note=f"{worst}; {note}")
    rel = 100 * (s["sd50"] / s["sd50_truth"] - 1)
    bnote = f"fit {s['sd50']:.3f}, pipeline {s['sd50_truth']:.3f} counts"
    if before is not None:
        bnote += f"; Gaussian entry forced: {100 * (before['sd50'] / before['sd50_truth'] - 1):+.1f} %"
    res.add(f"{label}: sd of an entry at 50 counts, fit vs pipeline", rel, "%", "within 10",
            bool(abs(rel) <= 10.0), note=bnote)
    res.add(f"{label}: residual mean about the model mean", s["residual_mean"], "counts",
            note=f"mean at 50: fit {s['mean50']:.3f}, pipeline {s['mean50_truth']:.3f}"
                 + (f"; Gaussian entry forced {before['residual_mean']:+.3f}" if before else ""))
    want = "firmware" if firmware else "gaussian"
    res.add(f"{label}: observation model chosen", float(s["chosen"] == want), "1 = right", "1",
            s["chosen"] == want, note=f"{s['chosen']}; fit {seconds:.1f} s")


def calibration_truth(res: Results, quick: bool = False) -> None:
    """The calibration targets on firmware worlds (several constants and seeds) and on the
    Gaussian worlds, where the Gaussian member must be chosen and today's figures kept."""
    from importlib import resources

    from analysis.errors import InputError
    from calibration import fit_runs
    from firmware_sim.world import load_world

    seeds = (1,) if quick else (1, 2)
    fw = dict(list(FIRMWARE_WORLDS.items())[:2]) if quick else FIRMWARE_WORLDS
    for k, (label, over) in enumerate(fw.items()):
        world = load_world().with_overrides(over) if over else load_world()
        truth = world_models(world)
        for seed in seeds:
            frames = calibration_frames(world, truth, np.random.default_rng([seed, k]))
            t0 = time.perf_counter()
            rep = fit_runs(frames, stand_ins=False)
            seconds = time.perf_counter() - t0
            try:
                before = score(fit_runs(frames, stand_ins=False, observation="gaussian"), truth)
            except InputError as exc:       # the biased fit can leave S or E without a breakpoint
                before = {"invalid": str(exc)}
            _report(res, f"calibration, {label}, seed {seed}", score(rep, truth), before, seconds, True)
    for label, (name, over) in GAUSSIAN_WORLDS.items():
        path = resources.files("droplet_data") / "worlds" / name
        world = load_world(path).with_overrides(over) if over else load_world(path)
        truth = world_models(world)
        frames = calibration_frames(world, truth, np.random.default_rng([seeds[0], 99]))
        t0 = time.perf_counter()
        rep = fit_runs(frames, stand_ins=False)
        _report(res, f"calibration, {label}", score(rep, truth), None, time.perf_counter() - t0, False)
