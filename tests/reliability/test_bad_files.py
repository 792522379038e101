"""Reliability, round two (issue 16, items 6 and 7), through the real CLI: outputs that cannot
be written, files that are not UTF-8, JSON of the wrong shape, a fit without its calibration
sweeps, empty and text tables (one-line errors, exit 2, never a traceback); and results that
were silently wrong: entries above the ADC ceiling, duplicate columns, a CSV cut inside its
last field, degenerate models files, bit flips in a checksummed Parquet part, and a flag
name that pandas reads back as NaN."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from analysis.estimators import ESTIMATORS, FLAG_NAMES, Flag
from analysis.models import ModelSet
from lab.cli import main as cli_main
from tests.reliability.test_bad_input import ROOT, one_line_error

PUBLISHED = json.loads((ROOT / "data" / "models" / "droplet-2013.json").read_text())


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A small grid run (power 255, two ranges), a small range run, and the grid's CSV."""
    from lab.rigs import run_emulated
    from rig.plans import make_plan
    d = tmp_path_factory.mktemp("round2")
    run_emulated(make_plan("grid", grid={"range_cm": [12.0, 16.0], "repeats": 6}), d / "grid",
                 seed=5, handle_sigint=False)
    run_emulated(make_plan("range", scale=0.1, repeats=1), d / "range", seed=5,
                 handle_sigint=False)
    assert cli_main(["export", str(d / "grid"), "--csv", str(d / "grid.csv")]) == 0
    return d


def copy_run(runs: Path, tmp_path: Path, name: str = "grid") -> Path:
    d = tmp_path / f"copy-{name}"
    shutil.copytree(runs / name, d)
    return d


# -- item 6: outputs that cannot be written ---------------------------------------------------
def _argv(command, runs, out):
    return {"estimate": ["estimate", runs / "grid.csv", "-o", out],
            "export": ["export", runs / "grid", "--csv", out],
            "fit": ["fit", runs / "grid", "-o", out]}[command]


@pytest.mark.parametrize("command", ["estimate", "export", "fit"])
@pytest.mark.parametrize("where", ["a directory", "under a file"])
def test_an_output_that_cannot_be_a_file(runs, tmp_path, capsys, command, where):
    if where == "a directory":
        out = tmp_path / "out.csv"
        out.mkdir()
        word = "is a directory"
    else:
        (tmp_path / "afile").write_text("keep me\n")
        out = tmp_path / "afile" / "out.csv"
        word = "not a directory"
    one_line_error(capsys, _argv(command, runs, out) + ["--force"], must=(word,))
    if where == "under a file":
        assert (tmp_path / "afile").read_text() == "keep me\n"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
@pytest.mark.parametrize("command", ["estimate", "export", "fit"])
def test_an_output_in_a_read_only_directory(runs, tmp_path, capsys, command):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        one_line_error(capsys, _argv(command, runs, ro / "out.csv"), must=("not writable",))
    finally:
        ro.chmod(0o755)


def test_estimate_does_not_overwrite_without_force(runs, tmp_path, capsys):
    out = tmp_path / "out.csv"
    out.write_text("keep me\n")
    one_line_error(capsys, ["estimate", runs / "grid.csv", "-o", out], must=("--force",))
    assert out.read_text() == "keep me\n"
    assert cli_main(["estimate", str(runs / "grid.csv"), "-o", str(out), "--force"]) == 0
    assert len(pd.read_csv(out)) == 12


def test_an_os_error_while_working_is_one_line(runs, tmp_path, capsys, monkeypatch):
    """What the system refuses mid-command (here: a disk full while reading) is one line,
    exit 1, not a traceback."""
    import lab.commands.export as export

    def full(*a, **k):
        raise OSError(28, "No space left on device", str(tmp_path / "x"))
    monkeypatch.setattr(export, "load_run", full)
    one_line_error(capsys, ["export", runs / "grid", "--csv", tmp_path / "o.csv"], rc_expected=1,
                   must=("No space left on device",))


