"""Tables from CSV or Parquet files: the named columns of a file, checked, and converted to
numbers with the file, line (CSV) or row (Parquet) and column named in every error.

Used by ``flowbelief.importers`` (trajectories) and ``flowbelief predict`` (one history).
CSV may be gzipped (``.gz``) and tab- or otherwise delimited; Parquet is read with pyarrow.
Times may be numbers, Parquet timestamps, durations and dates, or ISO 8601 date-times in a
CSV (all become seconds).

CSV is parsed with ``pyarrow.csv`` (about 25 times faster than Python's ``csv`` module),
which does not count lines: a row's line is found only when an error names it, by reading
the text again with Python's ``csv`` module (``Table.where``). Whatever Arrow cannot parse
(a row with too many or too few fields, a line of spaces, bad quoting or encoding), and
every value Arrow's number parser refuses, goes to the Python reader and converter, which
are the reference: both paths give the same table, and the same error for a bad one.
"""

from __future__ import annotations

__all__ = [
    "FORMATS",
    "Table",
    "TrajectoryImportError",
    "column_labels",
    "column_numbers",
    "column_times",
    "columns_of",
    "read_table",
]

import csv
import gzip
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flowbelief.data.trajectories import DatasetError

FORMATS = ("csv", "parquet")
SUFFIXES = {".csv": "csv", ".tsv": "csv", ".txt": "csv", ".parquet": "parquet",
            ".pq": "parquet"}
# what str.strip() removes (the characters for which str.isspace() is true), for Arrow's trim
SPACE = ("\t\n\x0b\x0c\r\x1c\x1d\x1e\x1f \x85\xa0\u1680\u2000\u2001\u2002\u2003\u2004"
         "\u2005\u2006\u2007\u2008\u2009\u200a\u2028\u2029\u202f\u205f\u3000")


class TrajectoryImportError(DatasetError):
    """A table that cannot be imported, naming the file, row, trajectory and column."""


@dataclass
class Table:
    """Raw columns of a file, before any conversion.

    Attributes:
        path: the file.
        format: ``csv`` or ``parquet``.
        names: every column of the file, in order.
        columns: the requested columns: ``(R,)`` pyarrow arrays (text for CSV), or lists of
            text for a CSV that Python's ``csv`` module read.
        rows: ``R``, the number of data rows.
        lines: ``(R,)`` the file line of each CSV row (the header is line 1) where Python's
            ``csv`` module read the file; None for Parquet, whose rows are numbered from 1,
            and for a CSV that Arrow read (``locate`` finds its lines on demand).
        locate: data row -> its file line (or None), for a CSV that Arrow read.
    """

    path: Path
    format: str
    names: list[str]
    columns: dict
    rows: int
    lines: np.ndarray | None = None
    locate: Callable[[int], int | None] | None = field(default=None, repr=False)

    def where(self, row: int) -> str:
        """``"FILE, line L"`` (CSV) or ``"FILE, row R"`` (Parquet) for data row ``row``."""
        if self.lines is not None:
            return f"{self.path}, line {int(self.lines[row])}"
        if self.locate is not None:
            line = self.locate(row)
            if line is not None:
                return f"{self.path}, line {line}"
            return f"{self.path}, data row {row + 1}"  # pragma: no cover - both readers agree
        return f"{self.path}, row {row + 1}"


def _format_of(path: Path, format: str | None) -> str:  # noqa: A002 - the option's name
    if format is not None:
        return format
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    kind = SUFFIXES.get(suffixes[-1]) if suffixes else None
    if kind is None:
        raise TrajectoryImportError(f"{path}: cannot tell the format from the extension; "
                                    f"pass --format (one of {', '.join(FORMATS)})")
    return kind


