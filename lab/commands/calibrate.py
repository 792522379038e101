"""`droplet-rig calibrate`: a designed, adaptive calibration of a pair within a rig-time budget."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from analysis.durations import format_duration, parse_duration
from analysis.errors import InputError
from lab import stopping
from lab.outputs import check_writable, refuse_inside_output
from lab.progress import Progress
from rig.recovery import EngineError
from rig.status import RunStatus

NAME = "calibrate"
HELP = "calibrate a pair in the least rig time: a sequential optimal design, measured and refitted"
DESCRIPTION = (
    "Calibrate S, E, A (per power), the per-unit gains and offsets and the observation model with "
    "a sequential optimal design: a coarse space-filling first round, then rounds chosen from the "
    "Fisher information of the candidate poses under the current fit (I-optimal for the curves' "
    "predictions, per second of rig time: matrices and gantry moves), each measured into "
    "DIR/runs/round-NN and refitted. Stops at --budget (rig time; default: a tenth of the "
    "paper's calibration plans) or when the predicted precision reaches --target. Writes "
    "DIR/models.json (as `droplet-rig fit`), DIR/design.json (each round's decisions, written "
    "before it is measured), DIR/summary.json and DIR/design.html. --resume continues a killed "
    "calibrate with the same decisions; --dry-run says what a budget buys under the published "
    "models."
)


EXAMPLES = """\
examples:
  droplet-rig calibrate --emulate --out cal --budget 45m       a pair in 45 minutes of rig time
  droplet-rig calibrate --gantry /dev/ttyACM0 --droplet /dev/ttyUSB0 --out pair-7 --target 0.25%
  droplet-rig calibrate --emulate --out cal --budget 2h --dry-run    what 2 hours buy
  droplet-rig calibrate --resume --emulate --out cal                  continue a killed calibrate
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--emulate", action="store_true", help="start the embedded emulator on ptys")
    p.add_argument("--world", metavar="FILE", help="world profile for --emulate")
    p.add_argument("--seed", type=int, metavar="S", help="seed (the emulator's random generator)")
    p.add_argument("--gantry", metavar="PORT", help="gantry port (device path or pyserial URL)")
    p.add_argument("--droplet", metavar="PORT", help="RX Droplet port (device path or URL)")
    p.add_argument("--out", metavar="DIR", help="output directory (new, or the one to --resume)")
    p.add_argument("--budget", metavar="DURATION",
                   help="rig time to spend: 45m, 2h, 1h30m, 5400s (default: a tenth of the "
                        "paper's calibration plans)")
    p.add_argument("--target", metavar="PRECISION",
                   help="stop when the predicted precision (largest relative standard error of "
                        "S, E, A) reaches this, e.g. 0.25%% (of the peak)")
    p.add_argument("--observation", choices=("auto", "gaussian", "firmware"), default=None,
                   help="observation model of the fits (default auto, as `droplet-rig fit`)")
    p.add_argument("--mount", metavar="rx=ID,tx=ID",
                   help="--emulate: the world's [[robot]] ids on the rig; recorded in models.json "
                        "(the reference pair of `fleet calibrate`)")
    p.add_argument("--resume", action="store_true", help="continue the calibrate in --out")
    p.add_argument("--dry-run", action="store_true",
                   help="what the budget buys (predicted standard errors, rig time); moves nothing")


def _pct(x) -> str:
    return "-" if x is None else f"{100 * float(x):.3f} %"


def run(args: argparse.Namespace) -> int:
    from lab import calibrate as dp
    from lab.calibrate_dry import dry_run_budget
    from lab.rigs import check_rig_options
    from rig.config import RigConfig
    from rig.kinematics import Kinematics

    budget = parse_duration(args.budget) if args.budget is not None else None
    target = dp.parse_precision(args.target) if args.target is not None else None
    cfg = RigConfig()
    kin = Kinematics(cfg.mount, cfg.gantry.settings)
    if args.dry_run:
        paper = dp.paper_protocol_s(kin)
        b = budget if budget is not None else paper / 10.0
        res = dry_run_budget(budget_s=b, target=target, kin=kin)
        print(f"budget: {format_duration(b)} (the paper's calibration plans: {format_duration(paper)})")
        for r in res["rounds"]:
            pr = r["predicted"]
            print(f"round {r['round']}: {r['positions']} positions, about "
                  f"{format_duration(r['predicted_rig_s'])}; predicted precision {_pct(pr['precision'])} "
                  "(" + ", ".join(f"{k} {_pct(v)}" for k, v in pr["curves"].items()) + ")")
        pr = res["predicted"]
        print(f"rig time: {format_duration(res['rig_time_s'])}")
        print(f"predicted precision: {_pct(pr['precision'])} of the peak; noise sigma stderr "
              f"{pr['noise_sigma']['stderr']:.4f} counts (under the published models)")
        return 0
    if not args.out:
        raise InputError("give --out DIR")
    check_rig_options(emulate=args.emulate, gantry=args.gantry, droplet=args.droplet,
                      world=args.world, seed=args.seed)
    if args.world is not None:       # a bad world: one line, before anything is written
        from lab.reproduce import emulated_world
        if not Path(args.world).is_file():
            raise InputError(f"{args.world}: no such world file")
        emulated_world(args.world)
    if not args.resume:
        refuse_inside_output(args.out)    # a new calibration inside another's directory
    check_writable(args.out)
    mount = None
    if args.mount:
        from firmware_sim.mount import parse_mount
        if not args.emulate:
            raise InputError("--mount chooses the emulated rig's robots: give --emulate")
        try:
            mount = parse_mount(args.mount)
        except ValueError as exc:
            raise InputError(str(exc)) from None
    opts = dp.Options(out=Path(args.out), budget_s=budget, target=target, world=args.world,
                      seed=args.seed, gantry=args.gantry, droplet=args.droplet,
                      resume=args.resume, observation=args.observation, mount=mount)

    progress = Progress.for_args(args)
    try:
        summary = dp.calibrate(opts, log=progress.line, progress=progress)
    except EngineError as exc:
        if dp.measured_rows(Path(args.out)):
            exc.resume = f"the data so far is saved in {args.out}; continue with --resume"
        else:
            exc.resume = f"nothing was measured; continue with --resume --out {args.out}"
        raise
    if summary.get("status") != RunStatus.COMPLETE:
        print(f"droplet-rig: calibrate {summary.get('status')}; continue with --resume")
        return stopping.exit_code() if summary.get("status") == RunStatus.INTERRUPTED else 1
    print(f"{args.out}: {summary['rounds']} rounds, rig time {format_duration(summary['rig_time_s'])} "
          f"(stopped: {summary['stopped']}); precision {_pct(summary['precision'])} of the peak")
    print(f"models: {Path(args.out) / dp.MODELS}")
    if summary.get("warning"):
        print(f"droplet-rig: warning: {summary['warning']}", file=sys.stderr)
    return 0
