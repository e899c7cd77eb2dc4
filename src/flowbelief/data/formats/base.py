"""What every table format shares: the raw ``Table`` a reader returns, the row bound, the
import error, the checks made before and after opening a file, and ``TableFormat``, the
description of one format (its name, suffixes, header and reader) that the registry holds.

A reader returns the requested columns unconverted: each one ``(R,)`` text (a list of
``str``, or pyarrow strings without nulls) or typed pyarrow values (numbers, timestamps,
durations, dates; a null is a missing value). ``flowbelief.data.tables`` converts them, naming
``Table.where(row)`` in every error.
"""

from __future__ import annotations

__all__ = ["SPACE", "Header", "Reader", "RowLimit", "Table", "TableFormat",
           "TrajectoryImportError", "check_columns", "check_regular"]

import os
import stat
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flowbelief.data.trajectories import DatasetError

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
        format: the name of the format that read it (``csv``, ``parquet``, ...).
        names: every column of the file, in order.
        columns: the requested columns, each ``(R,)``: text (a list of ``str``, or pyarrow
            strings without nulls: a CSV's) or typed pyarrow values (a Parquet file's).
        rows: ``R``, the number of data rows.
        lines: ``(R,)`` the file line of each row (the header is line 1 of a CSV) where the
            reader counted them (Python's ``csv`` module); None for Parquet, whose rows are
            numbered from 1, and for a CSV that Arrow read (``locate`` finds its lines on
            demand).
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


Header = Callable[[Path, "str | None"], list[str]]
Reader = Callable[[Path, list[str], "str | None", dict[str, str], RowLimit], Table]


@dataclass(frozen=True)
class TableFormat:
    """One table format, as the registry (``flowbelief.data.formats``) lists it.

    Args:
        name: the ``--format`` / ``ImportConfig.format`` value.
        suffixes: the lower-case file extensions it is told by (``(".csv", ".tsv")``); a
            trailing ``.gz`` is looked through.
        header: ``header(path, delimiter) -> names``, every column of the file, in order
            (reading as little as it can).
        read: ``read(path, columns, delimiter, roles, limit) -> Table``, the named columns
            (all must exist: ``check_columns``), at most ``limit.rows`` rows (checked as they
            are read). ``delimiter`` is the ``--delimiter`` option (text formats only);
            ``roles`` is ``{column: option}``, named in the missing-column message.

    Both are called with a path that ``check_regular`` accepted, and raise
    ``TrajectoryImportError`` naming the file (and the line or row) for anything unreadable.
    """

    name: str
    suffixes: tuple[str, ...]
    header: Header = field(repr=False)
    read: Reader = field(repr=False)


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


def check_columns(path: Path, names: list[str], wanted: list[str], roles: dict[str, str]
                  ) -> None:
    """Refuse ``wanted`` columns missing from the file's ``names`` (the message lists the
    file's columns and the option that named each missing one) or named twice there."""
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