def read_table(path: str | Path, columns: list[str], format: str | None = None,  # noqa: A002
               delimiter: str | None = None, roles: dict[str, str] | None = None) -> Table:
    """Read the named columns of a CSV or Parquet file, unconverted.

    Args:
        path: the file.
        columns: the columns to read (all must exist).
        format: ``csv``, ``parquet`` or ``None`` (from the extension).
        delimiter: CSV field separator (``None``: tab for ``.tsv``, else comma).
        roles: ``{column: option}`` to name in errors about missing columns.

    Raises:
        TrajectoryImportError: a missing, empty or unreadable file, or missing columns (the
            message lists the file's columns).
    """
    path = Path(path)
    if not path.exists():
        raise TrajectoryImportError(f"{path}: no such file")
    if path.is_dir():
        raise TrajectoryImportError(f"{path}: is a directory, not a table")
    kind = _format_of(path, format)
    if kind == "parquet":
        table = _read_parquet(path, columns, roles or {})
    else:
        table = _read_csv(path, columns, delimiter, roles or {})
    if table.rows == 0:
        raise TrajectoryImportError(f"{path}: no data rows below the header (the table is "
                                    "empty); expected one row per observation")
    return table


def columns_of(path: str | Path, format: str | None = None,  # noqa: A002
               delimiter: str | None = None) -> list[str]:
    """The column names of a CSV (its header) or Parquet file (its schema)."""
    path = Path(path)
    if not path.is_file():
        raise TrajectoryImportError(f"{path}: no such file")
    kind = _format_of(path, format)
    if kind == "parquet":
        try:
            import pyarrow.parquet as pq
            from pyarrow import ArrowException

            return list(pq.read_schema(path).names)
        except (ArrowException, OSError) as error:
            raise TrajectoryImportError(f"{path}: not a readable Parquet file ({error})"
                                        ) from None
    return _csv_header(path, _delimiter(path, delimiter))[0]


def _check_columns(path: Path, names: list[str], wanted: list[str], roles: dict[str, str]
                   ) -> None:
    missing = [c for c in wanted if c not in names]
    if missing:
        hints = {"--id-col": "--id-col; --no-id if the file holds one trajectory"}
        what = ", ".join(f"{c!r}" + (f" ({hints.get(roles[c], roles[c])})" if c in roles
                                     else "") for c in missing)
        raise TrajectoryImportError(
            f"{path}: no column {what}; the file has columns: "
            + ", ".join(repr(n) for n in names))
    doubled = sorted({c for c in wanted if names.count(c) > 1})
    if doubled:
        raise TrajectoryImportError(f"{path}: the header names column(s) {doubled} more than "
                                    "once; which one is meant is ambiguous")


def _delimiter(path: Path, delimiter: str | None) -> str:
    if delimiter is not None:
        return delimiter
    return "\t" if ".tsv" in [s.lower() for s in path.suffixes] else ","


def _open_text(path: Path):  # noqa: ANN202 - a text handle
    opener: Callable = gzip.open if path.suffix.lower() == ".gz" else open
    return opener(path, "rt", encoding="utf-8-sig", newline="")


def _blank(row: list[str]) -> bool:
    """No field but spaces (or no field): a blank row, skipped."""
    return not "".join(row).strip()


def _csv_header(path: Path, delimiter: str) -> tuple[list[str], int | None]:
    """The column names of a CSV (its first row that is not blank) and the number of lines
    up to and including it (None when a quoted field there spans lines: Arrow, which skips
    lines, cannot be told where the data starts)."""
    try:
        with _open_text(path) as handle:
            reader = csv.reader(handle, delimiter=delimiter)
            for count, header in enumerate(reader, start=1):
                if not _blank(header):
                    return ([h.strip() for h in header],
                            reader.line_num if reader.line_num == count else None)
    except (UnicodeDecodeError, gzip.BadGzipFile, EOFError) as error:
        raise TrajectoryImportError(f"{path}: not a readable text table ({error})") from None
    except csv.Error as error:
        raise TrajectoryImportError(f"{path}: malformed CSV ({error})") from None
    raise TrajectoryImportError(f"{path}: the file is empty; expected a header row naming "
                                "the columns, then one row per observation")


