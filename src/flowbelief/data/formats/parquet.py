"""Parquet tables (``.parquet``, ``.pq``), read with pyarrow: the schema's column names, and
the named columns as typed Arrow values (numbers, timestamps, durations, dates or text;
rows are numbered from 1 in errors). The row bound is checked from the file's metadata,
before any column is read.
"""

from __future__ import annotations

__all__ = ["PARQUET"]

from pathlib import Path

from flowbelief.data.formats.base import (
    RowLimit,
    Table,
    TableFormat,
    TrajectoryImportError,
    check_columns,
)


def _header(path: Path, delimiter: str | None) -> list[str]:
    """The column names of a Parquet file (its schema)."""
    try:
        # pyarrow loads on the first read, not with the package (keeps --help fast)
        import pyarrow.parquet as pq

        # pyarrow on first read: --help lists the formats without loading it
        from pyarrow import ArrowException

        return list(pq.read_schema(path).names)
    except (ArrowException, OSError) as error:
        raise TrajectoryImportError(f"{path}: not a readable Parquet file ({error})"
                                    ) from None


def _read_parquet(path: Path, columns: list[str], delimiter: str | None,
                  roles: dict[str, str], limit: RowLimit) -> Table:
    """The named columns of a Parquet file as Arrow arrays (``delimiter`` is not used)."""
    try:
        # pyarrow loads on the first read, not with the package (keeps --help fast)
        import pyarrow.parquet as pq

        # pyarrow on first read: --help lists the formats without loading it
        from pyarrow import ArrowException
    except ImportError:  # pragma: no cover - pyarrow is a dependency
        raise TrajectoryImportError("reading Parquet needs pyarrow: pip install pyarrow"
                                    ) from None
    try:
        metadata = pq.read_metadata(path)
        names = list(metadata.schema.to_arrow_schema().names)
    except (ArrowException, OSError) as error:
        raise TrajectoryImportError(f"{path}: not a readable Parquet file ({error})") from None
    check_columns(path, names, columns, roles)
    limit.check(path, metadata.num_rows)
    try:
        table = pq.read_table(path, columns=columns)
    except (ArrowException, OSError) as error:
        raise TrajectoryImportError(f"{path}: cannot be read ({error})") from None
    return Table(path, "parquet", names, {c: table.column(c) for c in columns}, table.num_rows)


PARQUET = TableFormat("parquet", (".parquet", ".pq"), header=_header, read=_read_parquet)
