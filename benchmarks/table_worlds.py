"""Issue 25's targets for a calibration of a world the paper's families need not fit.

``python -m benchmarks.table_worlds --bat-wing {gaussian,firmware} > W.toml`` writes a world in
none of the paper's families (``bat_wing_world_text``), for ``droplet-rig reproduce --world W.toml``.

``python -m benchmarks.table_worlds MODELS WORLD [POSES]``: MODELS is a calibration's
models.json (``droplet-rig reproduce --world WORLD``'s, or ``droplet-rig fit`` of its runs),
WORLD the world it was measured on (a family or table world, either noise pipeline). Prints,
against the world's truth (``lab.worlds.world_models``, ``firmware_sim.physics``):

- prediction: the largest and 99th-percentile |predicted - true| noise-free entry over 10-30 cm,
  all bearings and headings, per power, as a share of that power's peak entry there (target 1 %);
- reading sd: the models' sd of a reported entry against the sd of 300 fresh readings of the
  world's pipeline, at 40 poses, every entry and the unclipped ones (3 sd inside zero and the
  ADC's headroom) (target within 5 %; the sample sd's own spread is about 4 %);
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


def bat_wing_world_text(noise: str) -> str:
    """The datasheet world's platform, rig and console with other optics: a lensed S (a
    Gaussian of sd 42 deg with an 8 % shoulder, still 10 % at 90 deg, nothing from 100 deg),
    a bat-wing E (a dip on axis, its peak near 28 deg, cos^0.7 falling to 0 at 90 deg), A_p a
    floor reflection beside the direct light (0.25 of it over a path 3 cm longer) softly
    compressed towards 205 counts; other gains and emitter skews; the firmware pipeline or
    Gaussian readings of sd 2 (``noise``)."""
    import math
    import re
    from pathlib import Path

    base = (Path(__file__).parents[1] / "data" / "worlds" / "droplet-datasheet.toml").read_text()
    ang = [0, 5, 10, 15, 20, 25, 30, 35, 40, 45, 50, 55, 60, 65, 70, 75, 80, 85, 90, 100, 120,
           150, 180]
    S = [math.exp(-0.5 * (a / 42.0) ** 2) * (1 + 0.08 * math.sin(math.radians(2 * a)))
         if a < 92 else 0.0 for a in ang]
    E = [(0.8 + 0.25 * math.exp(-0.5 * ((a - 28) / 14.0) ** 2))
         * max(0.0, math.cos(math.radians(a))) ** 0.7 if a < 90 else 0.0 for a in ang]
    r = [0.3 * 1.12 ** k for k in range(60)]

    def amplitude(on_axis):
        light = [on_axis / x ** 2 + 0.25 * on_axis / (x ** 2 + 9.0) for x in r]
        return [205.0 * v / (205.0 + v) for v in light]

    def fmt(v):
        return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"

    def table(text, head, body):
        return re.sub(rf"^\[{re.escape(head)}\][^\n]*\n(?:(?!\[)[^\n]*\n)*",
                      f"[{head}]\n{body}\n\n", text, count=1, flags=re.M)

    t = table(base, "sensor", f"alpha_deg = {fmt(ang)}\nvalue = {fmt(S)}")
    t = table(t, "emitter", f"beta_deg = {fmt(ang)}\nvalue = {fmt(E)}")
    t = table(t, "amplitude.250", f"r_cm = {fmt(r)}\ncounts = {fmt(amplitude(3200.0))}")
    t = table(t, "amplitude.255", f"r_cm = {fmt(r)}\ncounts = {fmt(amplitude(15000.0))}")
    t = re.sub(r"^seed = \d+", "seed = 4242", t, flags=re.M)
    t = re.sub(r"sensor_gain = \[[^\]]*\]", "sensor_gain = [1.05, 0.93, 1.10, 0.97, 1.02, 0.96]", t)
    t = re.sub(r"emitter_skew_deg = \[[^\]]*\]",
               "emitter_skew_deg = [2.0, -1.0, 0.5, -2.5, 1.5, 0.0]", t)
    if noise == "gaussian":
        t = table(t, "noise", 'model = "gaussian"\nsigma = 2.0')
    return t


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


def reading_sd(models, world, seed: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """model sd / observed sd - 1 of every entry whose readings spread (sd > 0.5 counts), and
    whether the entry's truth lies 3 model sd inside the readings' range (above zero, below
    the ADC's headroom): the Gaussian member models unclipped readings only."""
    rng = np.random.default_rng(seed)
    k = READING_POSES
    R, th, ph = rng.uniform(10, 30, k), rng.uniform(-np.pi, np.pi, k), rng.uniform(-np.pi, np.pi, k)
    top = world.adc.ceiling - world.adc.ambient
    rel, inside = [], []
    for i in range(k):
        M, truth = readings(world, np.full(READINGS, R[i]), np.full(READINGS, th[i]),
                            np.full(READINGS, ph[i]), rng)
        observed = M.std(axis=0, ddof=1)
        model = np.asarray(models.noise_sigma(brightness(models, R[i], th[i], ph[i])))
        seen = observed > 0.5
        lam = truth[0]
        rel.append(model[seen] / observed[seen] - 1.0)
        inside.append(((lam >= 3 * model) & (lam <= top - 3 * model))[seen])
    return np.concatenate(rel), np.concatenate(inside)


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
    if len(argv) == 2 and argv[0] == "--bat-wing" and argv[1] in ("gaussian", "firmware"):
        sys.stdout.write(bat_wing_world_text(argv[1]))
        return 0
    if len(argv) not in (2, 3):
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    models, world = load_models(argv[0]), load_world(argv[1])
    poses = int(argv[2]) if len(argv) == 3 else 300
    for p, (worst, p99) in prediction(models, world).items():
        print(f"prediction, power {p}: worst {100 * worst:.2f} % of the peak, "
              f"99th percentile {100 * p99:.2f} % (target 1 %)")
    rel, inside = reading_sd(models, world)
    for label, sel in (("every entry", np.ones_like(inside)), ("unclipped", inside)):
        r = rel[sel]
        print(f"reading sd, model / observed - 1, {label}: median {100 * np.median(r):+.1f} %, "
              f"95 % within {100 * np.percentile(np.abs(r), 95):.1f} % ({r.size} entries; "
              "target 5 %)")
    for R0, vs_bound, vs_paper, bound in estimators(models, world, n=poses):
        print(f"R {R0:4.1f} cm: ML / bound {vs_bound[0]:.2f} {vs_bound[1]:.2f} {vs_bound[2]:.2f}; "
              f"ML / paper {vs_paper[0]:.2f} {vs_paper[1]:.2f} {vs_paper[2]:.2f} (range, bearing, "
              f"heading; bound {bound[0]:.3f} cm, {bound[1]:.2f}, {bound[2]:.2f} deg)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
