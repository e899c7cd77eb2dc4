"""The table formats' registry, and a toy format (JSON lines) added through ``register``
alone, which ``flowbelief.read_trajectories`` then imports like a CSV."""

import gzip
import json
import re
from pathlib import Path

import numpy as np
import pytest

import flowbelief
from flowbelief.data import formats
from flowbelief.data.formats.base import (
    RowLimit,
    Table,
    TableFormat,
    TrajectoryImportError,
    check_columns,
)
from flowbelief.data.importers import FORMATS, TrajectoryImportWarning
from flowbelief.data.tables import column_numbers, columns_of, read_table


# --- the registry -------------------------------------------------------------------------
def test_the_built_in_formats_and_their_suffixes():
    assert formats.names() == ("csv", "parquet")
    assert tuple(FORMATS) == formats.names() and repr(FORMATS) == "('csv', 'parquet')"
    assert formats.get("parquet") is formats.TABLE["parquet"]
    for name, kind in [("a.csv", "csv"), ("a.TSV", "csv"), ("a.txt", "csv"),
                       ("a.csv.gz", "csv"), ("dir.v2/a.tsv.GZ", "csv"), ("a.parquet", "parquet"),
                       ("a.pq", "parquet"), ("a.b.pq", "parquet")]:
        assert formats.format_of(Path(name)).name == kind, name
    assert formats.format_of(Path("a.dat"), "csv").name == "csv"  # the name wins


@pytest.mark.parametrize("path", ["a.dat", "a.gz", "a", "a.csv.bz2"])
def test_an_unknown_extension_names_the_formats(path):
    with pytest.raises(TrajectoryImportError,
                       match=rf"{path}: cannot tell the format .*one of csv, parquet\)"):
        formats.format_of(Path(path))


def test_an_unknown_format_is_refused_by_name(tmp_path):
    with pytest.raises(TrajectoryImportError,
                       match="unknown table format 'xlsx'; the formats are: csv, parquet"):
        formats.get("xlsx")
    path = tmp_path / "t.csv"
    path.write_text("id,x\na,1\n")
    for read in (lambda: columns_of(path, "xlsx"), lambda: read_table(path, ["x"], "xlsx")):
        with pytest.raises(TrajectoryImportError, match="unknown table format 'xlsx'"):
            read()
    with pytest.raises(ValueError, match=r"format must be one of \('csv', 'parquet'\), got "
                                         "'xlsx'"):
        flowbelief.ImportConfig(obs_cols=("x",), format="xlsx")


def test_register_refuses_a_claimed_or_bad_suffix_or_name(registry):
    for suffixes, part in [((".tsv",), "'.tsv' is already format 'csv'"),
                           ((".gz",), "must be a lower-case"), (("JSON",), "must be a lower")]:
        with pytest.raises(ValueError, match=part):
            formats.register(TableFormat("other", suffixes, header=_header, read=_read))
    with pytest.raises(ValueError, match="name must be non-empty text"):
        formats.register(TableFormat("", (".x",), header=_header, read=_read))
    assert formats.names() == ("csv", "parquet")
    again = TableFormat("csv", (".csv",), header=_header, read=_read)  # replaced, by name
    assert formats.register(again) is again and formats.get("csv") is again


# --- a toy format: JSON lines, one object per line ----------------------------------------
def _objects(path: Path):  # noqa: ANN202 - (line, object) pairs
    """``(line, object)`` for each line of a JSON-lines file that is not blank."""
    opener = gzip.open if path.suffix.lower() == ".gz" else open
    with opener(path, "rt", encoding="utf-8") as handle:
        for line, text in enumerate(handle, start=1):
            if not text.strip():
                continue
            try:
                row = json.loads(text)
            except json.JSONDecodeError as error:
                raise TrajectoryImportError(f"{path}, line {line}: not JSON ({error.msg})"
                                            ) from None
            if not isinstance(row, dict):
                raise TrajectoryImportError(f"{path}, line {line}: not a JSON object")
            yield line, row


def _header(path: Path, delimiter: str | None) -> list[str]:
    """The keys of the first object."""
    for _, row in _objects(path):
        return list(row)
    raise TrajectoryImportError(f"{path}: the file is empty")


def _read(path: Path, columns: list[str], delimiter: str | None, roles: dict[str, str],
          limit: RowLimit) -> Table:
    """The named keys of every object as Arrow arrays (typed as JSON has them: numbers,
    text; a missing key is a null), with each row's line."""
    import pyarrow as pa

    names = _header(path, delimiter)
    check_columns(path, names, columns, roles)
    lines, values = [], {c: [] for c in columns}
    for line, row in _objects(path):
        lines.append(line)
        limit.check(path, len(lines))
        for column in columns:
            values[column].append(row.get(column))
    return Table(path, "jsonl", names, {c: pa.array(v) for c, v in values.items()},
                 len(lines), np.asarray(lines, dtype=np.int64))


