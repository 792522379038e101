"""``python -m firmware_sim`` / ``droplet-rig emulate``: serve a Rig on ptys.

Prints exactly ``gantry: <path>`` and ``droplet: <path>`` (flushed) and serves
until SIGINT or SIGTERM, then removes the symlinks (and the directory if it
created it).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import tempfile

PROG = "python -m firmware_sim"


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Emulate the Droplet range-and-bearing rig (GRBL gantry + Droplet pair) on two ptys.")
    add_arguments(p)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The emulator's options (shared with ``droplet-rig emulate``)."""
    p.add_argument("--world", metavar="FILE", default=None,
                   help="world profile (TOML); default: the shipped droplet-2013 world")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: the world's seed)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--realtime", action="store_true", help="run at wall-clock speed (speedup 1)")
    pace.add_argument("--speedup", type=float, metavar="X", default=None,
                      help="run X times faster than real time (default: virtual time, as fast as the host asks)")
    p.add_argument("--fault", action="append", default=[], metavar="DEVICE.KEY=VALUE",
                   help="override a [faults.<device>] key, e.g. droplet.serial_corrupt=1e-3 (repeatable)")
    p.add_argument("--dir", metavar="DIR", default=None,
                   help="directory for the gantry/droplet symlinks (default: a fresh temporary directory)")


def run(args: argparse.Namespace, out=None) -> int:
    """Serve with parsed ``args`` until SIGINT/SIGTERM. Returns the exit status."""
    from .emulator import Rig
    from .pty_server import PtyServer
    from .world import WorldError

    out = out or sys.stdout
    if args.speedup is not None and not args.speedup > 0:
        print(f"{PROG}: error: --speedup must be > 0, got {args.speedup}", file=sys.stderr)
        return 2
    try:
        rig = Rig(args.world, args.seed, speedup=args.speedup, realtime=args.realtime, faults=args.fault)
    except (WorldError, ValueError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    created = args.dir is None or not os.path.isdir(args.dir)
    directory = tempfile.mkdtemp(prefix="droplet-rig-") if args.dir is None else os.path.abspath(args.dir)
    os.makedirs(directory, exist_ok=True)
    server = PtyServer(rig, directory)
    old = {}

    def on_signal(signum, frame):
        server.stop()

    try:
        server.open()
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, on_signal)
        print(f"gantry: {server.paths['gantry']}", file=out)
        print(f"droplet: {server.paths['droplet']}", file=out, flush=True)
        server.serve()
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        server.close()
        if created:
            shutil.rmtree(directory, ignore_errors=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse ``argv`` (default ``sys.argv[1:]``) and serve."""
    args = build_parser().parse_args(argv)
    return run(args)
