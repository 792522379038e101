"""Reliability against the emulated rig's faults (real ptys): serial corruption and dropped
bytes (no corrupt matrix accepted: checked against the emulator's own record of what it
sent), IR loss, ports that vanish and come back or never return, gantry alarms and missed
steps, and GRBL's extra ``ok`` after ``ALARM:2``."""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest
import serial

import firmware_sim
from rig import load_run
from lab.cli import main as cli_main
from rig.config import RigConfig, Run, Timeouts
from rig.result_line import parse_result_line, strip_checksum
from rig.session import run_sweep
from lab.rigs import run_emulated
from rig.gantry import GrblAlarm, GrblClient
from rig.link import Link
from rig.plans import make_plan
from rig.runstore import read_events, read_start, read_stop
from rig.testing import accepted_matrices, is_subsequence, sent_matrices

GRID = {"range_cm": [10.0, 15.0, 20.0], "theta_deg": [-60.0, 0.0, 60.0], "phi_deg": [180.0],
        "repeats": 30}


def planned(plan):
    return sorted((p.index, r) for p in plan for r in range(p.repeats))


def pairs(df):
    return sorted(zip(df.point.tolist(), df["repeat"].tolist()))


def test_subsequence_check_catches_a_corrupted_digit():
    """The truth comparison below has teeth: one changed entry is not in what was sent."""
    sent = [tuple(range(36)), tuple(range(1, 37)), tuple(range(2, 38))]
    assert is_subsequence([sent[0], sent[2]], sent)
    bad = list(sent[1])
    bad[7] ^= 1
    assert not is_subsequence([sent[0], tuple(bad)], sent)
    assert not is_subsequence([sent[2], sent[0]], sent)           # order matters too


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["droplet.serial_corrupt", "droplet.serial_drop"])
def test_serial_faults_never_let_a_corrupt_matrix_through(tmp_path, fault):
    plan = make_plan("grid", grid=GRID)
    tap = tmp_path / "tap"
    # seed 21 draws a corrupted rnb_c argument: a retried attempt, not a fatal refusal
    with firmware_sim.start_emulator(seed=21, faults={fault: 1e-3}, tap=tap) as emu:
        res = run_sweep(plan, emu.gantry_port, emu.droplet_port, tmp_path / "run", seed=21,
                        handle_sigint=False)
    assert res.status == "complete"
    start, stop = read_start(tmp_path / "run"), read_stop(tmp_path / "run")
    # the default world runs the 264557f console: no checksums, so a corrupted line is caught
    # by its echo and by its printed bearing/heading disagreeing with its matrix
    assert start["devices"]["droplet"]["checksum"] is False
    df = load_run(tmp_path / "run")
    assert pairs(df) == planned(plan)                                # none missing, none twice
    sent = sent_matrices(tap)
    acc = accepted_matrices(df)
    assert len(acc) == len(df[df.status == "ok"]) > 0
    assert is_subsequence(acc, sent), "an accepted matrix is not one the emulator sent"
    # every failed attempt was retried and counted by its cause
    failures = (stop["rejected_lines"] + stop["garbled_commands"] + stop["rnb_errors"]
                + stop["timeouts"] + stop["background"])
    assert int(df.attempts.sum()) - int((df.status == "ok").sum()) == failures
    assert stop["rejected_lines"] > 0 and stop["retries"] == int((df.attempts - 1).sum())
    assert (df[df.status == "failed"].attempts == 5).all()
    print(f"{fault}=1e-3: {len(sent)} result lines sent, {len(acc)} accepted, "
          f"{stop['rejected_lines']} rejected, {stop['retries']} retries, "
          f"{stop['rnb_errors']} firmware errors, {stop['timeouts']} timeouts")


def test_without_faults_every_sent_matrix_is_accepted(tmp_path):
    plan = make_plan("grid", grid={**GRID, "repeats": 10})
    tap = tmp_path / "tap"
    with firmware_sim.start_emulator(seed=22, tap=tap) as emu:
        run_sweep(plan, emu.gantry_port, emu.droplet_port, tmp_path / "run", handle_sigint=False)
    df = load_run(tmp_path / "run")
    assert accepted_matrices(df) == sent_matrices(tap)
    assert read_stop(tmp_path / "run")["rejected_lines"] == 0


