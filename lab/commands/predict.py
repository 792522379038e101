"""`droplet-rig predict`: what the robot should read at each pose of a table, under models."""

from __future__ import annotations

import sys
from pathlib import Path

from analysis.errors import InputError
from analysis.files import check_output_file
from analysis.fleet import models_and_fleet
from analysis.table import read_table, table_format, write_table
from lab.argtypes import add_fleet_option
from lab.progress import Progress

NAME = "predict"
HELP = "the noise-free brightness matrix (and the expected reading) at each pose of a table"
DESCRIPTION = (
    "Read a table (CSV or Parquet) with the columns range_cm, theta_deg and phi_deg (and "
    "optionally power, the emitter power byte; 255 without it) and write it back with the "
    "noise-free entries l_s{i}_e{j} of eq. 4 under the models (i = RX sensor, j = TX emitter, "
    "counts): per-unit gains and sensor and emitter offsets included, no ambient, no noise, "
    "no ADC ceiling. With --fleet, each row under its own robots' factors (its rx_robot's "
    "sensors, its tx_robot's emitters; a robot the fleet lacks gets the fleet's median, "
    "flagged in fleet_flag). "
    "With --reading, also the expected reported entry under the models' observation model, "
    "m_s{i}_e{j} (the firmware statistic's mean, ambient and clipping included). Works with "
    "every model kind (the paper's families, the stand-ins, the flexible curves). Other "
    "columns pass through."
)

EXAMPLES = """\
examples:
  droplet-rig predict --models models.json poses.csv -o expected.csv
  droplet-rig predict --models models.json poses.parquet --reading -o expected.parquet
  droplet-rig predict --fleet fleet/fleet.json pairs.csv -o expected.csv   (rx_robot, tx_robot columns)
defaults: the published models; power 255 where the table has no power column; CSV on stdout.
"""


def add_arguments(p) -> None:
    p.add_argument("poses", metavar="POSES",
                   help="CSV or Parquet file with range_cm, theta_deg, phi_deg (and power)")
    p.add_argument("-o", "--output", metavar="OUT",
                   help="output file (.csv or .parquet; refused if it exists, unless --force); "
                        "default: CSV on stdout")
    p.add_argument("--models", metavar="M",
                   help="models.json from `droplet-rig fit` (default: the published constants)")
    add_fleet_option(p)
    p.add_argument("--reading", action="store_true",
                   help="also the expected reading under the models' observation model "
                        "(m_s{i}_e{j})")
    p.add_argument("--force", action="store_true", help="overwrite an existing OUT")


def run(args) -> int:
    from analysis.predict import predict_table

    if args.output is not None:
        table_format(args.output)
        if Path(args.output).resolve() == Path(args.poses).resolve():
            raise InputError("the output file must not be the input file")
        check_output_file(args.output, force=args.force)
    models, fleet = models_and_fleet(args.models, args.fleet)
    out = predict_table(models, read_table(args.poses), reading=args.reading, fleet=fleet)
    if args.output is None:
        out.to_csv(sys.stdout, index=False)
        return 0
    try:
        write_table(out, args.output)
    except OSError as exc:
        raise InputError(f"{args.output}: cannot write: {exc.strerror or exc}") from None
    Progress.for_args(args).line(f"wrote {len(out)} rows to {args.output}")
    return 0