def _read_csv(path: Path, columns: list[str], delimiter: str | None, roles: dict[str, str]
              ) -> Table:
    delimiter = _delimiter(path, delimiter)
    names, skip = _csv_header(path, delimiter)
    _check_columns(path, names, columns, roles)
    table = None
    if columns and skip is not None:
        table = _read_csv_arrow(path, names, skip, columns, delimiter)
    if table is None:  # what Arrow cannot parse: Python's reader finds the problem (or not)
        table = _read_csv_python(path, columns, delimiter)
    return table


def _read_csv_arrow(path: Path, names: list[str], skip: int, columns: list[str],
                    delimiter: str) -> Table | None:
    """The requested columns as Arrow text, rows as Python's reader would give them (blank
    rows dropped); None for anything Arrow cannot parse."""
    import pyarrow as pa
    import pyarrow.compute as pc
    from pyarrow import csv as arrow_csv

    keys = [f"c{i}" for i in range(len(names))]  # the header may repeat or lack names
    wanted = list(dict.fromkeys(keys[names.index(c)] for c in columns))

    def read(include: list[str]) -> pa.Table:
        compression = "gzip" if path.suffix.lower() == ".gz" else None
        with pa.input_stream(str(path), compression=compression) as source:
            return arrow_csv.read_csv(
                source,
                read_options=arrow_csv.ReadOptions(skip_rows=skip, column_names=keys),
                parse_options=arrow_csv.ParseOptions(delimiter=delimiter,
                                                     newlines_in_values=True),
                convert_options=arrow_csv.ConvertOptions(
                    include_columns=include, column_types=dict.fromkeys(include, pa.string()),
                    strings_can_be_null=False, quoted_strings_can_be_null=False))

    def empty(table: pa.Table, key: str) -> pa.ChunkedArray:
        return pc.equal(pc.utf8_length(pc.utf8_trim(table.column(key), SPACE)), 0)

    try:
        table = read(wanted)
        if any(pc.any(empty(table, key)).as_py() for key in wanted):
            # Python's reader skips rows whose every field is blank (",,,"): so does this one
            whole = read(keys)
            blank = empty(whole, keys[0])
            for key in keys[1:]:
                blank = pc.and_(blank, empty(whole, key))
            if pc.any(blank).as_py():
                table = table.filter(pc.invert(blank))
    except (pa.ArrowException, OSError, EOFError, ValueError):
        return None
    return Table(path, "csv", names, {c: table.column(keys[names.index(c)]) for c in columns},
                 table.num_rows, locate=_LineFinder(path, delimiter))


class _LineFinder:
    """The file line of a data row, for a CSV that Arrow read: Python's ``csv`` module reads
    the text again up to that row (the error path only; lines are cached)."""

    def __init__(self, path: Path, delimiter: str) -> None:
        self.path, self.delimiter = path, delimiter
        self.lines: list[int] = []

    def __call__(self, row: int) -> int | None:
        if row >= len(self.lines):
            self.lines = []
            with _open_text(self.path) as handle:
                reader = csv.reader(handle, delimiter=self.delimiter)
                for header in reader:
                    if not _blank(header):
                        break
                for cells in reader:
                    if not _blank(cells):
                        self.lines.append(reader.line_num)
                        if len(self.lines) > row:
                            break
        return self.lines[row] if row < len(self.lines) else None


def _read_csv_python(path: Path, columns: list[str], delimiter: str) -> Table:
    """The reference reader (Python's ``csv`` module): every row's line, and the line of
    every problem (a row with the wrong number of fields, bad text)."""
    try:
        with _open_text(path) as handle:
            reader = csv.reader(handle, delimiter=delimiter)
            for header in reader:
                if not _blank(header):
                    break
            names = [h.strip() for h in header]
            index = [names.index(c) for c in columns]
            values: list[list[str]] = [[] for _ in columns]
            lines = []
            for row in reader:
                if _blank(row):
                    continue
                if len(row) != len(names):
                    raise TrajectoryImportError(
                        f"{path}, line {reader.line_num}: {len(row)} fields, the header has "
                        f"{len(names)} (a stray or missing {delimiter!r}?)")
                for store, i in zip(values, index, strict=True):
                    store.append(row[i])
                lines.append(reader.line_num)
    except (UnicodeDecodeError, gzip.BadGzipFile, EOFError) as error:
        raise TrajectoryImportError(f"{path}: not a readable text table ({error})") from None
    except csv.Error as error:
        raise TrajectoryImportError(f"{path}: malformed CSV ({error})") from None
    return Table(path, "csv", names, dict(zip(columns, values, strict=True)), len(lines),
                 np.asarray(lines, dtype=np.int64))


