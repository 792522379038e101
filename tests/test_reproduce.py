"""rig.reproduce: the output directory's rules, and fit -> evaluate -> report from run
directories (written here from synthetic data, so no sweep runs)."""

import io
import json

import numpy as np
import pytest

from analysis.errors import InputError
from analysis.models import ModelSet
from calibration.synthetic import paper_runs
from rig.reproduce import (MANIFEST, PLANS, QUICK, Options, Reporter, analyse, plan_for,
                           prepare_out)
from rig.runstore import BASE_COLUMNS, RunStore
from synthetic_runs import validation_runs

MODELS = ModelSet.published()


def _write_run(path, name, frame):
    store = RunStore.create(path, {"format": 1, "plan": {"name": name, "params": {}}, "seed": 1})
    for rec in frame.to_dict(orient="records"):
        row = {c: rec.get(c) for c in BASE_COLUMNS}
        for c in ("req_range_cm", "req_theta_deg", "req_phi_deg"):
            row[c] = rec.get(c, rec[c.replace("req_", "")])
        for c in (c for c in BASE_COLUMNS if c.startswith("l_s")):
            row[c] = int(rec[c])
        row["power"] = int(rec.get("power", 255))
        row["sweep"] = name
        store.add(row)
    store.finish("complete", {"rows": len(frame)})


@pytest.fixture(scope="module")
def run_dirs(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro")
    rng = np.random.default_rng(21)
    cal = paper_runs(MODELS, rng, angle_step_deg=9.0, r_step_cm=2.0)
    runs = out / "runs"
    runs.mkdir()
    for name, frame in zip(("sensor", "emitter", "amplitude", "amplitude-low"), cal):
        _write_run(runs / name, name, frame)
    val = validation_runs(MODELS, seed=22, scale=1 / 3, repeats=6, p_failed=0.02,
                          p_spurious=0.0)
    for name, frame in val.items():
        _write_run(runs / name, name, frame.assign(**{c: frame[c].fillna(0)
                                                      for c in frame.columns if c.startswith("l_s")}))
    return out


def test_analyse_writes_models_report_and_summary(run_dirs):
    buf = io.StringIO()
    res = analyse(run_dirs, quick=True, seed=1, world={"seed": 1}, rig={"measure": {"attempts": 5}},
                  source="synthetic run directories", reporter=Reporter(buf, tty=False))
    assert res.status == "complete"
    models = ModelSet.load(res.models)
    assert models.sensor_model.family == "paper-sensor"
    page = res.report.read_text()
    for key in ("4a", "4b", "4c", "5", "6", "7"):
        assert f'id="fig-{key}"' in page
    assert "Quick run" in page and "sensor model S" in page
    s = json.loads(res.summary.read_text())
    assert [c["id"] for c in s["claims"]] == ["C1", "C2", "C3", "C4", "C5"]
    assert {r["run"] for r in s["sweeps"]} == set(PLANS)
    assert "fitting" in buf.getvalue() and "claims:" in buf.getvalue()


def test_prepare_out_never_overwrites_silently(tmp_path):
    fresh = Options(out=tmp_path / "new", quick=True, seed=3)
    manifest, resuming = prepare_out(fresh)
    assert not resuming and (tmp_path / "new" / MANIFEST).is_file()
    # an incomplete reproduce with the same options is continued
    manifest, resuming = prepare_out(Options(out=tmp_path / "new", quick=True, seed=3))
    assert resuming and manifest["sessions"] == 2
    # ... but not with other options
    with pytest.raises(InputError, match="seed"):
        prepare_out(Options(out=tmp_path / "new", quick=True, seed=4))
    # a complete one is an error unless --force
    m = json.loads((tmp_path / "new" / MANIFEST).read_text())
    m["status"] = "complete"
    (tmp_path / "new" / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(InputError, match="complete"):
        prepare_out(Options(out=tmp_path / "new", quick=True, seed=3))
    # a foreign non-empty directory is an error; --force removes only our outputs
    foreign = tmp_path / "foreign"
    (foreign / "runs").mkdir(parents=True)
    (foreign / "keep.txt").write_text("mine")
    (foreign / "summary.json").write_text("{}")
    with pytest.raises(InputError, match="not empty"):
        prepare_out(Options(out=foreign))
    prepare_out(Options(out=foreign, force=True))
    assert (foreign / "keep.txt").read_text() == "mine"
    assert not (foreign / "runs").exists() and not (foreign / "summary.json").exists()
    assert (foreign / MANIFEST).is_file()
    with pytest.raises(InputError, match="no such directory"):
        prepare_out(Options(out=tmp_path / "a" / "b"))


def test_quick_plans_are_small_and_decidable():
    sizes = {}
    for name in PLANS:
        full, quick = list(plan_for(name, False)), list(plan_for(name, True))
        assert len(quick) < len(full)
        sizes[name] = sum(p.repeats for p in quick)
        assert quick[0].repeats == QUICK[name][1]
    assert len(list(plan_for("heading", True))) >= 13          # C5 needs 2n + 1 positions
    assert sum(1 for p in plan_for("range", True) if p.pose.range_cm <= 12) >= 3   # C2
    assert sum(sizes.values()) < 2500
    # the paper's counts: >= 250 / ~150 / ~125 a position
    assert [next(iter(plan_for(n, False))).repeats for n in ("range", "bearing", "heading")] == \
        [250, 150, 125]


def test_reporter_plain_lines_when_not_a_terminal():
    from rig.engine import Progress

    buf = io.StringIO()
    r = Reporter(buf, tty=False)
    r.start_sweep("range", 10, 100)
    for k in range(1, 11):
        r.sweep(Progress(10, 100, positions_done=k, measurements_done=10 * k))
    r.close()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 10 and lines[-1].startswith("  range: 10/10 positions")
