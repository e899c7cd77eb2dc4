"""Issue #39, round three: the second round of the same attempts on reading tables and
histories (``import``, ``predict --history``, ``read_history``, ETH/UCY files).

Each test replays one attempt of the issue and checks the property that must hold now:
bounded inputs (rows, steps) refused before they are read in bulk, non-regular files
refused by name, a column's numbers and dates kept apart, exact pedestrian ids and plain
ASCII numbers only."""

import gzip
import json
import os
import resource
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.data import eth_ucy, tables
from flowbelief.data import hdf5 as datasets
from flowbelief.data.formats import csv as csv_format
from flowbelief.data.importers import ImportConfig, read_history, read_trajectories
from flowbelief.data.tables import TrajectoryImportError
from flowbelief.validation import MAX_STEPS, InputError

from .helpers import assert_clean_cli_failure, time_limit


def invoke(args, seconds=60):
    with time_limit(seconds):
        return CliRunner().invoke(main, [str(a) for a in args])


def _history_csv(path: Path, rows: int) -> Path:
    """A valid ``time,obs_x,obs_y`` history of ``rows`` rows."""
    t = np.arange(rows) * 0.1
    lines = "\n".join(f"{v:.1f},{np.sin(v):.3f},{np.cos(v):.3f}" for v in t)
    path.write_text("time,obs_x,obs_y\n" + lines + "\n")
    return path


# --- item 2: unbounded histories -------------------------------------------------------------
def test_item02_predict_refuses_history_over_the_bound(tiny_runs, tmp_path):
    """"The docs cap a trajectory at 100,000 steps (MAX_STEPS), yet `predict` on a 10^6-row
    history exits 0 after using 20.5 GB; 150,000 rows take 3.4 GB." A history one row over
    the bound is refused with one line naming the bound; one at the bound is read."""
    over = _history_csv(tmp_path / "over.csv", MAX_STEPS + 1)
    result = invoke(["predict", tiny_runs["history"], "--history", over])
    assert_clean_cli_failure(result, str(over), "100,000")
    times, observations = read_history(_history_csv(tmp_path / "at.csv", MAX_STEPS),
                                       ["obs_x", "obs_y"])
    assert times.shape == (MAX_STEPS,) and observations.shape == (MAX_STEPS, 2)


