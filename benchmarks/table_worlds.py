"""Issue 25's targets for a calibration of a world the paper's families need not fit.

``python -m benchmarks.table_worlds MODELS WORLD [POSES]``: MODELS is a calibration's
models.json (``droplet-rig reproduce --world WORLD``'s, or ``droplet-rig fit`` of its runs),
WORLD the world it was measured on (a family or table world, either noise pipeline). Prints,
against the world's truth (``lab.worlds.world_models``, ``firmware_sim.physics``):

- prediction: the largest and 99th-percentile |predicted - true| noise-free entry over 10-30 cm,
  all bearings and headings, per power, as a share of that power's peak entry there (target 1 %);
- reading sd: the models' sd of a reported entry against the sd of 300 fresh readings of the
  world's pipeline, at 40 poses (target within 5 %; the sample sd's own spread is about 4 %);
- ML with the models on fresh readings: its RMS error over the Cramer-Rao bound under the truth
  (target 1.25) and over the paper estimator's (target < 1), per range, in range, bearing and
  heading.
"""

from __future__ import annotations

import sys

import numpy as np

from analysis import crlb
from analysis.estimators import ml, paper
from analysis.forward import brightness
from analysis.platform import wrap_angle
from calibration import load_models
from firmware_sim.physics import brightness_matrix
from firmware_sim.world import load_world
from lab.worlds import readings, world_models

RANGES_CM = (10.0, 14.0, 18.0, 22.0, 26.0, 30.0)
READING_POSES = 40
READINGS = 300


def _rms(x) -> float:
    return float(np.sqrt(np.nanmean(np.square(x))))


def prediction(models, world, n: int = 4000, seed: int = 7) -> dict:
    """Per power: (worst, 99th percentile) |predicted - true| over the peak true entry."""
    rng = np.random.default_rng(seed)
    R, th, ph = rng.uniform(10, 30, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    out = {}
    for p in models.powers:
        truth = brightness_matrix(world, R, th, ph, power=p)
        err = np.abs(brightness(models, R, th, ph, power=p) - truth)
        out[p] = (float(err.max() / truth.max()), float(np.percentile(err, 99) / truth.max()))
    return out


def reading_sd(models, world, seed: int = 7) -> np.ndarray:
    """model sd / observed sd - 1 of every entry whose readings spread (sd > 0.5 counts)."""
    rng = np.random.default_rng(seed)
    k = READING_POSES
    R, th, ph = rng.uniform(10, 30, k), rng.uniform(-np.pi, np.pi, k), rng.uniform(-np.pi, np.pi, k)
    rel = []
    for i in range(k):
        M, _ = readings(world, np.full(READINGS, R[i]), np.full(READINGS, th[i]),
                        np.full(READINGS, ph[i]), rng)
        observed = M.std(axis=0, ddof=1)
        model = np.asarray(models.noise_sigma(brightness(models, R[i], th[i], ph[i])))
        seen = observed > 0.5
        rel.append(model[seen] / observed[seen] - 1.0)
    return np.concatenate(rel)


def estimators(models, world, n: int = 300, seed: int = 5) -> list[tuple]:
    """Per range: (R, ML / bound (3,), ML / paper (3,), bound (3,)) in cm, deg, deg."""
    truth = world_models(world)
    rows = []
    for R0 in RANGES_CM:
        rng = np.random.default_rng([seed, int(10 * R0)])
        R = np.full(n, R0)
        th, ph = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
        L, _ = readings(world, R, th, ph, rng)
        b = crlb.bound(truth, R, th, ph)
        bound = np.array([_rms(b.range_cm), np.rad2deg(_rms(b.bearing)), np.rad2deg(_rms(b.heading))])
        errs = []
        for method in (ml.estimate, paper.estimate):
            e = method(L, models)
            errs.append(np.array([_rms(e.range_cm - R), np.rad2deg(_rms(wrap_angle(e.bearing - th))),
                                  np.rad2deg(_rms(wrap_angle(e.heading - ph)))]))
        rows.append((R0, errs[0] / bound, errs[0] / errs[1], bound))
    return rows


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) not in (2, 3):
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    models, world = load_models(argv[0]), load_world(argv[1])
    poses = int(argv[2]) if len(argv) == 3 else 300
    for p, (worst, p99) in prediction(models, world).items():
        print(f"prediction, power {p}: worst {100 * worst:.2f} % of the peak, "
              f"99th percentile {100 * p99:.2f} % (target 1 %)")
    rel = reading_sd(models, world)
    print(f"reading sd, model / observed - 1: median {100 * np.median(rel):+.1f} %, 95 % within "
          f"{100 * np.percentile(np.abs(rel), 95):.1f} % ({rel.size} entries; target 5 %)")
    for R0, vs_bound, vs_paper, bound in estimators(models, world, n=poses):
        print(f"R {R0:4.1f} cm: ML / bound {vs_bound[0]:.2f} {vs_bound[1]:.2f} {vs_bound[2]:.2f}; "
              f"ML / paper {vs_paper[0]:.2f} {vs_paper[1]:.2f} {vs_paper[2]:.2f} (range, bearing, "
              f"heading; bound {bound[0]:.3f} cm, {bound[1]:.2f}, {bound[2]:.2f} deg)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
