"""Tables: the named columns of CSV and Parquet files, with positions in every error."""

import gzip

import numpy as np
import pytest

from flowbelief.data.tables import (
    TrajectoryImportError,
    column_labels,
    column_numbers,
    columns_of,
    read_table,
)


def test_csv_columns_lines_and_values(tmp_path):
    path = tmp_path / "t.csv.gz"
    with gzip.open(path, "wt") as handle:
        handle.write("id,t,x,unused\na,0,1.5,z\n\nb,1,2e3,z\n")
    assert columns_of(path) == ["id", "t", "x", "unused"]
    table = read_table(path, ["id", "x"])
    assert table.format == "csv" and table.rows == 2 and set(table.columns) == {"id", "x"}
    assert table.where(1) == f"{path}, line 4"  # the blank line is skipped, not renumbered
    values, _ = column_numbers(table, "x", column_labels(table, "id"))
    np.testing.assert_array_equal(values, [1.5, 2000.0])


def test_parquet_columns_and_iso_times(tmp_path):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    path = tmp_path / "t.parquet"
    pq.write_table(pa.table({"t": ["2024-05-01T12:00:00", "2024-05-01T12:00:02.5"],
                             "x": [1.0, 2.0]}), path)
    assert columns_of(path) == ["t", "x"]
    table = read_table(path, ["t"])
    assert table.where(0) == f"{path}, row 1"
    times, how = column_numbers(table, "t", None, is_time=True)
    np.testing.assert_allclose(times - times[0], [0.0, 2.5])
    assert "ISO 8601" in how


@pytest.mark.parametrize("text, column, part", [
    ("id,x\na,1\nb,oops\n", "x", "line 3 (trajectory 'b'), column 'x': 'oops' is not a number"),
    ("id,x\na,1\nb,\n", "x", "line 3 (trajectory 'b'), column 'x'"),
    ("id,x\na,1\nb,inf\n", "x", "infinite"),
    ("id,x\n,1\n", "id", "line 2, column 'id': the trajectory id is missing"),
])
def test_bad_values_name_file_line_and_column(tmp_path, text, column, part):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    table = read_table(path, ["id", "x"])
    with pytest.raises(TrajectoryImportError) as error:
        labels = column_labels(table, "id")
        column_numbers(table, column, labels)
    assert part in str(error.value) and str(path) in str(error.value), str(error.value)


def test_unknown_columns_and_formats_are_refused(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("id,x\na,1\n")
    with pytest.raises(TrajectoryImportError, match="no column 'y'.*'id', 'x'"):
        read_table(path, ["y"])
    with pytest.raises(TrajectoryImportError, match="no such file"):
        columns_of(tmp_path / "missing.csv")
    (tmp_path / "t.dat").write_text("id,x\na,1\n")
    with pytest.raises(TrajectoryImportError, match="cannot tell the format"):
        columns_of(tmp_path / "t.dat")
    assert columns_of(tmp_path / "t.dat", format="csv") == ["id", "x"]


def test_arrow_reads_a_csv_and_finds_its_lines_only_when_asked(tmp_path, monkeypatch):
    from flowbelief.data.formats import csv as csv_format

    path = tmp_path / "t.csv"
    path.write_text('\n\nid,x,note\na,1,"one\nline more"\n,,\n\nb, 2 ,\n c ,3e0,"x"\n')
    scans = []
    real = csv_format._open_text
    monkeypatch.setattr(csv_format, "_open_text", lambda p: scans.append(p) or real(p))
    table = read_table(path, ["id", "x"])
    assert table.lines is None and table.rows == 3 and len(scans) == 1  # the header only
    labels = column_labels(table, "id")
    assert labels.tolist() == ["a", "b", "c"]
    values, how = column_numbers(table, "x", labels)
    np.testing.assert_array_equal(values, [1.0, 2.0, 3.0])
    assert how == "numbers" and len(scans) == 1  # no line was needed: none was counted
    assert [table.where(k) for k in (2, 0, 1)] == [f"{path}, line {n}" for n in (9, 5, 8)]
    # columns_of reads the header alone: a bad row further down is read_table's business
    path.write_text("id,x\na,1\nb,2,3\n")
    assert columns_of(path) == ["id", "x"]
    with pytest.raises(TrajectoryImportError, match="line 3: 3 fields, the header has 2"):
        read_table(path, ["id", "x"])
