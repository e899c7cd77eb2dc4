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

Times are numbers in any unit (seconds for the horizon options' wording); Parquet
timestamps, durations and dates, and ISO 8601 date-times in a CSV, become seconds (since
1970 for date-times). The models compute in float32: clock times such as seconds since
1970 lose their sub-second steps there, which the import warns about
(``relative_time=True`` starts each trajectory at 0).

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
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowbelief.data.tables import (
    FORMATS,
    Table,
    TrajectoryImportError,
    column_labels,
    column_numbers,
    columns_of,
    read_table,
)
from flowbelief.data.trajectories import DatasetError, TrajectoryDataset
from flowbelief.schema import from_dict

LISTED = 20  # skipped trajectory ids named in a warning (all are kept in the metadata)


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
    observation column; other columns are ignored. Times must be numbers.

    Raises:
        TrajectoryImportError: a missing file or column, an empty table, or a value that is
            not a finite number (naming the line and column).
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
    table = read_table(path, wanted, format)
    times, _ = column_numbers(table, wanted[0], None)
    observations = np.stack([column_numbers(table, c, None)[0] for c in observation_names],
                            axis=1)
    return times, observations


def read_trajectories(path: str | Path, config: ImportConfig) -> TrajectoryDataset:
    """Read a CSV or Parquet table of observations into a ``TrajectoryDataset``.

    Trajectories come in the order of their first row; each one's rows in file order (or
    sorted by time with ``config.sort``). The dataset's metadata records the source, the
    options, what was skipped and the sampling (see ``describe``); its
    ``trajectory_names`` are the ids.

    Raises:
        TrajectoryImportError: see the module docstring; nothing is returned then.

    Warns:
        TrajectoryImportWarning: trajectories shorter than ``config.min_length`` were
            skipped; or the times are too coarse for float32.
    """
    path = Path(path)
    roles = dict(config.roles())
    table = read_table(path, [c for c, _ in config.roles()], config.format, config.delimiter,
                       roles)
    labels = (column_labels(table, config.id_col) if config.id_col is not None
              else np.full(table.rows, "1", dtype=object))
    named = labels if config.id_col is not None else None  # for messages
    times, time_how = column_numbers(table, config.time_col, named, is_time=True)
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
    short = lengths < config.min_length
    keep_rows = order[~short[group[order]]]
    if not keep_rows.size:
        raise TrajectoryImportError(
            f"{path}: no trajectory has at least {config.min_length} points (min_length); "
            f"the longest has {int(lengths.max())}")
    kept = np.nonzero(~short)[0]
    skipped = [str(n) for n in names[short]]
    if skipped:
        listed = ", ".join(repr(n) for n in skipped[:LISTED])
        more = f" and {len(skipped) - LISTED} more" if len(skipped) > LISTED else ""
        warnings.warn(f"{path}: skipped {len(skipped)} of {len(names)} trajectories with "
                      f"fewer than {config.min_length} points (min_length): {listed}{more}",
                      TrajectoryImportWarning, stacklevel=2)
    offsets = np.concatenate([[0], np.cumsum(lengths[kept])])
    times = times[keep_rows]
    clock = float(np.abs(times).max())  # the file's times carry rounding errors of this size
    if config.relative_time:
        times = times - np.repeat(times[offsets[:-1]], lengths[kept])
    sampling = _sampling(times, offsets, clock)
    precision = float(np.spacing(np.float32(np.abs(times).max())))
    if sampling["min_step"] > 0 and precision > 0.01 * sampling["min_step"]:
        warnings.warn(
            f"{path}: times reach {np.abs(times).max():.6g}, where float32 (the models' "
            f"precision) only resolves steps of {precision:.3g}, coarser than the smallest "
            f"step {sampling['min_step']:.3g}"
            + ("" if config.relative_time else "; import with relative_time (--relative-time) "
               "to start every trajectory at 0"), TrajectoryImportWarning, stacklevel=2)
    metadata = {
        "layout": "imported",
        "source": str(path),
        "format": table.format,
        "import": config.to_dict(),
        "time_name": config.time_col,
        "time_values": time_how,
        "rows": int(table.rows),
        "trajectories_read": int(len(names)),
        "skipped_short": {"count": len(skipped), "min_length": config.min_length,
                          "ids": skipped},
        "sampling": sampling,
        "default_target": list(config.state_cols or config.obs_cols),
    }
    try:
        return TrajectoryDataset(
            times=times, states=states[keep_rows], observations=observations[keep_rows],
            offsets=offsets, state_names=config.state_cols,
            observation_names=config.obs_cols, metadata=metadata,
            trajectory_names=[str(n) for n in names[kept]])
    except DatasetError as error:  # pragma: no cover - the checks above come first
        raise TrajectoryImportError(f"{path}: {error}") from None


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
        lines.append(f"read {meta['rows']} rows, {meta['trajectories_read']} trajectories "
                     f"({meta['format']})")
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
        lines.append(f"times: read as {meta['time_values']}")
    return lines
