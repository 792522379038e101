"""From run rows to fit samples: every entry of every matrix at its own (alpha_ij, beta_ij, r_ij).

Each usable row (status ok, not flagged spurious, finite pose) contributes its
n x n entries; the geometry of each entry comes from the rig's recorded real
pose (``range_cm``, ``theta_deg``, ``phi_deg``) through eqs. 1-3
(``analysis.forward.pair_geometry``), never from the plan's request.
``alpha0`` is the incidence angle before any per-sensor offset.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import pandas as pd

from analysis.errors import InputError
from analysis.forward import pair_geometry
from analysis.platform import Platform
from analysis.table import matrices_from_frame

#: Per-row columns kept beside the entries (when the run has them).
ROW_COLUMNS = ("run", "sweep", "point", "repeat", "range_cm", "theta_deg", "phi_deg", "power",
               "aligned_sensor", "aligned_emitter")

DEFAULT_POWER = 255
#: Entries are grouped by pose (``Samples.groups``) when there are at most this many groups an
#: entry: below it what is computed per group saves enough to pay for the grouping.
GROUPED_SHARE = 0.8


@dataclass
class Samples:
    """Flattened entries (N,) and the rows they came from.

    y: measured intensity (counts); alpha0, beta: rad (signed); r: cm; i: RX sensor;
    j: TX emitter; power: emitter power byte; row: index into ``rows`` (i, j, power int16,
    row int32: a fit holds about a million entries). pose: a key per entry, equal for two
    entries only where their geometry is (alpha0, beta, r, i, j and power bit for bit: the
    same recorded pose, sensor and emitter, as a point's repeats are); None: not known.
    """

    platform: Platform
    y: np.ndarray
    alpha0: np.ndarray
    beta: np.ndarray
    r: np.ndarray
    i: np.ndarray
    j: np.ndarray
    power: np.ndarray
    row: np.ndarray
    rows: pd.DataFrame
    dropped: dict = field(default_factory=dict)
    pose: np.ndarray | None = None

    @property
    def n_entries(self) -> int:
        return int(self.y.size)

    @property
    def powers(self) -> list[int]:
        return sorted(int(p) for p in np.unique(self.power))

    @cached_property
    def groups(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(rep, inv) when entries share their geometry (``pose``: a point's repeats): entry e
        is in group inv[e], whose geometry is that of entry rep[inv[e]]. None when the poses
        are unknown or the groups would save little (over GROUPED_SHARE of the entries)."""
        if self.pose is None:
            return None
        inv, uniques = pd.factorize(self.pose)
        if len(uniques) > GROUPED_SHARE * self.pose.size:
            return None
        rep = np.empty(len(uniques), dtype=np.intp)
        rep[inv] = np.arange(self.pose.size)       # any member: all share their geometry
        return rep, inv

    @cached_property
    def grouped(self) -> "Samples":
        """One entry of each group (``groups``)."""
        return self.subset(self.groups[0])

    def subset(self, keep: np.ndarray) -> "Samples":
        """The entries where ``keep`` is true (rows table shared)."""
        return Samples(self.platform, self.y[keep], self.alpha0[keep], self.beta[keep], self.r[keep],
                       self.i[keep], self.j[keep], self.power[keep], self.row[keep], self.rows,
                       self.dropped, None if self.pose is None else self.pose[keep])


def _usable_rows(df: pd.DataFrame, where: str) -> tuple[pd.DataFrame, dict]:
    """The rows to fit and how many were dropped for which reason."""
    dropped = {}
    ok = df["status"].astype(str) == "ok"
    dropped["failed"] = int((~ok).sum())
    if "spurious" in df.columns:
        spur = df["spurious"].fillna(False).astype(bool) & ok
        dropped["spurious"] = int(spur.sum())
        ok &= ~spur
    pose = df[["range_cm", "theta_deg", "phi_deg"]]
    bad = [c for c in pose.columns if not pd.api.types.is_numeric_dtype(pose[c])]
    if bad:
        raise InputError(f"{where}: column {bad[0]} is not numeric")
    finite = np.isfinite(pose.to_numpy(dtype=float)).all(axis=1)
    dropped["no_pose"] = int((ok & ~finite).sum())
    return df[ok & finite], dropped


def build_samples(frames: list[pd.DataFrame], platform: Platform | None = None) -> Samples:
    """Entries of all usable rows of all runs; an InputError when nothing is usable."""
    platform = platform or Platform.droplet()
    n = platform.n
    parts, rows, totals = [], [], {}
    for k, df in enumerate(frames):
        where = str(df["run"].iloc[0]) if "run" in df.columns and len(df) else f"run {k}"
        for c in ("status", "range_cm", "theta_deg", "phi_deg"):
            if c not in df.columns:
                raise InputError(f"{where}: missing column {c}")
        use, dropped = _usable_rows(df, where)
        for key, v in dropped.items():
            totals[key] = totals.get(key, 0) + v
        if len(use) == 0:
            continue
        try:
            L = matrices_from_frame(use, n)
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        if "power" in use.columns:
            pw = pd.to_numeric(use["power"], errors="coerce").to_numpy(dtype=float)
            if not np.all(np.isfinite(pw) & (pw >= 0) & (pw <= 255) & (pw == np.round(pw))):
                raise InputError(f"{where}: column power must hold integer power bytes (0-255)")
            pw = pw.astype(int)
        else:
            pw = np.full(len(use), DEFAULT_POWER)
        info = pd.DataFrame({c: use[c].to_numpy() for c in ROW_COLUMNS if c in use.columns})
        if "run" not in info.columns:
            info["run"] = where
        if "sweep" not in info.columns:
            info["sweep"] = "unknown"
        info["power"] = pw
        parts.append((L, use["range_cm"].to_numpy(float), np.deg2rad(use["theta_deg"].to_numpy(float)),
                      np.deg2rad(use["phi_deg"].to_numpy(float)), pw))
        rows.append(info)
    if not parts:
        raise InputError("no usable rows: every row failed, was spurious or had no pose")
    rows_df = pd.concat(rows, ignore_index=True)
    L = np.concatenate([p[0] for p in parts])
    R = np.concatenate([p[1] for p in parts])
    th = np.concatenate([p[2] for p in parts])
    ph = np.concatenate([p[3] for p in parts])
    pw = np.concatenate([p[4] for p in parts])
    if np.any(R < platform.body_diameter_cm - 1e-9):
        bad = float(R[R < platform.body_diameter_cm - 1e-9].min())
        raise InputError(f"range_cm {bad:g} is below the body diameter {platform.body_diameter_cm:g} cm")
    g = pair_geometry(platform, R, th, ph)
    m = len(R)
    ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    y = L.reshape(-1)
    finite = np.isfinite(y)
    totals["not_finite_entries"] = int((~finite).sum())
    # indices in the narrowest integer types that hold them: a million entries a fit
    small = np.int16 if n <= 32767 else np.int64
    # a row's pose by the bits of what its geometry is computed from
    bits = np.stack([R, th, ph, pw.astype(float)], axis=1).view(np.int64)
    _, row_pose = np.unique(bits, axis=0, return_inverse=True)
    pose = (row_pose.reshape(-1).astype(np.int64)[:, None] * (n * n)
            + np.arange(n * n, dtype=np.int64)[None, :]).reshape(-1)
    s = Samples(platform, y, g.alpha.reshape(-1), g.beta.reshape(-1), g.r.reshape(-1),
                np.tile(ii.reshape(-1).astype(small), m), np.tile(jj.reshape(-1).astype(small), m),
                np.repeat(pw.astype(np.int16), n * n),
                np.repeat(np.arange(m, dtype=np.int32 if m < 2 ** 31 else np.int64), n * n),
                rows_df, totals, pose)
    return s.subset(finite) if not finite.all() else s
