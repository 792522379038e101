"""`droplet-rig`: one argparse parser; each subcommand is a module in rig.commands."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import rig.commands
from analysis.errors import InputError


def _command_modules():
    """The subcommand modules in rig.commands, sorted by name."""
    mods = []
    for info in pkgutil.iter_modules(rig.commands.__path__):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"rig.commands.{info.name}")
        if hasattr(mod, "NAME") and hasattr(mod, "run"):
            mods.append(mod)
    return sorted(mods, key=lambda m: m.NAME)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="droplet-rig",
        description="Characterise and validate the Droplets' six-channel infrared "
        "range and bearing: emulated rig, gantry and Droplet drivers, calibration, "
        "estimators and the paper's report.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for mod in _command_modules():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP))
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except InputError as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__   # always one line
        print(f"droplet-rig: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("droplet-rig: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except OSError as exc:       # the system refused (disk full, permissions): not a bug
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"droplet-rig: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
