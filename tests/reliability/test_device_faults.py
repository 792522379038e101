"""Reliability, round two (issue 16 items 1, 2, 4; issue 17's run metadata and null matrices):
the documented serial faults never stop a sweep, a crash says how to resume, one writer a run
directory, parts that never overwrite, resumes checked against start.json, run metadata in
start.json and in every part, page checksums, and failed rows whose matrices are null."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

import firmware_sim
from analysis.errors import InputError
from rig import load_run
from lab.cli import main as cli_main
from rig.config import Measure, RigConfig
from rig.result_line import firmware_angles_deg, format_result_line
from rig.link import Link
from rig.plans import make_plan
from rig.locks import RunLocked
from rig.runstore import (INTENSITY_COLUMNS, RunStore, part_files, read_events,
                          read_part_metadata, read_start, read_stop, summarize)
from rig.serial_devices import EchoMismatch, SerialDroplet
from rig.session import run_sweep
from lab.rigs import run_emulated
from rig.testing import accepted_matrices, is_subsequence, sent_matrices

ROOT = Path(__file__).resolve().parents[2]


def planned(plan):
    return sorted((p.index, r) for p in plan for r in range(p.repeats))


def pairs(df):
    return sorted(zip(df.point.tolist(), df["repeat"].tolist()))


def check_complete_and_clean(out: Path, plan, kin_tol_mm: float = 1.0) -> pd.DataFrame:
    """Every (point, repeat) once, ok or failed; failed rows null, ok rows whole and at the pose."""
    stop = read_stop(out)
    assert stop["status"] == "complete", stop
    df = load_run(out)
    assert pairs(df) == planned(plan)
    assert set(df.status) <= {"ok", "failed"}
    L = df[INTENSITY_COLUMNS]
    assert L[df.status == "failed"].isna().all().all()
    assert L[df.status == "ok"].notna().all().all()
    ok = df[df.status == "ok"]
    assert ((ok.enc_x_mm - ok.cmd_x_mm).abs() <= kin_tol_mm).all()
    return df


# -- issue 16 item 1: the documented serial faults do not stop an unattended run ----------
# Each case stopped the sweep on the base commit: gantry faults with a GrblProtocolError
# traceback (bad MPos / WCO / Enc field); droplet faults with a fatal refusal of a garbled
# command (`bad argument ( 2\x00255 )`, `bad argument ( :55 )`, a dropped line end merging
# two commands) or a garbled first clock read (a TypeError).
# each case is a whole emulated sweep (10-15 s): two of the corrupt-line seeds are heavy, run
# by CI after the README's suite
GANTRY_CASES = [pytest.param("gantry.serial_corrupt", 3, marks=pytest.mark.heavy),
                pytest.param("gantry.serial_corrupt", 4, marks=pytest.mark.heavy),
                ("gantry.serial_corrupt", 5), ("gantry.serial_drop", 3)]
DROPLET_CASES = [pytest.param("droplet.serial_corrupt", 3, True, 10, 0.3, marks=pytest.mark.heavy),
                 ("droplet.serial_corrupt", 1, False, 4, 0.15),
                 pytest.param("droplet.serial_drop", 1, True, 10, 0.3, marks=pytest.mark.heavy),
                 # a lost line end merging two commands; ~20 s on the shared machine: opt-in
                 pytest.param("droplet.serial_drop", 11, False, 10, 0.3, marks=pytest.mark.long)]


@pytest.mark.parametrize("fault,seed", GANTRY_CASES)
def test_gantry_serial_faults_do_not_stop_the_sweep(tmp_path, capsys, fault, seed):
    out = tmp_path / "g"
    rc = cli_main(["sweep", "--plan", "bearing", "--repeats", "2", "--emulate", "--seed",
                   str(seed), "--fault", f"{fault}=0.001", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    df = check_complete_and_clean(out, make_plan("bearing", repeats=2))
    stop = read_stop(out)
    met = stop["garbled_replies"] + stop["timeouts"] + stop["alarms"]
    assert met + stop["reports_asked_again"] >= 1        # it did meet one: a fault, or a report
    if met:                                              # the line damaged and asked again
        kinds = {e["event"] for e in read_events(out)}
        # a soft-limit alarm: a garbled move target beyond the travel (ALARM:2, unlocked)
        assert kinds & {"gantry_garbled", "gantry_error", "gantry_timeout", "alarm",
                        "soft_limit_alarm"}
    assert (df.status == "ok").all()


@pytest.mark.parametrize("fault,seed,batch,repeats,scale", DROPLET_CASES)
def test_droplet_serial_faults_do_not_stop_the_sweep_and_no_corrupt_matrix_is_kept(
        tmp_path, fault, seed, batch, repeats, scale):
    plan = make_plan("bearing", repeats=repeats, scale=scale)
    cfg = RigConfig(measure=Measure(batch=batch))
    tap = tmp_path / "tap"
    with firmware_sim.start_emulator(seed=seed, faults={fault: 0.003}, tap=tap) as emu:
        res = run_sweep(plan, emu.gantry_port, emu.droplet_port, tmp_path / "run", seed=seed,
                        config=cfg, handle_sigint=False)
    assert res.status == "complete"
    df = check_complete_and_clean(tmp_path / "run", plan)
    assert is_subsequence(accepted_matrices(df), sent_matrices(tap))
    stop = read_stop(tmp_path / "run")
    assert stop["rejected_lines"] + stop["garbled_commands"] > 0
    assert (df[df.status == "failed"].attempts == 5).all()


class ScriptedPort:
    """A port that answers each write with the next scripted bytes."""

    def __init__(self, replies):
        self.replies, self.out, self.written = list(replies), bytearray(), bytearray()

    def write(self, data):
        self.written += data
        if data.endswith(b"\n") and self.replies:
            self.out += self.replies.pop(0)
        return len(data)

    @property
    def in_waiting(self):
        return len(self.out)

    def read(self, n=1):
        got = bytes(self.out[:n])
        del self.out[:n]
        return got

    def close(self):
        pass


def test_a_measurement_whose_echo_names_another_power_is_discarded():
    """On firmware that atoi()s the argument, `rnb_c 255` garbled to `rnb_c 250` measures at the
    wrong power: the echo is the only sign, and the result after it must not be kept."""
    L = np.arange(36).reshape(6, 6) % 200 + 20
    bearing, heading = firmware_angles_deg(L)       # a line that is self-consistent
    result = format_result_line(L, 20.0, bearing, heading, 1) + b"\r\n"
    cfg = RigConfig(measure=Measure(batch=False, checksum=False))
    port = ScriptedPort([b"rnb_c 250\r\n" + result, b"rnb_c 255\r\n" + result])
    dev = SerialDroplet(Link("fake", opener=lambda spec: port), cfg)
    first, second = dev.measure(2, 255)
    assert isinstance(first, EchoMismatch) and "discarded" in str(first)
    assert np.array_equal(second.L, L)          # the exact echo: kept


def test_a_crash_writes_stop_json_with_the_error_and_the_resume_command(tmp_path, capsys,
                                                                      monkeypatch):
    from rig.engine import Engine

    calls = {"n": 0}
    real = Engine._spurious

    def broken(self, res, place):
        calls["n"] += 1
        if calls["n"] == 12:
            raise ZeroDivisionError("float division by zero")
        return real(self, res, place)

    monkeypatch.setattr(Engine, "_spurious", broken)
    out = tmp_path / "run"
    rc = cli_main(["sweep", "--plan", "bearing", "--repeats", "2", "--scale", "0.3",
                   "--emulate", "--seed", "2", "--out", str(out), "-q"])   # -q: no progress lines
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "Traceback" not in err[0]
    resume = f"droplet-rig sweep --resume {out} --emulate"
    assert err[0].endswith(resume) and "ZeroDivisionError: float division by zero" in err[0]
    stop = read_stop(out)
    assert stop["status"] == "error"
    assert stop["error"] == "ZeroDivisionError: float division by zero"
    assert stop["resume"] == resume
    monkeypatch.undo()
    assert cli_main(["sweep", "--resume", str(out), "--emulate"]) == 0   # and it does resume
    check_complete_and_clean(out, make_plan("bearing", repeats=2, scale=0.3))


def test_a_world_the_host_cannot_read_stops_instead_of_failing_every_row(tmp_path, capsys):
    """A 7-sensor Droplet prints 7x7 matrices: every line is rejected; the run must not end
    "complete" with every row failed."""
    world = tmp_path / "seven.toml"
    world.write_text("[platform]\nn = 7\nangles_deg = [0.0, 51.43, 102.86, 154.29, 205.71, "
                     "257.14, 308.57]\n")
    out = tmp_path / "run"
    rc = cli_main(["sweep", "--plan", "bearing", "--repeats", "2", "--scale", "0.3",
                   "--emulate", "--seed", "1", "--world", str(world), "--out", str(out), "-q"])
    err = capsys.readouterr().err
    assert rc == 1 and len(err.strip().splitlines()) == 1
    assert "15 result lines in a row rejected" in err and "expected 6 matrix rows, got 7" in err
    assert read_stop(out)["status"] == "error"
    assert summarize(out)["state"] == "resumable"


# -- issue 16 item 2: one writer at a time, parts never overwritten -------------------------
def test_a_second_writer_is_refused_while_the_first_holds_the_run(tmp_path, capsys):
    store = RunStore.create(tmp_path / "r", {"plan": {"name": "bearing", "params": {}}})
    with pytest.raises(RunLocked, match=rf"another session is writing this run \(pid {os.getpid()}"):
        RunStore.open(tmp_path / "r")
    rc = cli_main(["sweep", "--resume", str(tmp_path / "r"), "--emulate"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "another session is writing this run" in err[0]
    store.close()
    RunStore.open(tmp_path / "r").close()          # released: the next writer gets it


def test_parts_never_overwrite_even_without_the_lock(tmp_path):
    from tests.rig.test_runstore import row
    a = RunStore.create(tmp_path / "r", {"plan": {}, "uid": "u1"})
    b = RunStore(tmp_path / "r", {"plan": {}, "uid": "u1"})   # a writer that skipped the lock
    a.add(row(0, 0))
    b.add(row(0, 1))
    assert a.flush().name == "part-00000.parquet"
    assert b.flush().name == "part-00001.parquet"       # the name was taken: the next one
    assert pairs(load_run(tmp_path / "r")) == [(0, 0), (0, 1)]
    a.close()


@pytest.mark.heavy     # two whole sweeps (10 s); the lock's refusal is tested in the suite
def test_two_concurrent_sweeps_on_one_run_directory_lose_nothing(tmp_path, capsys):
    out = tmp_path / "r"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "lab.cli", "sweep", "--emulate", "--seed", "4"]
    first = subprocess.Popen(cmd + ["--plan", "bearing", "--repeats", "30", "--out", str(out)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    end = time.monotonic() + 60
    while not (out / "start.json").exists() and time.monotonic() < end and first.poll() is None:
        time.sleep(0.02)
    assert first.poll() is None, "the first sweep ended before the second started"
    capsys.readouterr()
    rc = cli_main(["sweep", "--emulate", "--resume", str(out)])      # the second writer
    err2 = capsys.readouterr().err.strip().splitlines()
    still_running = first.poll() is None
    out1, err1 = first.communicate(timeout=180)
    assert first.returncode == 0, err1.decode()
    assert still_running and rc == 2 and len(err2) == 1, err2
    assert "another session is writing this run" in err2[0]
    df = load_run(out)
    assert pairs(df) == planned(make_plan("bearing", repeats=30))   # none twice, none missing
    s = summarize(out)
    assert s["state"] == "complete" and s["duplicates"] == 0


def test_runs_never_says_complete_counts_beside_resumable(tmp_path, capsys):
    from tests.rig.test_runstore import row
    start = {"plan": {"name": "grid", "params": {"range_cm": [10.0], "theta_deg": [0.0],
                                                 "phi_deg": [180.0], "repeats": 3}}}
    s = RunStore.create(tmp_path / "r", start)
    for r in (0, 1, 1):                          # a duplicate (1) and a missing repeat (2)
        s.add(row(0, r))
    s.finish("complete", {})
    s.close()
    summary = summarize(tmp_path / "r")
    assert summary["state"] == "resumable" and summary["measured"] == 2
    assert summary["duplicates"] == 1 and summary["missing"] == 1
    assert cli_main(["runs", str(tmp_path / "r"), "--long"]) == 0
    text = capsys.readouterr().out
    assert "measurements: 2 of 3" in text and "1 duplicate row(s)" in text
    assert "resumable (1 measurement(s) to go" in text


# -- issue 16 item 4: a resume is checked against start.json and recorded -----------------
def _small_run(tmp_path, *extra):
    out = tmp_path / "r"
    rc = cli_main(["sweep", "--plan", "bearing", "--repeats", "2", "--scale", "0.3",
                   "--emulate", "--seed", "1", "--out", str(out), *extra])
    assert rc == 0
    return out


def _edit_start(out, fn):
    start = json.loads((out / "start.json").read_text())
    fn(start)
    (out / "start.json").write_text(json.dumps(start))


def test_a_resume_over_rows_of_another_plan_is_refused(tmp_path, capsys):
    out = _small_run(tmp_path)
    capsys.readouterr()
    _edit_start(out, lambda s: s["plan"]["params"].update(power=250))
    rc = cli_main(["sweep", "--resume", str(out), "--emulate"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert "rows on disk are not the recorded plan's" in err[0] and "power 255" in err[0]
    assert cli_main(["sweep", "--resume", str(out), "--emulate", "--force-resume"]) in (0, 3)


def test_a_resume_with_other_options_is_refused_unless_forced_and_is_recorded(tmp_path, capsys):
    out = tmp_path / "r"
    rc = cli_main(["sweep", "--plan", "bearing", "--repeats", "2", "--scale", "0.3",
                   "--emulate", "--seed", "1", "--fault", "droplet.serial_corrupt=1e-4",
                   "--out", str(out)])
    assert rc == 0
    # make it resumable: drop the last part and the stop record
    part_files(out)[-1].unlink()
    (out / "stop.json").unlink()
    capsys.readouterr()
    for opts, what in ((["--seed", "9"], "--seed 9 (recorded 1)"),
                       (["--fault", "droplet.serial_drop=1e-3"], "--fault"),
                       (["--world", str(ROOT / "data/worlds/paper-ideal.toml")], "--world")):
        rc = cli_main(["sweep", "--resume", str(out), "--emulate", *opts])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and what in err[0] and "--force-resume" in err[0], err
    assert read_start(out)["resumes"] == []                  # a refused resume records nothing
    # the same fault in another spelling is the same fault
    assert cli_main(["sweep", "--resume", str(out), "--emulate", "--fault",
                     "droplet.serial_corrupt=0.0001", "--seed", "1"]) == 0
    start = read_start(out)
    assert len(start["resumes"]) == 1 and start["resumes"][0]["differences"] == []
    assert start["resumes"][0]["given"]["seed"] == 1
    part_files(out)[-1].unlink()
    (out / "stop.json").unlink()
    assert cli_main(["sweep", "--resume", str(out), "--emulate", "--seed", "9",
                     "--force-resume"]) == 0
    last = read_start(out)["resumes"][-1]
    assert last["forced"] is True and last["differences"] == ["--seed 9 (recorded 1)"]
    assert last["given"]["seed"] == 9


# -- issue 17: run metadata, uid, parts that say what they are ----------------------------
def test_meta_uid_and_start_json_in_every_part(tmp_path):
    out = _small_run(tmp_path, "--meta", "operator=ana", "--meta", "trial=3",
                     "--meta", 'tags=["a", "b"]')
    start = read_start(out)
    assert start["md"] == {"operator": "ana", "trial": 3, "tags": ["a", "b"]}
    assert re.fullmatch(r"[0-9a-f]{32}", start["uid"])
    parts = part_files(out)
    assert parts
    for p in parts:
        meta = read_part_metadata(p)
        assert meta["uid"] == start["uid"] and meta["start"] == start
    assert len({read_part_metadata(p)["session"] for p in parts}) == 1


def test_bad_meta_is_a_one_line_error(tmp_path, capsys):
    for bad in ("novalue", "=x"):
        rc = cli_main(["sweep", "--plan", "bearing", "--emulate", "--meta", bad,
                       "--out", str(tmp_path / "r")])
        assert rc == 2 and "--meta" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_run_emulated_takes_md_and_extra_together(tmp_path):
    plan = make_plan("bearing", repeats=1, scale=0.2)
    seen = []
    res = run_emulated(plan, tmp_path / "r", seed=2, md={"sample": "unit 7"},
                       extra={"reproduce": {"quick": True}}, handle_sigint=False,
                       on_row=seen.append)
    assert res.status == "complete"
    start = read_start(tmp_path / "r")
    assert start["md"] == {"sample": "unit 7"} and start["reproduce"] == {"quick": True}
    assert start["emulator"]["seed"] == 2
    df = load_run(tmp_path / "r")
    assert [(r["point"], r["repeat"]) for r in seen] == pairs(df)
    assert [r["l_s1_e2"] for r in seen] == df.l_s1_e2.tolist()


def test_a_flipped_bit_in_a_part_is_a_one_line_error_naming_it(tmp_path, capsys):
    out = _small_run(tmp_path)
    part = part_files(out)[0]
    md = pq.ParquetFile(part).metadata
    col = md.row_group(0).column(md.schema.names.index("l_s2_e3"))
    end = col.data_page_offset + col.total_compressed_size - 1   # inside the data page
    data = bytearray(part.read_bytes())
    data[end] ^= 0x04
    part.write_bytes(bytes(data))
    with pytest.raises(InputError, match=re.escape(str(part)) + ": corrupt part"):
        load_run(out)
    capsys.readouterr()
    assert cli_main(["runs", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(part) in err[0] and "checksum" in err[0]


# -- issue 17: failed rows' matrices are null, and every reader takes that ----------------
def test_failed_rows_are_null_and_readers_take_them(tmp_path, capsys):
    world = tmp_path / "world.toml"
    world.write_text("[ir]\nloss = 0.95\n")
    plan = make_plan("grid", grid={"range_cm": [12.0, 16.0], "theta_deg": [0.0, 45.0],
                                   "phi_deg": [180.0], "repeats": 8})
    res = run_emulated(plan, tmp_path / "r", world=world, seed=8, handle_sigint=False)
    assert res.status == "complete"
    df = load_run(tmp_path / "r")
    failed = df.status == "failed"
    assert failed.any() and (~failed).any()
    assert df.loc[failed, INTENSITY_COLUMNS].isna().all().all()
    assert df.loc[~failed, INTENSITY_COLUMNS].notna().all().all()
    # a column mean over the rows is the mean over the measured ones (no zeros pulled in)
    assert df.l_s0_e0.mean() == pytest.approx(df.loc[~failed, "l_s0_e0"].mean())
    # export: empty cells, read back as NaN
    csv = tmp_path / "r.csv"
    assert cli_main(["export", str(tmp_path / "r"), "--csv", str(csv)]) == 0
    back = pd.read_csv(csv)
    assert back.loc[back.status == "failed", INTENSITY_COLUMNS].isna().all().all()
    text = csv.read_text().splitlines()
    k = 1 + int(np.flatnonzero(~failed.to_numpy())[0])
    assert re.match(r"\d+,\d+,\d+,ok,(True|False),\d+,\d+,", text[k]), text[k][:60]  # counts
    # runs
    assert cli_main(["runs", str(tmp_path / "r"), "--long"]) == 0
    assert f"{int(failed.sum())} failed" in capsys.readouterr().out
    # calibration drops failed rows; evaluation counts them
    from calibration.samples import build_samples
    samples = build_samples([df])
    assert samples.dropped["failed"] == int(failed.sum())
    from analysis.evaluation import measurement_errors, sweep_summary
    from calibration import load_models
    assert int(sweep_summary({"grid": df})["failed"].iloc[0]) == int(failed.sum())
    errs = measurement_errors({"grid": df}, load_models())
    assert len(errs) == int((~failed).sum()) * errs.estimator.nunique()
