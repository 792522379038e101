"""`droplet-rig calibrate --budget 10m` with every documented fault at 1e-2 on both devices
(docs/reliability.md, "Every fault at 1e-2 on both devices"): round 0 is thinned at a
checkpoint, the calibrate completes unattended (exit 0, models.json, summary.json; or, when
what round 0 measured is too little for the families, exit 1 with that in one line and no
models.json), says the budget ran out in round 0, holds the budget, and has every (point,
repeat) once."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from lab.cli import main
from rig.runstore import load_run, read_stop, summarize

ROOT = Path(__file__).resolve().parents[2]
WORLD = ROOT / "data" / "worlds" / "droplet-2013.toml"
PROBABILITIES = ("serial_drop", "serial_corrupt", "reply_delay_prob", "reply_loss",
                 "port_vanish")


def every_fault_at_1e2(tmp_path: Path) -> Path:
    """The default world with every [faults.droplet] and [faults.gantry] probability at 1e-2
    and both reply delays at 0.5 s."""
    text = WORLD.read_text()
    keys = {"droplet": PROBABILITIES + ("reply_delay_s",),
            "gantry": PROBABILITIES + ("reply_delay_s", "missed_steps", "limit_hit")}
    for dev, names in keys.items():
        head, sep, body = text.partition(f"[faults.{dev}]")
        end = body.find("\n[")
        block, tail = (body, "") if end < 0 else (body[:end], body[end:])
        for key in names:
            value = "0.5" if key == "reply_delay_s" else "0.01"
            block, n = re.subn(rf"(?m)^{key}\s*=\s*[0-9.eE+-]+", f"{key} = {value}", block)
            assert n == 1, (dev, key)
        text = head + sep + block + tail
    path = tmp_path / "f1e2.toml"
    path.write_text(text)
    return path


@pytest.mark.heavy        # about two minutes of emulated calibrate under heavy line noise
def test_calibrate_at_every_fault_1e2_completes_within_its_budget(tmp_path, capsys):
    out = tmp_path / "cal"
    code = main(["calibrate", "--emulate", "--world", str(every_fault_at_1e2(tmp_path)),
                 "--budget", "10m", "--seed", "3", "--out", str(out)])
    err = capsys.readouterr().err
    journal = json.loads((out / "design.json").read_text())
    if code == 0:
        summary = json.loads((out / "summary.json").read_text())
        assert (out / "models.json").is_file()
        assert summary["stopped"] == "budget"
        assert "the budget ran out during round 0" in summary["warning"]
        assert "the fit rests on part of it" in summary["warning"]
        assert "warning: the budget ran out during round 0" in err
    else:
        # at these faults a point can take 15 s, and round 0 can end too thin for the
        # families: then the error says so in one line, and no models.json is written
        assert code == 1 and "ran out in round 0" in err and "too little to fit" in err, err
        assert not (out / "models.json").exists() and journal["stopped"] == "budget"
        summary = {"rig_time_s": sum(summarize(d)["rig_time_s"]
                                     for d in (out / "runs").iterdir())}
    assert summary["rig_time_s"] <= 600.0
    r0 = journal["rounds"][0]
    assert r0["status"] == "cut by the budget" and len(r0["parts"]) == 1    # thinned once
    assert read_stop(out / r0["run"])["stopped"] == "thinned"
    dirs = [out / r0["run"]] + [out / p["run"] for p in r0["parts"]]
    assert sum(summarize(d)["rig_time_s"] for d in dirs) == pytest.approx(summary["rig_time_s"])
    kinds = set()
    for d, plan in zip(dirs, [r0["points"]] + [p["points"] for p in r0["parts"]]):
        df = load_run(d)
        assert not df.duplicated(["point", "repeat"]).any()         # every pair once
        kinds |= {plan[i][5] for i in df["point"]}
    assert kinds == {p[5] for p in r0["points"]}                      # every kind measured
    if code == 0:
        assert summary["measured_matrices"] == sum(len(load_run(d)) for d in dirs)
    assert err.count("came back as") <= 2           # damaged echoes counted, warned once a kind
