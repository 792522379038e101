"""analysis.table: tables of brightness matrices read and written exactly, bad files refused."""

import numpy as np
import pandas as pd
import pytest

from analysis.errors import InputError
from analysis.table import (frame_from_matrices, intensity_columns, matrices_from_frame,
                            read_table, write_table)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_every_double_reads_back_as_written(tmp_path, suffix):
    """Estimates are written as doubles and compared bit for bit: a CSV read must give back
    the very double written, whatever pandas' default parser does with the last digit."""
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.uniform(0, 40, 4000), rng.lognormal(0, 8, 4000),
                        [np.pi, 1 / 3, 5e-324, 1.7976931348623157e308]])
    p = tmp_path / f"t{suffix}"
    write_table(pd.DataFrame({"est_range_cm": x}), p)
    np.testing.assert_array_equal(read_table(p)["est_range_cm"].to_numpy(), x)


def test_matrices_round_trip_row_major(tmp_path):
    L = np.arange(2 * 36, dtype=float).reshape(2, 6, 6)
    df = frame_from_matrices(L)
    assert list(df.columns[:36]) == intensity_columns(6)
    assert df.loc[0, "l_s1_e0"] == 6.0  # sensor 1, emitter 0: row 1 of L
    np.testing.assert_array_equal(matrices_from_frame(df), L)


def test_a_cut_csv_and_a_repeated_column_are_refused(tmp_path):
    p = tmp_path / "cut.csv"
    p.write_text("a,b,c\n1,2,3\n4,5")
    with pytest.raises(InputError, match="no line end"):
        read_table(p)
    q = tmp_path / "dup.csv"
    q.write_text("a,b,a\n1,2,3\n")
    with pytest.raises(InputError, match="'a' appears more than once"):
        read_table(q)
    with pytest.raises(InputError, match="unknown table format"):
        read_table(tmp_path / "x.txt")