def _read_parquet(path: Path, columns: list[str], roles: dict[str, str]) -> Table:
    try:
        import pyarrow.parquet as pq
        from pyarrow import ArrowException
    except ImportError:  # pragma: no cover - pyarrow is a dependency
        raise TrajectoryImportError("reading Parquet needs pyarrow: pip install pyarrow"
                                    ) from None
    try:
        names = list(pq.read_schema(path).names)
    except (ArrowException, OSError) as error:
        raise TrajectoryImportError(f"{path}: not a readable Parquet file ({error})") from None
    _check_columns(path, names, columns, roles)
    try:
        table = pq.read_table(path, columns=columns)
    except (ArrowException, OSError) as error:
        raise TrajectoryImportError(f"{path}: cannot be read ({error})") from None
    return Table(path, "parquet", names, {c: table.column(c) for c in columns}, table.num_rows)


# --- values -------------------------------------------------------------------------------
def column_labels(table: Table, column: str) -> np.ndarray:
    """``(R,)`` trajectory ids as text; a missing id is an error."""
    raw = table.columns[column]
    if table.format == "parquet":
        raw = ["" if v is None else str(v) for v in raw.to_pylist()]
    if isinstance(raw, list):
        labels = np.asarray([v.strip() for v in raw], dtype=object)
    else:  # Arrow text (a CSV that Arrow read)
        import pyarrow.compute as pc

        labels = np.asarray(pc.utf8_trim(raw, SPACE).to_numpy(zero_copy_only=False),
                            dtype=object)
    empty = np.nonzero(labels == "")[0]
    if empty.size:
        raise TrajectoryImportError(f"{table.where(int(empty[0]))}, column {column!r}: the "
                                    "trajectory id is missing")
    return labels


def column_numbers(table: Table, column: str, labels: np.ndarray | None,
                   is_time: bool = False) -> tuple[np.ndarray, str]:
    """``(R,)`` float64 values of ``column`` and how they were read (for the report).

    Text is parsed by Arrow where it can be; where it cannot (a cell that is not a plain
    number: a typo, an ISO 8601 date-time, ``1_000``), by numpy and Python as before, which
    name the first bad cell.

    Raises:
        TrajectoryImportError: a value is not a number, missing or infinite (naming the first
            such row, its trajectory and the column).
    """
    values, how, _ = _numbers(table, column, labels, is_time)
    return values, how


def column_times(table: Table, column: str, labels: np.ndarray | None
                 ) -> tuple[np.ndarray, str, tuple[np.ndarray, float] | None]:
    """``column_numbers`` for a time column, and for date-times (or durations) their integer
    ticks and ticks per second, from which differences are exact (float64 seconds since 1970
    keep only about 0.2 microseconds)."""
    return _numbers(table, column, labels, True)


