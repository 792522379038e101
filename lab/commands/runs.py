"""`droplet-rig runs PATH...`: summaries of run directories, or a catalog of every run below a folder."""

from __future__ import annotations

import argparse

from analysis.durations import format_duration
from analysis.errors import InputError
from lab.catalog import catalog, find_runs, state_text, to_json_records
from rig.runstore import summarize

NAME = "runs"
HELP = "summarise run directories, or catalog every run below a folder (--json for machines)"
DESCRIPTION = (
    "Summarise each PATH: a run directory, or a folder searched for run directories "
    "(any folder holding start.json). The text form is one line a run (directory, plan, "
    "state, measurements, ok/failed/spurious, rig time); --long gives plan, positions, "
    "ok/failed/spurious, retries, faults, rig and wall time and state; a run being "
    "written is 'running' (its pid, host, since when, rig time and rows so far), one whose "
    "session died 'resumable'. --json prints the catalog "
    "(uid, plan, world or ports, seed, metadata, state, counts, rig time) as a JSON array. "
    "--where KEY=VALUE keeps the runs whose metadata (sweep --meta) has that value."
)
EXAMPLES = """\
examples:
  droplet-rig runs r1 --long                  one run, in full
  droplet-rig runs lab/                       every run below lab/, one line each
  droplet-rig runs lab/ --where pair=D07-D12 --json > pair.json
"""


def _key_value(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key.strip(), value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("rundirs", nargs="+", metavar="PATH",
                   help="run directory, or a folder to search for run directories")
    p.add_argument("--json", action="store_true", help="print the catalog as a JSON array")
    p.add_argument("-l", "--long", action="store_true",
                   help="every run in full (counts, faults, times) instead of one line a run")
    p.add_argument("--where", action="append", type=_key_value, default=[], metavar="KEY=VALUE",
                   help="keep runs whose metadata KEY equals VALUE (repeatable)")


def format_line(s: dict) -> str:
    """One line a run: directory, plan, state, measurements, ok/failed/spurious, rig time."""
    meas = s.get("measured", s["ok"] + s["failed"])
    planned = s["measurements_planned"]
    rig = s["rig_time_s"] + ((s.get("running") or {}).get("rig_time_s") or 0.0)
    return (f"{s['run_dir']}  {s['plan']}  {state_text(s)}  "
            f"{meas}" + (f"/{planned}" if planned else "") + " measurements  "
            f"{s['ok']} ok, {s['failed']} failed, {s['spurious']} spurious  "
            f"rig {format_duration(rig)}")


def format_summary(s: dict) -> list[str]:
    pos = s["positions_measured"]
    planned = s["positions_planned"]
    meas = s.get("measured", s["ok"] + s["failed"])
    state = state_text(s)
    lines = [
        f"{s['run_dir']}",
        f"  plan:         {s['plan']}",
        *([f"  metadata:     {', '.join(f'{k}={v}' for k, v in s['md'].items())}"]
          if s.get("md") else []),
        f"  positions:    {pos}" + (f" of {planned}" if planned is not None else ""),
        f"  measurements: {meas}" + (f" of {s['measurements_planned']}"
                                     if s["measurements_planned"] else "")
        + f": {s['ok']} ok, {s['failed']} failed, {s['spurious']} spurious"
        + (f", {s['duplicates']} duplicate row(s)" if s.get("duplicates") else ""),
        f"  retries:      {s['retries']}",
        "  faults:       " + _faults(s.get("faults") or {}),
        f"  rig time:     {format_duration(s['rig_time_s'])}",
        f"  wall time:    {format_duration(s['wall_s'])}"
        + (f" ({s['sessions']} session(s), {s['sessions_killed']} killed)" if s["sessions"] else ""),
        f"  state:        {state}",
    ]
    if s.get("stop_error"):
        lines.append(f"  stopped by:   {s['stop_error']}")
    return lines


_FAULT_LABELS = (("rejected_lines", "corrupt lines rejected"),
                 ("rejected_syntax", "by syntax"), ("rejected_checksum", "by checksum"),
                 ("rejected_estimate", "by printed estimate"),
                 ("repaired_lines", "damaged lines repaired"),
                 ("garbled_commands", "garbled commands"),
                 ("garbled_replies", "garbled gantry replies"),
                 ("rnb_errors", "firmware errors"),
                 ("timeouts", "timeouts"), ("background", "unheard"),
                 ("reconnects", "reconnects"), ("alarms", "alarms"),
                 ("missed_steps", "missed steps"), ("points_given_up", "points given up"),
                 ("moves_sent_again", "gantry moves sent again"),
                 ("terminators_sent", "lost line ends sent again"),
                 ("echoes_damaged", "damaged echoes"))


def _faults(f: dict) -> str:
    """``3 corrupt lines rejected, 0 firmware errors, ...`` (sessions that ended)."""
    return ", ".join(f"{int(f.get(k) or 0)} {label}" for k, label in _FAULT_LABELS)


def run(args: argparse.Namespace) -> int:
    where = dict(args.where)
    if args.json:
        import pandas as pd
        frames = [catalog(d, **where) for d in args.rundirs]
        print(to_json_records(pd.concat(frames, ignore_index=True)))
        return 0
    found = 0
    for d in args.rundirs:
        for rd in find_runs(d, **where):
            if args.long:
                if found:
                    print()
                print("\n".join(format_summary(summarize(rd))))
            else:
                print(format_line(summarize(rd)))
            found += 1
    if not found:
        raise InputError(f"no run directory (no start.json) in {', '.join(args.rundirs)}"
                         + (" matching " + ", ".join(f"{k}={v}" for k, v in where.items())
                            if where else ""))
    return 0
