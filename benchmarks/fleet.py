"""Issue 27's fleet benchmark and its worlds: a fleet on a shipped world's shapes.

``fleet_world_text(base, robots, seed)``: a world profile (TOML text) with ``base``'s shapes, noise
and rig, and ``robots`` [[robot]] tables whose factors are drawn from a seeded generator (gains
lognormal, sd 8 %; skews normal, sd 2 deg, clipped to +-5 deg), ids 1..robots.
``fleet_calibrate`` (benchmark ``fleet``): a reference calibration, then ``droplet-rig fleet
calibrate`` of the fleet on the emulator; wall and rig time, and the factors against the truth.
``ml_against_bound``: ML with ``--fleet`` on fresh readings of random pairs against the
Cramer-Rao bound under the world's truth factors.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lab.fleet_report import truth_factors, truth_fleet

GAIN_SD = 0.08
SKEW_SD_DEG = 2.0
SKEW_MAX_DEG = 5.0
#: Sets of random pairs ``main`` draws for ML against the bound (``ml_against_bound``).
ML_SEEDS = 4


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.4f}" for x in v) + "]"


def fleet_world_text(base: str | Path, robots: int, seed: int, n: int = 6) -> str:
    """``base``'s TOML with ``robots`` seeded [[robot]] tables appended (ids 1..robots)."""
    rng = np.random.default_rng(seed)
    text = Path(base).read_text().rstrip() + "\n"
    for rid in range(1, robots + 1):
        sg, eg = (np.exp(rng.normal(0.0, GAIN_SD, n)) for _ in range(2))
        ss, es = (np.clip(rng.normal(0.0, SKEW_SD_DEG, n), -SKEW_MAX_DEG, SKEW_MAX_DEG)
                  for _ in range(2))
        text += (f"\n[[robot]]\nid = {rid}\nsensor_gain = {_fmt(sg)}\nemitter_gain = {_fmt(eg)}\n"
                 f"sensor_skew_deg = {_fmt(ss)}\nemitter_skew_deg = {_fmt(es)}\n")
    return text


def reference_models(world_path: str | Path, rx: int, tx: int, out: Path) -> Path:
    """A reference pair's models.json: the world's truth shapes (a world of tables: curves
    through them, ``lab.worlds.world_models``) and observation model, robot ``rx``'s sensor and
    ``tx``'s emitter factors (a
    stand-in for `droplet-rig calibrate --mount rx=..,tx=..`, which the benchmark does not
    spend the time on)."""
    import dataclasses
    import json

    from benchmarks.observation import world_models
    from calibration.modelfile import save_models
    from firmware_sim.world import load_world

    w = load_world(world_path).mounted(rx, tx)
    tf = truth_factors(w)
    shapes = world_models(w)
    m = dataclasses.replace(shapes, sensor_gain=tf[rx][0], emitter_gain=tf[tx][2],
                            sensor_offset_rad=np.radians(tf[rx][1]))
    path = out / "models.json"
    save_models(m, path, force=True)
    doc = json.loads(path.read_text())
    doc["robots"] = {"rx": rx, "tx": tx}
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def score(fleet_json: Path, world_path: str | Path) -> dict:
    """Per robot: RMS relative error of its 12 gains, largest and RMS skew error (deg), rig time."""
    import json

    from firmware_sim.world import load_world
    tf = truth_factors(load_world(world_path))
    doc = json.loads(Path(fleet_json).read_text())
    out = {}
    for rid, f in doc["robots"].items():
        t = tf[int(rid)]
        g = np.r_[f["sensor_gain"], f["emitter_gain"]] / np.r_[t[0], t[2]] - 1
        s = np.r_[f["sensor_offset_deg"], f["emitter_skew_deg"]] - np.r_[t[1], t[3]]
        out[rid] = {"gain_rms_pct": float(100 * np.sqrt(np.mean(g ** 2))),
                    "skew_max_deg": float(np.abs(s).max()),
                    "skew_rms_deg": float(np.sqrt(np.mean(s ** 2))),
                    "rig_time_s": f["rig_time_s"]}
    return out


