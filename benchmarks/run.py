"""Run every benchmark, print a table of figures, and write them to a JSON file.

    .venv/bin/python -m benchmarks.run [--quick] [--only NAME ...] [-o FILE]

Each figure is measured in the same run as its baseline (a Python loop beside the
vectorised code, one measurement a command beside N a command), so ratios hold on a
noisy machine. Not part of the test suite.

As an entry point it sets what ``droplet-rig`` sets (glibc's allocator tuned for batched numpy
work, ``analysis.allocator``) and runs the sections with one BLAS thread (threadpoolctl, as a
context: the targets are per core); a command run as a subprocess gets its own settings.
"""

from __future__ import annotations

import argparse
import sys

from threadpoolctl import threadpool_limits

from analysis.allocator import keep_freed_memory
from benchmarks import sections
from benchmarks.common import Results


def main(argv=None) -> int:
    names = list(sections.SECTIONS)
    p = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run, figures not final)")
    p.add_argument("--only", nargs="+", choices=names, metavar="NAME",
                   help=f"run only these sections ({', '.join(names)})")
    p.add_argument("-o", "--output", default="benchmarks/results.json", help="JSON output file")
    args = p.parse_args(argv)
    keep_freed_memory()
    results = Results()
    print(f"machine: {results.machine}")
    print(f"{'':5}{'figure':<58} {'value':>14} {'unit':<14} {'target':<16} note")
    with threadpool_limits(limits=1, user_api="blas"):
        for name in args.only or names:
            print(f"--- {name}", flush=True)
            sections.SECTIONS[name](results, quick=args.quick)
    given = sys.argv[1:] if argv is None else list(argv)
    results.write(args.output, command=" ".join(["python -m benchmarks.run", *given]))
    missed = [f.name for f in results.figures if f.passed is False]
    print(f"wrote {args.output}; {len(results.figures)} figures, {len(missed)} below target")
    return 0


if __name__ == "__main__":
    sys.exit(main())
