"""The fleet report (``droplet-rig fleet report FLEETDIR``): FLEETDIR/report/.

- ``channel-<k>.png``: the spread of channel k's four factors across the fleet (sensor gain,
  sensor offset, emitter gain, emitter skew; each robot's value with its standard error, the
  fleet's mean and +-3 sd);
- ``report.txt`` (and ``index.html`` showing the figures): the spread per factor, the outliers
  (a robot's factor beyond 3 sd of the fleet, the sd robust: 1.4826 x the median absolute
  deviation from the channels' medians, pooled over the channels. With the plain sd no robot of a fleet of n could lie beyond
  (n - 1) / sqrt(n) sd, 2.5 for 8 robots: the outlier inflates it);
- with ``--world`` (the emulated fleet): for sample pairs of robots, fresh readings at random
  poses through the world's own pipeline, estimated by the paper estimator and ML with the
  fleet's factors, with shared factors (the fleet's median for every robot) and with the
  world's truth factors: the RMS error of range, bearing and heading of each, and
  ``pair-errors.png``. The truth column separates what the calibration leaves from what the
  estimator does with perfect factors (the paper's eq. 5 bearing, a weighted sum of unit
  directions, errs in a sawtooth that exact factors move but do not remove).
"""

from __future__ import annotations

import dataclasses
import html
import json
import math
from pathlib import Path

import numpy as np

from analysis.errors import InputError
from analysis.estimators import ESTIMATORS
from analysis.files import write_atomic
from analysis.fleet import FACTOR_KEYS, Fleet, load_fleet
from analysis.platform import wrap_angle
from firmware_sim.physics import brightness_matrix
from firmware_sim.sensing import measure_matrix
from firmware_sim.world import WorldError, load_world

REPORT = "report"
OUTLIER_SD = 3.0
SAMPLE_PAIRS = 6
POSES_PER_PAIR = 40
#: The factors each sample pair is estimated with (``pair_errors``).
FACTOR_SOURCES = ("fleet", "shared", "truth")
LABELS = {"sensor_gain": "sensor gain", "sensor_offset_deg": "sensor offset (deg)",
          "emitter_gain": "emitter gain", "emitter_skew_deg": "emitter skew (deg)"}
SE_KEYS = {"sensor_gain": "sensor_gain_se", "sensor_offset_deg": "sensor_offset_se_deg",
           "emitter_gain": "emitter_gain_se", "emitter_skew_deg": "emitter_skew_se_deg"}


def factor_table(fleet: Fleet) -> tuple[list[int], dict[str, np.ndarray]]:
    """Robot ids (sorted) and, per factor, a (robots, n) array."""
    ids = sorted(fleet.robots)
    return ids, {k: np.array([fleet.robots[r][k] for r in ids], float) for k in FACTOR_KEYS}


def outliers(fleet: Fleet, limit: float = OUTLIER_SD) -> list[dict]:
    """Each (robot, factor, channel) beyond ``limit`` sd of the fleet: the distance from the
    channel's median over the fleet's robust sd of that factor (1.4826 x the median absolute
    deviation, pooled over the channels: a channel's own of 8 robots is too unstable), gains
    compared in log. Needs at least 4 robots."""
    ids, tab = factor_table(fleet)
    out = []
    if len(ids) < 4:
        return out
    for key, a in tab.items():
        v = np.log(a) if key.endswith("gain") else a
        med = np.median(v, axis=0)
        sd = 1.4826 * np.median(np.abs(v - med))       # pooled over the channels
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (v - med) / sd
        for r, k in zip(*np.nonzero(np.abs(np.nan_to_num(z)) > limit)):
            out.append({"robot": ids[r], "factor": key, "channel": int(k),
                        "value": float(a[r, k]), "z": float(z[r, k])})
    return out


def channel_figures(fleet: Fleet):
    """{"channel-<k>": Figure}: channel k's four factors across the robots."""
    from matplotlib.figure import Figure
    ids, tab = factor_table(fleet)
    figs = {}
    x = np.arange(len(ids))
    for k in range(fleet.n):
        fig = Figure(figsize=(9, 6), constrained_layout=True)
        axes = fig.subplots(2, 2)
        for ax, key in zip(axes.flat, FACTOR_KEYS):
            v = tab[key][:, k]
            se = np.array([(fleet.robots[r].get(SE_KEYS[key]) or [np.nan] * fleet.n)[k]
                           for r in ids], float)
            ax.errorbar(x, v, yerr=np.where(np.isfinite(se), se, 0.0), fmt="o", ms=4, capsize=2)
            mu, sd = float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else 0.0
            ax.axhline(mu, color="k", lw=0.8)
            for s in (-OUTLIER_SD, OUTLIER_SD):
                ax.axhline(mu + s * sd, color="r", lw=0.6, ls="--")
            ax.set_xticks(x, [str(r) for r in ids], fontsize=7)
            ax.set_xlabel("robot")
            ax.set_ylabel(LABELS[key])
        fig.suptitle(f"channel {k}: the fleet's factors (mean, +-{OUTLIER_SD:g} sd dashed)")
        figs[f"channel-{k}"] = fig
    return figs


