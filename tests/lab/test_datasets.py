"""`estimate` on a partitioned Parquet dataset (lab.datasets): one process partition by partition,
and --dask on a LocalCluster of 2 workers, bitwise equal to each other, and row for row to the
whole table estimated at once to 1e-6 relative."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from analysis.models import ModelSet
from analysis.table import frame_from_matrices
from lab.cli import main
from lab.datasets import is_dataset, partitions
from analysis.forward import brightness


def _frame(seed: int, n: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    models = ModelSet.load(None)
    R, th, ph = rng.uniform(12, 28, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    L = np.clip(np.round(brightness(models, R, th, ph) + rng.normal(0, 2.0, (n, 6, 6))), 0, 255)
    df = frame_from_matrices(L)
    df.insert(0, "row", np.arange(n) + 1000 * seed)
    return df


@pytest.fixture()
def hive(tmp_path):
    """robot=0/part-0, robot=0/part-1, robot=1/part-0 (and markers that are not partitions)."""
    root = tmp_path / "swarm"
    parts = []
    for k, rel in enumerate(("robot=0/part-0.parquet", "robot=0/part-1.parquet",
                             "robot=1/part-0.parquet")):
        df = _frame(k, 9 + 4 * k)
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        df.to_parquet(root / rel, index=False)
        parts.append(df)
    (root / "_SUCCESS").write_text("")
    (root / "robot=1" / ".part-0.parquet.crc").write_text("x")
    return root, pd.concat(parts, ignore_index=True)


def test_a_directory_of_parquet_files_is_a_dataset_in_path_order(hive, tmp_path):
    root, _ = hive
    assert is_dataset(root) and not is_dataset(tmp_path / "nothing")
    assert [p.relative_to(root).as_posix() for p in partitions(root)] == [
        "robot=0/part-0.parquet", "robot=0/part-1.parquet", "robot=1/part-0.parquet"]


def _read(d):
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*.parquet"))}


def test_one_process_and_dask_on_two_workers_write_the_same_bytes(hive, tmp_path, capsys):
    pytest.importorskip("distributed", reason="dask[distributed] is not installed (the [dask] extra)")
    root, whole = hive
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["estimate", str(root), "--method", "ml", "--crlb", "-o", str(a)]) == 0
    assert "wrote 39 rows in 3 partitions" in capsys.readouterr().err
    assert main(["estimate", str(root), "--method", "ml", "--crlb", "--dask", "--workers", "2",
                 "-o", str(b)]) == 0
    assert "wrote 39 rows in 3 partitions" in capsys.readouterr().err
    got_a, got_b = _read(a), _read(b)
    assert list(got_a) == ["robot=0/part-0.parquet", "robot=0/part-1.parquet", "robot=1/part-0.parquet"]
    assert got_a == got_b                                   # bitwise, file by file
    # and row for row what the whole table gives in one piece, to the last few digits: ML's
    # sums over a batch's rows round as the batch falls (one row of 39 here, 2.6e-8 cm off)
    single = tmp_path / "whole.parquet"
    whole.to_parquet(single, index=False)
    assert main(["estimate", str(single), "--method", "ml", "--crlb", "-o",
                 str(tmp_path / "whole-est.parquet")]) == 0
    ref = pd.read_parquet(tmp_path / "whole-est.parquet")
    parted = pd.concat([pd.read_parquet(a / k) for k in got_a], ignore_index=True)
    pd.testing.assert_frame_equal(parted, ref, check_exact=False, rtol=1e-6, atol=1e-9)
    assert (parted["est_flag"] == "ok").mean() > 0.8
    # a hive reader gets the key back from the paths
    import pyarrow.dataset as ds
    keys = ds.dataset(a, format="parquet", partitioning="hive").to_table().column("robot")
    assert sorted(set(keys.to_pylist())) == [0, 1]


def test_a_dataset_needs_an_output_directory_and_a_sane_one(hive, tmp_path, capsys):
    root, _ = hive
    for argv, says in (([], "give -o DIR"),
                       (["-o", str(root / "est")], "inside the input"),
                       (["-o", str(tmp_path / "o"), "--workers", "2"], "go with --dask"),
                       (["-o", str(tmp_path / "o"), "--method", "zz"], "unknown method")):
        assert main(["estimate", str(root), *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    assert main(["estimate", str(root), "-o", str(tmp_path / "full")]) == 2
    assert "--force" in capsys.readouterr().err
    bad = tmp_path / "bad"
    (bad / "k=1").mkdir(parents=True)
    pd.DataFrame({"x": [1.0]}).to_parquet(bad / "k=1" / "p.parquet")
    assert main(["estimate", str(bad), "-o", str(tmp_path / "bad-out")]) == 2
    err = capsys.readouterr().err
    assert "partition" in err and "missing intensity column" in err


def test_quiet_prints_errors_only(hive, tmp_path, capsys):
    """-q: no partition lines and no summary; the partitions are written all the same."""
    root, _ = hive
    out = tmp_path / "q"
    assert main(["-q", "estimate", str(root), "--method", "paper", "-o", str(out)]) == 0
    assert capsys.readouterr().err == ""
    assert len(list(out.rglob("*.parquet"))) == 3
    one = tmp_path / "one.parquet"
    assert main(["-q", "estimate", str(root / "robot=0" / "part-0.parquet"), "--method", "paper",
                 "-o", str(one)]) == 0
    assert capsys.readouterr().err == "" and one.is_file()
