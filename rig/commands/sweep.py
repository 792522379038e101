"""`droplet-rig sweep`: run a plan on the rig (real ports or the embedded emulator) into a run directory."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from analysis.durations import format_duration
from analysis.errors import InputError
from rig.config import RigConfig, load_config
from rig.engine import EngineError, PortLost, Progress, run_emulated, run_sweep
from rig.kinematics import Kinematics
from rig.plans import dry_run, make_plan, plan_from_params, plan_names
from rig.runstore import read_start, summarize

NAME = "sweep"
HELP = "run a sweep plan on the gantry and Droplets (or --emulate) into a run directory"
DESCRIPTION = (
    "Run a sweep plan: home the gantry, move to every point, take the point's matrices "
    "with retries, and write the rows to a run directory (start.json, parts/, stop.json). "
    "--dry-run checks the plan against the travel and estimates the real rig's time. "
    "Ctrl-C finishes the current point and stops cleanly; --resume RUNDIR continues. "
    f"Plans: {', '.join(plan_names())}."
)


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _scale(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {text!r}") from None
    if not 0 < v <= 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {v:g}")
    return v


def _resume_command(args: argparse.Namespace, out: Path) -> str:
    """The exact command that continues this run (same ports or --emulate, same --config)."""
    cmd = ["droplet-rig", "sweep", "--resume", str(out)]
    if args.emulate:
        cmd.append("--emulate")
    else:
        if args.gantry:
            cmd += ["--gantry", args.gantry]
        if args.droplet:
            cmd += ["--droplet", args.droplet]
    if args.config:
        cmd += ["--config", args.config]
    return shlex.join(cmd)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plan", choices=plan_names(), help="the sweep plan")
    p.add_argument("--gantry", metavar="PORT", help="gantry port (device path or pyserial URL)")
    p.add_argument("--droplet", metavar="PORT", help="RX Droplet port (device path or URL)")
    p.add_argument("--emulate", action="store_true", help="start the embedded emulator on ptys")
    p.add_argument("--world", metavar="FILE", help="world profile for --emulate")
    p.add_argument("--fault", action="append", default=None, metavar="DEVICE.KEY=VALUE",
                   help="inject a fault into --emulate, e.g. droplet.serial_corrupt=1e-3 "
                        "(repeatable; a [faults.<device>] key of the world, docs/world.md)")
    p.add_argument("--repeats", type=_positive_int, metavar="N", help="matrices a position")
    p.add_argument("--scale", type=_scale, metavar="F", help="shrink the plan to about F (0-1]")
    p.add_argument("--power", type=int, metavar="P", help="emitter power byte 0..255")
    p.add_argument("--seed", type=int, metavar="S", help="seed (recorded; seeds the emulator)")
    p.add_argument("--grid", metavar="FILE", help="grid TOML file for --plan grid")
    p.add_argument("--config", metavar="FILE", help="rig configuration TOML")
    p.add_argument("--dry-run", action="store_true", help="check and estimate, move nothing")
    p.add_argument("--resume", metavar="RUNDIR", help="continue a stopped or killed run")
    p.add_argument("--out", metavar="RUNDIR", help="new run directory (must not exist)")


class _Bar:
    """A tqdm bar on stderr (off when stderr is not a terminal)."""

    def __init__(self) -> None:
        from tqdm import tqdm
        self._tqdm = tqdm
        self.bar = None

    def __call__(self, p: Progress) -> None:
        if self.bar is None:
            self.bar = self._tqdm(total=p.measurements_total, unit="meas", file=sys.stderr,
                                  disable=not sys.stderr.isatty(), dynamic_ncols=True)
        self.bar.n = p.measurements_done
        self.bar.set_postfix_str(f"pos {p.positions_done}/{p.positions_total} "
                                 f"rig {format_duration(p.rig_time_s)}", refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config) if args.config else RigConfig()
    if args.resume:
        if args.out and Path(args.out) != Path(args.resume):
            raise InputError("--resume continues RUNDIR in place; leave out --out")
        for opt in ("repeats", "scale", "power", "grid"):
            if getattr(args, opt) is not None:
                raise InputError(f"--{opt} cannot change a resumed run (its plan is in start.json)")
        start = read_start(args.resume)
        stored = start.get("plan", {}).get("name")
        if args.plan and args.plan != stored:
            raise InputError(f"{args.resume} is a {stored!r} run, not {args.plan!r}")
        plan = plan_from_params(stored, start["plan"]["params"])
        out = Path(args.resume)
        if not args.dry_run and summarize(out)["state"] == "complete":
            print(f"{out}: already complete; nothing to resume")
            return 0
    else:
        if not args.plan:
            raise InputError("give --plan NAME (or --resume RUNDIR)")
        plan = make_plan(args.plan, repeats=args.repeats, scale=args.scale, power=args.power,
                         grid=args.grid)
        out = Path(args.out) if args.out else None

    if args.dry_run:
        report = dry_run(plan, Kinematics(config.mount, config.gantry.settings))
        print("\n".join(report.lines()))
        if report.violations:
            print(f"droplet-rig: error: plan {plan.name!r} has {len(report.violations)} point(s) "
                  "out of travel", file=sys.stderr)
            return 1
        return 0

    if out is None:
        raise InputError("give --out RUNDIR (a new directory) for the run")
    if not args.resume and out.exists():
        raise InputError(f"{out}: already exists (use --resume {out} to continue a run)")
    cfg = None if args.resume and not args.config else config
    bar = _Bar()
    try:
        if args.emulate:
            if args.gantry or args.droplet:
                raise InputError("--emulate starts its own ports; leave out --gantry/--droplet")
            world, seed = args.world, args.seed
            if args.resume:
                emu = read_start(args.resume).get("emulator") or {}
                world = world or emu.get("world")
                seed = seed if seed is not None else emu.get("seed")
            faults = args.fault
            if args.resume and faults is None:
                faults = emu.get("faults")
            if world and not Path(world).is_file():
                raise InputError(f"{world}: no such world file")
            result = run_emulated(plan, out, world=world, seed=seed, config=cfg,
                                  progress=bar, resume=bool(args.resume), faults=faults)
        else:
            if args.fault:
                raise InputError("--fault injects faults into the emulator: give --emulate")
            gport = args.gantry or config.ports.gantry
            dport = args.droplet or config.ports.droplet
            if not gport or not dport:
                raise InputError("give --gantry PORT and --droplet PORT (or --emulate)")
            result = run_sweep(plan, gport, dport, out, config=cfg, seed=args.seed,
                               progress=bar, resume=bool(args.resume))
    except EngineError as exc:
        bar.close()
        msg = " ".join(str(exc).split())
        if (out / "start.json").is_file():   # there is a run to resume: say exactly how
            saved = "the data so far is saved" if isinstance(exc, PortLost) else "data saved"
            msg += f"; {saved} in {out}; resume with: {_resume_command(args, out)}"
        print(f"droplet-rig: error: {msg}", file=sys.stderr)
        return 1
    bar.close()
    c = result.counts
    print(f"{result.run_dir}: {result.status}; {c.ok} ok, {c.failed} failed, "
          f"{c.spurious} spurious, {c.retries} retries")
    return 0 if result.status == "complete" else 3
