"""Rig time on the emulated rig is its virtual clock, also on the 264557f console, which
has no ``sim_clock``: the server publishes the clock in a file beside the ports. A gantry
port kept open across runs (``KeptGantry``) spares the next run's homing."""

from __future__ import annotations

import os

import numpy as np
import pytest

import firmware_sim
from rig.plans import make_plan
from rig.runstore import load_run, read_start, summarize
from lab.rigs import run_emulated


def test_the_clock_file_follows_the_virtual_clock_and_goes_with_the_server(tmp_path):
    with firmware_sim.start_emulator(seed=1, directory=tmp_path / "ports") as emu:
        t0 = emu.clock()
        assert t0 is not None and t0 >= 0.0
        path = tmp_path / "ports" / "clock"
        assert path.is_file() and path.stat().st_size == 8
    assert not path.exists()            # the server removed what it wrote


def test_rig_time_on_the_264557f_console_is_virtual_time(tmp_path):
    res = run_emulated(make_plan("grid", grid={"range_cm": [14.0, 18.0], "repeats": 4}),
                       tmp_path / "run", seed=4, handle_sigint=False)
    assert res.status == "complete"
    droplet = read_start(tmp_path / "run")["devices"]["droplet"]
    assert droplet["clock"] is False    # no sim_clock on the paper's firmware
    s = summarize(tmp_path / "run")
    # 8 matrices at >= 0.75 s each on that firmware, plus two moves and homing
    assert s["rig_time_s"] >= 8 * 0.75
    assert s["rig_time_s"] > 5 * s["wall_s"]


def test_settings_are_agreed_value_by_value_over_noisy_reads():
    from rig.config import PLANNING_SETTINGS
    from rig.gantry import GrblError, GrblProtocolError
    from rig.session import agreed_settings
    true = {**PLANNING_SETTINGS, 0: 10.0, 27: 1.0}
    rng = np.random.default_rng(3)
    reads = []

    def read():
        reads.append(1)
        if rng.random() < 0.2:
            raise GrblError(9, "$$")
        out = {}
        for k, v in true.items():
            u = rng.random()
            if u < 0.15:
                continue                                  # a garbled line is missing
            out[k] = v + 1.0 if u < 0.3 else v            # or a flipped digit
        return out

    assert agreed_settings(read) == dict(sorted(true.items()))
    assert 3 <= len(reads) <= 16
    with pytest.raises(GrblProtocolError, match=r"read 16 times: no two agreeing values"):
        agreed_settings(lambda: {k: float(rng.integers(1 << 30)) for k in true})


def _events(run_dir) -> list[str]:
    import json
    return [json.loads(line)["event"] for line in (run_dir / "events.jsonl").open()]


def test_a_kept_gantry_port_starts_the_next_run_without_homing_unless_it_reset(tmp_path):
    from rig.session import KeptGantry, run_sweep
    plan = make_plan("grid", grid={"range_cm": [14.0, 18.0], "repeats": 1})
    keep = KeptGantry()
    with firmware_sim.start_emulator(seed=3, directory=tmp_path / "ports") as emu:
        def run(name):
            res = run_sweep(plan, emu.gantry_port, emu.droplet_port, tmp_path / name, seed=3,
                            handle_sigint=False, rig_clock=emu.clock, keep=keep)
            assert res.status == "complete"
            return res, _events(tmp_path / name)
        first, ev1 = run("a")
        assert "home" in ev1 and first.tally.homings == 1 and keep.position is not None
        second, ev2 = run("b")          # the same port, the machine where "a" left it
        assert "home" not in ev2 and "home_skipped" in ev2 and second.tally.homings == 0
        assert second.tally.rig_time_s < first.tally.rig_time_s
        assert len(load_run(tmp_path / "b")) == 2
        keep.link.reconnect()           # a reopened port: the Arduino reset, position lost
        third, ev3 = run("c")
        assert "home" in ev3 and "home_skipped" not in ev3 and third.tally.homings == 1
    keep.close()
    assert keep.link is None and keep.position is None


def test_a_run_without_a_kept_port_homes_at_its_start_as_before(tmp_path):
    res = run_emulated(make_plan("grid", grid={"range_cm": [14.0], "repeats": 1}),
                       tmp_path / "run", seed=5, handle_sigint=False)
    assert res.status == "complete" and res.tally.homings == 1
    assert "home" in _events(tmp_path / "run")