def truth_factors(world) -> dict:
    """id -> (sensor gain, sensor skew deg, emitter gain, emitter skew deg) of a world's robots."""
    out = {}
    for r in world.robots:
        u = r.units
        out[int(r.id)] = tuple(np.broadcast_to(np.asarray(v, float), (world.platform.n,)).copy()
                               for v in (u.sensor_gain, u.sensor_skew_deg, u.emitter_gain,
                                         u.emitter_skew_deg))
    return out


def truth_fleet(fleet: Fleet, world) -> Fleet:
    """``fleet`` with every robot's factors the world's truth (the shapes kept): what the
    bound under the truth and the report's truth column are computed with."""
    robots = {}
    for rid, (sg, ss, eg, es) in truth_factors(world).items():
        robots[rid] = {"sensor_gain": sg.tolist(), "sensor_offset_deg": ss.tolist(),
                       "emitter_gain": eg.tolist(), "emitter_skew_deg": es.tolist()}
    return dataclasses.replace(fleet, robots=robots)


def random_pair_readings(world, ids, rng, poses: int):
    """One random pair (RX != TX) of the robots ``ids`` mounted on ``world`` and ``poses``
    fresh full-power readings of it through the world's pipeline at random poses (R 10-30 cm,
    bearing and heading uniform): (rx, tx, R cm, theta rad, phi rad, readings (poses, n, n))."""
    rx, tx = (int(v) for v in rng.choice(ids, 2, replace=False))
    w = world.mounted(rx, tx)
    R = rng.uniform(10.0, 30.0, poses)
    th = rng.uniform(-math.pi, math.pi, poses)
    ph = rng.uniform(-math.pi, math.pi, poses)
    L = brightness_matrix(w, R, th, ph, 255)
    M = np.stack([measure_matrix(w, rng, L[k])[0] for k in range(poses)]).astype(float)
    return rx, tx, R, th, ph, M


def pair_errors(fleet: Fleet, world_path: str, seed: int = 0, pairs: int = SAMPLE_PAIRS,
                poses: int = POSES_PER_PAIR) -> dict:
    """RMS errors (range cm, bearing deg, heading deg) of the paper estimator and ML with the
    fleet's factors and with shared ones, on fresh readings of sample pairs of ``world_path``'s
    robots the fleet lists."""
    try:
        world = load_world(world_path)
    except (WorldError, OSError) as exc:
        raise InputError(f"{world_path}: {exc}") from None
    ids = [r.id for r in world.robots if r.id in fleet.robots]
    if len(ids) < 2:
        raise InputError(f"{world_path}: fewer than two of its robots are in the fleet")
    rng = np.random.default_rng(seed)
    shared = dataclasses.replace(
        fleet.shapes, sensor_gain=np.asarray(fleet.median["sensor_gain"], float),
        sensor_offset_rad=np.radians(np.asarray(fleet.median["sensor_offset_deg"], float)),
        emitter_gain=np.asarray(fleet.median["emitter_gain"], float),
        emitter_offset_rad=np.radians(np.asarray(fleet.median["emitter_skew_deg"], float)))
    truth = truth_fleet(fleet, world)
    res = {m: {f: [] for f in FACTOR_SOURCES} for m in ("paper", "ml")}
    sample = []
    for _ in range(pairs):
        rx, tx, R, th, ph, M = random_pair_readings(world, ids, rng, poses)
        sample.append((rx, tx))
        sources = {"fleet": fleet.pair_models(rx, tx)[0], "shared": shared,
                   "truth": truth.pair_models(rx, tx)[0]}
        for method in res:
            for label, models in sources.items():
                e = ESTIMATORS[method](M, models, power=255)
                res[method][label].append(np.stack([
                    e.range_cm - R, np.degrees(wrap_angle(e.bearing - th)),
                    np.degrees(wrap_angle(e.heading - ph))], axis=-1))
    out = {"pairs": sample, "poses_per_pair": poses, "rms": {}, "median_abs": {}}
    keys = ("range_cm", "bearing_deg", "heading_deg")
    for method, d in res.items():
        out["rms"][method], out["median_abs"][method] = {}, {}
        for label, errs in d.items():
            E = np.concatenate(errs)
            rms = np.sqrt(np.nanmean(E ** 2, axis=0))
            med = np.nanmedian(np.abs(E), axis=0)
            out["rms"][method][label] = dict(zip(keys, map(float, rms)))
            out["median_abs"][method][label] = dict(zip(keys, map(float, med)))
    return out