def test_runs_reports_the_fault_counts(tmp_path, capsys):
    out = tmp_path / "run"
    grid = tmp_path / "grid.toml"
    grid.write_text("range_cm = [12.0, 16.0]\ntheta_deg = [0.0, 45.0]\nrepeats = 25\n")
    rc = cli_main(["sweep", "--plan", "grid", "--grid", str(grid), "--emulate", "--seed", "4",
                   "--fault", "droplet.serial_corrupt=1e-3", "--out", str(out)])
    assert rc == 0
    assert read_start(out)["emulator"]["faults"] == ["droplet.serial_corrupt=1e-3"]
    stop = read_stop(out)
    capsys.readouterr()
    assert cli_main(["runs", str(out), "--long"]) == 0
    text = capsys.readouterr().out
    assert f"faults:       {stop['rejected_lines']} corrupt lines rejected" in text
    assert stop["rejected_lines"] > 0


@pytest.mark.parametrize("loss", [0.5, 0.95])
def test_ir_loss_every_position_measured_or_reported_failed(tmp_path, loss):
    world = tmp_path / "world.toml"
    world.write_text(f"[ir]\nloss = {loss}\n")
    plan = make_plan("grid", grid={**GRID, "range_cm": [12.0], "repeats": 12})
    res = run_emulated(plan, tmp_path / "run", world=world, seed=8, handle_sigint=False)
    assert res.status == "complete"
    df = load_run(tmp_path / "run")
    stop = read_stop(tmp_path / "run")
    assert pairs(df) == planned(plan)                   # nothing silently missing
    assert set(df.status) <= {"ok", "failed"}
    assert (df.attempts.between(1, 5)).all()
    assert (df[df.status == "failed"].attempts == 5).all()
    assert stop["failed"] == int((df.status == "failed").sum())
    assert stop["ok"] + stop["failed"] == len(df)
    if loss > 0.9:                                      # 0.95^5 per rnb_c: failures must show
        assert stop["failed"] > 0 and stop["rnb_errors"] > 0
    else:
        assert (df.status == "ok").mean() > 0.99


def test_ports_that_vanish_mid_command_and_return_are_reopened(tmp_path):
    world = tmp_path / "world.toml"
    world.write_text("[faults.droplet]\nport_vanish = 0.08\nport_return_s = 0.3\n"
                     "[faults.gantry]\nport_vanish = 0.08\nport_return_s = 0.3\n")
    plan = make_plan("grid", grid={**GRID, "repeats": 8})
    res = run_emulated(plan, tmp_path / "run", world=world, seed=3, handle_sigint=False,
                       config=RigConfig(timeouts=Timeouts(reconnect_s=10.0)))
    assert res.status == "complete"
    df = load_run(tmp_path / "run")
    assert pairs(df) == planned(plan)
    events = read_events(tmp_path / "run")
    reconnects = [e for e in events if e["event"] == "reconnect"]
    assert len(reconnects) == res.tally.reconnects >= 1
    # after each reconnect of the gantry it was homed again before the point was redone; a
    # Droplet port that came back leaves the gantry (its port, controller and position) be
    kinds = [e["event"] for e in events]
    for i, e in enumerate(events):
        if e["event"] == "reconnect" and e["error"].startswith("gantry"):
            assert "home" in kinds[i + 1:i + 3]
    assert any(e["event"] == "reconnect" and e["error"].startswith("droplet") for e in events)
    ok = df[df.status == "ok"]
    assert (abs(ok.enc_x_mm - ok.cmd_x_mm) <= 1.0).all()


