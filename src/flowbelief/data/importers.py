r"""Bring your own trajectories: CSV and Parquet tables in, a ``TrajectoryDataset`` out.

The table has one row per observation and columns for the trajectory id, the time, the
observation features and, optionally, the true state::

    id,time,x,y,true_x,true_y
    a,0.0,0.11,-0.02,0.10,0.00
    a,0.1,0.93,0.05,1.00,0.01
    b,0.0,...

``ImportConfig`` maps the columns (``id_col``, ``time_col``, ``obs_cols``, ``state_cols``).
The rows of a trajectory need not be contiguous, but their times must increase in file
order (``sort=True`` sorts them); any number of observation and state columns, regular or
irregular sampling and trajectories of different lengths are fine. Without state columns
the dataset has no states and its default target is the observations themselves (the
history task then forecasts the next observation); with them, the states.

Everything that cannot be used is refused with a ``TrajectoryImportError`` naming the file,
the line (CSV) or row (Parquet), the trajectory and the column: a missing file, an empty
file, unknown or doubly mapped columns, non-numeric, missing (empty, null, NaN) or infinite
values, and times that repeat or go backwards within a trajectory. Trajectories shorter
than ``min_length`` points are skipped, never silently: a ``TrajectoryImportWarning`` says
how many and which, and the dataset's metadata records them.

Several files (``read_trajectories([a, b, ...], config)``) make one dataset: they must have
the same columns; ids that repeat across files are told apart by their file (``FILE:ID``).

Times are numbers in any unit (seconds for the horizon options' wording); Parquet
timestamps, durations and dates, and ISO 8601 date-times in a CSV, become seconds (since
1970 for date-times). The models compute in float32, where clock times such as seconds
since 1970 lose their sub-second steps (float32 resolves 128 s there): when float32 would
round a trajectory's smallest step by more than 1%, every trajectory is started at 0
(``relative_time=True`` does that always) and a ``TrajectoryImportWarning`` says so. A
trajectory whose smallest step float32 rounds by half or more even then is refused.

Example:
    >>> import tempfile, pathlib
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "tracks.csv"
    >>> _ = path.write_text("id,t,x\na,0,0.0\na,1,1.1\na,2,1.9\nb,0,5.0\nb,2,4.0\n")
    >>> data = read_trajectories(path, ImportConfig(time_col="t", obs_cols=("x",)))
    >>> len(data), data.lengths.tolist(), data.default_target()
    (2, [3, 2], ('x',))
"""

from __future__ import annotations

__all__ = [
    "FORMATS",
    "ImportConfig",
    "Table",
    "TrajectoryImportError",
    "TrajectoryImportWarning",
    "columns_of",
    "describe",
    "read_history",
    "read_table",
    "read_trajectories",
]

import dataclasses
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowbelief.data.tables import (
    FORMATS,
    RowLimit,
    Table,
    TrajectoryImportError,
    column_labels,
    column_numbers,
    column_times,
    columns_of,
    import_limit,
    read_table,
)
from flowbelief.data.trajectories import DatasetError, TrajectoryDataset
from flowbelief.limits import MAX_STEPS
from flowbelief.schema import from_dict

LISTED = 20  # skipped trajectory ids named in a warning (all are kept in the metadata)
LOSSY = 0.01  # float32 rounding a trajectory's smallest step by more: relative times, or warn
UNRESOLVED = 0.5  # ... by this fraction of the step or more: refused


class TrajectoryImportWarning(UserWarning):
    """Something the import did that the user should know (skipped trajectories, precision)."""


