"""The table formats: the one list that ``flowbelief import``, ``read_trajectories`` and
``predict --history`` read (``flowbelief.data.tables.read_table`` dispatches through it).

Each format is one module holding a ``TableFormat`` (its name, file suffixes, header and
reader: see ``flowbelief.data.formats.base``) and one line below; a format of your own is
added with ``register``, and is then a ``--format`` / ``ImportConfig.format`` value and
found by its suffixes.

Example:
    >>> from pathlib import Path
    >>> from flowbelief.data import formats
    >>> formats.names()
    ('csv', 'parquet')
    >>> formats.format_of(Path("tracks.tsv.gz")).name
    'csv'
"""

from __future__ import annotations

__all__ = ["TABLE", "TableFormat", "format_of", "get", "names", "register"]

from pathlib import Path

from flowbelief.data.formats.base import TableFormat, TrajectoryImportError
from flowbelief.data.formats.csv import CSV
from flowbelief.data.formats.parquet import PARQUET

TABLE: dict[str, TableFormat] = {fmt.name: fmt for fmt in (CSV, PARQUET)}


def names() -> tuple[str, ...]:
    """Every format's name, the built-in ones first."""
    return tuple(TABLE)


def get(name: str) -> TableFormat:
    """The format called ``name``.

    Raises:
        TrajectoryImportError: no such format (the known ones are named).
    """
    if name not in TABLE:
        raise TrajectoryImportError(f"unknown table format {name!r}; the formats are: "
                                    + ", ".join(names()))
    return TABLE[name]


def format_of(path: Path, format: str | None = None) -> TableFormat:  # noqa: A002
    """The format ``format`` names, or (``None``) the one whose suffixes hold the file's
    extension (a trailing ``.gz`` looked through).

    Raises:
        TrajectoryImportError: an unknown name, or an extension no format claims.
    """
    if format is not None:
        return get(format)
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    for fmt in TABLE.values():
        if suffixes and suffixes[-1] in fmt.suffixes:
            return fmt
    raise TrajectoryImportError(f"{path}: cannot tell the format from the extension; "
                                f"pass --format (one of {', '.join(names())})")


def register(fmt: TableFormat) -> TableFormat:
    """Add (or replace, by name) a format; returns it.

    Raises:
        ValueError: an empty name, a suffix that another format already claims, or one
            that is not a lower-case ``.ext``.
    """
    if not isinstance(fmt.name, str) or not fmt.name:
        raise ValueError(f"a format's name must be non-empty text, got {fmt.name!r}")
    for suffix in fmt.suffixes:
        if not suffix.startswith(".") or suffix != suffix.lower() or suffix == ".gz":
            raise ValueError(f"format {fmt.name!r}: suffix {suffix!r} must be a lower-case "
                             "'.ext' (not '.gz', which every format looks through)")
        owner = next((f.name for f in TABLE.values() if f.name != fmt.name
                      and suffix in f.suffixes), None)
        if owner is not None:
            raise ValueError(f"format {fmt.name!r}: suffix {suffix!r} is already format "
                             f"{owner!r}'s")
    TABLE[fmt.name] = fmt
    return fmt