def test_a_port_that_never_returns_stops_cleanly_with_a_resume_command(tmp_path, capsys):
    world = tmp_path / "world.toml"
    world.write_text("[droplet]\nfirmware = \"extended\"\n"   # rnb_n: rows before the vanish
                     "[faults.droplet]\nport_vanish = 0.08\nport_return_s = -1\n")
    cfg = tmp_path / "rig.toml"
    cfg.write_text("[timeouts]\nreconnect_s = 1.0\n")
    grid = tmp_path / "grid.toml"
    grid.write_text("range_cm = [10.0, 15.0]\ntheta_deg = [0.0, 30.0, 60.0]\nrepeats = 20\n")
    out = tmp_path / "run"
    # seed 10: the first vanish falls after rows are on disk (one during the handshake would
    # leave no run to resume; which line draws it depends on the seed)
    rc = cli_main(["sweep", "--plan", "grid", "--grid", str(grid), "--emulate", "--seed", "10",
                   "--world", str(world), "--config", str(cfg), "--out", str(out), "-q"])
    err = capsys.readouterr().err                   # -q: the error line only, no progress
    assert rc == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    assert lines[0].endswith(f"resume with: droplet-rig sweep --resume {out} --emulate "
                             f"--config {cfg}")
    stop = read_stop(out)
    assert stop["status"] == "port_lost" and "did not come back" in stop["error"]
    df = load_run(out)
    assert len(df) == stop["rows"] > 0                      # the data so far is on disk
    assert (df.status == "ok").all()


def test_gantry_alarms_and_missed_steps_halt_record_rehome_and_remeasure(tmp_path):
    world = tmp_path / "world.toml"
    world.write_text("[faults.gantry]\nlimit_hit = 0.15\nmissed_steps = 0.15\n"
                     "missed_steps_mm = 3.0\n")
    plan = make_plan("grid", grid={**GRID, "repeats": 10})
    res = run_emulated(plan, tmp_path / "run", world=world, seed=5, handle_sigint=False,
                       config=RigConfig(run=Run(max_recoveries=20)))
    assert res.status == "complete"
    c = res.tally
    assert c.alarms >= 1 and c.missed_steps >= 1
    assert c.homings >= 1 + c.alarms + c.missed_steps
    events = read_events(tmp_path / "run")
    alarms = [e for e in events if e["event"] == "alarm"]
    missed = [e for e in events if e["event"] == "missed_steps"]
    assert len(alarms) == c.alarms and len(missed) == c.missed_steps
    assert all("ALARM:1" in e["error"] for e in alarms)
    assert all(abs(e["enc_x_mm"] - e["cmd_x_mm"]) > 1.0 for e in missed)
    df = load_run(tmp_path / "run")
    assert pairs(df) == planned(plan)
    # every row was taken at a pose the encoder confirmed
    assert (abs(df.enc_x_mm - df.cmd_x_mm) <= 1.0).all()
    for e in alarms + missed:          # the interrupted point was measured in full again
        assert len(df[df.point == e["point"]]) == 10


def test_after_alarm_2_nothing_is_answered_until_the_reset():
    """GRBL 1.1h answers nothing after ALARM:2, not the line that raised it, not ``?``,
    until a soft reset (protocol.c's critical-event loop). The client must not wait for
    a reply that never comes, and after the reset each command reads its own reply."""
    serial.protocol_handler_packages.append("firmware_sim")
    link = Link("sim://gantry?rig=alarm2trap&seed=1")
    try:
        g = GrblClient(link, line_timeout=2.0)
        g.wait_banner()                           # the open reset the controller
        g.unlock()
        t0 = time.monotonic()
        with pytest.raises(GrblAlarm) as ei:
            g.command("G53 G0 X-300")             # beyond the 265 mm travel: soft limit
        assert ei.value.code == 2 and time.monotonic() - t0 < 1.0   # no wait for an 'ok'
        with pytest.raises(GrblAlarm, match="locked"):
            g.status()
        g.soft_reset()
        g.unlock()                                # $X: its own [MSG:Caution: Unlocked], ok
        build = g.command("$I")
        assert any(line.startswith("[VER:") for line in build), build
        assert g.status().state == "Idle"
    finally:
        link.close()
        from firmware_sim.protocol_sim import release_rig
        release_rig("alarm2trap")