@dataclass(frozen=True)
class ImportConfig:
    """How a table's columns map onto trajectories.

    Args:
        obs_cols: the observation columns (at least one), in this order.
        state_cols: the true-state columns, if known (none: forecast the observations).
        id_col: the trajectory id column (any values: text or numbers); ``None``: the whole
            table is one trajectory.
        time_col: the time column (numbers, increasing within each trajectory).
        format: ``csv`` or ``parquet``; ``None``: from the file's extension (``.csv``,
            ``.tsv``, ``.txt``, optionally ``.gz``; ``.parquet``, ``.pq``).
        delimiter: CSV field separator; ``None``: tab for ``.tsv``, else a comma.
        min_length: trajectories with fewer points are skipped (and reported).
        sort: sort each trajectory's rows by time instead of refusing unsorted ones.
        relative_time: subtract each trajectory's first time (every trajectory starts at 0).
    """

    obs_cols: tuple[str, ...] = ()
    state_cols: tuple[str, ...] = ()
    id_col: str | None = "id"
    time_col: str = "time"
    format: str | None = None
    delimiter: str | None = None
    min_length: int = 2
    sort: bool = False
    relative_time: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "obs_cols", tuple(self.obs_cols))
        object.__setattr__(self, "state_cols", tuple(self.state_cols))
        if not self.obs_cols:
            raise ValueError("name at least one observation column (obs_cols, --obs-cols)")
        roles = self.roles()
        for name, role in roles:
            if not isinstance(name, str) or not name:
                raise ValueError(f"{role}: column names must be non-empty text, got {name!r}")
        seen: dict[str, str] = {}
        for name, role in roles:
            if name in seen:
                where = "twice in " + role if seen[name] == role else \
                    f"as {seen[name]} and as {role}"
                raise ValueError(f"column {name!r} is mapped {where}; each column can play "
                                 "one part only")
            seen[name] = role
        if self.format is not None and self.format not in FORMATS:
            raise ValueError(f"format must be one of {FORMATS}, got {self.format!r}")
        if self.delimiter is not None and len(self.delimiter) != 1:
            raise ValueError(f"delimiter must be one character, got {self.delimiter!r}")
        if isinstance(self.min_length, bool) or not isinstance(self.min_length, int) or \
                self.min_length < 1:
            raise ValueError(f"min_length must be a positive integer, got {self.min_length!r}")

    def roles(self) -> list[tuple[str, str]]:
        """``[(column, role), ...]`` for every mapped column, roles named as the CLI options."""
        out = [] if self.id_col is None else [(self.id_col, "--id-col")]
        out.append((self.time_col, "--time-col"))
        out += [(c, "--obs-cols") for c in self.obs_cols]
        out += [(c, "--state-cols") for c in self.state_cols]
        return out

    def to_dict(self) -> dict:
        """Plain data (TOML- and JSON-ready) that ``from_dict`` reads back."""
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items() if v is not None}

    @classmethod
    def from_dict(cls, values: dict) -> ImportConfig:
        """The inverse of ``to_dict`` (checked)."""
        return from_dict(cls, values, "import options")


def read_history(path: str | Path, observation_names: list[str] | tuple[str, ...],
                 time_names: list[str] | tuple[str, ...] = ("time",),
                 format: str | None = None) -> tuple[np.ndarray, np.ndarray]:  # noqa: A002
    """One history from a table: ``times (T,)`` and ``observations (T, O)``.

    The table needs a time column (the first of ``time_names`` it has) and every
    observation column; other columns are ignored. Times must be numbers. A history has at
    most ``MAX_STEPS`` (100,000) rows, the longest trajectory: the rows are counted as they
    are read, and a longer table is refused before it is read whole.

    Raises:
        TrajectoryImportError: a missing or non-regular file, a missing column, an empty
            table, more than ``MAX_STEPS`` rows, or a value that is not a finite number
            (naming the line and column).
    """
    path = Path(path)
    names = columns_of(path, format)
    present = [n for n in time_names if n in names]
    wanted = [present[0] if present else time_names[0], *observation_names]
    missing = [c for c in wanted if c not in names]
    if missing:
        raise TrajectoryImportError(
            f"{path}: expected {len(wanted)} columns ({', '.join(wanted)}), in any order; "
            f"missing {missing}; the file has columns {names}")
    limit = RowLimit(MAX_STEPS, f"a history has at most {MAX_STEPS:,} points (rows), the "
                                "steps of the longest trajectory; keep its latest ones")
    table = read_table(path, wanted, format, limit=limit)
    times, _ = column_numbers(table, wanted[0], None)
    observations = np.stack([column_numbers(table, c, None)[0] for c in observation_names],
                            axis=1)
    return times, observations


