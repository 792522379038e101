"""Reading run directories (DESIGN.md section 8) into DataFrames for the fit.

``load_runs(paths, reader=None)``: one DataFrame per run directory. The default
reader concatenates ``RUNDIR/parts/*.parquet``; the CLI passes ``rig.load_run``
when the rig provides it, so calibration itself never imports the host.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable

import pandas as pd

from analysis.errors import InputError

#: Columns a run must carry for the fit (architecture.md, run directory).
REQUIRED_COLUMNS = ("status", "range_cm", "theta_deg", "phi_deg")


def read_run_dir(path: str | Path) -> pd.DataFrame:
    """All rows of one run directory (``parts/*.parquet`` in name order)."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such run directory")
    if not p.is_dir():
        raise InputError(f"{p}: not a run directory")
    parts = sorted((p / "parts").glob("*.parquet"))
    if not parts:
        raise InputError(f"{p}: empty run (no parts/*.parquet)")
    frames = []
    for part in parts:
        try:
            frames.append(pd.read_parquet(part, page_checksum_verification=True))
        except Exception as exc:  # pyarrow raises its own types for truncated or foreign files
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise InputError(f"{part}: cannot read as parquet: {first}") from None
    return pd.concat(frames, ignore_index=True)


def load_runs(paths: Iterable[str | Path],
              reader: Callable[[str | Path], pd.DataFrame] | None = None) -> list[pd.DataFrame]:
    """One DataFrame per run directory, each with a ``run`` column naming its directory."""
    read = reader or read_run_dir
    out = []
    for path in paths:
        p = Path(path)
        if not p.exists():
            raise InputError(f"{p}: no such run directory")
        df = read(p)
        if len(df) == 0:
            raise InputError(f"{p}: empty run (no rows)")
        missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
        if missing:
            raise InputError(f"{p}: missing column(s) {', '.join(missing)}")
        df = df.copy()
        df["run"] = p.name
        out.append(df)
    if not out:
        raise InputError("no run directories given")
    return out