def test_item02_history_read_stops_at_the_bound(tmp_path):
    """"predict on a 10^6-row history exits 0 after using 20.5 GB": the bound is checked
    as the rows stream in, before the table is read in bulk. A gzipped history of 3*10^7
    rows (180 MB of text, 200 kB on disk) is refused with little memory used beyond the
    imports' own."""
    chunk = gzip.compress(b"0,0,0\n" * 1_000_000, compresslevel=1)
    path = tmp_path / "huge.csv.gz"
    path.write_bytes(gzip.compress(b"time,obs_x,obs_y\n") + chunk * 30)  # gzip members
    script = textwrap.dedent(f"""
        import json, re
        import pyarrow.csv  # noqa: F401 - imported before the baseline is taken
        from flowbelief.data.importers import read_history

        def peak():  # VmHWM: this process's peak resident memory, in kB
            return int(re.search(r"VmHWM:\\s+(\\d+)", open("/proc/self/status").read())[1])

        baseline = peak()
        try:
            read_history({str(path)!r}, ["obs_x", "obs_y"])
            message = None
        except Exception as error:
            message = f"{{type(error).__name__}}: {{error}}"
        print(json.dumps([message, peak() - baseline]))
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr
    message, peak_kb = json.loads(done.stdout.strip().splitlines()[-1])
    assert message is not None and message.startswith("TrajectoryImportError"), message
    assert "100,000" in message and str(path) in message, message
    # read whole, the table would take 720 MB as numbers (180 MB as text)
    assert peak_kb < 150_000, f"{peak_kb / 1e3:.0f} MB over the imports: read whole?"


def test_item02_api_refuses_history_over_the_bound(estimators):
    """"(and in the Python API: TrainedEstimator.belief / stream updates with a too-long
    history)": one point over the bound is an ``InputError`` naming it, in ``belief`` and
    ``beliefs``, before the model runs."""
    estimator = estimators["history"]
    times = np.arange(MAX_STEPS + 1) * 0.1
    observations = np.zeros((MAX_STEPS + 1, 2))
    with time_limit(20), pytest.raises(InputError, match="100,000"):
        estimator.belief(times, observations)
    with time_limit(20), pytest.raises(InputError, match="history 1: .*100,000"):
        estimator.beliefs([(times[:5], observations[:5]), (times, observations)])
    assert estimator.belief(times[:5], observations[:5]).dim == 2


# --- item 4: non-regular and unbounded inputs -------------------------------------------------
def test_item04_import_refuses_fifo_and_device(tmp_path):
    """"`import /dev/zero --format csv` grows to the memory limit and prints 'Error: out
    of memory ()'; `import fifo.csv` blocks forever." Both are refused at once, as not
    regular files."""
    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)
    out = tmp_path / "out.h5"
    result = invoke(["import", fifo, "--out", out, "--obs-cols", "x"], seconds=10)
    assert_clean_cli_failure(result, str(fifo), "not a regular file", "FIFO")
    assert not out.exists()

    def limited():  # a regression must not eat the machine's memory
        resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))

    done = subprocess.run(
        [sys.executable, "-m", "flowbelief", "import", "/dev/zero", "--format", "csv",
         "--out", out, "--obs-cols", "x"], capture_output=True, text=True, timeout=60,
        preexec_fn=limited, env={**os.environ, "OMP_NUM_THREADS": "1"})
    errors = [line for line in done.stderr.splitlines() if line.startswith("Error:")]
    assert done.returncode in (1, 2) and "Traceback" not in done.stderr, done.stderr
    assert errors == ["Error: /dev/zero: not a regular file (a character device); only "
                      "files are read"], done.stderr
    assert not out.exists()


def test_item04_predict_names_non_regular_history(tiny_runs, tmp_path):
    """"`predict` refuses both but says 'no such file'": the message says what is wrong."""
    fifo = tmp_path / "history.csv"
    os.mkfifo(fifo)
    for source, extra in ((fifo, []), (Path("/dev/zero"), [])):
        result = invoke(["predict", tiny_runs["history"], "--history", source, *extra],
                        seconds=10)
        assert_clean_cli_failure(result, str(source), "not a regular file")
        assert "no such file" not in result.output
    missing = tmp_path / "missing.csv"
    assert_clean_cli_failure(invoke(["predict", tiny_runs["history"], "--history", missing]),
                             "no such file")


def test_item04_import_rows_are_bounded(tmp_path, monkeypatch):
    """"a stated bound on input file size / rows checked before bulk reading": an import
    reads at most ``MAX_ROWS`` rows (all files together); one more is refused with the
    bound named (the bound lowered here, so that the file stays small), in the CLI and in
    the Python API, for CSV (both readers) and Parquet."""
    assert tables.MAX_ROWS == 10**8
    monkeypatch.setattr(tables, "MAX_ROWS", 1000)
    rows = "\n".join(f"a,{i},{i * 0.5}" for i in range(1001))
    path = tmp_path / "t.csv"
    path.write_text("id,time,x\n" + rows + "\n")
    out = tmp_path / "out.h5"
    result = invoke(["import", path, "--out", out, "--obs-cols", "x"])
    assert_clean_cli_failure(result, str(path), "1,000 rows")
    assert not out.exists()
    with monkeypatch.context() as patch:  # Python's reader, the reference, counts alike
        patch.setattr(csv_format, "_read_csv_arrow", lambda *args: None)
        with pytest.raises(TrajectoryImportError, match="1,000 rows"):
            read_trajectories(path, ImportConfig(obs_cols=("x",)))
    import pyarrow as pa
    import pyarrow.parquet as pq

    parquet = tmp_path / "t.parquet"
    pq.write_table(pa.table({"id": ["a"] * 1001, "time": np.arange(1001.0),
                             "x": np.zeros(1001)}), parquet)
    with pytest.raises(TrajectoryImportError, match="1,000 rows"):
        read_trajectories(parquet, ImportConfig(obs_cols=("x",)))
    half = tmp_path / "half.csv"  # two files of 600 rows: over the bound together
    half.write_text("id,time,x\n" + "\n".join(f"b,{i},0" for i in range(600)) + "\n")
    other = tmp_path / "other.csv"
    other.write_text(half.read_text())
    with pytest.raises(TrajectoryImportError, match="1,000 rows"):
        read_trajectories([half, other], ImportConfig(obs_cols=("x",)))
    assert len(read_trajectories(half, ImportConfig(obs_cols=("x",)))) == 1


def test_item04_eth_ucy_refuses_fifo_and_oversized(tmp_path, monkeypatch):
    """"`import fifo.csv` blocks forever" (the same attempt on an ETH/UCY split): a FIFO
    among a split's files is refused by name, not read nor skipped; a recording over
    ``MAX_FILE_BYTES`` is refused before it is read."""
    split = tmp_path / "eth" / "train"
    split.mkdir(parents=True)
    (split / "a.txt").write_text("0 1 0.0 0.0\n10 1 1.0 1.0\n")
    os.mkfifo(split / "b.txt")
    with time_limit(10), pytest.raises(eth_ucy.EthUcyError,
                                       match=r"b\.txt: not a regular file \(a FIFO\)"):
        eth_ucy.read_split(tmp_path / "eth", "train")
    with time_limit(10), pytest.raises(eth_ucy.EthUcyError, match="not a regular file"):
        eth_ucy.read_file(split / "b.txt")
    assert eth_ucy.MAX_FILE_BYTES == 256 * 2**20
    monkeypatch.setattr(eth_ucy, "MAX_FILE_BYTES", 10)
    with pytest.raises(eth_ucy.EthUcyError, match="25 bytes; a recording has at most 10"):
        eth_ucy.read_file(split / "a.txt")


# --- item 5: numbers read as dates -------------------------------------------------------------
@pytest.mark.parametrize(("cells", "other"), [(["1", "2", "3", "2022-06"], "2022-06"),
                                              (["2022-06-01", "2022-06-02", "3"], "3")])
def test_item05_time_column_mixing_numbers_and_dates(tmp_path, cells, other):
    """"A time column `1, 2, 3, 2022-06` is imported with the numbers read as the years 1,
    2 and 3 (steps of 3.15e7 s)": a column that mixes numbers and dates is refused, naming
    the first cell of the other kind."""
    path = tmp_path / "mixed.csv"
    path.write_text("id,time,x\n" + "".join(f"a,{c},{i}\n" for i, c in enumerate(cells)))
    out = tmp_path / "out.h5"
    result = invoke(["import", path, "--out", out, "--obs-cols", "x"])
    line = 1 + 1 + cells.index(other)
    assert_clean_cli_failure(result, rf"line {line}\b", repr(other), "date")
    assert not out.exists()
    dates = tmp_path / "dates.csv"
    dates.write_text("id,time,x\na,2022-06-01,0\na,2022-06-02T00:00:01,1\n")
    data = read_trajectories(dates, ImportConfig(obs_cols=("x",)))
    assert np.diff(data[0].times).tolist() == [86401.0]


# --- item 14: huge ETH/UCY ids ------------------------------------------------------------------
def test_item14_huge_pedestrian_ids_stay_apart(tmp_path):
    """"Huge ETH/UCY ids (99999999999999999999999 and ...998) merge into one pedestrian
    (float parsing)": ids are kept exactly; two distinct ids never merge, equal ones
    (``1`` and ``1.0``) still do."""
    path = tmp_path / "walk.txt"
    path.write_text("0 99999999999999999999999 1.0 1.0\n"
                    "10 99999999999999999999998 2.0 2.0\n"
                    "10 1 0.0 0.0\n"
                    "20 1.0 0.5 0.5\n")
    data = eth_ucy.read_file(path)
    assert sorted(data.trajectory_names) == ["walk.txt:1", "walk.txt:99999999999999999999998",
                                             "walk.txt:99999999999999999999999"]
    assert sorted(data.lengths.tolist()) == [1, 1, 2]
    same_frame = tmp_path / "same.txt"
    same_frame.write_text("0 99999999999999999999999 1.0 1.0\n"
                          "0 99999999999999999999998 2.0 2.0\n")
    assert len(eth_ucy.read_file(same_frame)) == 2


# --- item 18: numbers that are not plain ASCII numbers -----------------------------------------
def _table(path: Path, rows: dict[str, list[str]]) -> Path:
    """An ``id,time,x`` table of one trajectory ``a`` from the cells of ``time`` and ``x``."""
    cells = zip(rows["time"], rows["x"], strict=True)
    path.write_text("id,time,x\n" + "".join(f"a,{t},{x}\n" for t, x in cells))
    return path


@pytest.mark.parametrize("cell", ["1_000", "\u0661\u0662\u0663", "\uff11", "1_0.5"])
@pytest.mark.parametrize("column", ["x", "time"])
def test_item18_only_plain_ascii_numbers(tmp_path, cell, column):
    """"CSV import accepts `1_000` and Arabic-Indic digits as numbers": only plain ASCII
    decimal numbers are numbers; others are refused, naming the cell (NaN and inf are still
    refused as missing and infinite values)."""
    rows = {"time": ["0", "1", "2"], "x": ["0.5", "1e3", "-.25"]}
    rows[column][1] = cell
    path = _table(tmp_path / "t.csv", rows)
    result = invoke(["import", path, "--out", tmp_path / "o.h5", "--obs-cols", "x"])
    assert_clean_cli_failure(result, "line 3", f"column '{column}'", "not a number")
    assert repr(cell) in result.output
    with pytest.raises(TrajectoryImportError, match="not a number"):
        read_history(path, ["x"])
    rows[column][1] = "nan"
    _table(path, rows)
    with pytest.raises(TrajectoryImportError, match=r"line 3.*missing value \(NaN\)"):
        read_trajectories(path, ImportConfig(obs_cols=("x",)))
    rows[column][1] = "1"
    _table(path, rows)
    if column == "x":
        out = tmp_path / "ok.h5"
        assert invoke(["import", path, "--out", out, "--obs-cols", "x"]).exit_code == 0
        assert datasets.load(out).observations[:, 0].tolist() == [0.5, 1.0, -0.25]


def test_item18_eth_ucy_plain_numbers(tmp_path):
    """"(the same attempt on ETH/UCY files)": `1_000` and non-ASCII digits in a row are
    refused, naming the line and the column."""
    for cell in ("1_0", "\u0661"):
        path = tmp_path / "walk.txt"
        path.write_text(f"0 1 0.0 0.0\n10 {cell} 1.0 1.0\n")
        with pytest.raises(eth_ucy.EthUcyError, match=rf"line 2: the pedestrian id "
                                                       rf"'{cell}' is not a number"):
            eth_ucy.read_file(path)