def read_trajectories(path: str | Path | Sequence[str | Path], config: ImportConfig
                      ) -> TrajectoryDataset:
    """Read one or several CSV or Parquet tables of observations into a ``TrajectoryDataset``.

    Trajectories come in the order of their first row; each one's rows in file order (or
    sorted by time with ``config.sort``). The dataset's metadata records the source, the
    options, what was skipped and the sampling (see ``describe``); its
    ``trajectory_names`` are the ids.

    Several files (``path`` a list) must have the same columns (in any order) and the same
    kind of times; their trajectories follow one another in file order, and a trajectory
    never spans files. The ids are kept while no id occurs in two files; if one does, every
    id becomes ``FILE:ID`` (``FILE`` the file's name, or its path as given where two files
    share a name). Without an id column each file is one trajectory, named ``FILE``.

    Times that float32 cannot resolve (clock times: an ISO 8601 date-time or seconds since
    1970) are made relative automatically, each trajectory starting at 0, with a
    ``TrajectoryImportWarning`` saying so; a trajectory that even then spans too many of its
    steps for float32 (its smallest step would be rounded by half or more) is refused.

    Raises:
        TrajectoryImportError: see the module docstring; nothing is returned then.

    Warns:
        TrajectoryImportWarning: trajectories shorter than ``config.min_length`` were
            skipped; the times were made relative; or float32 rounds the steps (by 1% to
            50%).
    """
    paths = [Path(path)] if isinstance(path, str | os.PathLike) else [Path(p) for p in path]
    parts = _read_parts(paths, config)
    source = str(paths[0]) if len(paths) == 1 else \
        ", ".join(map(str, paths[:3])) + (f" and {len(paths) - 3} more" if len(paths) > 3
                                          else "")
    names, namespaced = _trajectory_names(parts, config)
    lengths = np.concatenate([p.lengths for p in parts])
    part_of = np.concatenate([np.full(len(p.lengths), k) for k, p in enumerate(parts)])
    rows = np.concatenate([p.rows for p in parts])  # each point's row in its file
    times = np.concatenate([p.times for p in parts])
    relative_times = np.concatenate([p.relative for p in parts])
    observations = np.concatenate([p.observations for p in parts])
    states = np.concatenate([p.states for p in parts])

    kept, point_kept, skipped = _long_enough(source, names, lengths, config.min_length)
    offsets = np.concatenate([[0], np.cumsum(lengths[kept])])
    times, relative_times = times[point_kept], relative_times[point_kept]
    observations, states = observations[point_kept], states[point_kept]
    first_rows = rows[point_kept][offsets[:-1]]
    clock = float(np.abs(times).max())  # the file's times carry rounding errors of this size
    times, relative = _representable(times, relative_times, offsets, config, parts[0].how,
                                     names[kept], [parts[k].table for k in part_of[kept]],
                                     first_rows)
    metadata = _metadata(parts, config, source, relative, len(names), skipped,
                         _sampling(times, offsets, clock), namespaced)
    try:
        return TrajectoryDataset(
            times=times, states=states, observations=observations,
            offsets=offsets, state_names=config.state_cols,
            observation_names=config.obs_cols, metadata=metadata,
            trajectory_names=[str(n) for n in names[kept]])
    except DatasetError as error:  # pragma: no cover - the checks above come first
        raise TrajectoryImportError(f"{source}: {error}") from None


def _read_parts(paths: list[Path], config: ImportConfig) -> list[_Part]:
    """Each file's trajectories (``_read_part``), the files checked alike: none given
    twice, the same columns, the same kind of times; at most ``MAX_ROWS`` rows in all."""
    if not paths:
        raise TrajectoryImportError("no file to import")
    seen: dict[Path, Path] = {}
    for p in paths:
        key = p.resolve()
        if key in seen:
            raise TrajectoryImportError(f"{p}: given twice (as {seen[key]} and as {p})")
        seen[key] = p
    if len(paths) > 1:
        _check_same_columns(paths, config)
    parts: list[_Part] = []
    for p in paths:  # at most MAX_ROWS rows in all
        parts.append(_read_part(p, config, sum(part.table.rows for part in parts)))
    for part in parts[1:]:
        if part.how != parts[0].how:
            raise TrajectoryImportError(
                f"{part.table.path}: column {config.time_col!r} holds {part.how}, but in "
                f"{parts[0].table.path} {parts[0].how}; every file's times must be alike")
    return parts


