"""`droplet-rig estimate`: range, bearing and heading for every row of a table of matrices."""

from __future__ import annotations

import errno
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.crlb import bound
from analysis.errors import InputError
from analysis.estimators import ESTIMATORS, FLAG_NAMES, Flag
from analysis.estimators.common import REPORTABLE_MAX, above_ceiling
from analysis.files import check_output_file
from analysis.fleet import models_and_fleet
from analysis.table import (intensity_columns, matrices_from_frame, read_table, table_format,
                            write_table)
from lab.argtypes import add_fleet_option
from lab.progress import Progress

NAME = "estimate"
HELP = "estimate range, bearing and heading from brightness matrices (CSV, Parquet or a run)"
DESCRIPTION = (
    "Read a table whose 36 columns l_s{i}_e{j} hold brightness matrices (i = RX sensor, "
    "j = TX emitter, 0-based), estimate range, bearing and heading for every row, and write "
    "the table back with est_range_cm, est_bearing_deg, est_heading_deg and est_flag "
    "(and err_range_cm, err_bearing_deg, err_heading_deg, estimate minus truth with the "
    "angles wrapped to (-180, 180], when it carries range_cm, theta_deg, phi_deg) "
    "(ok, not_finite, negative, no_signal, saturated, out_of_model, no_convergence, "
    "out_of_range: an entry above the models' adc_ceiling, or above 255 when they give none, "
    "which no reading can report). Other "
    "columns pass through unchanged. A 'power' column, when present, gives each row's "
    "emitter power byte. --method ml is the maximum-likelihood estimate under the models "
    "and their noise model; --crlb adds the Cramer-Rao bound at the estimated pose "
    "(crlb_range_cm, crlb_bearing_deg, crlb_heading_deg). --method firmware-2013 is what the "
    "2013 firmware computes: with the published constants its own functions, with --models "
    "the functions `droplet-rig firmware-models` writes for them (per-unit factors left out)."
)


EXAMPLES = """\
examples:
  droplet-rig estimate table.parquet -o est.csv
  droplet-rig estimate r1 --method ml --models models.json --crlb -o r1-ml.parquet
  droplet-rig estimate r1 --method firmware-2013 --models models.json -o r1-robot.csv
defaults: --method paper, the published models, power 255 when there is no power column.
"""


def add_arguments(p) -> None:
    p.add_argument("input", metavar="INPUT",
                   help="CSV or Parquet file with the l_s{i}_e{j} columns, a run directory, or a "
                   "directory of Parquet files (a partitioned dataset: -o DIR)")
    p.add_argument("-o", "--output", metavar="OUTPUT",
                   help="output file (.csv or .parquet; refused if it exists, unless --force); "
                   "default: CSV on stdout")
    p.add_argument("--force", action="store_true", help="overwrite an existing OUTPUT")
    p.add_argument("--method", default="paper", metavar="METHOD",
                   help=f"estimator: {', '.join(sorted(ESTIMATORS))} (default: paper)")
    p.add_argument("--models", metavar="FILE",
                   help="models.json from `droplet-rig fit` (default: the published constants)")
    p.add_argument("--power", type=int, default=255,
                   help="emitter power byte when the table has no 'power' column (default 255)")
    p.add_argument("--adc-ceiling", type=float, metavar="COUNTS",
                   help="entries above it are flagged out_of_range (default: the models' "
                   "adc_ceiling, else 255, the largest entry a Droplet result line carries)")
    add_fleet_option(p)
    p.add_argument("--crlb", action="store_true",
                   help="add the Cramer-Rao bound on the standard deviations at the estimated "
                   "pose: crlb_range_cm, crlb_bearing_deg, crlb_heading_deg")
    from lab import datasets            # a directory of Parquet files, --dask: lab/datasets.py
    datasets.add_arguments(p)


def _read_input(path: str):
    """A table file, or a run directory's rows (``rig.load_run``; failed rows estimate as nan)
    with its start.json's robot ids as ``rx_robot`` / ``tx_robot``."""
    if Path(path).is_dir():
        from rig.runstore import load_run, read_start
        df = load_run(path)
        start = read_start(path)
        for key in ("rx_robot", "tx_robot"):    # the robots on the rig, for --fleet
            if key not in df.columns and start.get(key) is not None:
                df[key] = int(start[key])
        return df
    return read_table(path)


