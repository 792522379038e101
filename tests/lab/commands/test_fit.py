"""models.json (load_models/save_models), Fig. 4, the text report and `droplet-rig fit`."""

import json

import matplotlib
import numpy as np
import pytest

from analysis.errors import InputError
from analysis.models import ModelSet
from calibration import fit_report_text, fit_runs, load_models, save_models
from calibration.figures import figures, save_figures
from calibration.synthetic import paper_runs
from lab.cli import main


def write_run_dir(path, frame):
    """A run directory as the rig writes it: start.json and parts/part-00000.parquet."""
    (path / "parts").mkdir(parents=True)
    (path / "start.json").write_text(json.dumps({"plan": {"name": str(frame["sweep"].iloc[0])}}))
    frame.drop(columns=["run"], errors="ignore").to_parquet(path / "parts" / "part-00000.parquet", index=False)


@pytest.fixture(scope="module")
def small_runs():
    """The four sweeps, coarse (3.6 deg, 8 mm, a third of the pairs): enough for a CLI check."""
    pairs = [(i, j) for i in range(6) for j in range(6) if (i + j) % 3 == 0]
    return paper_runs(ModelSet.published(), np.random.default_rng(9), angle_step_deg=3.6, r_step_cm=0.8,
                      pairs=pairs, low_pairs=pairs)


@pytest.fixture(scope="module")
def small_report(small_runs):
    return fit_runs(small_runs)


@pytest.fixture
def run_dirs(tmp_path, small_runs):
    dirs = []
    for f in small_runs:
        d = tmp_path / "runs" / f["run"].iloc[0]
        write_run_dir(d, f)
        dirs.append(d)
    return dirs


# -- models.json ----------------------------------------------------------------------------

def test_load_models_default_is_published():
    m = load_models()
    assert m.sensor_model.params == {"c0": 1.0, "c4": 1.0, "k": 0.125}
    assert m.amplitude_models[255].params == {"a": 14000.0, "r0": 3.0, "c": -1.0}


def test_save_and_load_round_trip(tmp_path, small_report):
    p = tmp_path / "models.json"
    save_models(small_report, p)
    m = load_models(p)
    for key in ("fit", "provenance", "stand_ins", "noise_detail"):
        assert key in m.extra
    assert m.sensor_model == small_report.models.sensor_model
    assert m.amplitude_models == small_report.models.amplitude_models
    np.testing.assert_allclose(m.sensor_gain, small_report.models.sensor_gain)
    assert m.noise == small_report.models.noise
    assert m.adc_ceiling == small_report.models.adc_ceiling
    cov = m.extra["fit"]["covariance"]
    assert len(cov["names"]) == len(cov["matrix"]) == small_report.fit.p
    assert [p.name for p in tmp_path.iterdir()] == ["models.json"]     # no temporary left behind
    # a ModelSet saves too, and loads back equal
    save_models(m, tmp_path / "again.json")
    assert load_models(tmp_path / "again.json").emitter_model == m.emitter_model


def test_save_refuses_to_overwrite(tmp_path):
    p = tmp_path / "models.json"
    p.write_text("keep")
    with pytest.raises(InputError, match="exists"):
        save_models(load_models(), p)
    assert p.read_text() == "keep"
    save_models(load_models(), p, force=True)
    assert load_models(p).sensor_model == load_models().sensor_model


def test_save_keeps_a_file_that_appears_while_writing_and_writes_mode_0644(tmp_path, monkeypatch):
    import os
    import stat

    from analysis import files

    p = tmp_path / "models.json"
    real = files.write_atomic_with

    def racing(path, writer, **kw):          # someone else's models.json lands meanwhile
        p.write_text("theirs")
        return real(path, writer, **kw)

    monkeypatch.setattr(files, "write_atomic_with", racing)
    with pytest.raises(InputError, match="exists"):
        save_models(load_models(), p)
    assert p.read_text() == "theirs"
    assert [q.name for q in tmp_path.iterdir()] == ["models.json"]
    monkeypatch.setattr(files, "write_atomic_with", real)
    old = os.umask(0o077)
    try:
        save_models(load_models(), tmp_path / "mine.json")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "mine.json").stat().st_mode) == 0o644   # like the report


def _published_dict():
    return load_models().to_dict()


@pytest.mark.parametrize("edit,message", [
    (lambda d: d["sensor"]["params"].update(k=float("nan")), "NaN"),
    (lambda d: d["emitter"].update(family="gaussian-blob"), "unknown family"),
    (lambda d: d.pop("amplitude"), "missing 'amplitude'"),
])
def test_bad_models_files_are_input_errors(tmp_path, edit, message):
    d = _published_dict()
    edit(d)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))          # json writes NaN as the bare word NaN
    with pytest.raises(InputError, match=message):
        load_models(p)
    with pytest.raises(InputError):
        save_models(d, tmp_path / "out.json")
    assert not (tmp_path / "out.json").exists()


# -- figures and report ---------------------------------------------------------------------