def _long_enough(source: str, names: np.ndarray, lengths: np.ndarray, min_length: int
                 ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The trajectories of at least ``min_length`` points: their indices ``(K,)``, whether
    each point ``(N,)`` is one of theirs, and the ids of the others, which a
    ``TrajectoryImportWarning`` names (to ``read_trajectories``' caller).

    Raises:
        TrajectoryImportError: no trajectory is long enough.
    """
    short = lengths < min_length
    point_kept = np.repeat(~short, lengths)
    if not point_kept.any():
        raise TrajectoryImportError(
            f"{source}: no trajectory has at least {min_length} points (min_length); "
            f"the longest has {int(lengths.max())}")
    kept = np.nonzero(~short)[0]
    skipped = [str(n) for n in names[short]]
    if skipped:
        listed = ", ".join(repr(n) for n in skipped[:LISTED])
        more = f" and {len(skipped) - LISTED} more" if len(skipped) > LISTED else ""
        warnings.warn(f"{source}: skipped {len(skipped)} of {len(names)} trajectories with "
                      f"fewer than {min_length} points (min_length): {listed}{more}",
                      TrajectoryImportWarning, stacklevel=3)
    return kept, point_kept, skipped


def _metadata(parts: list[_Part], config: ImportConfig, source: str, relative: str,
              read: int, skipped: list[str], sampling: dict, namespaced: bool) -> dict:
    """An imported dataset's metadata: its source and options, what was read and skipped
    (``read`` trajectories in all), whether its times were made relative, its sampling."""
    metadata = {
        "layout": "imported",
        "source": source,
        "format": "+".join(dict.fromkeys(p.table.format for p in parts)),
        "import": config.to_dict(),
        "time_name": config.time_col,
        "time_values": parts[0].how,
        "relative_time": relative,
        "rows": int(sum(p.table.rows for p in parts)),
        "trajectories_read": int(read),
        "skipped_short": {"count": len(skipped), "min_length": config.min_length,
                          "ids": skipped},
        "sampling": sampling,
        "default_target": list(config.state_cols or config.obs_cols),
    }
    if len(parts) > 1:
        metadata["files"] = [{"source": str(p.table.path), "rows": int(p.table.rows),
                              "trajectories": len(p.lengths)} for p in parts]
        metadata["ids"] = ("FILE:ID (ids repeat across files)" if namespaced else
                           "FILE (no id column)" if config.id_col is None else
                           "as in the files")
    return metadata


@dataclass
class _Part:
    """One file's trajectories, point by point in dataset order (trajectory by trajectory)."""

    table: Table
    names: np.ndarray  # (M,) ids, in the order of their first row
    lengths: np.ndarray  # (M,)
    rows: np.ndarray  # (N,) each point's data row in the file
    times: np.ndarray
    relative: np.ndarray  # the times from each trajectory's first
    observations: np.ndarray
    states: np.ndarray
    how: str  # how the times were read


def _read_part(path: Path, config: ImportConfig, rows_before: int) -> _Part:
    """Read and check one file (after ``rows_before`` rows of other files): values, ids,
    and time order within each trajectory."""
    roles = dict(config.roles())
    limit = import_limit(rows_before)
    table = read_table(path, [c for c, _ in config.roles()], config.format, config.delimiter,
                       roles, limit)
    labels = (column_labels(table, config.id_col) if config.id_col is not None
              else np.full(table.rows, "1", dtype=object))
    named = labels if config.id_col is not None else None  # for messages
    times, time_how, ticks = column_times(table, config.time_col, named)
    observations = np.stack([column_numbers(table, c, named)[0] for c in config.obs_cols],
                            axis=1)
    states = (np.stack([column_numbers(table, c, named)[0] for c in config.state_cols], axis=1)
              if config.state_cols else np.zeros((table.rows, 0)))

    names, first, group = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.empty(len(names), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(names))  # order of first row
    group = rank[group.reshape(-1)]
    names = names[np.argsort(first, kind="stable")]
    rows = np.arange(table.rows)
    order = np.lexsort((rows, times, group) if config.sort else (rows, group))
    _check_times(table, config, labels, times, group, order)
    lengths = np.bincount(group, minlength=len(names))
    starts = np.repeat(np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    if ticks is None:
        relative = times[order] - times[order][starts]
    else:  # exact differences: float64 seconds since 1970 keep only about 0.2 microseconds
        ticks_in_order = ticks[0][order]
        relative = (ticks_in_order - ticks_in_order[starts]) / ticks[1]
    return _Part(table, names, lengths, order, times[order], relative, observations[order],
                 states[order], time_how)


def _check_same_columns(paths: list[Path], config: ImportConfig) -> None:
    """Refuse a file whose columns are not the first file's (the order may differ)."""
    first = columns_of(paths[0], config.format, config.delimiter)
    for path in paths[1:]:
        names = columns_of(path, config.format, config.delimiter)
        if sorted(names) == sorted(first):
            continue
        missing = [n for n in dict.fromkeys(first) if names.count(n) < first.count(n)]
        extra = [n for n in dict.fromkeys(names) if first.count(n) < names.count(n)]
        what = "; ".join(part for part in (
            f"it lacks {', '.join(map(repr, missing))}" if missing else "",
            f"it has {', '.join(map(repr, extra))} besides" if extra else "") if part)
        raise TrajectoryImportError(
            f"{path}: its columns differ from {paths[0]}'s ({what}); the files of one import "
            "must have the same columns")


def _trajectory_names(parts: list[_Part], config: ImportConfig) -> tuple[np.ndarray, bool]:
    """Every trajectory's name, and whether the ids were prefixed with their file."""
    if len(parts) == 1:
        return parts[0].names, False
    files = [p.table.path.name for p in parts]
    if len(set(files)) < len(files):
        files = [str(p.table.path) for p in parts]
    if config.id_col is None:
        return np.asarray(files, dtype=object), False
    ids = np.concatenate([p.names for p in parts])
    if len(np.unique(ids)) == len(ids):
        return ids, False
    return np.asarray([f"{file}:{name}" for file, p in zip(files, parts, strict=True)
                       for name in p.names], dtype=object), True


def _resolution(times: np.ndarray, offsets: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per trajectory: float32's rounding of its smallest step (as a fraction of that step,
    0 without steps), its largest absolute time, float32's spacing there, its smallest
    step."""
    starts = offsets[:-1]
    largest = np.maximum.reduceat(np.abs(times), starts)
    steps = np.empty_like(times)
    steps[:-1] = np.diff(times)
    steps[offsets[1:] - 1] = np.inf  # no step from a trajectory's last point
    smallest = np.minimum.reduceat(steps, starts)
    spacing = np.spacing(largest.astype(np.float32)).astype(np.float64)
    return spacing / smallest, largest, spacing, smallest


def _representable(times: np.ndarray, relative_times: np.ndarray, offsets: np.ndarray,
                   config: ImportConfig, how: str, names: np.ndarray, tables: list[Table],
                   first_rows: np.ndarray) -> tuple[np.ndarray, str]:
    """The times the dataset keeps, and whether they are relative (``no``, ``requested`` or
    ``automatic``): relative when asked, or when float32 would round the absolute times'
    steps by more than 1% and relative times are better; refused where float32 rounds a
    trajectory's smallest step by half or more even so."""
    relative = "requested" if config.relative_time else "no"
    rounding, largest, spacing, smallest = _resolution(times, offsets)
    worst = int(np.argmax(rounding))
    note = None
    if relative == "no" and rounding[worst] > LOSSY:
        rel_rounding = _resolution(relative_times, offsets)[0]
        if rel_rounding.max() < rounding[worst]:
            relative = "automatic"
            what = "" if how == "numbers" else f" ({how})"
            note = (f"{tables[worst].path}: times reach {largest[worst]:.6g}{what}, where "
                    f"float32 (the models' precision) resolves only steps of "
                    f"{spacing[worst]:.3g}, coarser than the smallest step "
                    f"{smallest[worst]:.3g}: imported with relative times instead (each "
                    "trajectory starts at 0, as relative_time, --relative-time, does)")
    if relative != "no":
        times = relative_times
        rounding, largest, spacing, smallest = _resolution(times, offsets)
        worst = int(np.argmax(rounding))
    trajectory = "its one trajectory" if config.id_col is None and len(tables) == 1 \
        else f"trajectory {names[worst]!r}"
    if rounding[worst] >= UNRESOLVED:
        since = " from its first time" if relative != "no" else ""
        raise TrajectoryImportError(
            f"{tables[worst].where(int(first_rows[worst]))}: {trajectory} reaches time "
            f"{largest[worst]:.6g}{since}, where float32 (the models' precision) resolves "
            f"only steps of {spacing[worst]:.3g}, too coarse for its smallest step "
            f"{smallest[worst]:.3g}: its times cannot be represented; split it into "
            "shorter trajectories")
    if note is not None:
        warnings.warn(note, TrajectoryImportWarning, stacklevel=3)
    if rounding[worst] > LOSSY:
        warnings.warn(
            f"{tables[worst].path}: times reach {largest[worst]:.6g} in {trajectory}, where "
            f"float32 (the models' precision) only resolves steps of {spacing[worst]:.3g}, "
            f"coarser than its smallest step {smallest[worst]:.3g}", TrajectoryImportWarning,
            stacklevel=3)
    return times, relative


def _check_times(table: Table, config: ImportConfig, labels: np.ndarray, times: np.ndarray,
                 group: np.ndarray, order: np.ndarray) -> None:
    """Refuse repeated times within a trajectory, and (unless sorting) times going back."""
    same = group[order][1:] == group[order][:-1]
    step = np.diff(times[order])
    for bad, problem in ((same & (step < 0), "back"), (same & (step == 0), "repeat")):
        if not bad.any():
            continue
        k = int(np.nonzero(bad)[0][0])
        a, b = int(order[k]), int(order[k + 1])
        first, second = table.where(a), table.where(b).split(", ")[-1]
        trajectory = "" if config.id_col is None else f" (trajectory {labels[b]!r})"
        column = f"column {config.time_col!r}"
        if problem == "back":
            raise TrajectoryImportError(
                f"{table.where(b)}{trajectory}, {column}: time goes backwards "
                f"({times[b]:.9g} after {times[a]:.9g} at {first.split(', ')[-1]}); rows of "
                "a trajectory must be in time order (or import with sort, --sort)")
        raise TrajectoryImportError(
            f"{first}{trajectory}, {column}: time {times[a]:.9g} appears twice (again at "
            f"{second}); a trajectory has one observation per time")


def _sampling(times: np.ndarray, offsets: np.ndarray, clock: float) -> dict:
    """Regular or irregular: the smallest, median and largest step within trajectories
    (regular: all equal to 1e-6 relative, or to the rounding of times as large as
    ``clock``)."""
    steps = np.diff(times)
    inside = np.ones(steps.shape[0], dtype=bool)
    inside[offsets[1:-1] - 1] = False
    steps = steps[inside]
    if not steps.size:
        return {"regular": True, "min_step": 0.0, "median_step": 0.0, "max_step": 0.0}
    low, mid, high = (float(v) for v in np.quantile(steps, [0.0, 0.5, 1.0]))
    slack = max(1e-6 * high, 16 * np.finfo(np.float64).eps * clock)
    return {"regular": bool(high - low <= slack), "min_step": low,
            "median_step": mid, "max_step": high}


def describe(dataset: TrajectoryDataset) -> list[str]:
    """Lines summarizing an imported dataset: read, kept, skipped and why, dims, sampling."""
    meta = dataset.metadata
    lines = []
    if "rows" in meta:
        files = f" from {len(meta['files'])} files" if "files" in meta else ""
        lines.append(f"read {meta['rows']} rows, {meta['trajectories_read']} trajectories"
                     f"{files} ({meta['format']})")
        if meta.get("ids", "as in the files") != "as in the files":
            lines.append(f"trajectory names: {meta['ids']}")
    lengths = dataset.lengths
    lines.append(f"kept {len(dataset)} trajectories, {dataset.num_points} points "
                 f"(per trajectory: min {lengths.min()}, mean {lengths.mean():.1f}, "
                 f"max {lengths.max()})")
    skipped = meta.get("skipped_short", {})
    if skipped.get("count"):
        ids = skipped["ids"]
        listed = ", ".join(repr(n) for n in ids[:LISTED])
        more = f" and {len(ids) - LISTED} more" if len(ids) > LISTED else ""
        lines.append(f"skipped {skipped['count']} trajectories with fewer than "
                     f"{skipped['min_length']} points: {listed}{more}")
    obs = list(dataset.observation_names)
    lines.append(f"observations: {len(obs)}-D {obs}")
    states = list(dataset.state_names)
    lines.append(f"states: {len(states)}-D {states}" if states else
                 "states: none (the default target is the next observation)")
    sampling = meta.get("sampling")
    if sampling and sampling.get("max_step"):
        if sampling["regular"]:
            lines.append(f"sampling: regular, every {sampling['median_step']:.6g}")
        else:
            lines.append(f"sampling: irregular, steps {sampling['min_step']:.6g} to "
                         f"{sampling['max_step']:.6g} (median {sampling['median_step']:.6g})")
    if meta.get("time_values", "numbers") != "numbers":
        relative = meta.get("relative_time", "no") != "no"
        lines.append(f"times: read as {meta['time_values']}"
                     + (", then each trajectory started at 0" if relative else ""))
    return lines
