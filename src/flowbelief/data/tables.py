"""Tables from CSV, Parquet or any registered format (``flowbelief.data.formats``): the
named columns of a file, checked, and converted to numbers with the file, line (CSV) or row
(Parquet) and column named in every error.

Used by ``flowbelief.data.importers`` (trajectories) and ``flowbelief predict`` (one history).
``read_table`` and ``columns_of`` find the file's format (``--format``, or its extension)
in the registry and call its reader; this module converts what the reader returns. A
column is text (a list of ``str``, or Arrow strings: CSV) or typed Arrow values (Parquet:
numbers, timestamps, durations, dates, or text again). Times may be numbers, timestamps,
durations and dates, or ISO 8601 date-times in text (all become seconds).

Text is parsed by Arrow's number parser where it can be; every value it refuses goes to
the Python converter, the reference, which names the first bad cell.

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

import re
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from flowbelief.data import formats
from flowbelief.data.formats.base import (
    SPACE,
    RowLimit,
    Table,
    TrajectoryImportError,
    check_regular,
)

MAX_ROWS = 10**8  # data rows one import reads (all its files together); empty lines not counted
# a plain ASCII decimal number (Arrow's parser accepts exactly these), or NaN and infinities
NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:nan|inf|infinity)",
                    re.ASCII | re.IGNORECASE)
DATE_LIKE = re.compile(r"[+-]?\d{4,}-\d\d", re.ASCII)  # how an ISO 8601 date(-time) begins


class _FormatNames(Sequence[str]):
    """The registered formats' names, read from the registry at each use (a format added by
    ``formats.register`` is one); shown as a tuple, e.g. ``('csv', 'parquet')``."""

    def __getitem__(self, index: int) -> str:
        return formats.names()[index]

    def __len__(self) -> int:
        return len(formats.TABLE)

    def __contains__(self, name: object) -> bool:
        return name in formats.names()

    def __iter__(self) -> Iterator[str]:
        return iter(formats.names())

    def __repr__(self) -> str:
        return repr(formats.names())


FORMATS: Sequence[str] = _FormatNames()


def import_limit(rows_before: int = 0) -> RowLimit:
    """The bound of an import's file read after ``rows_before`` rows of its other files:
    ``MAX_ROWS`` in all."""
    before = f", {rows_before:,} of them in the files before this one" if rows_before else ""
    return RowLimit(MAX_ROWS - rows_before,
                    f"an import reads at most {MAX_ROWS:,} rows (all its files together"
                    f"{before})")


def read_table(path: str | Path, columns: list[str], format: str | None = None,  # noqa: A002
               delimiter: str | None = None, roles: dict[str, str] | None = None,
               limit: RowLimit | None = None) -> Table:
    """Read the named columns of a table file, unconverted, with its format's reader.

    Args:
        path: the file.
        columns: the columns to read (all must exist).
        format: a registered format's name (``csv``, ``parquet``, ...) or ``None`` (from the
            extension).
        delimiter: CSV field separator (``None``: tab for ``.tsv``, else comma).
        roles: ``{column: option}`` to name in errors about missing columns.
        limit: the most data rows to read (``None``: an import's, ``MAX_ROWS``); checked as
            the rows stream in (Parquet: from its metadata, before reading).

    Raises:
        TrajectoryImportError: a missing, empty, unreadable or non-regular file, an unknown
            format, more rows than ``limit``, or missing columns (the message lists the
            file's columns).
    """
    path = Path(path)
    check_regular(path)
    limit = import_limit() if limit is None else limit
    table = formats.format_of(path, format).read(path, columns, delimiter, roles or {}, limit)
    if table.rows == 0:
        raise TrajectoryImportError(f"{path}: no data rows below the header (the table is "
                                    "empty); expected one row per observation")
    return table


def columns_of(path: str | Path, format: str | None = None,  # noqa: A002
               delimiter: str | None = None) -> list[str]:
    """The column names of a table file (a CSV's header, a Parquet file's schema)."""
    path = Path(path)
    check_regular(path)
    return formats.format_of(path, format).header(path, delimiter)


# --- values -------------------------------------------------------------------------------
def column_labels(table: Table, column: str) -> np.ndarray:
    """``(R,)`` trajectory ids as text; a missing id is an error."""
    raw = table.columns[column]
    if not isinstance(raw, list) and not _arrow_text(raw):  # typed values, or nulls
        raw = ["" if v is None else str(v) for v in raw.to_pylist()]
    if isinstance(raw, list):
        labels = np.asarray([v.strip() for v in raw], dtype=object)
    else:  # Arrow text without nulls (a CSV that Arrow read, a Parquet text column)
        # pyarrow loads on the first read, not with the package (keeps --help fast)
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
    if isinstance(raw, list):
        values, text = None, raw
    else:  # Arrow values: typed ones are read as they are, text goes on as text
        values, text, how, ticks = _arrow_numbers(raw, column, table, is_time)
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


def _arrow_text(raw: object) -> bool:
    """Whether Arrow values ``raw`` are text without nulls (trimmed by Arrow, as a CSV's)."""
    # pyarrow loads on the first read, not with the package (keeps --help fast)
    import pyarrow as pa

    return (pa.types.is_string(raw.type) or pa.types.is_large_string(raw.type)) and \
        raw.null_count == 0


def _arrow_cast(text: object) -> np.ndarray | None:
    """Arrow text as float64 by Arrow's parser (stricter than Python's: what it accepts,
    Python reads as the same number), or None if it refuses any cell."""
    # pyarrow loads on the first read, not with the package (keeps --help fast)
    import pyarrow as pa

    # pyarrow on first read: --help imports this module (the formats) without it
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
    """Typed Arrow values (Parquet's) as float64 (and ticks, for times); text columns go on
    as Arrow text, like a CSV's."""
    # pyarrow loads on the first read, not with the package (keeps --help fast)
    import pyarrow as pa

    # pyarrow on first read: --help imports this module (the formats) without it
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

