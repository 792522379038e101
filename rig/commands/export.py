"""`droplet-rig export RUNDIR --csv FILE`: a run's rows as CSV."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from analysis.errors import InputError
from rig.runstore import INTENSITY_COLUMNS, load_run

NAME = "export"
HELP = "export a run directory's rows to CSV"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("rundir", metavar="RUNDIR", help="run directory")
    p.add_argument("--csv", required=True, metavar="FILE", help="CSV file to write")
    p.add_argument("--force", action="store_true", help="overwrite an existing FILE")


def run(args: argparse.Namespace) -> int:
    dest = Path(args.csv)
    if dest.exists() and not args.force:
        raise InputError(f"{dest}: already exists (use --force to overwrite)")
    if not dest.parent.is_dir():
        raise InputError(f"{dest.parent}: no such directory")
    df = load_run(args.rundir)
    # whole counts in the file, an empty cell for a failed row's null entry (not "12.0")
    df = df.astype({c: "UInt8" for c in INTENSITY_COLUMNS if c in df.columns})
    tmp = dest.with_name(f".{dest.name}.tmp-{os.getpid()}")
    try:
        df.to_csv(tmp, index=False)
        os.replace(tmp, dest)
    finally:
        if tmp.exists():
            tmp.unlink()
    print(f"{dest}: {len(df)} rows")
    return 0