def test_figures_draw_model_data_and_stand_ins(tmp_path, small_report):
    assert matplotlib.get_backend().lower() == "agg"
    figs = figures(small_report)
    assert set(figs) == {"4a", "4b", "4c"}
    for name, fig in figs.items():
        ax = fig.axes[0]
        styles = [ln.get_linestyle() for ln in ax.get_lines()]
        assert "-" in styles and "--" in styles, name
        assert ax.containers, name                  # the error bars
        assert "(deg)" in ax.get_xlabel() or "(cm)" in ax.get_xlabel()
    thin = [ln.get_linewidth() for ln in figs["4c"].axes[0].get_lines() if ln.get_linestyle() == "-"]
    assert min(thin) < max(thin)                    # the low-power model is the thin line
    paths = save_figures(small_report, tmp_path / "figs")
    names = [f"4{x}" for x in "abc"] + [f"noise-{p}" for p in small_report.samples.powers]
    assert sorted(p.name for p in paths) == sorted(f"fig{n}.{e}" for n in names for e in ("png", "svg"))
    assert all(p.stat().st_size > 1000 for p in paths)


def test_text_report_lists_everything(small_report):
    text = fit_report_text(small_report)
    for needle in ("sensor.c4", "emitter.k", "amplitude.255.r0", "amplitude.250.a", "+-", "chi2/dof",
                   "AIC", "BIC", "sqrt-cos", "inverse-square", "delta AIC", "Noise model",
                   "saturation at power 255", "zero mean", "Per-unit calibration"):
        assert needle in text, needle
    assert "/tmp" not in text and "/work" not in text


# -- the CLI ----------------------------------------------------------------------------------

def test_cli_fit_writes_models_report_and_figures(tmp_path, run_dirs, capsys):
    out = tmp_path / "models.json"
    rc = main(["fit", *map(str, run_dirs), "-o", str(out), "--report", str(tmp_path / "fit.txt"),
               "--figures", str(tmp_path / "figs"), "--no-stand-ins"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "fit: wrote" in err
    m = load_models(out)
    prov = m.extra["provenance"]
    assert sorted(r["run"] for r in prov["runs"]) == ["amplitude", "amplitude-low", "emitter", "sensor"]
    assert prov["entries_used"] > 1000
    assert str(tmp_path) not in out.read_text()      # no machine paths in the file
    assert "Goodness of fit" in (tmp_path / "fit.txt").read_text()
    assert {oct(p.stat().st_mode & 0o777) for p in (out, tmp_path / "fit.txt")} == {"0o644"}
    assert (tmp_path / "figs" / "fig4c.svg").is_file()
    # the fitted file drives an estimator
    assert m.amplitude(15.0, 255) == pytest.approx(14000 / 144 - 1, rel=0.05)


def _one_line_error(capsys, rc):
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()          # progress lines may come first
    errors = [ln for ln in lines if ln.startswith("droplet-rig: error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], err
    assert all(ln.startswith("fit: ") for ln in lines[:-1]), err
    return errors[0]


def test_cli_missing_dir(tmp_path, capsys):
    rc = main(["fit", str(tmp_path / "nope"), "-o", str(tmp_path / "m.json")])
    assert "no such run directory" in _one_line_error(capsys, rc)
    assert not (tmp_path / "m.json").exists()


def test_cli_empty_run(tmp_path, capsys):
    d = tmp_path / "empty"
    (d / "parts").mkdir(parents=True)
    (d / "start.json").write_text("{}")
    rc = main(["fit", str(d), "-o", str(tmp_path / "m.json")])
    assert "empty run" in _one_line_error(capsys, rc)
    assert not (tmp_path / "m.json").exists()


def test_cli_refuses_to_overwrite(tmp_path, run_dirs, capsys):
    out = tmp_path / "m.json"
    out.write_text("precious")
    rc = main(["fit", *map(str, run_dirs), "-o", str(out)])
    assert "exists" in _one_line_error(capsys, rc)
    assert out.read_text() == "precious"


def test_cli_all_rows_failed(tmp_path, small_runs, capsys):
    dirs = []
    for k, run in enumerate(small_runs):        # every calibration sweep, every row failed
        f = run.copy()
        f["status"] = "failed"
        write_run_dir(tmp_path / f"failed{k}", f)
        dirs.append(str(tmp_path / f"failed{k}"))
    rc = main(["fit", *dirs, "-o", str(tmp_path / "m.json")])
    assert "no usable rows" in _one_line_error(capsys, rc)
    assert not (tmp_path / "m.json").exists()


def test_cli_nan_models_file_is_one_line_error(tmp_path, capsys):
    d = _published_dict()
    d["amplitude"]["255"]["params"]["a"] = float("nan")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(d))
    table = tmp_path / "m.csv"
    table.write_text(",".join(f"l_s{i}_e{j}" for i in range(6) for j in range(6)) + "\n" + ",".join(["5"] * 36) + "\n")
    rc = main(["estimate", str(table), "--models", str(bad)])
    assert "NaN" in _one_line_error(capsys, rc)


def test_cli_fit_quiet_prints_errors_only(tmp_path, run_dirs, capsys):
    """-q: the fit's stage lines are not printed; the file is written all the same."""
    out = tmp_path / "m.json"
    assert main(["-q", "fit", *map(str, run_dirs), "-o", str(out)]) == 0
    assert out.is_file()
    assert capsys.readouterr().err == ""
    rc = main(["-q", "fit", *map(str, run_dirs), "-o", str(out)])
    assert rc != 0 and "already exists" in capsys.readouterr().err    # errors still print
