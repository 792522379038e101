"""`droplet-rig sweep`: run a plan on the rig (real ports or the embedded emulator) into a run directory."""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
from pathlib import Path
from typing import Any

from analysis.errors import InputError
from lab import stopping
from lab.argtypes import positive_int
from lab.outputs import check_writable, refuse_inside_output
from lab.progress import Progress
from lab.rigs import check_rig_options, run_emulated
from rig.config import RigConfig, load_config
from rig.kinematics import Kinematics
from rig.plans import dry_run, make_plan, plan_from_params, plan_names
from rig.recovery import EngineError, PortLost
from rig.runstore import read_start, summarize
from rig.session import check_rows_against_plan, run_sweep
from rig.status import RunState, RunStatus

NAME = "sweep"
HELP = "run a sweep plan on the gantry and Droplets (or --emulate) into a run directory"
DESCRIPTION = (
    "Run a sweep plan: home the gantry, move to every point, take the point's matrices "
    "with retries, and write the rows to a run directory (start.json, parts/, stop.json). "
    "--dry-run checks the plan against the travel and estimates the real rig's time. "
    "Ctrl-C (or SIGTERM) finishes the current point and stops cleanly (exit 130, or 143); "
    "--resume RUNDIR continues. Exit 3 when measurements failed for good. "
    f"Plans: {', '.join(plan_names())}."
)


EXAMPLES = """\
examples:
  droplet-rig sweep --plan bearing --emulate --out r1 --meta operator=ana --meta pair=D07-D12
  droplet-rig sweep --plan range --gantry /dev/ttyACM0 --droplet /dev/ttyUSB0 --out r2 --live
  droplet-rig sweep --plan sensor --dry-run                    the rig time it would take
  droplet-rig sweep --resume r2 --gantry /dev/ttyACM0 --droplet /dev/ttyUSB0
"""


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


def _robot_id(text: str) -> int:
    try:
        v = int(text, 16) if text.lower().startswith("0x") else int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a robot id: {text!r}") from None
    if not 0 <= v <= 0xFFFF:
        raise argparse.ArgumentTypeError(f"robot id must be 0..65535, got {text}")
    return v


def _robots(args) -> tuple[dict, tuple[int, int] | None]:
    """start.json's robot ids from --rx-robot/--tx-robot or --mount, and the emulator's mount."""
    mount = None
    if getattr(args, "mount", None):
        from firmware_sim.mount import parse_mount
        if not args.emulate:
            raise InputError("--mount chooses the emulated rig's robots: give --emulate "
                             "(on a real rig, --rx-robot ID --tx-robot ID)")
        try:
            mount = parse_mount(args.mount)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        for name, v in zip(("rx_robot", "tx_robot"), mount):
            given = getattr(args, name, None)
            if given is not None and given != v:
                raise InputError(f"--{name.replace('_', '-')} {given} disagrees with --mount")
    rx = args.rx_robot if args.rx_robot is not None else (mount[0] if mount else None)
    tx = args.tx_robot if args.tx_robot is not None else (mount[1] if mount else None)
    extra = {k: v for k, v in (("rx_robot", rx), ("tx_robot", tx)) if v is not None}
    return extra, mount


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plan", choices=plan_names(), help="the sweep plan")
    p.add_argument("--gantry", metavar="PORT", help="gantry port (device path or pyserial URL)")
    p.add_argument("--droplet", metavar="PORT", help="RX Droplet port (device path or URL)")
    p.add_argument("--emulate", action="store_true", help="start the embedded emulator on ptys")
    p.add_argument("--world", metavar="FILE", help="world profile for --emulate")
    p.add_argument("--fault", action="append", default=None, metavar="DEVICE.KEY=VALUE",
                   help="inject a fault into --emulate, e.g. droplet.serial_corrupt=1e-3 "
                        "(repeatable; a [faults.<device>] key of the world, docs/world.md)")
    p.add_argument("--repeats", type=positive_int, metavar="N", help="matrices a position")
    p.add_argument("--scale", type=_scale, metavar="F", help="shrink the plan to about F (0-1]")
    p.add_argument("--power", type=int, metavar="P", help="emitter power byte 0..255")
    p.add_argument("--seed", type=int, metavar="S", help="seed (recorded; seeds the emulator)")
    p.add_argument("--rx-robot", type=_robot_id, metavar="ID",
                   help="the robot mounted as RX (recorded in start.json; default: the extended "
                        "console's get_id)")
    p.add_argument("--tx-robot", type=_robot_id, metavar="ID", help="the robot mounted as TX")
    p.add_argument("--mount", metavar="rx=ID,tx=ID",
                   help="--emulate: the world's [[robot]] ids on the rig (recorded as above)")
    p.add_argument("--grid", metavar="FILE", help="grid TOML file for --plan grid")
    p.add_argument("--config", metavar="FILE", help="rig configuration TOML")
    p.add_argument("--dry-run", action="store_true", help="check and estimate, move nothing")
    p.add_argument("--resume", metavar="RUNDIR", nargs="?", const=True,
                   help="continue a stopped or killed run: --out RUNDIR --resume (as calibrate "
                        "and reproduce), or --resume RUNDIR")
    p.add_argument("--out", metavar="RUNDIR", help="new run directory (must not exist)")
    p.add_argument("--meta", action="append", default=None, metavar="KEY=VALUE",
                   help="metadata for the run, stored in start.json 'md' and in every part "
                        "(repeatable; VALUE is parsed as JSON when it can be, else kept as text)")
    p.add_argument("--live", action="store_true",
                   help="draw the sweep as it runs: a matplotlib window when a display is "
                        "available, else RUNDIR.live.html beside it, a page that reloads itself")
    p.add_argument("--models", metavar="FILE",
                   help="models.json for --live's curves (default: the published constants)")
    p.add_argument("--force-resume", action="store_true",
                   help="resume even where the options or the rows on disk differ from what "
                        "start.json recorded (the differences are recorded)")


