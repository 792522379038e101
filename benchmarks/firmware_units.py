"""What the robot loses by the per-unit factors the firmware file leaves out.

``droplet-rig firmware-models`` writes the calibrated shapes and amplitudes; the 2013
estimator has no place for per-channel gains or sensor skews. On fresh readings of emulated
worlds (firmware_sim's pipeline, as RX takes them on a first try; the world's truth as the
calibration, so this measures the left-out factors, not a fit), per range: RMS error of
firmware-2013 with the shipped functions, with the calibrated functions (what the rebuilt
robot computes), and with the calibrated functions on readings whose gains were divided out
first (what the robot would gain from the gains; skews have no place in its basis table),
and, for scale, the calibrated functions on a copy of the world whose units are identical
(gains 1, skews 0): the gap to it is what the world's per-unit deviations cost the estimator.

    python -m benchmarks.firmware_units [--poses N]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from benchmarks.observation import FIRMWARE_WORLDS, readings, world_models

RANGES_CM = (8.0, 14.0, 20.0, 26.0)


def _rms(x) -> float:
    x = np.asarray(x, float)
    return float(np.sqrt(np.nanmean(np.square(x)))) if np.isfinite(x).any() else float("nan")


def measure(world, n_poses: int, seed: int) -> list[dict]:
    from firmware_sim.world import Units
    from analysis.estimators import firmware2013 as fw
    from analysis.platform import wrap_angle

    models = world_models(world)
    plain = dataclasses.replace(models, sensor_gain=None, emitter_gain=None, sensor_offset_rad=None,
                                emitter_offset_rad=None)
    gain = np.outer(models.sensor_gain if models.sensor_gain is not None else np.ones(6),
                    models.emitter_gain if models.emitter_gain is not None else np.ones(6))
    rows = []
    for R0 in RANGES_CM:
        rng = np.random.default_rng([seed, int(10 * R0)])
        R = np.full(n_poses, R0)
        th, ph = rng.uniform(-np.pi, np.pi, n_poses), rng.uniform(-np.pi, np.pi, n_poses)
        L, _ = readings(world, R, th, ph, rng)
        same = dataclasses.replace(world, units=Units())
        L_same, _ = readings(same, R, th, ph, np.random.default_rng([seed, int(10 * R0), 1]))
        runs = {"shipped": fw.estimate(L, None, functions="shipped"),
                "calibrated": fw.estimate(L, plain, functions="models"),
                "calibrated, gains out": fw.estimate(np.clip(L / gain, 0, 255), plain,
                                                     functions="models"),
                "identical units": fw.estimate(L_same, plain, functions="models")}
        row = {"R": R0}
        for name, e in runs.items():
            ok = np.isfinite(e.range_cm)
            row[name] = (_rms(e.range_cm - R), np.rad2deg(_rms(wrap_angle(e.bearing - th))),
                         np.rad2deg(_rms(wrap_angle(e.heading - ph))), int((~ok).sum()))
        rows.append(row)
    return rows


def main(argv=None) -> int:
    from firmware_sim.world import load_world

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--poses", type=int, default=400, help="poses per range (default 400)")
    args = p.parse_args(argv)
    for label, overrides in FIRMWARE_WORLDS.items():
        world = load_world().with_overrides(overrides) if overrides else load_world()
        print(f"## {label}")
        print("R cm | estimator | range RMS cm | bearing RMS deg | heading RMS deg | NaN")
        for row in measure(world, args.poses, seed=int(overrides.get("seed", world.seed))):
            for name in ("shipped", "calibrated", "calibrated, gains out", "identical units"):
                r, b, h, bad = row[name]
                print(f"{row['R']:g} | {name} | {r:.3g} | {b:.3g} | {h:.3g} | {bad}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
