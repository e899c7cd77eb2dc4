"""Importing CSV and Parquet trajectories: values survive, every bad input is named, short
trajectories are reported, and a flow trained on an imported file beats the
constant-velocity Kalman filter."""

import gzip
import json
import warnings

import numpy as np
import pytest

from flowbelief.data import hdf5 as datasets
from flowbelief.data.importers import (
    ImportConfig,
    TrajectoryImportError,
    TrajectoryImportWarning,
    describe,
    read_history,
    read_trajectories,
)
from flowbelief.data.tasks import TaskConfig, build_task
from flowbelief.schema import ConfigError


def ragged(dim=2, states=2, seed=0, lengths=(7, 3, 12, 5), irregular=True):
    """Trajectories of the given lengths as rows ``(id, t, obs..., state...)``, interleaved
    (rows of different trajectories alternate, each trajectory's rows in time order)."""
    rng = np.random.default_rng(seed)
    rows = []
    for m, n in enumerate(lengths):
        steps = rng.uniform(0.05, 0.3, n) if irregular else np.full(n, 0.1)
        times = np.round(np.cumsum(steps) - steps[0] + m, 6)
        for k in range(n):
            rows.append((k, m, f"traj-{m}", times[k], *np.round(rng.normal(size=dim + states), 6)))
    rows.sort(key=lambda r: (r[0], r[1]))  # k-major: trajectories interleave
    return [r[2:] for r in rows]


def write_csv(path, header, rows, delimiter=","):
    text = delimiter.join(header) + "\n" + "".join(
        delimiter.join(str(v) for v in row) + "\n" for row in rows)
    path.write_text(text)
    return path


def config(dim=2, states=2, **options):
    return ImportConfig(obs_cols=tuple(f"o{i}" for i in range(dim)),
                        state_cols=tuple(f"s{i}" for i in range(states)), **options)


def header(dim=2, states=2):
    return ["id", "time", *[f"o{i}" for i in range(dim)], *[f"s{i}" for i in range(states)]]


def expected(rows, dim, states):
    """Per trajectory (in order of first row): times, observations, states."""
    out = {}
    for row in rows:
        out.setdefault(row[0], []).append(row[1:])
    return {k: np.array(v, dtype=float) for k, v in out.items()}


@pytest.mark.parametrize("dim, states", [(1, 0), (2, 2), (4, 6)])
def test_csv_round_trip_keeps_every_value(tmp_path, dim, states):
    rows = ragged(dim, states)
    path = write_csv(tmp_path / "t.csv", header(dim, states), rows)
    data = read_trajectories(path, config(dim, states))
    truth = expected(rows, dim, states)
    assert list(data.trajectory_names) == list(truth)  # order of first appearance
    assert data.lengths.tolist() == [7, 3, 12, 5]
    for m, (name, values) in enumerate(truth.items()):
        traj = data[m]
        np.testing.assert_array_equal(traj.times, values[:, 0])
        np.testing.assert_array_equal(traj.observations, values[:, 1:1 + dim])
        np.testing.assert_array_equal(traj.states, values[:, 1 + dim:])
        assert data.trajectory_names[m] == name
    back = datasets.load(datasets.save(data, tmp_path / "t.h5"))
    for name in ("times", "states", "observations", "offsets"):
        np.testing.assert_array_equal(getattr(back, name), getattr(data, name))
    assert back.trajectory_names == data.trajectory_names
    assert back.observation_names == tuple(f"o{i}" for i in range(dim))
    assert back.state_names == tuple(f"s{i}" for i in range(states))
    assert back.metadata["layout"] == "imported" and back.metadata["rows"] == len(rows)
    assert back.metadata["sampling"]["regular"] is False
    default = back.state_names if states else back.observation_names
    assert back.default_target() == default