def _pair_figure(errs: dict):
    from matplotlib.figure import Figure
    fig = Figure(figsize=(9, 3.2), constrained_layout=True)
    axes = fig.subplots(1, 3)
    names = [("range_cm", "range (cm)"), ("bearing_deg", "bearing (deg)"),
             ("heading_deg", "heading (deg)")]
    methods = list(errs["rms"])
    x = np.arange(len(methods))
    for ax, (key, label) in zip(axes, names):
        for k, fl in enumerate(FACTOR_SOURCES):
            ax.bar(x + 0.27 * (k - 1), [errs["rms"][m][fl][key] for m in methods], 0.27,
                   label=f"{fl} factors")
        ax.set_xticks(x, methods)
        ax.set_ylabel(f"RMS error, {label}")
    # one legend above the panels, where no bar can be under it
    fig.legend(*axes[0].get_legend_handles_labels(), loc="upper center", ncol=len(FACTOR_SOURCES),
               bbox_to_anchor=(0.5, 0.93), frameon=False)
    fig.suptitle("sample pairs: fleet factors, shared (median) factors, the truth's factors")
    fig.get_layout_engine().set(rect=(0, 0, 1, 0.86))
    return fig


def report_text(fleet: Fleet, outl: list[dict], errs: dict | None) -> str:
    ids, tab = factor_table(fleet)
    lines = [f"fleet: {len(ids)} robots ({', '.join(map(str, ids))}); reference pair "
             f"rx={fleet.reference.get('rx')}, tx={fleet.reference.get('tx')}", "",
             "spread across the fleet (sd over robots, per channel):"]
    for key, a in tab.items():
        sd = a.std(axis=0, ddof=1) if len(ids) > 1 else np.zeros(fleet.n)
        unit = " %" if key.endswith("gain") else " deg"
        vals = 100 * sd / a.mean(axis=0) if key.endswith("gain") else sd
        lines.append(f"  {LABELS[key]:22s} " + " ".join(f"{v:6.2f}" for v in vals) + unit)
    times = [fleet.robots[r].get("rig_time_s") for r in ids]
    times = [t for t in times if t is not None]
    if times:
        lines.append(f"rig time per robot: mean {np.mean(times):.0f} s, largest {max(times):.0f} s")
    lines += ["", f"outliers (beyond {OUTLIER_SD:g} robust sd of the fleet's median):"]
    lines += [f"  robot {o['robot']}: {LABELS[o['factor']]}, channel {o['channel']}: "
              f"{o['value']:.4g} ({o['z']:+.1f} sd)" for o in outl] or ["  none"]
    if errs is not None:
        lines += ["", f"sample pairs (rx, tx): {errs['pairs']}, {errs['poses_per_pair']} random "
                      "poses each (R 10-30 cm): fleet factors / shared factors / the truth's "
                      "factors"]
        for stat, title in (("rms", "RMS error"), ("median_abs", "median |error|")):
            lines.append(f" {title}:")
            for m, d in errs[stat].items():
                lines.append(f"  {m:6s} " + ", ".join(
                    f"{k} " + " / ".join(f"{d[f][k]:.3f}" for f in FACTOR_SOURCES)
                    for k in ("range_cm", "bearing_deg", "heading_deg")))
    return "\n".join(lines) + "\n"


def write_report(fleetdir: Path, *, world: str | None = None, seed: int = 0) -> list[Path]:
    """Write FLEETDIR/report/ (module docstring); the files written."""
    path = fleetdir / "fleet.json"
    if not path.is_file():
        raise InputError(f"{fleetdir}: no fleet.json (run `droplet-rig fleet calibrate` first)")
    fleet = load_fleet(path)
    if not fleet.robots:
        raise InputError(f"{path}: no robots yet")
    out = fleetdir / REPORT
    out.mkdir(exist_ok=True)
    written = []
    for name, fig in channel_figures(fleet).items():
        fig.savefig(out / f"{name}.png", dpi=90)
        written.append(out / f"{name}.png")
    outl = outliers(fleet)
    errs = pair_errors(fleet, world, seed) if world else None
    if errs is not None:
        _pair_figure(errs).savefig(out / "pair-errors.png", dpi=90)
        written.append(out / "pair-errors.png")
    text = report_text(fleet, outl, errs)
    written.append(write_atomic(out / "report.txt", text))
    write_atomic(out / "report.json", json.dumps({"outliers": outl, "pair_errors": errs},
                                                 indent=2) + "\n")
    imgs = "".join(f'<p><img src="{p.name}"></p>' for p in written if p.suffix == ".png")
    written.append(write_atomic(out / "index.html",
                                f"<!doctype html><meta charset=utf-8><title>fleet report</title>"
                                f"<pre>{html.escape(text)}</pre>{imgs}\n"))
    return written
