"""Tables from CSV or Parquet files: the named columns of a file, checked, and converted to
numbers with the file, line (CSV) or row (Parquet) and column named in every error.

Used by ``flowbelief.data.importers`` (trajectories) and ``flowbelief predict`` (one history).
CSV may be gzipped (``.gz``) and tab- or otherwise delimited; Parquet is read with pyarrow.
Times may be numbers, Parquet timestamps, durations and dates, or ISO 8601 date-times in a
CSV (all become seconds).

CSV is parsed with ``pyarrow.csv`` (about 25 times faster than Python's ``csv`` module),
which does not count lines: a row's line is found only when an error names it, by reading
the text again with Python's ``csv`` module (``Table.where``). Whatever Arrow cannot parse
(a row with too many or too few fields, a line of spaces, bad quoting or encoding), and
every value Arrow's number parser refuses, goes to the Python reader and converter, which
are the reference: both paths give the same table, and the same error for a bad one.

Bounds: only regular files are read (a FIFO, a device or a socket is refused before it is
opened), and a table is read as its rows stream in, stopping at the caller's bound
(``MAX_ROWS`` for an import: rows beyond it are never held). A number is a plain ASCII
decimal number (an optional sign, digits with an optional point, an optional exponent; or
``nan``/``inf``, refused later as missing or infinite): ``1_000`` or digits of other
scripts are not numbers. A time column holds numbers or ISO 8601 date-times, never both.
"""

from __future__ import annotations

__all__ = [
    "FORMATS",
    "MAX_ROWS",
    "RowLimit",
    "Table",
    "TrajectoryImportError",
    "check_regular",
    "column_labels",
    "column_numbers",
    "column_times",
    "columns_of",
    "import_limit",
    "is_plain_number",
    "read_table",
]

import csv
import gzip
import os
import re
import stat
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flowbelief.data.trajectories import DatasetError

FORMATS = ("csv", "parquet")
MAX_ROWS = 10**8  # data rows one import reads (all its files together); empty lines not counted
# a plain ASCII decimal number (Arrow's parser accepts exactly these), or NaN and infinities
NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:nan|inf|infinity)",
                    re.ASCII | re.IGNORECASE)
DATE_LIKE = re.compile(r"[+-]?\d{4,}-\d\d", re.ASCII)  # how an ISO 8601 date(-time) begins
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


@dataclass(frozen=True)
class RowLimit:
    """The most data rows a read may hold, and why (for the message)."""

    rows: int
    reason: str

    def check(self, path: Path, rows: int) -> None:
        """Raise once ``rows`` exceeds the bound."""
        if rows > self.rows:
            raise TrajectoryImportError(f"{path}: more than {self.rows:,} data rows; "
                                        f"{self.reason}")


def import_limit(rows_before: int = 0) -> RowLimit:
    """The bound of an import's file read after ``rows_before`` rows of its other files:
    ``MAX_ROWS`` in all."""
    before = f", {rows_before:,} of them in the files before this one" if rows_before else ""
    return RowLimit(MAX_ROWS - rows_before,
                    f"an import reads at most {MAX_ROWS:,} rows (all its files together"
                    f"{before})")


def check_regular(path: Path) -> None:
    """Refuse a path that is missing, a directory or not a regular file (a FIFO, a device,
    a socket: reading one could block or never end), before anything opens it.

    Raises:
        TrajectoryImportError: naming the path and what it is.
    """
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        raise TrajectoryImportError(f"{path}: no such file") from None
    except OSError as error:
        raise TrajectoryImportError(f"{path}: cannot be read ({error.strerror})") from None
    if stat.S_ISDIR(mode):
        raise TrajectoryImportError(f"{path}: is a directory, not a table")
    if not stat.S_ISREG(mode):
        kind = ("a FIFO" if stat.S_ISFIFO(mode) else "a character device" if stat.S_ISCHR(mode)
                else "a block device" if stat.S_ISBLK(mode) else "a socket"
                if stat.S_ISSOCK(mode) else "a special file")
        raise TrajectoryImportError(f"{path}: not a regular file ({kind}); only files are "
                                    "read")


