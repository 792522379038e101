"""End to end over real ptys against the emulator: a small sweep, and a sweep killed with
SIGKILL partway then resumed (exactly the planned (point, repeat) set, earlier parts untouched)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

import firmware_sim
from rig import load_run
from lab.cli import main as cli_main
from rig.session import run_sweep
from rig.plans import make_plan, plan_from_params
from rig.runstore import part_files, read_start, read_stop

pytestmark = pytest.mark.skipif(not hasattr(firmware_sim, "start_emulator"),
                                reason="firmware_sim.start_emulator not available")


def planned_pairs(run_dir):
    start = read_start(run_dir)
    plan = plan_from_params(start["plan"]["name"], start["plan"]["params"])
    return sorted((p.index, r) for p in plan for r in range(p.repeats))


def test_small_emulated_sweep_cli(tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli_main(["sweep", "--plan", "sensor", "--scale", "0.02", "--repeats", "100",
                   "--emulate", "--seed", "7", "--out", str(out)])
    assert rc == 0
    df = load_run(out)
    assert sorted(zip(df.point, df["repeat"])) == planned_pairs(out)
    assert (df.status == "ok").mean() > 0.9
    # the default world runs the paper's 264557f console: no sim_clock, no checksums; the
    # virtual time comes from the emulated rig's clock and grows with every matrix
    assert df.t_virtual_s.notna().all() and (df.power == 255).all()
    assert df.sort_values("t_wall_s").t_virtual_s.is_monotonic_increasing
    # the rig really turned: the brightest sensor follows theta
    ok = df[df.status == "ok"]
    assert ok.theta_deg.nunique() == 8
    assert read_stop(out)["status"] == "complete"
    start = read_start(out)
    assert start["devices"]["gantry"]["banner"].startswith("Grbl 1.1h")
    assert start["devices"]["droplet"]["checksum"] is False and start["seed"] == 7
    assert start["devices"]["droplet"]["id"] is None                 # 264557f has no get_id
    capsys.readouterr()
    assert cli_main(["runs", str(out), "--long"]) == 0
    assert "state:        complete" in capsys.readouterr().out
    # a second run into the same directory is refused, nothing touched
    parts = [p.read_bytes() for p in part_files(out)]
    assert cli_main(["sweep", "--plan", "sensor", "--emulate", "--out", str(out)]) == 2
    assert [p.read_bytes() for p in part_files(out)] == parts


@pytest.mark.heavy     # 12 s; the suite keeps the stronger bit-identical kill test (test_kills)
def test_sigkilled_sweep_resumes_without_gaps_or_duplicates(tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text("[run]\nflush_rows = 40\nflush_s = 0.2\n")
    out = tmp_path / "run"
    with firmware_sim.start_emulator(seed=11) as emu:
        cmd = [sys.executable, "-m", "lab.cli", "sweep", "--plan", "range", "--repeats", "150",
               "--gantry", emu.gantry_port, "--droplet", emu.droplet_port, "--config", str(cfg),
               "--out", str(out)]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            deadline = time.monotonic() + 60
            while len(part_files(out)) < 3 and time.monotonic() < deadline:
                assert proc.poll() is None, proc.stderr.read().decode()
                time.sleep(0.01)
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            proc.stderr.close()
        assert proc.returncode == -signal.SIGKILL, "the sweep ended before it could be killed"
        assert read_stop(out) is None                 # killed: no clean stop
        before = {p.name: p.read_bytes() for p in part_files(out)}
        rows_before = load_run(out)
        assert 0 < len(rows_before) < len(planned_pairs(out))
        res = run_sweep(None, emu.gantry_port, emu.droplet_port, out, resume=True,
                        handle_sigint=False)
    assert res.status == "complete"
    df = load_run(out)
    pairs = list(zip(df.point, df["repeat"]))
    assert len(pairs) == len(set(pairs)) and sorted(pairs) == planned_pairs(out)
    for name, data in before.items():                 # parts written before the kill: untouched
        assert (out / "parts" / name).read_bytes() == data
    merged = df.merge(rows_before, on=["point", "repeat"], suffixes=("", "_before"))
    assert len(merged) == len(rows_before)
    assert (merged.l_s0_e0 == merged.l_s0_e0_before).all()
    assert (merged.t_wall_s == merged.t_wall_s_before).all()
    assert read_stop(out)["status"] == "complete"


def test_sim_url_ports(tmp_path):
    pytest.importorskip("firmware_sim.protocol_sim")
    plan = make_plan("range", scale=0.1, repeats=10)
    res = run_sweep(plan, "sim://gantry?rig=rigtest&seed=3", "sim://droplet?rig=rigtest&seed=3",
                    tmp_path / "run", handle_sigint=False)
    assert res.status == "complete"
    assert sorted(zip(*[load_run(tmp_path / "run")[c] for c in ("point", "repeat")])) == \
        planned_pairs(tmp_path / "run")