def ml_against_bound(fleet_json: str | Path, world_path: str | Path, out: Path, *,
                     pairs: int = 8, poses: int = 50, seed: int = 0) -> dict:
    """ML with ``--fleet`` against the Cramer-Rao bound under the truth on fresh readings of
    random robot pairs: ``pairs`` pairs (RX != TX) of the world's robots the fleet lists,
    ``poses`` random poses each (R 10-30 cm, bearing and heading uniform, full power), read
    through the world's own pipeline with the pair mounted (its truth factors), estimated by
    ``droplet-rig estimate TABLE --method ml --fleet FLEET`` and compared with the bound under
    the world's truth factors (``analysis.fleet.fleet_bound``). Per quantity: the RMS error of
    the rows ML estimated (flag ok) where the bound is finite, the RMS of the bound there, their
    ratio; OUT/pairs.csv holds the rows."""
    import math

    import pandas as pd

    from analysis.fleet import fleet_bound, load_fleet
    from analysis.table import intensity_columns
    from firmware_sim.world import load_world
    from lab.cli import main as cli
    from lab.fleet_report import random_pair_readings

    world = load_world(world_path)
    fleet = load_fleet(fleet_json)
    ids = [r.id for r in world.robots if r.id in fleet.robots]
    rng = np.random.default_rng(seed)
    n = world.platform.n
    frames = []
    for _ in range(pairs):
        rx, tx, R, th, ph, M = random_pair_readings(world, ids, rng, poses)
        f = pd.DataFrame(M.reshape(poses, n * n), columns=intensity_columns(n))
        frames.append(f.assign(range_cm=R, theta_deg=np.degrees(th), phi_deg=np.degrees(ph),
                               power=255, rx_robot=rx, tx_robot=tx))
    table = pd.concat(frames, ignore_index=True)
    out.mkdir(parents=True, exist_ok=True)
    src, dst = out / "readings.csv", out / "pairs.csv"
    table.to_csv(src, index=False)
    if cli(["estimate", str(src), "--fleet", str(fleet_json), "--method", "ml",
            "-o", str(dst), "--force"]) != 0:
        raise RuntimeError("estimate --fleet failed")
    est = pd.read_csv(dst)
    b = fleet_bound(truth_fleet(fleet, world), table, table["range_cm"].to_numpy(),
                    np.radians(table["theta_deg"].to_numpy()),
                    np.radians(table["phi_deg"].to_numpy()), 255)
    ok = est["est_flag"].eq("ok").to_numpy().copy()
    finite = np.isfinite(b.range_cm) & np.isfinite(b.bearing) & np.isfinite(b.heading)
    res = {"pairs": pairs, "poses_per_pair": poses, "rows": len(table),
           "ml_ok": int(ok.sum()), "bound_finite": int(finite.sum()), "quantities": {}}
    ok &= finite          # a pose the readings cannot place (the bound infinite) is left out
    for q, err, bound, scale in (("range_cm", "err_range_cm", b.range_cm, 1.0),
                                 ("bearing_deg", "err_bearing_deg", b.bearing, 180 / math.pi),
                                 ("heading_deg", "err_heading_deg", b.heading, 180 / math.pi)):
        e = est[err].to_numpy(float)[ok]
        sd = np.asarray(bound, float)[ok] * scale
        rms, brms = float(np.sqrt(np.mean(e ** 2))), float(np.sqrt(np.mean(sd ** 2)))
        res["quantities"][q] = {"rms": rms, "bound_rms": brms, "ratio": rms / brms}
    return res


def main(argv=None) -> int:
    """``python -m benchmarks.fleet OUTDIR [ROBOTS [FLEETWORLD]]``: a fleet of ROBOTS (default
    12) on droplet-2013.toml's shapes (or FLEETWORLD's first ROBOTS robots), calibrated on the
    emulator against robots 1 and 2 (the first two); prints wall and rig times, the factors'
    errors and ML against the bound on ``ML_SEEDS`` sets of random pairs (JSON also in
    OUTDIR/benchmark.json)."""
    import json
    import sys
    import time

    from lab.fleet import Options, fleet_calibrate

    from firmware_sim.world import load_world

    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0])
    robots = int(args[1]) if len(args) > 1 else 12
    out.mkdir(parents=True, exist_ok=True)
    if len(args) > 2:                      # a fleet world as it is (its first robots)
        world = Path(args[2]).resolve()
        robots = min(robots, len(load_world(world).robots))
    else:
        base = Path(__file__).resolve().parents[1] / "data" / "worlds" / "droplet-2013.toml"
        world = out / "fleet.toml"
        world.write_text(fleet_world_text(base, robots, seed=2027))
    ids = [r.id for r in load_world(world).robots][:robots]
    models = reference_models(world, ids[0], ids[1], out)
    t0 = time.perf_counter()
    fleet_calibrate(Options(out=out / "fleet", models=models, robots=ids,
                            world=str(world), seed=1), log=lambda m: print(m, file=sys.stderr))
    wall = time.perf_counter() - t0
    doc = json.loads((out / "fleet" / "fleet.json").read_text())
    res = {"robots": robots, "wall_s": wall, "reference_rig_time_s": doc["reference_rig_time_s"],
           "per_robot": score(out / "fleet" / "fleet.json", world),
           "ml_against_bound": [ml_against_bound(out / "fleet" / "fleet.json", world,
                                                 out / f"ml-{seed}", seed=seed)
                                for seed in range(ML_SEEDS)]}
    (out / "benchmark.json").write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))
    return 0



if __name__ == "__main__":
    raise SystemExit(main())