def read_table(path: str | Path, columns: list[str], format: str | None = None,  # noqa: A002
               delimiter: str | None = None, roles: dict[str, str] | None = None,
               limit: RowLimit | None = None) -> Table:
    """Read the named columns of a CSV or Parquet file, unconverted.

    Args:
        path: the file.
        columns: the columns to read (all must exist).
        format: ``csv``, ``parquet`` or ``None`` (from the extension).
        delimiter: CSV field separator (``None``: tab for ``.tsv``, else comma).
        roles: ``{column: option}`` to name in errors about missing columns.
        limit: the most data rows to read (``None``: an import's, ``MAX_ROWS``); checked as
            the rows stream in (Parquet: from its metadata, before reading).

    Raises:
        TrajectoryImportError: a missing, empty, unreadable or non-regular file, more rows
            than ``limit``, or missing columns (the message lists the file's columns).
    """
    path = Path(path)
    check_regular(path)
    limit = import_limit() if limit is None else limit
    kind = _format_of(path, format)
    if kind == "parquet":
        table = _read_parquet(path, columns, roles or {}, limit)
    else:
        table = _read_csv(path, columns, delimiter, roles or {}, limit)
    if table.rows == 0:
        raise TrajectoryImportError(f"{path}: no data rows below the header (the table is "
                                    "empty); expected one row per observation")
    return table


def columns_of(path: str | Path, format: str | None = None,  # noqa: A002
               delimiter: str | None = None) -> list[str]:
    """The column names of a CSV (its header) or Parquet file (its schema)."""
    path = Path(path)
    check_regular(path)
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


def _read_csv(path: Path, columns: list[str], delimiter: str | None, roles: dict[str, str],
              limit: RowLimit) -> Table:
    delimiter = _delimiter(path, delimiter)
    names, skip = _csv_header(path, delimiter)
    _check_columns(path, names, columns, roles)
    table = None
    if columns and skip is not None:
        table = _read_csv_arrow(path, names, skip, columns, delimiter, limit)
    if table is None:  # what Arrow cannot parse: Python's reader finds the problem (or not)
        table = _read_csv_python(path, columns, delimiter, limit)
    return table


def _read_csv_arrow(path: Path, names: list[str], skip: int, columns: list[str],
                    delimiter: str, limit: RowLimit) -> Table | None:
    """The requested columns as Arrow text, rows as Python's reader would give them (blank
    rows dropped); None for anything Arrow cannot parse. The rows are read block by block,
    and more than ``limit`` rows (empty lines not counted, rows of blank fields counted)
    are refused as they come."""
    import pyarrow as pa
    import pyarrow.compute as pc
    from pyarrow import csv as arrow_csv

    keys = [f"c{i}" for i in range(len(names))]  # the header may repeat or lack names
    wanted = list(dict.fromkeys(keys[names.index(c)] for c in columns))

    def read(include: list[str]) -> pa.Table:
        compression = "gzip" if path.suffix.lower() == ".gz" else None
        with pa.input_stream(str(path), compression=compression) as source:
            reader = arrow_csv.open_csv(
                source,
                read_options=arrow_csv.ReadOptions(skip_rows=skip, column_names=keys),
                parse_options=arrow_csv.ParseOptions(delimiter=delimiter,
                                                     newlines_in_values=True),
                convert_options=arrow_csv.ConvertOptions(
                    include_columns=include, column_types=dict.fromkeys(include, pa.string()),
                    strings_can_be_null=False, quoted_strings_can_be_null=False))
            batches, rows = [], 0
            for batch in reader:
                rows += batch.num_rows
                limit.check(path, rows)
                batches.append(batch)
            return pa.Table.from_batches(batches, schema=reader.schema)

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
    except TrajectoryImportError:
        raise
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


def _read_csv_python(path: Path, columns: list[str], delimiter: str, limit: RowLimit
                     ) -> Table:
    """The reference reader (Python's ``csv`` module): every row's line, and the line of
    every problem (a row with the wrong number of fields, bad text); more than ``limit``
    rows (counted as Arrow counts them) are refused as they come."""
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
            rows = 0
            for row in reader:
                if row:  # an empty line is no row; a row of blank fields is one
                    rows += 1
                    limit.check(path, rows)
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


