"""Tables from CSV or Parquet files: the named columns of a file, checked, and converted to
numbers with the file, line (CSV) or row (Parquet) and column named in every error.

Used by ``flowbelief.importers`` (trajectories) and ``flowbelief predict`` (one history).
CSV may be gzipped (``.gz``) and tab- or otherwise delimited; Parquet is read with pyarrow.
Times may be numbers, Parquet timestamps, durations and dates, or ISO 8601 date-times in a
CSV (all become seconds).
"""

from __future__ import annotations

__all__ = [
    "FORMATS",
    "Table",
    "TrajectoryImportError",
    "column_labels",
    "column_numbers",
    "columns_of",
    "read_table",
]

import csv
import gzip
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowbelief.data.trajectories import DatasetError

FORMATS = ("csv", "parquet")
SUFFIXES = {".csv": "csv", ".tsv": "csv", ".txt": "csv", ".parquet": "parquet",
            ".pq": "parquet"}


class TrajectoryImportError(DatasetError):
    """A table that cannot be imported, naming the file, row, trajectory and column."""


@dataclass
class Table:
    """Raw columns of a file, before any conversion.

    Attributes:
        path: the file.
        format: ``csv`` or ``parquet``.
        names: every column of the file, in order.
        columns: the requested columns: ``(R,)`` text (CSV) or pyarrow arrays (Parquet).
        rows: ``R``, the number of data rows.
        lines: ``(R,)`` the file line of each CSV row (the header is line 1); None for
            Parquet, whose rows are numbered from 1.
    """

    path: Path
    format: str
    names: list[str]
    columns: dict
    rows: int
    lines: np.ndarray | None = None

    def where(self, row: int) -> str:
        """``"FILE, line L"`` (CSV) or ``"FILE, row R"`` (Parquet) for data row ``row``."""
        if self.lines is not None:
            return f"{self.path}, line {int(self.lines[row])}"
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
    return _read_csv(path, [], delimiter, {}).names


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


def _read_csv(path: Path, columns: list[str], delimiter: str | None, roles: dict[str, str]
              ) -> Table:
    if delimiter is None:
        delimiter = "\t" if ".tsv" in [s.lower() for s in path.suffixes] else ","
    opener: Callable = gzip.open if path.suffix.lower() == ".gz" else open
    try:
        with opener(path, "rt", encoding="utf-8-sig", newline="") as handle:
            reader = csv.reader(handle, delimiter=delimiter)
            header = None
            for header in reader:
                if any(cell.strip() for cell in header):
                    break
            else:
                header = None
            if header is None:
                raise TrajectoryImportError(f"{path}: the file is empty; expected a header "
                                            "row naming the columns, then one row per "
                                            "observation")
            names = [h.strip() for h in header]
            _check_columns(path, names, columns, roles)
            index = [names.index(c) for c in columns]
            values: list[list[str]] = [[] for _ in columns]
            lines = []
            for row in reader:
                if not row or not any(cell.strip() for cell in row):
                    continue  # blank line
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
    labels = np.asarray([v.strip() for v in raw], dtype=object)
    empty = np.nonzero(labels == "")[0]
    if empty.size:
        raise TrajectoryImportError(f"{table.where(int(empty[0]))}, column {column!r}: the "
                                    "trajectory id is missing")
    return labels


def column_numbers(table: Table, column: str, labels: np.ndarray | None,
                   is_time: bool = False) -> tuple[np.ndarray, str]:
    """``(R,)`` float64 values of ``column`` and how they were read (for the report).

    Raises:
        TrajectoryImportError: a value is not a number, missing or infinite (naming the first
            such row, its trajectory and the column).
    """
    raw = table.columns[column]

    def where(row: int) -> str:
        trajectory = "" if labels is None else f" (trajectory {labels[row]!r})"
        return f"{table.where(row)}{trajectory}, column {column!r}"

    how = "numbers"
    if table.format == "parquet":
        values, text, how = _arrow_numbers(raw, column, table, is_time)
    else:
        text = raw
        values = None
    if values is None:
        try:
            values = np.asarray(text, dtype=np.float64)
        except ValueError:
            values = None
            if is_time:
                values = _datetimes(text)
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
    return values, how


def _datetimes(text: list[str]) -> np.ndarray | None:
    """Seconds since 1970 of ISO 8601 date-times, or None if any cell is not one."""
    try:
        stamps = np.asarray([cell.strip() for cell in text], dtype="datetime64[ns]")
    except ValueError:
        return None
    if np.isnat(stamps).any():
        return None
    return stamps.astype(np.int64) / 1e9


def _arrow_numbers(raw: object, column: str, table: Table, is_time: bool
                   ) -> tuple[np.ndarray | None, list[str] | None, str]:
    """Parquet values as float64; text columns go on to the CSV path as strings."""
    import pyarrow as pa
    import pyarrow.compute as pc

    kind = raw.type
    nulls = raw.null_count
    if nulls:
        row = int(np.nonzero(raw.is_null().to_numpy(zero_copy_only=False))[0][0])
        raise TrajectoryImportError(f"{table.where(row)}, column {column!r}: missing value "
                                    "(null)")
    if pa.types.is_string(kind) or pa.types.is_large_string(kind):
        return None, raw.to_pylist(), "numbers"
    if pa.types.is_timestamp(kind) or pa.types.is_duration(kind) or pa.types.is_date(kind):
        if not is_time:
            raise TrajectoryImportError(f"{table.path}: column {column!r} holds {kind}; "
                                        "only the time column may hold times")
        if pa.types.is_date(kind):
            days = pc.cast(raw, pa.date32()).cast(pa.int32()).to_numpy(zero_copy_only=False)
            return days.astype(np.float64) * 86400.0, None, "dates, as seconds since 1970"
        per_second = {"s": 1.0, "ms": 1e3, "us": 1e6, "ns": 1e9}[kind.unit]
        ticks = raw.cast(pa.int64()).to_numpy(zero_copy_only=False).astype(np.float64)
        what = "timestamps, as seconds since 1970" if pa.types.is_timestamp(kind) else \
            "durations, in seconds"
        return ticks / per_second, None, what
    if pa.types.is_integer(kind) or pa.types.is_floating(kind) or pa.types.is_decimal(kind):
        return raw.cast(pa.float64()).to_numpy(zero_copy_only=False), None, "numbers"
    raise TrajectoryImportError(f"{table.path}: column {column!r} holds {kind}, not numbers")


# --- trajectories -------------------------------------------------------------------------
