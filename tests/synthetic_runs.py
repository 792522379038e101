"""Run-like DataFrames for tests: the forward model plus Gaussian noise at plan-like poses.

Columns follow architecture.md's run directory (the subset evaluation reads, plus
timestamps); a fraction of rows is failed (no matrix) and a fraction spurious
(background-only matrix taken as a measurement).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from analysis.forward import brightness
from analysis.table import intensity_columns


def make_run(sweep: str, models, poses_deg, repeats: int, *, seed: int, sigma: float = 2.0,
             p_failed: float = 0.0, p_spurious: float = 0.0, power: int = 255,
             ceiling: float = 179.0) -> pd.DataFrame:
    """A run of ``sweep`` at poses (R cm, theta deg, phi deg), ``repeats`` rows each."""
    rng = np.random.default_rng(seed)
    poses = np.asarray(poses_deg, dtype=float)
    n = models.platform.n
    rows = []
    t = 0.0
    for point, (R, th, ph) in enumerate(poses):
        lam = brightness(models, R, np.deg2rad(th), np.deg2rad(ph), power)
        for rep in range(repeats):
            t += 0.52
            failed = rng.random() < p_failed
            spurious = (not failed) and rng.random() < p_spurious
            if failed:
                L = np.full((n, n), np.nan)
            elif spurious:
                L = np.clip(np.rint(np.abs(rng.normal(0.0, 3.0, (n, n)))), 0, ceiling)
                L[rng.integers(n), rng.integers(n)] = 9.0
            else:
                L = np.clip(np.rint(lam + rng.normal(0.0, sigma, (n, n))), 0, ceiling)
            rows.append({"sweep": sweep, "point": point, "repeat": rep,
                         "status": "failed" if failed else "ok", "spurious": bool(spurious),
                         "attempts": 5 if failed else 1, "range_cm": R, "theta_deg": th,
                         "phi_deg": ph, "req_range_cm": R, "req_theta_deg": th, "req_phi_deg": ph,
                         "power": power, "t_virtual_s": t, "t_wall_s": t / 50.0,
                         **dict(zip(intensity_columns(n), L.reshape(-1)))})
    return pd.DataFrame(rows)


def validation_runs(models, *, seed: int = 7, scale: float = 1.0, repeats: int = 20,
                    sigma: float = 2.0, p_failed: float = 0.02, p_spurious: float = 0.005
                    ) -> dict[str, pd.DataFrame]:
    """The three validation sweeps (range, bearing, heading) like rig.plans' defaults."""
    step = 5.0 / scale
    ranges = np.arange(4.6, 19.8 + 1e-9, 0.8 / scale)
    circle = np.arange(-180.0 + step, 180.0 + 1e-9, step)
    return {
        "range": make_run("range", models, [(r, 0.0, 180.0) for r in ranges], repeats,
                          seed=seed, sigma=sigma, p_failed=p_failed, p_spurious=p_spurious),
        "bearing": make_run("bearing", models,
                            [(15.0, t, ((t + 360.0) % 360.0) - 180.0) for t in circle], repeats,
                            seed=seed + 1, sigma=sigma, p_failed=p_failed, p_spurious=p_spurious),
        "heading": make_run("heading", models, [(15.0, 0.0, f) for f in circle], repeats,
                            seed=seed + 2, sigma=sigma, p_failed=p_failed, p_spurious=p_spurious),
    }
