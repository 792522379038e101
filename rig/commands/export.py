"""`droplet-rig export RUNDIR --csv FILE`: a run's rows as CSV."""

from __future__ import annotations

import argparse
from pathlib import Path

from analysis.errors import InputError
from analysis.files import write_atomic_with
from rig.runstore import load_run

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
    try:
        write_atomic_with(dest, lambda tmp: df.to_csv(tmp, index=False), exclusive=not args.force)
    except FileExistsError:
        raise InputError(f"{dest}: already exists (use --force to overwrite)") from None
    print(f"{dest}: {len(df)} rows")
    return 0
