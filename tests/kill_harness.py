"""SIGKILL a command at seeded random moments, resume it each time, and compare what it
wrote with an uninterrupted run's (rows of every run, models.json, summary.json), with
timestamps, durations, pids and paths stripped.

Used by tests/reliability/test_kills.py and tests/e2e/test_kill_identity.py, and as a script
for the long version: ``python -m tests.kill_harness sweep|calibrate|reproduce --kills 20``.
`small_calibrate_main` runs the CLI with the coarser design of tests/e2e/test_calibrate.py.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
#: columns and keys that are the moment or the place of a run, not its result
STAMP_COLUMNS = ("t_virtual_s", "t_wall_s")
STAMP_KEYS = {"t_wall_s", "wall_s", "started", "ended", "created", "pid", "time", "timestamp",
              "duration_s", "elapsed_s", "provenance", "out", "path", "dir", "run", "resume",
              "resumes", "sessions", "rig_time_killed_s", "written", "seconds", "rig_time_s",
              "pace", "command_line", "generated", "wall_time_s"}


#: exit statuses of a command that ran to its end (3: a sweep with measurements failed for good)
ENDED = (0, 3)


def small_calibrate_main(argv: list[str]) -> int:
    """`lab.cli.main` with the coarse first round and candidate grid of the calibrate tests."""
    from rig import poses
    from lab import calibrate as dp
    from lab.cli import main
    poses.FIRST_ANGLE_STEP_DEG = 30.0
    poses.FIRST_RANGES_CM = (16.0,)
    poses.FIRST_AMPLITUDE_R_CM = {255: (12.0, 18.0, 30.0), 250: (5.0, 8.0, 14.0)}
    poses.CANDIDATE_ANGLE_STEP_DEG = 3.0
    poses.CANDIDATE_RANGES_CM = (12.0, 20.0, 28.0)
    poses.CANDIDATE_R_STEP_CM = 0.5
    poses.GENERAL_ANGLE_STEP_DEG = 30.0
    poses.GENERAL_RANGES_CM = {255: (12.0, 20.0), 250: (6.0, 10.0)}
    dp.MAX_ROUNDS = 3
    return main(argv)


def strip(obj):
    """A JSON value without its stamps (keys in STAMP_KEYS, at any depth)."""
    if isinstance(obj, dict):
        return {k: strip(v) for k, v in obj.items() if k not in STAMP_KEYS}
    if isinstance(obj, list):
        return [strip(v) for v in obj]
    return obj


def run_dirs(out: Path) -> list[Path]:
    """Every run directory under ``out`` (a directory holding start.json), sorted."""
    return sorted(p.parent for p in out.rglob("start.json"))


def rows(run: Path):
    from rig import load_run
    df = load_run(run).sort_values(["point", "repeat"]).reset_index(drop=True)
    return df.drop(columns=[c for c in STAMP_COLUMNS if c in df.columns])


def differences(a: Path, b: Path,
                files=("models.json", "summary.json", "design.json")) -> list[str]:
    """What differs between two outputs: the rows of each run, and ``files``, stamps stripped.
    Empty when they are bit-identical."""
    out = [f"{p}: no run in it" for p in (a, b) if not run_dirs(p)]
    ra, rb = [p.relative_to(a) for p in run_dirs(a)], [p.relative_to(b) for p in run_dirs(b)]
    if ra != rb:
        out.append(f"run directories differ: {ra} vs {rb}")
    for rel in ra:
        if rel not in rb:
            continue
        da, db = rows(a / rel), rows(b / rel)
        if not da.equals(db):
            n = "" if len(da) != len(db) else \
                f", {int((~((da == db) | (da.isna() & db.isna()))).any(axis=1).sum())} rows"
            out.append(f"{rel or '.'}: rows differ ({len(da)} vs {len(db)}{n})")
    for name in files:
        fa, fb = a / name, b / name
        if fa.is_file() != fb.is_file():
            out.append(f"{name}: in one output only")
        elif fa.is_file():
            ja, jb = strip(json.loads(fa.read_text())), strip(json.loads(fb.read_text()))
            if ja != jb:
                keys = sorted(k for k in set(ja) | set(jb) if ja.get(k) != jb.get(k)) \
                    if isinstance(ja, dict) and isinstance(jb, dict) else []
                out.append(f"{name} differs: {keys}")
    return out


def _found(out: Path, name: str) -> list[Path]:
    """Every ``name`` under ``out``, read while the command writes there: a run directory made
    as a temporary one and renamed can vanish during the walk (walked again then)."""
    for _ in range(50):
        try:
            return list(out.rglob(name))
        except FileNotFoundError:
            time.sleep(0.005)
    return list(out.rglob(name))


def _sessions(out: Path) -> int:
    """Sessions started in every run under ``out`` (events.jsonl's session_start lines)."""
    n = 0
    for ev in _found(out, "events.jsonl"):
        try:
            n += ev.read_text(errors="replace").count('"session_start"')
        except OSError:
            pass
    return n


def rounds_done(out: Path) -> int:
    """Runs under ``out`` whose stop.json says complete (a calibrate's measured rounds)."""
    n = 0
    for stop in _found(out, "stop.json"):
        try:
            n += json.loads(stop.read_text()).get("status") == "complete"
        except (OSError, ValueError):
            pass
    return n


def run_with_kills(first: list[str], again: list[str], out: Path, kills: int, seed: int,
                   *, cwd: Path, window_s: tuple[float, float] = (0.0, 1.5),
                   timeout_s: float = 600.0, moment=_sessions, finish: bool = True) -> int:
    """Run ``first`` (then ``again``, the resume, once ``out`` exists) and SIGKILL it
    ``kills`` times at seeded random moments, each within ``window_s`` after ``moment(out)``
    grew (by default: after a sweep session began), then run it to the end (``finish``;
    False: leave it killed, for more kills at other moments). Returns the number of kills
    that landed (a run that finishes first is not killed: the next kill goes to the next
    run). The command must end in ENDED."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    rng = np.random.default_rng(seed)
    landed = 0
    for _ in range(kills):
        cmd = again if out.exists() else first
        before = moment(out) if out.exists() else 0
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                env=env, cwd=cwd)
        try:
            end = time.monotonic() + 120
            while (not out.exists() or moment(out) <= before) and proc.poll() is None \
                    and time.monotonic() < end:
                time.sleep(0.01)
            time.sleep(rng.uniform(*window_s))
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                landed += 1
            elif proc.returncode not in ENDED:
                raise AssertionError(f"{cmd} failed: {proc.stderr.read().decode()}")
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            proc.stderr.close()
    if not finish:
        return landed
    done = subprocess.run(again, capture_output=True, env=env, cwd=cwd, timeout=timeout_s)
    if done.returncode not in ENDED:
        raise AssertionError(f"{again} failed: {done.stderr.decode()}")
    return landed


def commands(command: str, out: Path, tmp: Path, seed: int, faults: list[str],
             world: str | None = None) -> tuple:
    """(first, again) argv of one of the three commands, small enough for a test."""
    py = [sys.executable, "-m"]
    fl = [a for f in faults for a in ("--fault", f)] + (["--world", world] if world else [])
    if command == "sweep":
        grid, cfg = tmp / "grid.toml", tmp / "rig.toml"
        grid.write_text('range_cm = [9.0, 17.0, 25.0]\n'
                        'theta_deg = { start = -180.0, stop = 150.0, step = 30.0 }\n'
                        'phi_deg = 180.0\nrepeats = 4\n')
        cfg.write_text("[run]\nflush_rows = 8\nflush_s = 0.05\n[measure]\nbatch = false\n")
        base = py + ["lab.cli", "sweep", "--emulate", "--config", str(cfg)]
        return (base + ["--plan", "grid", "--grid", str(grid), "--seed", str(seed),
                        "--out", str(out), *fl], base + ["--resume", str(out)])
    if command == "calibrate":
        base = py + ["tests.kill_harness", "--small-calibrate", "calibrate", "--emulate",
                     "--out", str(out)]
        return (base + ["--seed", str(seed), "--budget", "12m", *fl], base + ["--resume"])
    if command == "reproduce":
        cmd = py + ["lab.cli", "reproduce", "--quick", "--seed", str(seed), "--out", str(out),
                    *fl]
        return cmd, cmd
    raise ValueError(command)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--small-calibrate"]:
        return small_calibrate_main(argv[1:])
    ap = argparse.ArgumentParser(prog="python -m tests.kill_harness")
    ap.add_argument("command", choices=("sweep", "calibrate", "reproduce"))
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--kill-seed", type=int, default=20240607)
    ap.add_argument("--fault", action="append", default=[])
    ap.add_argument("--world", default=None)
    ap.add_argument("--window-s", type=float, default=1.5,
                    help="each kill falls up to this many seconds after a session starts")
    ap.add_argument("--between-rounds", action="store_true",
                    help="calibrate: kill just after a round is measured (at its fit), not "
                         "in the middle of a round")
    ap.add_argument("--dir", required=True, help="scratch directory (new)")
    args = ap.parse_args(argv)
    tmp = Path(args.dir).resolve()
    tmp.mkdir(parents=True)
    ref, out = tmp / "straight", tmp / "killed"
    first, _ = commands(args.command, ref, tmp, args.seed, args.fault, args.world)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.monotonic()
    ref_run = subprocess.run(first, env=env, cwd=tmp, capture_output=True)
    if ref_run.returncode not in ENDED:
        raise AssertionError(ref_run.stderr.decode())
    print(f"uninterrupted: {time.monotonic() - t0:.1f} s")
    first, again = commands(args.command, out, tmp, args.seed, args.fault, args.world)
    if args.between_rounds:
        landed = run_with_kills(first, again, out, args.kills, args.kill_seed, cwd=tmp,
                                window_s=(0.0, 0.5), moment=rounds_done)
    else:
        landed = run_with_kills(first, again, out, args.kills, args.kill_seed, cwd=tmp,
                                window_s=(0.0, args.window_s))
    diff = differences(ref, out)
    print(f"{args.command}: {landed} kills landed; " +
          ("bit-identical" if not diff else "DIFFERENT: " + "; ".join(diff)))
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