#: Rows estimated at a time: the estimators' and the bound's work arrays (n^2 x 3 Jacobians
#: and the like) are held for one block, so the peak memory beyond the table and its output
#: columns does not grow with the row count.
BLOCK_ROWS = 32768


def _numeric(df, n: int) -> bool:
    cols = [c for c in intensity_columns(n) if c in df.columns]
    return len(cols) == n * n and all(pd.api.types.is_numeric_dtype(df[c]) for c in cols)


def _estimate_blocks(df, models, power, method: str, options: dict, top: float,
                     crlb: bool) -> dict:
    """The output columns, estimated ``BLOCK_ROWS`` rows at a time."""
    n = models.platform.n
    rows = len(df)
    names = ["est_range_cm", "est_bearing_deg", "est_heading_deg"]
    if crlb:
        names += ["crlb_range_cm", "crlb_bearing_deg", "crlb_heading_deg"]
    cols = {name: np.full(rows, np.nan) for name in names}
    flags = np.zeros(rows, dtype=np.int64)
    for a in range(0, rows, BLOCK_ROWS):
        b = min(rows, a + BLOCK_ROWS)
        L = matrices_from_frame(df.iloc[a:b], n)
        pw = power if np.ndim(power) == 0 else power[a:b]
        est = ESTIMATORS[method](L, models, power=pw, **options)
        over = above_ceiling(L.reshape(len(L), n * n), top) & ~np.isin(
            est.flag, (Flag.NOT_FINITE, Flag.NEGATIVE))
        if over.any():
            est.flag[over] = Flag.OUT_OF_RANGE
            for v in (est.range_cm, est.bearing, est.heading):
                v[over] = np.nan
        cols["est_range_cm"][a:b] = est.range_cm
        cols["est_bearing_deg"][a:b] = np.rad2deg(est.bearing)
        cols["est_heading_deg"][a:b] = np.rad2deg(est.heading)
        flags[a:b] = est.flag
        if crlb:
            ok = np.isfinite(est.range_cm)
            bd = bound(models, np.where(ok, est.range_cm, 10.0), np.where(ok, est.bearing, 0.0),
                       np.where(ok, est.heading, 0.0), pw)
            cols["crlb_range_cm"][a:b] = np.where(ok, bd.range_cm, np.nan)
            cols["crlb_bearing_deg"][a:b] = np.where(ok, np.rad2deg(bd.bearing), np.nan)
            cols["crlb_heading_deg"][a:b] = np.where(ok, np.rad2deg(bd.heading), np.nan)
    out = {name: cols[name] for name in names[:3]}
    out["est_flag"] = [FLAG_NAMES[int(f)] for f in flags]
    out.update({name: cols[name] for name in names[3:]})
    return out


#: Truth columns an input may carry (a run directory's rig pose), and the error each gives.
TRUTH_ERRORS = (("range_cm", "est_range_cm", "err_range_cm", False),
                ("theta_deg", "est_bearing_deg", "err_bearing_deg", True),
                ("phi_deg", "est_heading_deg", "err_heading_deg", True))


def _add_errors(out) -> None:
    """err_* = estimate - truth for each truth column the table carries; the angle errors
    wrapped to (-180, 180]."""
    from analysis.platform import wrap_angle
    for truth, est, err, angle in TRUTH_ERRORS:
        if truth not in out.columns:
            continue
        t = out[truth].to_numpy(dtype=float, na_value=np.nan)
        d = out[est].to_numpy(dtype=float) - t
        out[err] = wrap_angle(d, half_turn=180.0) if angle else d


