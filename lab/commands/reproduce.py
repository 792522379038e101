"""`droplet-rig reproduce`: every sweep of the paper, the fit, the evaluation and the report."""

from __future__ import annotations

import argparse
from pathlib import Path

from analysis.errors import InputError
from rig.status import RunStatus

NAME = "reproduce"
HELP = "run the paper's sweeps, fit the models, evaluate the estimators, write the report"
DESCRIPTION = (
    "Reproduce the paper end to end: the calibration sweeps (sensor, emitter, amplitude, "
    "amplitude-low) and the validation sweeps (range, bearing, heading) at the paper's counts "
    "on the embedded emulator (or on real ports with --gantry/--droplet), the fit of the "
    "sensor, emitter, amplitude and noise models, every estimator against the rig's ground "
    "truth, and a self-contained HTML report. Writes DIR/models.json, DIR/report/index.html, "
    "DIR/summary.json and DIR/runs/<plan>/. A DIR holding an incomplete reproduce with the "
    "same options is continued; any other non-empty DIR needs --force, which removes only "
    "this command's own outputs (those DIR/reproduce.json records, each checked unchanged "
    "since it was written) and refuses, deleting nothing, if any other file is where an "
    "output goes. --quick scales the sweeps down for tests and demos."
)


EXAMPLES = """\
examples:
  droplet-rig reproduce                       the paper on the embedded emulator (reproduce-out/)
  droplet-rig reproduce --quick --out q       a smaller run of every sweep, the same report
  droplet-rig reproduce --quick --out q --resume   continue it after a stop
  droplet-rig reproduce --gantry /dev/ttyACM0 --droplet /dev/ttyUSB0 --out lab-pair-3
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--world", metavar="FILE", help="world profile for the emulator (TOML)")
    p.add_argument("--out", metavar="DIR", default="reproduce-out",
                   help="output directory (default: reproduce-out)")
    p.add_argument("--quick", action="store_true",
                   help="scaled-down sweeps (minutes, not hours); the report says so")
    p.add_argument("--seed", type=int, metavar="S", help="seed (the emulator's random generator)")
    p.add_argument("--gantry", metavar="PORT", help="real gantry port (with --droplet)")
    p.add_argument("--droplet", metavar="PORT", help="real RX Droplet port (with --gantry)")
    p.add_argument("--calibration", choices=("paper", "designed"), default="paper",
                   help="the calibration step: the paper's plans (default) or the designed "
                        "calibration of `droplet-rig calibrate` (a tenth of their rig time) into "
                        "DIR/calibration")
    p.add_argument("--resume", action="store_true",
                   help="continue the reproduce in DIR (refused when DIR holds none); running "
                        "the same command again without it continues too")
    p.add_argument("--force", action="store_true",
                   help="replace the outputs an earlier reproduce wrote in DIR (only those)")


def run(args: argparse.Namespace) -> int:
    from lab import stopping
    from lab.outputs import check_writable, refuse_inside_output
    from lab.progress import Progress
    from lab.reproduce import Options, reproduce

    if args.resume and not (Path(args.out) / "reproduce.json").is_file():
        raise InputError(f"{args.out}: no reproduce to resume (no reproduce.json)")
    if args.resume and args.force:
        raise InputError("--resume continues DIR; --force replaces it: give one")
    refuse_inside_output(args.out)
    check_writable(args.out)
    opts = Options(out=Path(args.out), world=args.world, quick=args.quick, seed=args.seed,
                   gantry=args.gantry, droplet=args.droplet, force=args.force,
                   calibration=args.calibration)
    res = reproduce(opts, reporter=Progress.for_args(args))
    if res.status != RunStatus.COMPLETE:
        print(f"droplet-rig: reproduce {res.status}: {res.message}", flush=True)
        return stopping.exit_code() if res.status == RunStatus.INTERRUPTED else 1
    print(f"report: {res.report}")
    print(f"summary: {res.summary}")
    print(f"models: {res.models}")
    return 0
