"""`droplet-rig runs RUNDIR`: a run directory's summary."""

from __future__ import annotations

import argparse

from analysis.durations import format_duration
from rig.runstore import summarize

NAME = "runs"
HELP = "summarise run directories (plan, positions, ok/failed/spurious, times, state)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("rundirs", nargs="+", metavar="RUNDIR", help="run directory")


def format_summary(s: dict) -> list[str]:
    pos = s["positions_measured"]
    planned = s["positions_planned"]
    meas = s["ok"] + s["failed"]
    state = s["state"]
    if state == "resumable" and s["missing"] is not None:
        state += f" ({s['missing']} measurement(s) to go; --resume {s['run_dir']})"
    lines = [
        f"{s['run_dir']}",
        f"  plan:         {s['plan']}",
        f"  positions:    {pos}" + (f" of {planned}" if planned is not None else ""),
        f"  measurements: {meas}" + (f" of {s['measurements_planned']}"
                                     if s["measurements_planned"] else "")
        + f": {s['ok']} ok, {s['failed']} failed, {s['spurious']} spurious",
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


_FAULT_LABELS = (("rejected_lines", "corrupt lines rejected"), ("rnb_errors", "firmware errors"),
                 ("timeouts", "timeouts"), ("background", "unheard"),
                 ("reconnects", "reconnects"), ("alarms", "alarms"),
                 ("missed_steps", "missed steps"))


def _faults(f: dict) -> str:
    """``3 corrupt lines rejected, 0 firmware errors, ...`` (sessions that ended)."""
    return ", ".join(f"{int(f.get(k) or 0)} {label}" for k, label in _FAULT_LABELS)


def run(args: argparse.Namespace) -> int:
    for d in args.rundirs:
        print("\n".join(format_summary(summarize(d))))
    return 0