JSONL = TableFormat("jsonl", (".jsonl", ".ndjson"), header=_header, read=_read)


@pytest.fixture
def registry(monkeypatch):
    """The registry as it is, restored after the test."""
    monkeypatch.setattr(formats, "TABLE", dict(formats.TABLE))


@pytest.fixture
def jsonl(registry):
    """The toy format, registered for one test."""
    return formats.register(JSONL)


def _rows(seed: int = 3) -> list[dict]:
    rng = np.random.default_rng(seed)
    rows = []
    for name, length in (("car 1", 5), ("007", 1), ("b", 4)):
        times = np.cumsum(rng.uniform(0.05, 0.2, length)) - 0.05
        for t, (x, y) in zip(times, rng.normal(size=(length, 2)), strict=True):
            rows.append({"id": name, "time": float(t), "x": float(x), "y": float(y)})
    return rows


def _write(path: Path, rows: list[dict]) -> Path:
    if path.suffix == ".csv":
        path.write_text("id,time,x,y\n" + "".join(
            f"{r['id']},{r['time']!r},{r['x']!r},{r['y']!r}\n" for r in rows))
    else:
        opener = gzip.open if path.suffix == ".gz" else open
        with opener(path, "wt", encoding="utf-8") as handle:
            handle.write("".join(json.dumps(r) + "\n" for r in rows))
    return path


@pytest.mark.parametrize("name, format", [("t.jsonl", None), ("t.ndjson.gz", None),
                                          ("t.json", "jsonl")])
def test_a_registered_format_imports_as_a_csv_would(tmp_path, jsonl, name, format):  # noqa: A002
    assert "jsonl" in FORMATS and formats.names() == ("csv", "parquet", "jsonl")
    rows = _rows()
    config = flowbelief.ImportConfig(obs_cols=("x", "y"), format=format)
    with pytest.warns(TrajectoryImportWarning, match="skipped 1 of 3 .*'007'"):
        data = flowbelief.read_trajectories(_write(tmp_path / name, rows), config)
    with pytest.warns(TrajectoryImportWarning, match="skipped 1 of 3 .*'007'"):
        reference = flowbelief.read_trajectories(
            _write(tmp_path / "t.csv", rows), flowbelief.ImportConfig(obs_cols=("x", "y")))
    assert data.trajectory_names == reference.trajectory_names == ("car 1", "b")
    for field in ("times", "observations", "offsets"):
        np.testing.assert_array_equal(getattr(data, field), getattr(reference, field))
    assert data.metadata["format"] == "jsonl" and data.metadata["source"] == str(tmp_path / name)
    assert data.metadata["import"] == {**reference.metadata["import"],
                                       **({} if format is None else {"format": format})}
    same = [k for k in reference.metadata if k not in ("format", "source", "import")]
    assert [data.metadata[k] for k in same] == [reference.metadata[k] for k in same]
    assert columns_of(tmp_path / name, format) == ["id", "time", "x", "y"]


def test_the_toy_readers_errors_name_the_file_and_line(tmp_path, jsonl):
    config = flowbelief.ImportConfig(obs_cols=("x", "y"))
    rows = [json.dumps(r) for r in _rows()[:4]]
    path = tmp_path / "bad.jsonl"
    path.write_text("\n".join(rows[:2] + ["", "{not json"] + rows[2:]) + "\n")
    with pytest.raises(TrajectoryImportError, match=rf"{re.escape(str(path))}, line 4: not JSON"):
        flowbelief.read_trajectories(path, config)
    path.write_text("\n".join(rows[:2] + ['{"id": "car 1", "time": 9, "x": 1}']) + "\n")
    with pytest.raises(TrajectoryImportError,
                       match=rf"{re.escape(str(path))}, line 3, column 'y': missing value"):
        flowbelief.read_trajectories(path, config)
    with pytest.raises(TrajectoryImportError, match=r"no column 'z' \(--obs-cols\)"):
        flowbelief.read_trajectories(path, flowbelief.ImportConfig(obs_cols=("z",)))
    table = read_table(path, ["time"])
    np.testing.assert_array_equal(column_numbers(table, "time", None, True)[0][-1], 9.0)


def test_the_registry_is_restored_after_a_test():
    assert formats.names() == ("csv", "parquet") and "jsonl" not in FORMATS