def _read_parquet(path: Path, columns: list[str], roles: dict[str, str], limit: RowLimit
                  ) -> Table:
    try:
        import pyarrow.parquet as pq
        from pyarrow import ArrowException
    except ImportError:  # pragma: no cover - pyarrow is a dependency
        raise TrajectoryImportError("reading Parquet needs pyarrow: pip install pyarrow"
                                    ) from None
    try:
        metadata = pq.read_metadata(path)
        names = list(metadata.schema.to_arrow_schema().names)
    except (ArrowException, OSError) as error:
        raise TrajectoryImportError(f"{path}: not a readable Parquet file ({error})") from None
    _check_columns(path, names, columns, roles)
    limit.check(path, metadata.num_rows)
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
    ASCII number: a typo, an ISO 8601 date-time, ``1_000``, other scripts' digits), cell by
    cell, naming the first bad one.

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
        values, ticks = _text_values([cell.strip() for cell in text], is_time, where)
        if ticks is not None:
            how = "ISO 8601 date-times, as seconds since 1970-01-01"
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


def _kind(cell: str, is_time: bool) -> str:
    """``number`` (plain ASCII), ``date`` (what begins like an ISO 8601 date, in a time
    column) or ``other``."""
    if NUMBER.fullmatch(cell):
        return "number"
    return "date" if is_time and DATE_LIKE.match(cell) else "other"


def _text_values(cells: list[str], is_time: bool, where: Callable[[int], str]
                 ) -> tuple[np.ndarray, tuple[np.ndarray, float] | None]:
    """Stripped text cells as float64: all plain numbers, or (``is_time``) all ISO 8601
    date-times (seconds since 1970, with their nanosecond ticks).

    Raises:
        TrajectoryImportError: naming the first cell that is empty, neither kind, or of the
            other kind than the column's first.
    """
    kinds = [_kind(cell, is_time) for cell in cells]
    if "other" in kinds:
        row = kinds.index("other")
        if not cells[row]:
            raise TrajectoryImportError(f"{where(row)}: missing value (empty)")
        what = "a number or an ISO 8601 date-time" if is_time else "a number"
        raise TrajectoryImportError(f"{where(row)}: {cells[row]!r} is not {what}")
    first = kinds[0]
    other = "date" if first == "number" else "number"
    if other in kinds:
        row = kinds.index(other)
        names = {"number": "a number", "date": "a date-time"}
        raise TrajectoryImportError(
            f"{where(row)}: {cells[row]!r} is {names[other]}, but the column's first value "
            f"{cells[0]!r} is {names[first]}; a time column holds numbers or ISO 8601 "
            "date-times, not both")
    if first == "number":
        return np.asarray(cells, dtype=np.float64), None
    return _datetimes(cells, where)


def _datetimes(cells: list[str], where: Callable[[int], str]
               ) -> tuple[np.ndarray, tuple[np.ndarray, float]]:
    """Seconds since 1970 of ISO 8601 date-times and their nanoseconds (a UTC offset is
    applied; numpy's warning that it keeps no time zone is not passed on).

    Raises:
        TrajectoryImportError: naming the first cell numpy cannot read as one.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        try:
            stamps = np.asarray(cells, dtype="datetime64[ns]")
        except ValueError:
            stamps = None
        if stamps is None or np.isnat(stamps).any():
            row = next((row for row, cell in enumerate(cells) if not _is_datetime(cell)),
                       0)
            raise TrajectoryImportError(f"{where(row)}: {cells[row]!r} is not an ISO 8601 "
                                        "date-time")
    ticks = stamps.astype(np.int64)
    return ticks / 1e9, (ticks, 1e9)


def _is_datetime(cell: str) -> bool:
    try:
        return not np.isnat(np.datetime64(cell, "ns"))
    except ValueError:
        return False


def is_plain_number(text: str) -> bool:
    """Whether ``text`` (stripped) is a plain ASCII decimal number, ``nan`` or ``inf``."""
    return NUMBER.fullmatch(text.strip()) is not None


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
