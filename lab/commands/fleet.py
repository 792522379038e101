"""`droplet-rig fleet calibrate|report`: every robot's own factors, a few minutes of rig each."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from analysis.durations import format_duration
from analysis.errors import InputError
from lab.progress import Progress
from rig.recovery import EngineError
from rig.status import RunStatus

NAME = "fleet"
HELP = "calibrate every robot of a fleet against a calibrated reference pair; the fleet report"
DESCRIPTION = (
    "fleet calibrate: MODELS.json, a calibration of a reference pair (`calibrate --mount "
    "rx=A,tx=B`, which records the pair's ids), gives the fleet's shared shapes. For each robot "
    "of --robots it measures the few poses that identify its factors (as RX against the "
    "reference TX, then as TX against the reference RX), chosen by the designed calibration's "
    "Fisher-information design with the shapes held, within --budget-per-robot of rig time, and "
    "fits its 6 gains and 6 offsets of each role. The emulator swaps robots by itself; on a "
    "real rig the operator is asked to mount each robot (or --yes --mount-command CMD does it). "
    "Writes FLEETDIR/fleet.json (shapes, and robots: id -> factors with standard errors and "
    "rig_time_s). --resume continues a killed run; running again on robots already done "
    "refines them only. fleet report FLEETDIR: the spread of the factors, the outliers, and "
    "range/bearing/heading errors with the fleet's, shared and (--world) the truth's factors "
    "(FLEETDIR/report/)."
)
EXAMPLES = """\
examples:
  droplet-rig calibrate --emulate --world fleet.toml --mount rx=1,tx=2 --out ref
  droplet-rig fleet calibrate --emulate --world fleet.toml --models ref/models.json \\
      --robots 3,4,5,6 --out fleet
  droplet-rig fleet calibrate --gantry /dev/ttyACM0 --droplet /dev/ttyUSB0 \\
      --models ref/models.json --robots 17,18 --out fleet
  droplet-rig fleet calibrate --resume --emulate --world fleet.toml --models ref/models.json \\
      --robots 3,4,5,6 --out fleet
  droplet-rig fleet report fleet --world fleet.toml
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("verb", choices=("calibrate", "report"), help="what to do")
    p.add_argument("fleetdir", nargs="?", metavar="FLEETDIR", help="report: the fleet directory")
    p.add_argument("--emulate", action="store_true", help="start the embedded emulator on ptys")
    p.add_argument("--world", metavar="FILE", help="world profile for --emulate (report: the "
                                                   "truth to compare with and to sample pairs in)")
    p.add_argument("--seed", type=int, metavar="S", help="seed (the emulator's random generator)")
    p.add_argument("--gantry", metavar="PORT", help="gantry port")
    p.add_argument("--droplet", metavar="PORT", help="RX Droplet port")
    p.add_argument("--models", metavar="MODELS.json", help="the reference pair's calibration")
    p.add_argument("--reference", metavar="rx=A,tx=B",
                   help="the reference pair's robot ids, if MODELS.json does not record them")
    p.add_argument("--robots", metavar="ID,ID,...", help="the robots to calibrate")
    p.add_argument("--out", metavar="FLEETDIR", help="output directory")
    p.add_argument("--budget-per-robot", default="5m", metavar="DURATION",
                   help="rig time a robot (both roles, the swaps excluded; default 5m)")
    p.add_argument("--resume", action="store_true", help="continue a killed fleet calibrate")
    p.add_argument("--yes", action="store_true",
                   help="do not prompt for swaps (a real rig then needs --mount-command)")
    p.add_argument("--mount-command", metavar="CMD",
                   help="a command that mounts robots {rx} and {tx} (e.g. 'robot-arm {rx} {tx}')")


def parse_robots(text: str | None) -> list[int]:
    if not text:
        raise InputError("--robots: give the robots to calibrate, e.g. --robots 3,4,5")
    out = []
    for part in text.split(","):
        part = part.strip()
        if not re.fullmatch(r"\d{1,5}|0[xX][0-9a-fA-F]{1,4}", part):
            raise InputError(f"--robots: {part!r} is not a robot id (0..65535)")
        v = int(part, 16) if part.lower().startswith("0x") else int(part)
        if v > 0xFFFF:
            raise InputError(f"--robots: {part} is not a robot id (0..65535)")
        if v in out:
            raise InputError(f"--robots: robot {v} is listed twice")
        out.append(v)
    return out


def run(args: argparse.Namespace) -> int:
    if args.verb == "report":
        return _report(args)
    from lab import fleet as lf
    from analysis.durations import parse_duration
    from lab.rigs import check_rig_options
    if not args.out:
        raise InputError("give --out FLEETDIR")
    if not args.models:
        raise InputError("give --models MODELS.json (a calibration of the reference pair)")
    if not Path(args.models).is_file():
        raise InputError(f"{args.models}: no such models file")
    robots = parse_robots(args.robots)
    budget = parse_duration(args.budget_per_robot, "--budget-per-robot")
    check_rig_options(emulate=args.emulate, gantry=args.gantry, droplet=args.droplet,
                      world=args.world, seed=args.seed)
    ref = None
    if args.reference:
        from firmware_sim.mount import parse_mount
        try:
            ref = parse_mount(args.reference)
        except ValueError as exc:
            raise InputError(str(exc).replace("--mount", "--reference")) from None
    opts = lf.Options(out=Path(args.out), models=Path(args.models), robots=robots,
                      budget_per_robot_s=budget, resume=args.resume, yes=args.yes,
                      world=args.world, seed=args.seed, gantry=args.gantry, droplet=args.droplet,
                      mount_command=args.mount_command, reference=ref)

    log = Progress.for_args(args).line

    try:
        doc = lf.fleet_calibrate(opts, log=log)
    except EngineError as exc:
        exc.resume = f"the data so far is saved in {args.out}; continue with --resume"
        raise
    if doc.get("status") not in (None, RunStatus.COMPLETE):
        print(f"droplet-rig: fleet calibrate {doc.get('status')}; continue with --resume")
        return 3
    for rid, f in doc["robots"].items():
        print(f"robot {rid}: rig time {format_duration(f['rig_time_s'] or 0.0)}")
    print(f"fleet: {Path(args.out) / lf.FLEET} ({len(doc['robots'])} robots)")
    return 0


def _report(args) -> int:
    from lab.fleet_report import write_report
    if not args.fleetdir:
        raise InputError("fleet report: give FLEETDIR")
    if args.world is not None and not Path(args.world).is_file():
        raise InputError(f"{args.world}: no such world file")
    paths = write_report(Path(args.fleetdir), world=args.world, seed=args.seed or 0)
    for p in paths:
        print(p)
    return 0