# -- item 6: files that are not UTF-8 -----------------------------------------------------------
@pytest.mark.parametrize("kind", ["grid", "config", "world"])
def test_toml_files_with_invalid_utf8(tmp_path, capsys, kind):
    f = tmp_path / f"{kind}.toml"
    f.write_bytes({"grid": b"range_cm = 12\n# \xff\xfe\n", "config": b"[run]\n# \xc3\x28\n",
                   "world": b"[noise]\n# \xff\n"}[kind])
    opt = {"grid": ["--plan", "grid", "--grid", f], "config": ["--plan", "range", "--config", f],
           "world": ["--plan", "range", "--world", f]}[kind]
    one_line_error(capsys, ["sweep", *opt, "--emulate", "--out", tmp_path / "run"],
                   must=(f.name,))
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("command", ["runs", "resume"])
def test_a_journal_with_invalid_utf8(runs, tmp_path, capsys, command):
    d = copy_run(runs, tmp_path)
    ev = d / "events.jsonl"
    ev.write_bytes(ev.read_bytes() + b'{"event": "\xff\xfe"}\n')
    argv = ["runs", d] if command == "runs" else ["sweep", "--resume", d, "--emulate"]
    one_line_error(capsys, argv, must=("events.jsonl", "UTF-8"))


def test_a_models_file_with_invalid_utf8(runs, tmp_path, capsys):
    m = tmp_path / "models.json"
    m.write_bytes(json.dumps(PUBLISHED).encode()[:-1] + b', "x": "\xff"}')
    one_line_error(capsys, ["estimate", runs / "grid.csv", "--models", m, "-o", tmp_path / "o.csv"],
                   must=("models.json", "UTF-8"))


# -- item 6: JSON of the wrong shape ------------------------------------------------------------
@pytest.mark.parametrize("key,value,word", [
    (("plan",), 5, "plan"),
    (("plan", "params"), 5, "plan.params"),
    (("plan", "name"), [], "plan.name"),
    (("emulator",), "x", "emulator"),
    (("emulator", "seed"), "3", "emulator.seed"),
    (("emulator", "faults"), [5], "emulator.faults"),
    (("config",), {"run": 5}, "config"),
])
@pytest.mark.parametrize("command", ["runs", "resume"])
def test_start_json_of_the_wrong_shape(runs, tmp_path, capsys, key, value, word, command):
    d = copy_run(runs, tmp_path)
    start = json.loads((d / "start.json").read_text())
    node = start
    for k in key[:-1]:
        node = node[k]
    node[key[-1]] = value
    (d / "start.json").write_text(json.dumps(start))
    argv = ["runs", d] if command == "runs" else ["sweep", "--resume", d, "--emulate"]
    one_line_error(capsys, argv, must=("start.json", word))


def _models_file(tmp_path, edit) -> Path:
    d = json.loads(json.dumps(PUBLISHED))
    edit(d)
    p = tmp_path / "models.json"
    p.write_text(json.dumps(d))
    return p


MODEL_EDITS = {
    "params 5": (lambda d: d["sensor"].__setitem__("params", 5), "sensor"),
    "units []": (lambda d: d.__setitem__("units", []), "units"),
    "string gains": (lambda d: d.__setitem__("units", {"sensor_gain": ["1"] * 5 + ["x"]}),
                     "sensor_gain"),
    "string gain": (lambda d: d.__setitem__("units", {"emitter_gain": "abc"}), "emitter_gain"),
    "string offsets": (lambda d: d.__setitem__("units", {"sensor_offset_deg": "abc"}),
                       "sensor_offset_deg"),
    # item 7: accepted before, silently wrong
    "six identical angles": (lambda d: d["platform"].__setitem__("angles_deg", [30] * 6),
                             "angles_deg"),
    "a = 0": (lambda d: d["amplitude"]["255"]["params"].__setitem__("a", 0.0), "amplitude.255"),
    "a < 0": (lambda d: d["amplitude"]["250"]["params"].__setitem__("a", -1100.0),
              "amplitude.250"),
}


@pytest.mark.parametrize("case", list(MODEL_EDITS))
def test_models_files_of_the_wrong_shape_or_degenerate(runs, tmp_path, capsys, case):
    edit, word = MODEL_EDITS[case]
    m = _models_file(tmp_path, edit)
    one_line_error(capsys, ["estimate", runs / "grid.csv", "--models", m, "-o", tmp_path / "o.csv"],
                   must=("models.json", word))
    assert not (tmp_path / "o.csv").exists()


