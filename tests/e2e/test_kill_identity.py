"""SIGKILL at seeded random moments, then resume: the resumed output is bit-identical to the
uninterrupted run's (the rows of every run, models.json, summary.json, design.json), with
stamps stripped (timestamps, durations, pids, paths, rig time: tests/kill_harness.py).
A sweep is tested in tests/reliability/test_kills.py; the faults a resumed rig meets in
tests/firmware_sim/test_faults.py (a sweep under faults is not repeatable to the bit even
uninterrupted: docs/reliability.md).

The 20-kill versions: ``python -m tests.kill_harness sweep|calibrate|reproduce --kills 20
--dir DIR`` (docs/reliability.md)."""

from __future__ import annotations

import json
import os
import subprocess

import pytest

from tests.kill_harness import (ENDED, ROOT, commands, differences, rounds_done,
                                 run_with_kills)


def _straight(command, tmp_path, seed, faults=()):
    ref = tmp_path / "straight"
    first, _ = commands(command, ref, tmp_path, seed, list(faults))
    done = subprocess.run(first, capture_output=True, cwd=tmp_path, timeout=600,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode in ENDED, done.stderr.decode()
    return ref


def _killed(command, tmp_path, seed, kills, kill_seed, faults=(), window_s=(0.0, 1.5),
            **kw):
    out = tmp_path / "killed"
    first, again = commands(command, out, tmp_path, seed, list(faults))
    landed = run_with_kills(first, again, out, kills, kill_seed, cwd=tmp_path,
                            window_s=window_s, **kw)
    assert landed >= 1
    return out


@pytest.mark.heavy
def test_calibrate_killed_in_its_first_round_and_resumed_is_bit_identical(tmp_path):
    """Two kills in round 0 (each within 1.5 s of a sweep session's start): the resumed
    calibrate measures the rest of round 0 and decides every later round from the rows on
    disk, as the uninterrupted one did. (A process that restarts at a later round homes from
    elsewhere, and the budget charges that rig time: docs/reliability.md.)"""
    ref = _straight("calibrate", tmp_path, 5)
    out = _killed("calibrate", tmp_path, 5, 2, 3, window_s=(0.0, 1.5))
    assert [p.name for p in (out / "runs").iterdir()] and rounds_done(out) == rounds_done(ref)
    assert differences(ref, out) == []


@pytest.mark.heavy
def test_calibrate_killed_after_its_first_round_and_in_the_next_is_bit_identical(tmp_path):
    """A kill just after round 0 was measured (its fit running), then one in round 1: the
    resumed process starts from a fresh emulator that homes from elsewhere, and a killed
    session's unwritten rows are lost with their rig time, yet every later round is planned
    and cut by the budget account (lab.budget_account), which is the same with or without
    kills: rows, models.json, summary.json and design.json are the uninterrupted run's."""
    ref = _straight("calibrate", tmp_path, 5)
    out = tmp_path / "killed"
    first, again = commands("calibrate", out, tmp_path, 5, [])
    landed = run_with_kills(first, again, out, 1, 3, cwd=tmp_path, window_s=(0.0, 0.3),
                            moment=rounds_done, finish=False)
    assert landed == 1 and rounds_done(out) == 1
    assert not (out / "runs" / "round-01" / "start.json").exists()    # round 1 not begun
    # round 1's session measures its 207 matrices in about 0.9 s of wall time: the kill
    # comes early enough in it to land there on a fast machine too
    assert run_with_kills(first, again, out, 1, 4, cwd=tmp_path, window_s=(0.05, 0.25)) == 1
    events = (out / "runs" / "round-01" / "events.jsonl").read_text()
    assert events.count('"session_start"') == 2                       # killed in round 1
    assert rounds_done(out) == rounds_done(ref)
    assert differences(ref, out) == []
    # the rig time really spent differs (a fresh emulator's homing, the killed session's
    # lost rows); what the rounds were charged does not
    charged = [[r["charged_s"] for r in json.loads((d / "design.json").read_text())["rounds"]]
               for d in (ref, out)]
    assert charged[0] == charged[1] and len(charged[0]) >= 3


@pytest.mark.heavy
def test_reproduce_killed_and_rerun_is_bit_identical(tmp_path):
    ref = _straight("reproduce", tmp_path, 5)
    out = _killed("reproduce", tmp_path, 5, 2, 4, window_s=(0.0, 3.0))
    assert differences(ref, out) == []


def test_differences_sees_a_changed_row_and_a_changed_model(tmp_path):
    """The comparison can fail: one reading changed, one fitted value changed."""
    import json
    import pyarrow.parquet as pq
    from rig.runstore import part_files
    faults = ()
    ref = _straight("sweep", tmp_path, 7, faults)
    other = tmp_path / "other"
    subprocess.run(["cp", "-a", str(ref), str(other)], check=True)
    assert differences(ref, other) == []
    assert f"{tmp_path / 'nowhere'}: no run in it" in differences(ref, tmp_path / "nowhere")
    (other / "models.json").write_text(json.dumps({"fit": {"S": 1.0}}))
    (ref / "models.json").write_text(json.dumps({"fit": {"S": 1.0, "seconds": 3}}))
    assert differences(ref, other) == []                    # a duration is a stamp
    (other / "models.json").write_text(json.dumps({"fit": {"S": 1.5}}))
    assert differences(ref, other) == ["models.json differs: ['fit']"]
    (other / "models.json").write_text(json.dumps({"fit": {"S": 1.0}}))
    part = part_files(other)[0]
    table = pq.read_table(part)
    col = table.column("l_s0_e0").to_pylist()
    col[0] = (col[0] or 0) + 1
    table = table.set_column(table.schema.get_field_index("l_s0_e0"), "l_s0_e0",
                             __import__("pyarrow").array(col, table.column("l_s0_e0").type))
    pq.write_table(table, part, write_page_checksum=True)
    got = differences(ref, other)
    assert len(got) == 1 and "rows differ (144 vs 144, 1 rows)" in got[0]