def test_parquet_equals_csv_and_reads_timestamps(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = ragged(3, 1)
    csv_data = read_trajectories(write_csv(tmp_path / "t.csv", header(3, 1), rows),
                                 config(3, 1))
    columns = list(zip(*rows, strict=True))
    table = pa.table({"id": list(columns[0]),
                      **{name: np.array(col, dtype=float)
                         for name, col in zip(header(3, 1)[1:], columns[1:], strict=True)}})
    pq.write_table(table, tmp_path / "t.parquet")
    parquet = read_trajectories(tmp_path / "t.parquet", config(3, 1))
    for name in ("times", "states", "observations", "offsets"):
        np.testing.assert_array_equal(getattr(parquet, name), getattr(csv_data, name))
    assert parquet.trajectory_names == csv_data.trajectory_names
    assert parquet.metadata["format"] == "parquet"
    # integer ids and a timestamp time column (seconds since 1970)
    stamps = pa.array(np.array([0, 250, 1000, 0, 500], dtype="int64"),
                      type=pa.timestamp("ms"))
    pq.write_table(pa.table({"vehicle": [7, 7, 7, 9, 9], "when": stamps,
                             "x": [1.0, 2.0, 3.0, 4.0, 5.0]}), tmp_path / "s.pq")
    data = read_trajectories(tmp_path / "s.pq", ImportConfig(
        obs_cols=("x",), id_col="vehicle", time_col="when"))
    assert data.trajectory_names == ("7", "9")
    np.testing.assert_allclose(data.times, [0.0, 0.25, 1.0, 0.0, 0.5])
    assert "timestamps" in data.metadata["time_values"]


def test_no_states_forecasts_the_next_observation(tmp_path):
    rows = ragged(2, 0, lengths=(8, 9))
    data = read_trajectories(write_csv(tmp_path / "t.csv", header(2, 0), rows), config(2, 0))
    assert data.states.shape == (17, 0) and data.default_target() == ("o0", "o1")
    task = build_task(data, TaskConfig(kind="history", min_history=2))
    np.testing.assert_allclose(task.targets.numpy(), data.observations[task.target_index],
                               rtol=1e-6)
    assert set(task.target_index - 1) <= set(range(data.num_points))
    assert task.target_time.min() > 0


def test_unsorted_rows_are_refused_or_sorted(tmp_path):
    rows = [("a", 0.0, 1.0), ("a", 0.2, 2.0), ("a", 0.1, 3.0), ("b", 0.0, 4.0), ("b", 0.1, 5.0)]
    path = write_csv(tmp_path / "u.csv", ["id", "time", "x"], rows)
    with pytest.raises(TrajectoryImportError) as error:
        read_trajectories(path, ImportConfig(obs_cols=("x",)))
    message = str(error.value)
    for part in (str(path), "line 4", "'a'", "'time'", "backwards", "--sort"):
        assert part in message, message
    data = read_trajectories(path, ImportConfig(obs_cols=("x",), sort=True))
    np.testing.assert_array_equal(data[0].times, [0.0, 0.1, 0.2])
    np.testing.assert_array_equal(data[0].observations[:, 0], [1.0, 3.0, 2.0])


BAD_TABLES = [
    # (file text, options, expected parts of the message)
    ("", {}, ["the file is empty"]),
    ("\n\n", {}, ["the file is empty"]),
    ("id,time,x\n", {}, ["no data rows"]),
    ("id,time,x\na,0,1\n", {"obs_cols": ("x", "q")},
     ["no column 'q' (--obs-cols)", "'id', 'time', 'x'"]),
    ("id,t,x\na,0,1\n", {}, ["no column 'time' (--time-col)", "'id', 't', 'x'"]),
    ("id,time,x\na,0,1\na,1,abc\n", {}, ["line 3", "(trajectory 'a')", "column 'x'",
                                         "'abc' is not a number"]),
    ("id,time,x\na,0,1\nb,0,\n", {}, ["line 3", "(trajectory 'b')", "column 'x'",
                                      "missing value (empty)"]),
    ("id,time,x\na,0,nan\n", {}, ["line 2", "column 'x'", "missing value (NaN)"]),
    ("id,time,x\na,0,1\na,1,inf\n", {}, ["line 3", "column 'x'", "infinite value"]),
    ("id,time,x\na,zero,1\n", {}, ["line 2", "column 'time'", "'zero' is not a number"]),
    ("id,time,x\na,0,1\n,1,2\n", {}, ["line 3", "column 'id'", "trajectory id is missing"]),
    ("id,time,x\na,0,1\na,1,2\nb,0,3\na,1,4\n", {},
     ["line 3", "(trajectory 'a')", "time 1 appears twice", "line 5"]),
    ("id,time,x\na,0,1,9\n", {}, ["line 2", "4 fields, the header has 3"]),
    ("id,time,x,x\na,0,1,2\n", {}, ["column(s) ['x'] more than once"]),
    ("id,time,x\na,0,1\nb,0,2\n", {"min_length": 3},
     ["no trajectory has at least 3 points", "the longest has 1"]),
]


@pytest.mark.parametrize("text, options, parts", BAD_TABLES)
def test_bad_tables_are_refused_naming_the_problem(tmp_path, text, options, parts):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(TrajectoryImportError) as error:
        read_trajectories(path, ImportConfig(**{"obs_cols": ("x",), **options}))
    message = str(error.value)
    assert message.startswith(str(path)), message
    for part in parts:
        assert part in message, (part, message)


@pytest.mark.parametrize("options, part", [
    ({"obs_cols": ()}, "at least one observation column"),
    ({"obs_cols": ("x", "x")}, "'x' is mapped twice in --obs-cols"),
    ({"obs_cols": ("x",), "state_cols": ("x",)}, "'x' is mapped as --obs-cols and as "
                                                 "--state-cols"),
    ({"obs_cols": ("time",)}, "'time' is mapped as --time-col and as --obs-cols"),
    ({"obs_cols": ("x",), "id_col": "x"}, "as --id-col and as --obs-cols"),
    ({"obs_cols": ("x",), "format": "xlsx"}, "format must be one of"),
    ({"obs_cols": ("x",), "min_length": 0}, "min_length must be a positive integer"),
])
def test_bad_mappings_are_refused(options, part):
    with pytest.raises(ValueError) as error:
        ImportConfig(**options)
    assert part in str(error.value), str(error.value)


def test_files_that_are_not_tables(tmp_path):
    for name, content, part in [("none.csv", None, "no such file"),
                                ("t.xlsx", b"PK", "cannot tell the format"),
                                ("t.parquet", b"not parquet", "not a readable Parquet file"),
                                ("t.csv", b"\xff\xfe\x00\x81", "not a readable text table")]:
        path = tmp_path / name
        if content is not None:
            path.write_bytes(content)
        with pytest.raises(TrajectoryImportError, match=part):
            read_trajectories(path, ImportConfig(obs_cols=("x",)))


def test_parquet_nulls_text_and_booleans(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    base = {"id": ["a", "a", "a"], "time": [0.0, 1.0, 2.0]}
    for values, part in [(pa.array([1.0, None, 3.0]), "row 2, column 'x': missing value"),
                         (pa.array(["1", "2", "x3"]), "row 3 (trajectory 'a'), column 'x': "
                                                      "'x3' is not a number"),
                         (pa.array([True, False, True]), "column 'x' holds bool")]:
        pq.write_table(pa.table({**base, "x": values}), tmp_path / "p.parquet")
        with pytest.raises(TrajectoryImportError) as error:
            read_trajectories(tmp_path / "p.parquet", ImportConfig(obs_cols=("x",)))
        assert part in str(error.value), str(error.value)
    pq.write_table(pa.table({**base, "x": pa.array(["1", "2.5", "3"])}), tmp_path / "p.pq")
    data = read_trajectories(tmp_path / "p.pq", ImportConfig(obs_cols=("x",)))
    np.testing.assert_array_equal(data.observations[:, 0], [1.0, 2.5, 3.0])


def test_short_trajectories_are_skipped_and_reported(tmp_path):
    rows = ragged(1, 0, lengths=(7, 3, 12, 1, 2))
    path = write_csv(tmp_path / "t.csv", header(1, 0), rows)
    with pytest.warns(TrajectoryImportWarning, match="skipped 2 of 5 trajectories with fewer "
                                                     "than 3 points") as caught:
        data = read_trajectories(path, config(1, 0, min_length=3))
    assert "'traj-3', 'traj-4'" in str(caught[0].message)
    assert caught[0].filename == __file__  # it points at the caller of read_trajectories
    assert list(data.trajectory_names) == ["traj-0", "traj-1", "traj-2"]
    assert data.metadata["skipped_short"] == {"count": 2, "min_length": 3,
                                              "ids": ["traj-3", "traj-4"]}
    lines = describe(data)
    assert any("skipped 2 trajectories with fewer than 3 points" in ln for ln in lines), lines
    assert "observations: 1-D ['o0']" in lines and any("states: none" in ln for ln in lines)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing to report: no warning
        read_trajectories(path, config(1, 0, min_length=1))


def test_one_trajectory_without_id_tab_separated_and_gzipped(tmp_path):
    rows = [(0.0, 1.0, 2.0), (0.5, 1.5, 2.5), (0.75, 2.0, 3.0)]
    path = write_csv(tmp_path / "t.tsv", ["time", "a", "b"], rows, delimiter="\t")
    data = read_trajectories(path, ImportConfig(obs_cols=("a", "b"), id_col=None))
    assert len(data) == 1 and data.lengths.tolist() == [3]
    with gzip.open(tmp_path / "t.csv.gz", "wt") as handle:
        handle.write("time;a;b\n0;1;2\n1;3;4\n")
    data = read_trajectories(tmp_path / "t.csv.gz", ImportConfig(obs_cols=("a", "b"),
                                                                 id_col=None, delimiter=";"))
    np.testing.assert_array_equal(data.observations, [[1, 2], [3, 4]])


def test_clock_times_warn_and_relative_time_starts_at_zero(tmp_path):
    start = 1.7e9
    rows = [("a", start + 0.1 * k, float(k)) for k in range(5)] + \
           [("b", start + 50 + 0.1 * k, float(k)) for k in range(4)]
    path = write_csv(tmp_path / "clock.csv", ["id", "time", "x"], [
        (i, f"{t:.1f}", x) for i, t, x in rows])
    with pytest.warns(TrajectoryImportWarning, match="float32"):
        read_trajectories(path, ImportConfig(obs_cols=("x",)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data = read_trajectories(path, ImportConfig(obs_cols=("x",), relative_time=True))
    np.testing.assert_allclose(data[1].times, [0.0, 0.1, 0.2, 0.3], atol=1e-6)
    assert data.metadata["sampling"]["regular"]


def test_iso_date_times_become_seconds(tmp_path):
    path = tmp_path / "iso.csv"
    path.write_text("id,time,x\na,2024-05-01T12:00:00,1\na,2024-05-01T12:00:02.5,2\n")
    data = read_trajectories(path, ImportConfig(obs_cols=("x",), relative_time=True))
    np.testing.assert_allclose(data.times, [0.0, 2.5])
    assert "ISO 8601" in data.metadata["time_values"]


def test_import_config_from_dict():
    values = {"obs_cols": ["a", "b"], "state_cols": ["c"], "time_col": "t", "min_length": 4}
    parsed = ImportConfig.from_dict(values)
    assert parsed.obs_cols == ("a", "b") and ImportConfig.from_dict(parsed.to_dict()) == parsed
    with pytest.raises(ConfigError, match="unknown key"):
        ImportConfig.from_dict({"obs_cols": ["a"], "obs_col": "b"})


def test_read_history_picks_its_columns(tmp_path):
    path = write_csv(tmp_path / "h.csv", ["id", "b", "time", "a"],
                     [("z", 2.0, 0.0, 1.0), ("z", 4.0, 1.0, 3.0)])
    times, obs = read_history(path, ("a", "b"))
    np.testing.assert_array_equal(times, [0.0, 1.0])
    np.testing.assert_array_equal(obs, [[1.0, 2.0], [3.0, 4.0]])
    with pytest.raises(TrajectoryImportError, match="expected 3 columns"):
        read_history(path, ("a", "c"))


# --- Arrow's parser, the Python reference, several files, clock times ---------------------
def python_reader(monkeypatch):
    """Make every CSV go through Python's csv module (the reference), as before Arrow."""
    from flowbelief.data.formats import csv as csv_format

    monkeypatch.setattr(csv_format, "_read_csv_arrow", lambda *args: None)


SAMPLE = (  # quoting, spaces, blank and empty-field rows, CRLF, exponents, ids with zeros
    "\ufeffid , time,o0,o1 ,s0,unused\r\n"
    "007,0.0, 1.5,-2e-3,0.25,z\r\n"
    '"a,b",0.0,3,4,5,"quoted, with ""quotes"""\r\n'
    "\r\n"
    "007,0.125,1.5e1 ,+6,.5,\r\n"
    ",,,,,\r\n"
    '"a,b",1e-1,7,8,9,"two\r\nlines"\r\n'
    "  007 ,1.75,-0,1E+2,10.,x\r\n"
    "x9,0,1,2,3,\r\n"
    "x9,2.5,1000,2,3,\r\n"
)


@pytest.mark.parametrize("suffix", [".csv", ".csv.gz", ".tsv"])
def test_arrow_reader_gives_the_python_readers_dataset(tmp_path, monkeypatch, suffix):
    from flowbelief.data.tables import read_table

    text = SAMPLE.replace(",", "\t") if suffix == ".tsv" else SAMPLE
    if suffix == ".tsv":  # the quoted commas stay commas
        text = text.replace('"a\tb"', '"a,b"').replace('"quoted\t with', '"quoted, with')
    path = tmp_path / f"sample{suffix}"
    if suffix.endswith(".gz"):
        with gzip.open(path, "wt", newline="") as handle:
            handle.write(text)
    else:
        path.write_bytes(text.encode())
    options = config(2, 1)
    table = read_table(path, ["id", "time", "o0"])
    assert table.lines is None and table.locate is not None  # Arrow read it
    fast = read_trajectories(path, options)
    rows = ragged(3, 2, seed=4, lengths=(40, 1, 25))  # and a plain, bigger table
    plain = read_trajectories(write_csv(tmp_path / "plain.csv", header(3, 2), rows),
                              config(3, 2, min_length=1))
    python_reader(monkeypatch)
    assert read_table(path, ["id", "time", "o0"]).lines is not None
    slow = read_trajectories(path, options)
    plain_slow = read_trajectories(tmp_path / "plain.csv", config(3, 2, min_length=1))
    for a, b in ((fast, slow), (plain, plain_slow)):
        for name in ("times", "states", "observations", "offsets"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert a.trajectory_names == b.trajectory_names
        assert a.metadata == b.metadata
    assert fast.trajectory_names == ("007", "a,b", "x9")
    np.testing.assert_array_equal(fast.times, [0.0, 0.125, 1.75, 0.0, 0.1, 0.0, 2.5])
    np.testing.assert_array_equal(fast.observations[:, 0], [1.5, 15, -0.0, 3, 7, 1, 1000])
    assert fast.metadata["rows"] == 7


ARROW_ERRORS = [
    # (text, the expected parts): blank lines, rows of empty fields and a field across two
    # lines put rows and lines apart; each error must still name the right line
    ("id,time,x\n\na,0,1\n,,\n\"a\",1,\"2\n\"\nb,0,3\n\nb,0,4\n",
     ["line 7 (trajectory 'b'), column 'time': time 0 appears twice (again at line 9)"]),
    ("id,time,x\n\na,0,1\n,,\n\"a\",1,\"2\n\"\nb,1,3\n\nb,0,4\n",
     ["line 9 (trajectory 'b'), column 'time': time goes backwards (0 after 1 at line 7)"]),
    ("id,time,x\n\na,0,1\n,,\n\"a\",1,\"2\n\"\nb,0,3\n\nb,1,nan\n",
     ["line 9 (trajectory 'b'), column 'x': missing value (NaN)"]),
    ("id,time,x\n\na,0,1\n,,\n\"a\",1,\"2\n\"\nb,0,3\n\nb,1,3.5.1\n",
     ["line 9 (trajectory 'b'), column 'x': '3.5.1' is not a number"]),
    ("id,time,x\n\na,0,1\n,,\n\"a\",1,\"2\n\"\nb,0,3\n\nb,1,\n",
     ["line 9 (trajectory 'b'), column 'x': missing value (empty)"]),
    ("id,time,x\n\na,0,1\n,,\n\"a\",1,\"2\n\"\nb,0,3\n\n ,1,2\n",
     ["line 9, column 'id': the trajectory id is missing"]),
    ("id,time,x\n\na,0,1\n,,\n\"a\",1,\"2\n\"\nb,0,-inf\n",
     ["line 7 (trajectory 'b'), column 'x': infinite value"]),
    ("id,time,x\n\na,0,1\n,,\n\"a\",1,\"2\n\"\nb,0,3,4\n", ["line 7: 4 fields, the header "
                                                          "has 3"]),
    ("id,time,x\n\na,0,1\n   \na,1,2\nb,0,3\nb,0,4\n",  # spaces: Arrow refuses, Python reads
     ["line 6 (trajectory 'b'), column 'time': time 0 appears twice (again at line 7)"]),
]


@pytest.mark.parametrize("text, parts", ARROW_ERRORS)
def test_errors_name_the_right_line_after_blank_and_long_rows(tmp_path, monkeypatch, text,
                                                              parts):
    from flowbelief.data.tables import read_table

    path = tmp_path / "bad.csv"
    path.write_text(text)
    if "3,4" not in text and "   " not in text:  # (Arrow refuses those two: Python reads)
        assert read_table(path, ["id", "time", "x"]).lines is None  # Arrow read it
    messages = []
    for reader in ("arrow", "python"):
        if reader == "python":
            python_reader(monkeypatch)
        with pytest.raises(TrajectoryImportError) as error:
            read_trajectories(path, ImportConfig(obs_cols=("x",)))
        messages.append(str(error.value))
    assert messages[0] == messages[1]  # the same words as the reference reader's
    for part in parts:
        assert f"{path}, {part}" in messages[0], messages[0]


def test_several_files_make_one_dataset(tmp_path):
    (tmp_path / "other").mkdir()
    one = write_csv(tmp_path / "one.csv", ["id", "time", "x"],
                    [("a", 0, 1), ("b", 0, 2), ("a", 1, 3), ("b", 1, 4)])
    two = write_csv(tmp_path / "two.csv", ["x", "id", "time"],  # same columns, other order
                    [(5, "c", 0), (6, "c", 1), (7, "d", 0), (8, "d", 2)])
    data = read_trajectories([one, two], ImportConfig(obs_cols=("x",)))
    assert data.trajectory_names == ("a", "b", "c", "d")  # distinct ids: kept
    np.testing.assert_array_equal(data.observations[:, 0], [1, 3, 2, 4, 5, 6, 7, 8])
    np.testing.assert_array_equal(data.times, [0, 1, 0, 1, 0, 1, 0, 2])
    assert data.metadata["files"] == [{"source": str(one), "rows": 4, "trajectories": 2},
                                      {"source": str(two), "rows": 4, "trajectories": 2}]
    assert data.metadata["rows"] == 8 and data.metadata["ids"] == "as in the files"
    assert describe(data)[0] == "read 8 rows, 4 trajectories from 2 files (csv)"
    # an id in both files: every id is prefixed with its file's name
    three = write_csv(tmp_path / "three.csv", ["id", "time", "x"], [("a", 5, 9), ("a", 6, 10)])
    data = read_trajectories([one, two, three], ImportConfig(obs_cols=("x",)))
    assert data.trajectory_names == ("one.csv:a", "one.csv:b", "two.csv:c", "two.csv:d",
                                     "three.csv:a")
    assert "trajectory names: FILE:ID (ids repeat across files)" in describe(data)
    # two files of the same name: their paths as given
    same = write_csv(tmp_path / "other" / "one.csv", ["id", "time", "x"], [("a", 0, 1),
                                                                          ("a", 1, 2)])
    data = read_trajectories([one, same], ImportConfig(obs_cols=("x",)))
    assert data.trajectory_names == (f"{one}:a", f"{one}:b", f"{same}:a")
    # no id column: each file is one trajectory, named after it
    data = read_trajectories([three, same], ImportConfig(obs_cols=("x",), id_col=None))
    assert data.trajectory_names == ("three.csv", "one.csv") and data.lengths.tolist() == [2, 2]


def test_several_files_short_trajectories_and_lengths(tmp_path):
    one = write_csv(tmp_path / "one.csv", ["id", "time", "x"],
                    [("a", 0, 1), ("a", 1, 2), ("a", 2, 3), ("b", 0, 4)])
    two = write_csv(tmp_path / "two.csv", ["id", "time", "x"],
                    [("c", 0, 5), ("c", 1, 6), ("c", 2, 7)])
    with pytest.warns(TrajectoryImportWarning, match="skipped 1 of 3 trajectories.*'b'"):
        data = read_trajectories([one, two], ImportConfig(obs_cols=("x",), min_length=3))
    assert data.trajectory_names == ("a", "c") and data.lengths.tolist() == [3, 3]
    assert data.metadata["skipped_short"]["ids"] == ["b"]


@pytest.mark.parametrize("second, parts", [
    ("id,time,x,y\na,0,1,1\na,1,2,2\n", ["it has 'y' besides"]),
    ("id,time\na,0\na,1\n", ["it lacks 'x'"]),
    ("id,t,x\na,0,1\na,1,2\n", ["it lacks 'time'", "it has 't' besides"]),
    ("id,time,x\na,0,1\na,0,2\n", [", line 2 (trajectory 'a')", "again at line 3"]),
    ("id,time,x\na,2024-05-01T00:00:00,1\na,2024-05-01T00:00:01,2\n",
     ["column 'time' holds ISO 8601 date-times", "but in", "numbers"]),
    ("", ["the file is empty"]),
])
def test_a_file_unlike_the_first_is_refused_by_name(tmp_path, second, parts):
    first = write_csv(tmp_path / "first.csv", ["id", "time", "x"], [("a", 0, 1), ("a", 1, 2)])
    other = tmp_path / "second.csv"
    other.write_text(second)
    with pytest.raises(TrajectoryImportError) as error:
        read_trajectories([first, other], ImportConfig(obs_cols=("x",)))
    message = str(error.value)
    assert message.startswith(str(other)), message
    for part in parts:
        assert part in message, (part, message)
    with pytest.raises(TrajectoryImportError, match="given twice"):
        read_trajectories([first, tmp_path / "." / "first.csv"], ImportConfig(obs_cols=("x",)))


def test_iso_clock_times_become_relative_by_themselves(tmp_path):
    path = tmp_path / "iso.csv"
    path.write_text("id,time,x\n"
                    "a,2024-05-01T12:00:00,1\na,2024-05-01T12:00:00.1,2\n"
                    "a,2024-05-01T12:00:00.3,3\n"
                    "b,2024-05-02T08:00:00Z,4\nb,2024-05-02T09:00:00.5+01:00,5\n"
                    "b,2024-05-02T08:00:00.25Z,6\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        data = read_trajectories(path, ImportConfig(obs_cols=("x",), sort=True))
    assert len(caught) == 1 and caught[0].category is TrajectoryImportWarning, caught
    message = str(caught[0].message)
    for part in (str(path), "float32", "steps of 128", "relative times", "starts at 0"):
        assert part in message, message
    # exact differences (from the nanoseconds, not from float64 seconds since 1970)
    np.testing.assert_array_equal(data.times, [0.0, 0.1, 0.3, 0.0, 0.25, 0.5])
    np.testing.assert_array_equal(data.observations[:, 0], [1, 2, 3, 4, 6, 5])  # UTC offsets
    assert data.metadata["relative_time"] == "automatic"
    assert "then each trajectory started at 0" in describe(data)[-1]
    # asked for, it is no news; numbers near 0 stay as they are
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_trajectories(path, ImportConfig(obs_cols=("x",), sort=True, relative_time=True))
        near = write_csv(tmp_path / "n.csv", ["id", "time", "x"], [("a", 0.5, 1), ("a", 1, 2)])
        kept = read_trajectories(near, ImportConfig(obs_cols=("x",)))
    np.testing.assert_array_equal(kept.times, [0.5, 1.0])
    assert kept.metadata["relative_time"] == "no"


# --- the command line, end to end ----------------------------------------------------------
def vehicle_csv(path, trajectories=200, seed=0, states=True):
    """Bimodal vehicle trajectories (irregularly kept points, noisy observations) as a CSV."""
    from flowbelief.vehicle.model import VehicleConfig
    from flowbelief.vehicle.simulator import simulate

    data = simulate(VehicleConfig.bimodal(keep_prob=0.3), trajectories, seed=seed)
    lines = ["track,t,px,py" + (",x,y" if states else "")]
    for m, traj in enumerate(data):
        for k, t in enumerate(traj.times):
            row = [f"car{m}", f"{t:.3f}", *(f"{v:.6g}" for v in traj.observations[k])]
            if states:
                row += [f"{v:.6g}" for v in traj.states[k, :2]]
            lines.append(",".join(row))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_import_command(tmp_path):
    from click.testing import CliRunner

    from flowbelief.cli import main

    source = vehicle_csv(tmp_path / "cars.csv", trajectories=30)
    out = tmp_path / "cars.h5"
    args = ["import", str(source), "--out", str(out), "--id-col", "track", "--time-col", "t",
            "--obs-cols", "px,py", "--state-cols", "x,y", "--min-length", "6"]
    runner = CliRunner()
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    data = datasets.load(out)
    skipped = data.metadata["skipped_short"]["count"]
    assert len(data) + skipped == 30 and data.lengths.min() >= 6
    assert "read " in result.output and "observations: 2-D ['px', 'py']" in result.output
    assert "sampling: irregular" in result.output and f"wrote {out}" in result.output
    if skipped:
        assert f"skipped {skipped} trajectories" in result.output
    again = runner.invoke(main, args)
    assert again.exit_code != 0 and "--force" in again.output
    assert runner.invoke(main, args + ["--force"]).exit_code == 0
    for extra, message in [(["--obs-cols", "px,speed"], "no column 'speed' (--obs-cols)"),
                           (["--state-cols", "px"], "mapped as --obs-cols and as --state-cols"),
                           (["--obs-cols", "px,,py"], "comma-separated"),
                           (["--format", "parquet"], "not a readable Parquet file")]:
        result = runner.invoke(main, args + ["--force"] + extra)
        assert result.exit_code != 0 and message in result.output, (extra, result.output)
        assert "Traceback" not in result.output
    assert datasets.load(out).num_points == data.num_points  # refused runs left it whole


def test_import_command_several_files_and_clock_times(tmp_path):
    from click.testing import CliRunner

    from flowbelief.cli import main

    runner = CliRunner()
    day1, day2 = tmp_path / "day1.csv", tmp_path / "day2.csv"
    for path, day in ((day1, 1), (day2, 2)):  # the same cars each day, ISO 8601 times
        path.write_text("car,when,px\n" + "".join(
            f"car{m},2024-05-0{day}T08:{m:02d}:{k // 10:02d}.{k % 10},{k + m}\n"
            for m in range(3) for k in range(12)))
    out = tmp_path / "cars.h5"
    args = ["import", str(day1), str(day2), "--out", str(out), "--id-col", "car",
            "--time-col", "when", "--obs-cols", "px"]
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    notes = [line for line in result.output.splitlines() if "relative times" in line]
    assert len(notes) == 1 and "float32" in notes[0] and "resolves only steps of 128" in \
        notes[0], result.output
    assert "read 72 rows, 6 trajectories from 2 files (csv)" in result.output
    data = datasets.load(out)
    assert data.trajectory_names[:2] == ("day1.csv:car0", "day1.csv:car1")
    assert data.trajectory_names[3] == "day2.csv:car0"
    np.testing.assert_allclose(data[0].times, np.arange(12) * 0.1, rtol=0, atol=1e-12)
    assert data.metadata["relative_time"] == "automatic" and data.metadata["sampling"]["regular"]
    # refused runs: a file with other columns, a trajectory float32 cannot hold, --out an input
    other = tmp_path / "other.csv"
    other.write_text("car,when,px,py\ncar0,2024-05-03T08:00:00,1,2\n")
    year = tmp_path / "year.csv"
    year.write_text("car,when,px\nc,2024-01-01T00:00:00,1\nc,2024-01-01T00:00:01,2\n"
                    "c,2025-01-01T00:00:00,3\n")
    for files, message in [([day1, other], f"{other}: its columns differ from {day1}'s (it "
                                           "has 'py' besides)"),
                           ([year], f"{year}, line 2: trajectory 'c' reaches time 3.16224e+07 "
                                    "from its first time"),
                           ([day1, out], "is an input file")]:
        result = runner.invoke(main, ["import", *map(str, files), "--out", str(out),
                                      "--force", *args[5:]])
        assert result.exit_code == 1 and message in result.output, result.output
        assert "Traceback" not in result.output
    assert datasets.load(out).num_points == 72  # refused runs left it whole
    assert "FILE:ID" in runner.invoke(main, ["import", "--help"]).output


@pytest.mark.slow
def test_flow_beats_constant_velocity_kalman_on_an_imported_csv(tmp_path):
    """A flow trained briefly on an imported CSV of bimodal vehicle trajectories beats the
    ML-fitted constant-velocity Kalman filter on held-out log-likelihood, 3 s ahead.

    Measured (data seeds 1, 2, 3): flow -4.87, -4.87, -4.81 nats against cv-kalman -6.67,
    -6.51, -6.87 (standard errors about 0.1); the test asks for 0.5.
    """
    from click.testing import CliRunner

    from flowbelief.cli import main

    runner = CliRunner()
    source = vehicle_csv(tmp_path / "cars.csv", trajectories=200, seed=1, states=False)
    data = tmp_path / "cars.h5"
    result = runner.invoke(main, ["import", str(source), "--out", str(data), "--id-col",
                                  "track", "--time-col", "t", "--obs-cols", "px,py"])
    assert result.exit_code == 0, result.output
    common = ["--data", str(data), "--task", "history", "--horizon", "3s", "--window", "10",
              "--seed", "0", "--set", "task.min_history=2", "-q"]
    scores = {}
    for model, extra in [("cv-kalman", []),
                         ("flow", ["--conditioner", "gru", "--iterations", "150",
                                   "--batch-size", "256", "--set", "model.conditioner.hidden=16",
                                   "--set", "model.flow.transforms=3",
                                   "--set", "model.flow.hidden=[32, 32]",
                                   "--set", "train.eval_every=150"])]:
        run = tmp_path / model
        result = runner.invoke(main, ["train", "--model", model, *common, *extra,
                                      "--out", str(run)])
        assert result.exit_code == 0, result.output
        result = runner.invoke(main, ["evaluate", str(run), "--json",
                                      "--coverage-contexts", "200"])
        assert result.exit_code == 0, result.output
        scores[model] = json.loads(result.output)
    flow, kalman = scores["flow"], scores["cv-kalman"]
    assert flow["n"] == kalman["n"] > 100  # the same held-out targets
    margin = flow["log_likelihood"] - kalman["log_likelihood"]
    noise = 3 * np.hypot(flow["log_likelihood_se"], kalman["log_likelihood_se"])
    assert margin > max(0.5, noise), (flow["log_likelihood"], kalman["log_likelihood"])


@pytest.mark.parametrize("dim, states", [(1, False), (2, True), (4, True)])
def test_train_evaluate_predict_in_any_dimension(tmp_path, dim, states):
    """import -> train (flow, cv-kalman) -> evaluate -> predict, for 1-D to 4-D data."""
    from click.testing import CliRunner

    from flowbelief.cli import main

    rng = np.random.default_rng(dim)
    names = [f"sensor{i}" for i in range(dim)]
    truth = [f"true{i}" for i in range(dim)] if states else []
    lines = [",".join(["run", "clock", *names, *truth])]
    for m in range(40):
        n = int(rng.integers(8, 25))
        t = np.cumsum(rng.uniform(0.1, 0.5, n))
        path = np.cumsum(rng.normal(size=(n, dim)), axis=0) + rng.normal(size=dim) * 5
        observed = path + 0.3 * rng.normal(size=path.shape)
        for k in range(n):
            lines.append(",".join([f"r{m}", f"{t[k]:.4f}", *(f"{v:.5f}" for v in observed[k]),
                                   *((f"{v:.5f}" for v in path[k]) if states else ())]))
    source = tmp_path / "runs.csv"
    source.write_text("\n".join(lines) + "\n")
    data = tmp_path / "runs.h5"
    runner = CliRunner()
    args = ["import", str(source), "--out", str(data), "--id-col", "run", "--time-col",
            "clock", "--obs-cols", ",".join(names)]
    if states:
        args += ["--state-cols", ",".join(truth)]
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    assert f"observations: {dim}-D" in result.output
    history = tmp_path / "history.csv"
    history.write_text(f"clock,{','.join(reversed(names))},note\n" + "".join(
        f"{0.3 * k:.1f},{','.join(str(float(k + i)) for i in reversed(range(dim)))},x\n"
        for k in range(6)))
    for model in ("flow", "cv-kalman"):
        run = tmp_path / model
        result = runner.invoke(main, [
            "train", "--data", str(data), "--model", model, "--conditioner", "gru",
            "--iterations", "4", "--batch-size", "32", "--set", "model.flow.transforms=2",
            "--set", "train.eval_every=2", "--set", "task.min_history=2", "-q",
            "--out", str(run)])
        assert result.exit_code == 0, result.output
        result = runner.invoke(main, ["evaluate", str(run), "--json",
                                      "--coverage-contexts", "50"])
        assert result.exit_code == 0, result.output
        scores = json.loads(result.output)
        assert np.isfinite(scores["log_likelihood"]) and scores["n"] > 0
        samples = tmp_path / f"{model}.csv"
        result = runner.invoke(main, ["predict", str(run), "--history", str(history),
                                      "--samples", "5", "--out", str(samples)])
        assert result.exit_code == 0, result.output
        assert "mean:" in result.output
        assert samples.read_text().splitlines()[0] == ",".join(truth or names)
        if dim != 2:
            result = runner.invoke(main, ["predict", str(run), "--history", str(history),
                                          "--plot", str(tmp_path / "p.png")])
            assert result.exit_code != 0 and "2-D beliefs" in result.output
    bad = tmp_path / "bad.csv"
    bad.write_text("clock,other\n0,1\n")
    result = runner.invoke(main, ["predict", str(tmp_path / "flow"), "--history", str(bad)])
    assert result.exit_code != 0 and "sensor0" in result.output
