"""`droplet-rig export RUNDIR --csv FILE`: a run's rows as CSV."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from analysis.errors import InputError
from analysis.files import check_output_file
from rig.runstore import load_run

NAME = "export"
HELP = "export a run directory's rows to CSV"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("rundir", metavar="RUNDIR", help="run directory")
    p.add_argument("--csv", required=True, metavar="FILE", help="CSV file to write")
    p.add_argument("--force", action="store_true", help="overwrite an existing FILE")


def run(args: argparse.Namespace) -> int:
    dest = check_output_file(args.csv, force=args.force)
    df = load_run(args.rundir)
    tmp = dest.with_name(f".{dest.name}.tmp-{os.getpid()}")
    try:
        df.to_csv(tmp, index=False)
        os.replace(tmp, dest)
    except OSError as exc:
        raise InputError(f"{dest}: cannot write: {exc.strerror or exc}") from None
    finally:
        if tmp.exists():
            tmp.unlink()
    print(f"{dest}: {len(df)} rows")
    return 0
