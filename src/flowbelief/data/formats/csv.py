"""CSV tables (``.csv``, ``.tsv``, ``.txt``, optionally gzipped): the header and the named
columns as text, with the file line of every row an error names.

CSV is parsed with ``pyarrow.csv`` (about 25 times faster than Python's ``csv`` module),
which does not count lines: a row's line is found only when an error names it, by reading
the text again with Python's ``csv`` module (``Table.where``). Whatever Arrow cannot parse
(a row with too many or too few fields, a line of spaces, bad quoting or encoding) goes to
the Python reader, the reference: both paths give the same table, and the same error for a
bad one. The first row that is not blank is the header; blank rows are skipped; the
delimiter is a comma, or a tab for ``.tsv``, unless one is given.
"""

from __future__ import annotations

__all__ = ["CSV"]

import csv
import gzip
from collections.abc import Callable
from pathlib import Path

import numpy as np

from flowbelief.data.formats.base import (
    SPACE,
    RowLimit,
    Table,
    TableFormat,
    TrajectoryImportError,
    check_columns,
)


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
    check_columns(path, names, columns, roles)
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
    # pyarrow loads on the first read, not with the package (keeps --help fast)
    import pyarrow as pa
    import pyarrow.compute as pc

    # pyarrow on first read: --help lists the formats without loading it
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


def _header(path: Path, delimiter: str | None) -> list[str]:
    """The column names of a CSV: its first row that is not blank, stripped."""
    return _csv_header(path, _delimiter(path, delimiter))[0]


CSV = TableFormat("csv", (".csv", ".tsv", ".txt"), header=_header, read=_read_csv)
