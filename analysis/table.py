"""Tables of brightness matrices on disk: the 36 columns l_s{i}_e{j}, CSV or Parquet."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.errors import InputError
from analysis.files import write_atomic_with

FORMATS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}
#: Every CSV float read back as the double written: pandas before 3 parses one ulp off unless
#: asked for round_trip; pandas 3 parses exactly and deprecates the option.
_EXACT_FLOATS = {"float_precision": "round_trip"} if int(pd.__version__.split(".")[0]) < 3 else {}


def intensity_columns(n: int = 6) -> list[str]:
    """Column names of L[i, j] in row-major order: l_s{i}_e{j}, i = RX sensor, j = TX emitter."""
    return [f"l_s{i}_e{j}" for i in range(n) for j in range(n)]


def table_format(path: str | Path) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise InputError(f"{path}: unknown table format {suffix or '(none)'!r}; use .csv or .parquet")
    return FORMATS[suffix]


def _check_last_csv_line(p: Path, columns: int, rows: int) -> None:
    """A CSV cut short (a crash, a partial copy) ends in a row with too few fields, which
    pandas fills with NaN silently: refuse it, naming the line. A cut inside the last field
    leaves every field there; what shows it is the missing line end (every CSV writer ends
    its rows with one): refuse a last row without it, unless it ends in a closed quote."""
    if rows == 0:
        return
    with open(p, "rb") as fh:
        fh.seek(0, os.SEEK_END)
        fh.seek(max(0, fh.tell() - 65536))
        raw = fh.read()
        tail = raw.decode("utf-8", "replace").rstrip("\r\n").rsplit("\n", 1)[-1]
    if not raw.endswith((b"\n", b"\r")) and not raw.endswith(b'"'):
        raise InputError(f"{p}: the last line has no line end, so its last field may be cut "
                         "(a truncated file? if it is complete, end it with a newline)")
    fields = next(csv.reader([tail]), [])
    if len(fields) < columns:
        raise InputError(f"{p}: the last line has {len(fields)} of {columns} fields "
                         "(a truncated file?)")


def _check_csv_header(p: Path) -> None:
    """pandas renames a repeated column name (``a``, ``a.1``): refuse it, naming the column."""
    with open(p, newline="", encoding="utf-8", errors="replace") as fh:
        names = next(csv.reader(fh), [])
    seen = set()
    for name in names:
        if name in seen:
            raise InputError(f"{p}: column {name!r} appears more than once in the header")
        seen.add(name)


def _check_duplicate_columns(p: Path, df: pd.DataFrame) -> None:
    dup = df.columns[df.columns.duplicated()]
    if len(dup):
        raise InputError(f"{p}: column {dup[0]!r} appears more than once")


def read_table(path: str | Path) -> pd.DataFrame:
    """Read a CSV or Parquet file; a missing, truncated or foreign file is an InputError."""
    p = Path(path)
    fmt = table_format(p)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    try:
        if fmt == "parquet":
            df = pd.read_parquet(p, page_checksum_verification=True)
            _check_duplicate_columns(p, df)
            return df
        df = pd.read_csv(p, **_EXACT_FLOATS)
        _check_csv_header(p)
        _check_last_csv_line(p, len(df.columns), len(df))
        return df
    except InputError:
        raise
    except (OSError, ValueError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"{p}: cannot read as {fmt}: {first}") from None
    except Exception as exc:  # pyarrow raises its own types for foreign or truncated files
        if type(exc).__module__.startswith("pyarrow"):
            raise InputError(f"{p}: cannot read as {fmt}: {str(exc).splitlines()[0]}") from None
        raise


def matrices_from_frame(df: pd.DataFrame, n: int = 6) -> np.ndarray:
    """The brightness matrices (rows, n, n) from the l_s{i}_e{j} columns; clear errors."""
    cols = intensity_columns(n)
    missing = [c for c in cols if c not in df.columns]
    if missing:
        more = f" (and {len(missing) - 3} more)" if len(missing) > 3 else ""
        raise InputError(f"missing intensity column(s) {', '.join(missing[:3])}{more}")
    block = df[cols]
    # a table of no rows (a header alone) has untyped columns: nothing in them is text
    bad = [c for c in cols if len(block) and not pd.api.types.is_numeric_dtype(block[c])]
    if bad:
        col = bad[0]
        values = pd.to_numeric(block[col], errors="coerce")
        text = np.flatnonzero(values.isna() & block[col].notna())
        row = int(text[0]) if len(text) else 0      # else numbers stored as text: row 0 shows it
        raise InputError(f"column {col} is not numeric (row {row}: {block[col].iloc[row]!r})")
    return block.to_numpy(dtype=float).reshape(len(df), n, n)


def frame_from_matrices(L: np.ndarray) -> pd.DataFrame:
    """A DataFrame with the l_s{i}_e{j} columns from matrices (rows, n, n)."""
    L = np.asarray(L)
    n = L.shape[-1]
    return pd.DataFrame(L.reshape(len(L), n * n), columns=intensity_columns(n))


def write_table(df: pd.DataFrame, path: str | Path) -> None:
    """Write CSV or Parquet atomically (``analysis.files``: fsynced, renamed, mode 0644)."""
    p = Path(path)
    fmt = table_format(p)
    p.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "parquet":
        write_atomic_with(p, lambda tmp: df.to_parquet(tmp, index=False))
    else:
        write_atomic_with(p, lambda tmp: df.to_csv(tmp, index=False))