# -- item 6: fit without its calibration sweeps -------------------------------------------------
@pytest.mark.parametrize("name", ["range", "grid"])
def test_fit_without_the_calibration_sweeps(runs, tmp_path, capsys, name):
    line = one_line_error(capsys, ["fit", runs / name, "-o", tmp_path / "m.json"],
                          must=("sensor", "emitter", "amplitude", "missing"))
    assert name in line.split("hold:")[1]          # says what the runs given were
    assert not (tmp_path / "m.json").exists()


# -- item 6: empty and text tables ----------------------------------------------------------------
@pytest.mark.parametrize("crlb", [False, True])
@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_a_table_of_no_rows_gives_a_table_of_no_rows(runs, tmp_path, fmt, crlb):
    """A header alone is a table of no rows: estimating it is an empty table (like a filter on
    an empty input), with every output column, exit 0. An empty export round-trips."""
    df = pd.read_csv(runs / "grid.csv")
    src = tmp_path / f"empty.{fmt}"
    if fmt == "csv":
        src.write_text((runs / "grid.csv").read_text().splitlines()[0] + "\n")
    else:
        df.iloc[:0].to_parquet(src)
    out = tmp_path / "out.csv"
    assert cli_main(["estimate", str(src), "-o", str(out)] + (["--crlb"] if crlb else [])) == 0
    got = pd.read_csv(out)
    assert len(got) == 0 and list(got.columns[:len(df.columns)]) == list(df.columns)
    assert {"est_range_cm", "est_flag"} <= set(got.columns)
    assert ("crlb_range_cm" in got.columns) == crlb


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_numbers_stored_as_text(runs, tmp_path, capsys, fmt):
    df = pd.read_csv(runs / "grid.csv")
    df["l_s2_e3"] = df["l_s2_e3"].astype(str)
    src = tmp_path / f"text.{fmt}"
    if fmt == "csv":
        df.loc[3, "l_s2_e3"] = "12 counts"
        df.to_csv(src, index=False)
    else:
        df.to_parquet(src)
    one_line_error(capsys, ["estimate", src, "-o", tmp_path / "o.csv"],
                   must=("l_s2_e3", "not numeric", "row 3" if fmt == "csv" else "row 0"))


# -- item 7: silent wrong results -------------------------------------------------------------------
@pytest.mark.parametrize("method", sorted(ESTIMATORS))
def test_counts_above_the_adc_ceiling_are_flagged(runs, tmp_path, method):
    df = pd.read_csv(runs / "grid.csv")
    df["l_s0_e5"] = df["l_s0_e5"].astype(float)
    df.loc[0, "l_s0_e5"] = 1e308           # no ADC reports this
    df.loc[1, "l_s3_e2"] = 256             # one above a result line's byte
    src = tmp_path / "in.csv"
    df.to_csv(src, index=False)
    out = tmp_path / "out.csv"
    assert cli_main(["estimate", str(src), "--method", method, "-o", str(out)]) == 0
    got = pd.read_csv(out, keep_default_na=False)
    assert got["est_flag"][:2].tolist() == ["out_of_range"] * 2
    assert got["est_range_cm"][:2].eq("").all()      # NaN, written empty
    assert (got["est_flag"][2:] == "ok").all()
    # a models file's own ceiling is the one used
    d = json.loads(json.dumps(PUBLISHED))
    d["adc_ceiling"] = float(df.loc[2, [c for c in df.columns if c.startswith("l_s")]].max()) - 1
    m = tmp_path / "models.json"
    m.write_text(json.dumps(d))
    assert cli_main(["estimate", str(src), "--method", method, "--models", str(m), "-o", str(out),
                     "--force"]) == 0
    assert pd.read_csv(out)["est_flag"][2] == "out_of_range"


def test_the_library_flags_entries_above_the_models_ceiling():
    m = ModelSet.published()
    import dataclasses
    capped = dataclasses.replace(m, adc_ceiling=200.0)
    L = np.full((2, 6, 6), 20.0)
    L[0, 1, 1] = 201.0
    for name, est in ESTIMATORS.items():
        assert est(L, capped).flag.tolist() == [Flag.OUT_OF_RANGE, Flag.OK], name
        assert est(L, m).flag.tolist()[0] != Flag.OUT_OF_RANGE, name   # no ceiling: no check