def _numbers(table: Table, column: str, labels: np.ndarray | None, is_time: bool
             ) -> tuple[np.ndarray, str, tuple[np.ndarray, float] | None]:
    raw = table.columns[column]

    def where(row: int) -> str:
        trajectory = "" if labels is None else f" (trajectory {labels[row]!r})"
        return f"{table.where(row)}{trajectory}, column {column!r}"

    how, ticks = "numbers", None
    if table.format == "parquet":
        values, text, how, ticks = _arrow_numbers(raw, column, table, is_time)
    else:
        values, text = None, raw
    if values is None and not isinstance(text, list):
        values = _arrow_cast(text)
        if values is None:
            text = text.to_pylist()
    if values is None:
        try:
            values = np.asarray(text, dtype=np.float64)
        except ValueError:
            values = None
            if is_time:
                values, ticks = _datetimes(text)
                how = "ISO 8601 date-times, as seconds since 1970-01-01"
            if values is None:
                for row, cell in enumerate(text):
                    try:
                        float(cell)
                    except ValueError:
                        if not cell.strip():
                            raise TrajectoryImportError(f"{where(row)}: missing value (empty)"
                                                        ) from None
                        raise TrajectoryImportError(
                            f"{where(row)}: {cell.strip()!r} is not a number") from None
    bad = np.nonzero(~np.isfinite(values))[0]
    if bad.size:
        row = int(bad[0])
        kind = "missing value (NaN)" if np.isnan(values[row]) else "infinite value"
        raise TrajectoryImportError(f"{where(row)}: {kind}")
    return values, how, ticks


def _arrow_cast(text: object) -> np.ndarray | None:
    """Arrow text as float64 by Arrow's parser (stricter than Python's: what it accepts,
    Python reads as the same number), or None if it refuses any cell."""
    import pyarrow as pa
    import pyarrow.compute as pc

    try:
        values = pc.cast(pc.utf8_trim(text, SPACE), pa.float64())
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return None
    return np.array(values.to_numpy(zero_copy_only=False), dtype=np.float64)


def _datetimes(text: list[str]) -> tuple[np.ndarray | None, tuple[np.ndarray, float] | None]:
    """Seconds since 1970 of ISO 8601 date-times and their nanoseconds, or ``(None, None)``
    if any cell is not one (a UTC offset is applied; numpy's warning that it keeps no time
    zone is not passed on)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            stamps = np.asarray([cell.strip() for cell in text], dtype="datetime64[ns]")
    except ValueError:
        return None, None
    if np.isnat(stamps).any():
        return None, None
    ticks = stamps.astype(np.int64)
    return ticks / 1e9, (ticks, 1e9)


def _arrow_numbers(raw: object, column: str, table: Table, is_time: bool
                   ) -> tuple[np.ndarray | None, object, str, tuple[np.ndarray, float] | None]:
    """Parquet values as float64 (and ticks, for times); text columns go on as Arrow text,
    like a CSV's."""
    import pyarrow as pa
    import pyarrow.compute as pc

    kind = raw.type
    nulls = raw.null_count
    if nulls:
        row = int(np.nonzero(raw.is_null().to_numpy(zero_copy_only=False))[0][0])
        raise TrajectoryImportError(f"{table.where(row)}, column {column!r}: missing value "
                                    "(null)")
    if pa.types.is_string(kind) or pa.types.is_large_string(kind):
        return None, raw, "numbers", None
    if pa.types.is_timestamp(kind) or pa.types.is_duration(kind) or pa.types.is_date(kind):
        if not is_time:
            raise TrajectoryImportError(f"{table.path}: column {column!r} holds {kind}; "
                                        "only the time column may hold times")
        if pa.types.is_date(kind):
            days = pc.cast(raw, pa.date32()).cast(pa.int32()).to_numpy(zero_copy_only=False)
            return (days.astype(np.float64) * 86400.0, None, "dates, as seconds since 1970",
                    (days.astype(np.int64) * 86400, 1.0))
        per_second = {"s": 1.0, "ms": 1e3, "us": 1e6, "ns": 1e9}[kind.unit]
        ticks = raw.cast(pa.int64()).to_numpy(zero_copy_only=False).astype(np.int64)
        what = "timestamps, as seconds since 1970" if pa.types.is_timestamp(kind) else \
            "durations, in seconds"
        return ticks.astype(np.float64) / per_second, None, what, (ticks, per_second)
    if pa.types.is_integer(kind) or pa.types.is_floating(kind) or pa.types.is_decimal(kind):
        return raw.cast(pa.float64()).to_numpy(zero_copy_only=False), None, "numbers", None
    raise TrajectoryImportError(f"{table.path}: column {column!r} holds {kind}, not numbers")


# --- trajectories -------------------------------------------------------------------------
