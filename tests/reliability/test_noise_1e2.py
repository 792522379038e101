"""Every documented fault at once at 1e-2 on both devices (a bad cable, a flaky hub, a
sticky switch): a sweep completes unattended, every (point, repeat) once, and every accepted
matrix is one the emulator printed (compared in order with its pre-fault tap)."""

from __future__ import annotations

import pytest

import firmware_sim
from rig import load_run
from rig.plans import make_plan
from rig.runstore import read_stop
from rig.session import run_sweep
from rig.testing import accepted_matrices, is_subsequence, sent_matrices

#: every key of [faults.droplet] and [faults.gantry] (docs/world.md) at 1e-2
EVERY_FAULT = {f"{dev}.{key}": 1e-2 for dev in ("droplet", "gantry")
               for key in ("serial_drop", "serial_corrupt", "reply_delay_prob", "reply_loss",
                           "port_vanish")}
EVERY_FAULT.update({"droplet.reply_delay_s": 0.5, "gantry.reply_delay_s": 0.5,
                    "gantry.missed_steps": 1e-2, "gantry.limit_hit": 1e-2})
GRID = {"range_cm": [12.0, 20.0], "theta_deg": [-60.0, 30.0], "phi_deg": [180.0], "repeats": 4}


@pytest.mark.heavy        # about a minute of emulated sweep: CI runs it after the README's suite
def test_every_fault_at_1e2_a_sweep_completes_with_every_pair_once_and_no_corrupt_matrix(
        tmp_path):
    plan = make_plan("grid", grid=GRID)
    tap = tmp_path / "tap"
    with firmware_sim.start_emulator(seed=30, faults=EVERY_FAULT, tap=tap) as emu:
        res = run_sweep(plan, emu.gantry_port, emu.droplet_port, tmp_path / "run", seed=30,
                        handle_sigint=False)
    assert res.status == "complete"
    df = load_run(tmp_path / "run")
    want = sorted((p.index, r) for p in plan for r in range(p.repeats))
    assert sorted(zip(df.point.tolist(), df["repeat"].tolist())) == want
    assert (df.status == "ok").mean() >= 0.9          # measured, not written off
    assert is_subsequence(accepted_matrices(df), sent_matrices(tap))
    counts = read_stop(tmp_path / "run")
    # what the line did is in the record: damaged lines rejected by cause, and repaired
    assert counts["rejected_lines"] == (counts["rejected_syntax"] + counts["rejected_checksum"]
                                        + counts["rejected_estimate"])
    assert counts["rejected_lines"] > 0 and counts["repaired_lines"] > 0
    assert counts["echoes_damaged"] > 0       # counted (the log warns once a kind)
