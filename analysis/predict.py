"""What the robot should read at a pose: eq. 4's noise-free entries under a ModelSet.

``predict_table(models, poses, reading=False)``: for every row of a table with ``range_cm``,
``theta_deg``, ``phi_deg`` (and optionally ``power``, the emitter power byte; 255 without it)
the noise-free entries ``l_s{i}_e{j}`` = g_i h_j S(alpha_ij) E(beta_ij) A_p(r_ij) (counts;
per-unit gains and sensor offsets included; no ambient, no noise, no ADC ceiling), and with
``reading`` the expected reported entry under the models' observation model,
``m_s{i}_e{j}`` (the Gaussian member: lambda itself; the firmware statistic: its mean, with
its ambient, clipping and the max - min of its readings). Works with every model kind
(``analysis.models``, ``analysis.curves``). Other columns pass through; existing
``l_``/``m_`` columns of those names are replaced.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from analysis.errors import InputError
from analysis.forward import brightness
from analysis.models import ModelSet
from analysis.table import intensity_columns

POSE_COLUMNS = ("range_cm", "theta_deg", "phi_deg")
DEFAULT_POWER = 255


def reading_columns(n: int = 6) -> list[str]:
    """Column names of the expected readings: m_s{i}_e{j}, row-major like l_s{i}_e{j}."""
    return [f"m_s{i}_e{j}" for i in range(n) for j in range(n)]


def _numeric(df: pd.DataFrame, column: str) -> np.ndarray:
    values = pd.to_numeric(df[column], errors="coerce").to_numpy(dtype=float)
    bad = ~np.isfinite(values)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InputError(f"column {column}: row {k + 1} is not a finite number "
                         f"({df[column].iloc[k]!r})")
    return values


def poses_of(df: pd.DataFrame, models: ModelSet):
    """(R cm, theta rad, phi rad, power) of every row; an InputError naming the first problem."""
    missing = [c for c in POSE_COLUMNS if c not in df.columns]
    if missing:
        raise InputError(f"missing column{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                         f"(a pose table needs {', '.join(POSE_COLUMNS)}, optionally power)")
    R = _numeric(df, "range_cm")
    body = models.platform.body_diameter_cm
    if np.any(R < body):
        k = int(np.flatnonzero(R < body)[0])
        raise InputError(f"column range_cm: row {k + 1} is {R[k]:g} cm, below the body "
                         f"diameter {body:g} cm (the robots would overlap)")
    th = np.deg2rad(_numeric(df, "theta_deg"))
    ph = np.deg2rad(_numeric(df, "phi_deg"))
    if "power" in df.columns:
        pw = _numeric(df, "power")
        bad = (pw != np.round(pw)) | (pw < 0) | (pw > 255)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise InputError(f"column power: row {k + 1} is {pw[k]:g}, not a power byte (0-255)")
        pw = pw.astype(int)
        unknown = sorted(set(np.unique(pw).tolist()) - set(models.powers))
        if unknown:
            raise InputError(f"column power: no amplitude model for power {unknown[0]} in the "
                             f"models (have {', '.join(map(str, models.powers))})")
    else:
        if DEFAULT_POWER not in models.powers:
            raise InputError(f"no power column and no amplitude model for power {DEFAULT_POWER} "
                             f"(have {', '.join(map(str, models.powers))})")
        pw = np.full(len(df), DEFAULT_POWER)
    return R, th, ph, pw


def predict_entries(models: ModelSet, R, theta, phi, power) -> np.ndarray:
    """Noise-free entries (M, n, n), counts, for poses (M,) (rad) and power bytes (M,)."""
    n = models.platform.n
    L = np.empty((len(R), n, n))
    for p in np.unique(power):
        sel = power == p
        L[sel] = brightness(models, R[sel], theta[sel], phi[sel], int(p))
    return L


def predict_table(models: ModelSet, poses: pd.DataFrame, reading: bool = False,
                  fleet=None) -> pd.DataFrame:
    """The pose table with l_s{i}_e{j} (and with ``reading`` m_s{i}_e{j}) added; see above.

    ``fleet`` (an ``analysis.fleet.Fleet``): each row under its own pair's factors (its
    ``rx_robot``'s sensors, its ``tx_robot``'s emitters; the fleet's median for a robot the
    fleet lacks, flagged in a ``fleet_flag`` column), the shapes the fleet's."""
    R, th, ph, pw = poses_of(poses, models)
    n = models.platform.n
    flags = None
    if fleet is None:
        L = predict_entries(models, R, th, ph, pw).reshape(len(R), n * n)
    else:
        from analysis.fleet import FLEET_FLAG_NAMES, pair_groups
        L = np.empty((len(R), n * n))
        flags = np.zeros(len(R), int)
        for rx, tx, idx in pair_groups(poses.reset_index(drop=True)):
            pair, flag = fleet.pair_models(rx, tx)
            L[idx] = predict_entries(pair, R[idx], th[idx], ph[idx], pw[idx]).reshape(len(idx), n * n)
            flags[idx] = flag
    cols = intensity_columns(n)
    out = poses.drop(columns=[c for c in poses.columns if c in cols or c in reading_columns(n)])
    parts = [out.reset_index(drop=True), pd.DataFrame(L, columns=cols)]
    if reading:
        parts.append(pd.DataFrame(np.asarray(models.entry_mean(L), dtype=float).reshape(L.shape),
                                  columns=reading_columns(n)))
    if flags is not None:
        parts.append(pd.DataFrame({"fleet_flag": [FLEET_FLAG_NAMES[int(f)] for f in flags]}))
    res = pd.concat(parts, axis=1)
    res.index = poses.index
    return res