def _estimate_fleet(df, fleet, models, power, method: str, options: dict, top: float,
                    crlb: bool):
    """The output table with each row's own robots' factors (``--fleet``): RX's sensor and TX's
    emitter factors per row (``analysis.fleet``), the fleet's median for an unknown robot
    (flagged in ``fleet_flag``)."""
    from analysis.fleet import FLEET_FLAG_NAMES, fleet_bound, fleet_estimate
    L = matrices_from_frame(df, models.platform.n)
    est, fleet_flag = fleet_estimate(fleet, df, L, power, ESTIMATORS[method], **options)
    over = above_ceiling(L.reshape(len(L), L.shape[-1] ** 2), top) & ~np.isin(
        est.flag, (Flag.NOT_FINITE, Flag.NEGATIVE))
    if over.any():
        est.flag[over] = Flag.OUT_OF_RANGE
        for a in (est.range_cm, est.bearing, est.heading):
            a[over] = np.nan
    out = df.copy()
    out["est_range_cm"] = est.range_cm
    out["est_bearing_deg"] = np.rad2deg(est.bearing)
    out["est_heading_deg"] = np.rad2deg(est.heading)
    out["est_flag"] = [FLAG_NAMES[int(f)] for f in est.flag]
    if crlb:
        ok = np.isfinite(est.range_cm)
        pose = (np.where(ok, est.range_cm, 10.0), np.where(ok, est.bearing, 0.0),
                np.where(ok, est.heading, 0.0))
        b = fleet_bound(fleet, df, *pose, power)
        out["crlb_range_cm"] = np.where(ok, b.range_cm, np.nan)
        out["crlb_bearing_deg"] = np.where(ok, np.rad2deg(b.bearing), np.nan)
        out["crlb_heading_deg"] = np.where(ok, np.rad2deg(b.heading), np.nan)
    out["fleet_flag"] = [FLEET_FLAG_NAMES[int(f)] for f in fleet_flag]
    return out


def run(args) -> int:
    from lab.datasets import estimate_dataset, is_dataset
    if getattr(args, "dask", False) or is_dataset(args.input):
        return estimate_dataset(args, run)
    if args.adc_ceiling is not None and not args.adc_ceiling > 0:
        raise InputError(f"--adc-ceiling must be > 0, got {args.adc_ceiling:g}")
    if args.method not in ESTIMATORS:
        raise InputError(f"unknown method {args.method!r}; choose from {', '.join(sorted(ESTIMATORS))}")
    if args.output is not None:
        table_format(args.output)
        if Path(args.output).resolve() == Path(args.input).resolve():
            raise InputError("the output file must not be the input file")
        check_output_file(args.output, force=args.force)
    models, fleet = models_and_fleet(args.models, args.fleet)
    df = _read_input(args.input)
    n = models.platform.n
    matrices_from_frame(df.iloc[:0] if _numeric(df, n) else df, n)   # the columns' errors
    if "power" in df.columns:
        power = df["power"].to_numpy()
        if len(power) and (not np.issubdtype(power.dtype, np.number)
                           or np.isnan(power.astype(float)).any()):
            raise InputError("column power must hold integer power bytes")
        power = power.astype(int)
    else:
        power = args.power
    unknown = sorted(set(np.unique(power).tolist()) - set(models.powers))
    if unknown:
        raise InputError(f"no amplitude model for power {unknown[0]} in the models "
                         f"(have {models.powers})")
    options = {}
    if args.method == "firmware-2013" and args.models is not None:
        # what `droplet-rig firmware-models` writes for these models, as the rebuilt robot runs it
        from analysis.estimators.firmware2013 import functions_for
        from calibration.firmware_export import LEFT_OUT_NOTE
        functions_for(models, "models")      # a model the robot cannot carry: one line, first
        options["functions"] = "models"
        Progress.for_args(args).line(
            f"note: firmware-2013 with {Path(args.models).name}: {LEFT_OUT_NOTE}")
    # a table holds reported counts: with no ceiling in the models, a result line's byte
    top = args.adc_ceiling if args.adc_ceiling is not None else (
        REPORTABLE_MAX if models.adc_ceiling is None else models.adc_ceiling)
    try:
        if fleet is None:
            out = df
            for name, values in _estimate_blocks(df, models, power, args.method, options, top,
                                                 args.crlb).items():
                out[name] = values
        else:
            out = _estimate_fleet(df, fleet, models, power, args.method, options, top, args.crlb)
    except MemoryError:
        raise OSError(errno.ENOMEM, f"not enough memory to estimate {len(df)} rows of "
                      f"{args.input} (free memory, or split the table)") from None
    _add_errors(out)
    if args.output is None:
        out.to_csv(sys.stdout, index=False)
    else:
        try:
            write_table(out, args.output)
        except OSError as exc:
            raise InputError(f"{args.output}: cannot write: {exc.strerror or exc}") from None
        counts = out["est_flag"].value_counts()
        ok = int(counts.get("ok", 0))
        Progress.for_args(args).line(
            f"wrote {len(out)} rows to {args.output} ({ok} ok, {len(out) - ok} flagged)")
    return 0