def parse_meta(items: list[str] | None) -> dict[str, Any]:
    """``KEY=VALUE`` strings as a dict (VALUE as JSON when it parses, else the text)."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise InputError(f"--meta {item!r}: expected KEY=VALUE")
        if key in out:
            raise InputError(f"--meta {key}: given twice")
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
        if isinstance(out[key], float) and not math.isfinite(out[key]):
            out[key] = value
    return out


def _live_view(args: argparse.Namespace, plan, out: Path):
    """``--live``: a pyplot window fed by the engine's per-row callback when a display is
    available, else a self-reloading page RUNDIR.live.html (logged where it is)."""
    import logging

    from analysis.models import ModelSet
    from lab.live import LivePage, LiveWindow
    models = ModelSet.load(args.models)
    name = plan.name if plan is not None else read_start(out).get("plan", {}).get("name", "run")
    if LiveWindow.available():
        return LiveWindow(models=models, title=f"{name}: {out}")
    page = Path(f"{out}.live.html")              # beside the run: a run directory has one writer
    logging.getLogger("rig").warning("--live: no display; open %s (it reloads itself)", page)
    return LivePage(page, plan=name, run_dir=out, models=models)


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config) if args.config else RigConfig()
    if args.resume is True:                  # --out RUNDIR --resume
        if not args.out:
            raise InputError("--resume: give the run directory (--out RUNDIR --resume)")
        args.resume = args.out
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
        if not args.dry_run and summarize(out)["state"] == RunState.COMPLETE:
            bad = check_rows_against_plan(out, plan)
            if bad and not args.force_resume:
                raise InputError(f"{out}: the rows on disk are not the recorded plan's: "
                                 f"{'; '.join(bad)} (use --force-resume to resume anyway)")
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
    if not args.resume:
        refuse_inside_output(out)         # a new run inside another's directory breaks it
    check_writable(out)
    cfg = None if args.resume and not args.config else config
    md = parse_meta(args.meta)
    bar = Progress.for_args(args)
    if args.resume and md:
        raise InputError("--meta cannot change a resumed run (its metadata is in start.json)")
    live = _live_view(args, plan, out) if args.live else None
    robots, mount = _robots(args)
    if args.resume and robots:
        raise InputError("--rx-robot/--tx-robot/--mount cannot change a resumed run (its robots "
                         "are in start.json)")
    deferred = stopping.deferred()
    stop = deferred.__enter__()          # Ctrl-C, SIGTERM: stop after the current point
    common = dict(config=cfg, progress=bar, resume=bool(args.resume), stop=stop,
                  handle_sigint=stop is None, extra=robots or None,
                  force_resume=args.force_resume, md=md, on_row=live,
                  resume_hint=_resume_command(args, out))
    try:
        check_rig_options(emulate=args.emulate, gantry=args.gantry, droplet=args.droplet,
                          world=args.world if args.emulate else None,
                          faults=args.fault, need_ports=False)
        if args.emulate:
            result = run_emulated(plan, out, world=args.world, seed=args.seed, faults=args.fault,
                                  mount=mount, **common)
        else:
            gport = args.gantry or config.ports.gantry
            dport = args.droplet or config.ports.droplet
            if args.resume and not (args.gantry and args.droplet):   # the ports it was run on
                dev = read_start(args.resume).get("devices") or {}
                gport = gport or (dev.get("gantry") or {}).get("port")
                dport = dport or (dev.get("droplet") or {}).get("port")
            if not gport or not dport:
                raise InputError("give --gantry PORT and --droplet PORT (or --emulate)")
            result = run_sweep(plan, gport, dport, out, seed=args.seed, **common)
    except EngineError as exc:
        if (out / "start.json").is_file():   # there is a run to resume: say exactly how
            saved = "the data so far is saved" if isinstance(exc, PortLost) else "data saved"
            exc.resume = f"{saved} in {out}; resume with: {_resume_command(args, out)}"
        raise
    finally:
        deferred.__exit__(None, None, None)
        bar.close()
        if live is not None:
            live.close()
    c = result.tally
    print(f"{result.run_dir}: {result.status}; {c.ok} ok, {c.failed} failed, "
          f"{c.spurious} spurious, {c.retries} retries")
    if c.noise_summary():
        print(f"{result.run_dir}: {c.noise_summary()}")
    if result.status == RunStatus.INTERRUPTED:
        print(f"droplet-rig: stopped; resume with: {_resume_command(args, out)}", file=sys.stderr)
        return stopping.exit_code()
    if result.status != RunStatus.COMPLETE:
        return 1
    failed = summarize(out)["failed"]       # every session's rows, not only this one's
    if failed:
        print(f"droplet-rig: {out}: {failed} measurement(s) failed for good (their rows are "
              "kept, marked failed)", file=sys.stderr)
        return 3
    return 0