@pytest.mark.parametrize("name", ["l_s0_e1", "point"])
def test_a_duplicate_column_is_refused(runs, tmp_path, capsys, name):
    lines = (runs / "grid.csv").read_text().splitlines()
    header = lines[0].split(",")
    header[header.index("sweep")] = name            # the same name twice
    src = tmp_path / "dup.csv"
    src.write_text("\n".join([",".join(header)] + lines[1:]) + "\n")
    one_line_error(capsys, ["estimate", src, "-o", tmp_path / "o.csv"], must=(repr(name), "more than once"))


def test_a_duplicate_column_in_parquet_is_refused(runs, tmp_path, capsys):
    import pyarrow as pa
    t = pq.read_table(next((runs / "grid" / "parts").glob("*.parquet")))
    t = t.append_column("l_s0_e0", t.column("l_s0_e0"))
    pq.write_table(t, tmp_path / "dup.parquet")
    assert isinstance(t, pa.Table)
    one_line_error(capsys, ["estimate", tmp_path / "dup.parquet", "-o", tmp_path / "o.csv"],
                   must=("dup.parquet", "l_s0_e0"))


def test_a_csv_cut_inside_its_last_field_is_refused(runs, tmp_path, capsys):
    """Every field of the last row is there, but the last is cut ("grid" -> "gr", or a number
    losing digits). Rule: a CSV's rows end with a line end; a last row without one may be cut,
    unless its last field is a closed quote. A complete file without it: add the newline."""
    text = (runs / "grid.csv").read_text()
    assert text.endswith("\n")
    cut = tmp_path / "cut.csv"
    cut.write_text(text[:-3])
    one_line_error(capsys, ["estimate", cut, "-o", tmp_path / "o.csv"], must=("cut.csv", "line end"))
    whole = tmp_path / "whole.csv"
    whole.write_text(text)
    assert cli_main(["estimate", str(whole), "-o", str(tmp_path / "o.csv")]) == 0
    quoted = tmp_path / "quoted.csv"
    df = pd.read_csv(runs / "grid.csv")
    df.to_csv(quoted, index=False, quoting=1, lineterminator="\n")
    quoted.write_text(quoted.read_text().rstrip("\n"))     # ends in a closed quote
    assert cli_main(["estimate", str(quoted), "-o", str(tmp_path / "q.csv")]) == 0


def _flip_inside_a_page(part: Path, table) -> None:
    """Flip one bit of a float64 stored once in the file (plain, so inside a data page: not
    a statistic, which holds only minima and maxima)."""
    data = bytearray(part.read_bytes())
    for name in table.column_names:
        col = table.column(name)
        if str(col.type) != "double":
            continue
        for v in col.to_pylist()[1:-1]:
            b = np.float64(v).tobytes()
            if v is not None and bytes(data).count(b) == 1:
                i = bytes(data).find(b)
                data[i + 3] ^= 0x10
                part.write_bytes(bytes(data))
                return
    raise AssertionError("no float stored once")


@pytest.mark.parametrize("command", ["runs", "export", "estimate"])
def test_bit_flips_in_a_checksummed_part_are_detected(runs, tmp_path, capsys, command):
    d = copy_run(runs, tmp_path)
    part = sorted((d / "parts").glob("part-*.parquet"))[0]
    table = pq.read_table(part)
    pq.write_table(table, part, write_page_checksum=True, compression="none",
                   use_dictionary=False)
    _flip_inside_a_page(part, table)
    assert not pq.read_table(part).equals(table)         # read silently, and wrong
    argv = {"runs": ["runs", d], "export": ["export", d, "--csv", tmp_path / "o.csv"],
            "estimate": ["estimate", part, "-o", tmp_path / "o.csv"]}[command]
    one_line_error(capsys, argv, must=(part.name,))


def test_the_not_finite_flag_reads_back_as_a_string(tmp_path):
    assert FLAG_NAMES[1] == "not_finite" and Flag(1) is Flag.NOT_FINITE
    assert "nan" not in FLAG_NAMES.values()
    L = np.full((2, 36), 20.0)
    L[0, 4] = np.nan
    src = tmp_path / "in.csv"
    pd.DataFrame(L, columns=[f"l_s{i}_e{j}" for i in range(6) for j in range(6)]).to_csv(
        src, index=False)
    out = tmp_path / "out.csv"
    assert cli_main(["estimate", str(src), "-o", str(out)]) == 0
    flags = pd.read_csv(out)["est_flag"]           # pandas' default NaN strings
    assert flags.tolist() == ["not_finite", "ok"] and flags.notna().all()
