"""Ragged trajectory datasets: an in-memory container, HDF5 files, splits by trajectory.

A dataset holds ``N`` kept points of ``M`` trajectories, concatenated trajectory by
trajectory, time increasing within each. Trajectory ``m`` occupies rows
``offsets[m]:offsets[m + 1]``.

The HDF5 layout written by ``save`` (format ``flowbelief-trajectories``, version 1)::

    /times         (N,)      float64
    /states        (N, S)    float64   true states (may have S = 0 for recorded data)
    /observations  (N, O)    float64   noisy observations
    /offsets       (M + 1,)  int64
    attrs: format, format_version, state_names, observation_names, metadata (JSON),
           sha256 of every array (detects corrupted files)

``TrajectoryWriter`` writes the same layout block by block (memory bounded by one block) and
``TrajectoryFile`` reads any range of trajectories without loading the rest: together they
handle files larger than memory.

The published layout (``position`` (2, N), ``time`` (N,); a trajectory starts wherever
time does not increase) is read by ``load_published`` and written by ``save_published``.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

__all__ = [
    "DatasetError",
    "Trajectory",
    "TrajectoryDataset",
    "TrajectoryFile",
    "TrajectoryWriter",
    "atomic_path",
    "concatenate",
    "load",
    "load_published",
    "save",
    "save_published",
]

FORMAT = "flowbelief-trajectories"
FORMAT_VERSION = 1
ARRAYS = ("times", "states", "observations", "offsets")


class DatasetError(ValueError):
    """A dataset file or array that cannot be used, with the reason."""


@dataclass(frozen=True)
class Trajectory:
    """One trajectory: times ``(L,)``, states ``(L, S)``, observations ``(L, O)``."""

    times: np.ndarray
    states: np.ndarray
    observations: np.ndarray


@dataclass
class TrajectoryDataset:
    """Ragged trajectories stored as flat arrays with offsets.

    Args:
        times: ``(N,)`` time of each kept point, increasing within a trajectory.
        states: ``(N, S)`` true state at each kept point (``S = 0`` when unknown).
        observations: ``(N, O)`` noisy observation at each kept point.
        offsets: ``(M + 1,)`` start row of each trajectory, ``offsets[0] = 0``,
            ``offsets[-1] = N``, non-decreasing.
        state_names, observation_names: column names.
        metadata: how the data was made (stored in files as JSON).
    """

    times: np.ndarray
    states: np.ndarray
    observations: np.ndarray
    offsets: np.ndarray
    state_names: Sequence[str] = ()
    observation_names: Sequence[str] = ()
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, dtype=np.float64)
        self.states = np.asarray(self.states, dtype=np.float64)
        self.observations = np.asarray(self.observations, dtype=np.float64)
        self.offsets = np.asarray(self.offsets, dtype=np.int64)
        self.state_names = tuple(self.state_names)
        self.observation_names = tuple(self.observation_names)
        self.validate()

    def validate(self) -> None:
        """Check shapes, finiteness and ordering; raise ``DatasetError`` naming the problem."""
        n = self.times.shape[0] if self.times.ndim == 1 else -1
        if self.times.ndim != 1:
            raise DatasetError(f"times must have shape (N,), got {self.times.shape}")
        if self.states.ndim != 2 or self.states.shape[0] != n:
            raise DatasetError(f"states must have shape ({n}, S), got {self.states.shape}")
        if self.observations.ndim != 2 or self.observations.shape[0] != n:
            raise DatasetError(
                f"observations must have shape ({n}, O), got {self.observations.shape}"
            )
        if self.observations.shape[1] < 1:
            raise DatasetError("observations need at least one column")
        o = self.offsets
        if o.ndim != 1 or o.shape[0] < 1 or o[0] != 0 or o[-1] != n or np.any(np.diff(o) < 0):
            raise DatasetError(
                f"offsets must start at 0, end at N = {n} and never decrease; got shape "
                f"{o.shape}" + (f", first {o[0]}, last {o[-1]}" if o.size else "")
            )
        for name in ("times", "states", "observations"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise DatasetError(f"{name} contains NaN or infinite values")
        if len(self.state_names) not in (0, self.states.shape[1]):
            raise DatasetError(
                f"{len(self.state_names)} state names for {self.states.shape[1]} state columns"
            )
        if len(self.observation_names) not in (0, self.observations.shape[1]):
            raise DatasetError(
                f"{len(self.observation_names)} observation names for "
                f"{self.observations.shape[1]} observation columns"
            )
        step = np.diff(self.times)
        starts = np.zeros(n, dtype=bool)
        starts[o[:-1][o[:-1] < n]] = True
        if n > 1 and np.any(step[~starts[1:]] <= 0):
            bad = int(np.nonzero((step <= 0) & ~starts[1:])[0][0]) + 1
            traj = int(np.searchsorted(o, bad, side="right") - 1)
            raise DatasetError(
                f"times must increase strictly within a trajectory; trajectory {traj} "
                f"repeats or reverses time at row {bad} (t = {self.times[bad]})"
            )

    # --- sizes and access ---------------------------------------------------------------
    def __len__(self) -> int:
        return self.offsets.shape[0] - 1

    @property
    def num_points(self) -> int:
        return int(self.times.shape[0])

    @property
    def lengths(self) -> np.ndarray:
        """``(M,)`` number of kept points per trajectory."""
        return np.diff(self.offsets)

    @property
    def trajectory_ids(self) -> np.ndarray:
        """``(N,)`` the trajectory index of every point."""
        return np.repeat(np.arange(len(self)), self.lengths)

    def __getitem__(self, m: int) -> Trajectory:
        if not -len(self) <= m < len(self):
            raise IndexError(f"trajectory {m} out of range for {len(self)} trajectories")
        m = m % len(self)
        a, b = self.offsets[m], self.offsets[m + 1]
        return Trajectory(self.times[a:b], self.states[a:b], self.observations[a:b])

    def __iter__(self) -> Iterator[Trajectory]:
        for m in range(len(self)):
            yield self[m]

    def positions(self) -> np.ndarray:
        """``(N, 2)`` true positions (the ``x``, ``y`` state columns)."""
        return self.states[:, self.state_index("x", "y")]

    def state_index(self, *names: str) -> list[int]:
        missing = [n for n in names if n not in self.state_names]
        if missing:
            raise DatasetError(
                f"state columns {missing} not in this dataset (has {list(self.state_names)})"
            )
        return [self.state_names.index(n) for n in names]

    def subset(self, trajectories: np.ndarray | Sequence[int]) -> TrajectoryDataset:
        """The dataset restricted to the given trajectory indices (in the given order)."""
        idx = np.asarray(trajectories, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"trajectory indices out of range for {len(self)} trajectories")
        lengths = self.lengths[idx]
        starts = self.offsets[idx]
        rows = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
        rows = rows + np.arange(lengths.sum())
        return TrajectoryDataset(
            times=self.times[rows],
            states=self.states[rows],
            observations=self.observations[rows],
            offsets=np.concatenate([[0], np.cumsum(lengths)]),
            state_names=self.state_names,
            observation_names=self.observation_names,
            metadata=dict(self.metadata),
        )

    def split(
        self, fractions: Sequence[float] = (0.8, 0.1, 0.1), seed: int = 0
    ) -> tuple[TrajectoryDataset, ...]:
        """Split by trajectory (never by point) into parts of the given fractions, seeded."""
        fractions = np.asarray(fractions, dtype=float)
        if np.any(fractions < 0) or not np.isclose(fractions.sum(), 1.0):
            raise ValueError(f"split fractions must be non-negative and sum to 1, got {fractions}")
        order = np.random.default_rng(seed).permutation(len(self))
        cuts = np.round(np.cumsum(fractions)[:-1] * len(self)).astype(int)
        return tuple(self.subset(np.sort(part)) for part in np.split(order, cuts))

    def summary(self) -> str:
        lengths = self.lengths
        return (
            f"{len(self)} trajectories, {self.num_points} points "
            f"(per trajectory: mean {lengths.mean():.1f}, min {lengths.min()}, "
            f"max {lengths.max()}), states {list(self.state_names)}, "
            f"observations {list(self.observation_names)}"
        )


def concatenate(parts: Sequence[TrajectoryDataset], metadata: dict | None = None
                ) -> TrajectoryDataset:
    """The trajectories of ``parts`` one after the other (same columns in every part).

    Args:
        metadata: the result's metadata (default: the first part's).
    """
    if not parts:
        raise DatasetError("nothing to concatenate")
    first = parts[0]
    for part in parts[1:]:
        if (part.state_names, part.observation_names) != (first.state_names,
                                                          first.observation_names):
            raise DatasetError("datasets with different columns cannot be concatenated")
    shifts = np.cumsum([0] + [p.num_points for p in parts[:-1]])
    offsets = np.concatenate([[0]] + [p.offsets[1:] + s for p, s in zip(parts, shifts,
                                                                       strict=True)])
    return TrajectoryDataset(
        times=np.concatenate([p.times for p in parts]),
        states=np.concatenate([p.states for p in parts]),
        observations=np.concatenate([p.observations for p in parts]),
        offsets=offsets.astype(np.int64), state_names=first.state_names,
        observation_names=first.observation_names,
        metadata=dict(first.metadata if metadata is None else metadata))


# --- files ----------------------------------------------------------------------------------
class atomic_path:  # noqa: N801 - used like a function: ``with atomic_path(p) as tmp``
    """Context manager giving a temporary path beside ``path``; renamed onto it on success.

    On an exception the temporary file is removed and ``path`` is left untouched.
    """

    def __init__(self, path: str | os.PathLike, suffix: str = "") -> None:
        self.path = Path(path)
        self.suffix = suffix or self.path.suffix

    def __enter__(self) -> Path:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            prefix=f".{self.path.name}.", suffix=".tmp" + self.suffix, dir=self.path.parent
        )
        os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file normal permissions
        self.tmp = Path(tmp)
        return self.tmp

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            with open(self.tmp, "rb+") as handle:
                os.fsync(handle.fileno())
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)


def _digest(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()


def save(dataset: TrajectoryDataset, path: str | os.PathLike) -> Path:
    """Write ``dataset`` to an HDF5 file atomically (chunked, gzip-compressed, checksummed)."""
    path = Path(path)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["state_names"] = json.dumps(list(dataset.state_names))
        f.attrs["observation_names"] = json.dumps(list(dataset.observation_names))
        f.attrs["metadata"] = json.dumps(dataset.metadata)
        for name in ARRAYS:
            array = getattr(dataset, name)
            options = {}
            if array.size >= 1024:
                options = {"chunks": True, "compression": "gzip", "compression_opts": 1,
                           "shuffle": True}
            f.create_dataset(name, data=array, **options)
            f.attrs[f"sha256_{name}"] = _digest(array)
    return path


CHUNK_ROWS = 16_384  # HDF5 chunk length (rows) of the appendable arrays


class TrajectoryWriter:
    """Write a dataset block by block into one HDF5 file, atomically.

    The arrays are resizable, chunked and compressed; each ``append`` adds trajectories at
    the end (offsets are shifted), checksums are updated incrementally, and the file
    appears under ``path`` only when ``close`` (or leaving the ``with`` block without an
    exception) finishes it. The result reads back with ``load`` exactly as if the
    concatenated dataset had been written by ``save``.

    Example::

        with TrajectoryWriter("big.h5", metadata={...}) as writer:
            for block in blocks:
                writer.append(block)
    """

    def __init__(self, path: str | os.PathLike, metadata: dict | None = None) -> None:
        self.path = Path(path)
        self.metadata = dict(metadata or {})
        self._atomic = atomic_path(self.path)
        self._tmp = self._atomic.__enter__()
        self._file = h5py.File(self._tmp, "w")
        self._hashes = {name: hashlib.sha256() for name in ARRAYS}
        self._names: tuple[tuple[str, ...], tuple[str, ...]] | None = None
        self.trajectories = 0
        self.points = 0
        self._open = True

    def append(self, dataset: TrajectoryDataset) -> None:
        """Add the trajectories of ``dataset`` (same columns as the previous blocks)."""
        if not self._open:
            raise DatasetError(f"{self.path}: the writer is closed")
        names = (tuple(dataset.state_names), tuple(dataset.observation_names))
        if self._names is None:
            self._names = names
            widths = {"times": (), "states": (dataset.states.shape[1],),
                      "observations": (dataset.observations.shape[1],), "offsets": ()}
            for name in ARRAYS:
                dtype = np.int64 if name == "offsets" else np.float64
                self._file.create_dataset(
                    name, shape=(0, *widths[name]), maxshape=(None, *widths[name]),
                    dtype=dtype, chunks=(CHUNK_ROWS, *widths[name]), compression="gzip",
                    compression_opts=1, shuffle=True)
            self._extend("offsets", np.zeros(1, np.int64))
        elif names != self._names:
            raise DatasetError(f"{self.path}: block columns {names} differ from the first "
                               f"block's {self._names}")
        self._extend("times", dataset.times)
        self._extend("states", dataset.states)
        self._extend("observations", dataset.observations)
        self._extend("offsets", dataset.offsets[1:] + self.points)
        self.trajectories += len(dataset)
        self.points += dataset.num_points

    def _extend(self, name: str, values: np.ndarray) -> None:
        values = np.ascontiguousarray(values)
        target = self._file[name]
        n = target.shape[0]
        target.resize(n + values.shape[0], axis=0)
        target[n:] = values
        self._hashes[name].update(values.tobytes())

    def close(self) -> Path:
        """Write the attributes and move the finished file onto ``path``."""
        if not self._open:
            return self.path
        if self._names is None:
            self.abort()
            raise DatasetError(f"{self.path}: nothing was written (no block appended)")
        f = self._file
        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["state_names"] = json.dumps(list(self._names[0]))
        f.attrs["observation_names"] = json.dumps(list(self._names[1]))
        f.attrs["metadata"] = json.dumps(self.metadata)
        for name in ARRAYS:
            f.attrs[f"sha256_{name}"] = self._hashes[name].hexdigest()
        f.close()
        self._open = False
        self._atomic.__exit__(None, None, None)
        return self.path

    def abort(self) -> None:
        """Drop the temporary file; ``path`` is left untouched."""
        if self._open:
            self._file.close()
            self._open = False
            self._atomic.__exit__(DatasetError, None, None)

    def __enter__(self) -> TrajectoryWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class TrajectoryFile:
    """A flowbelief HDF5 file opened for reading ranges of trajectories (not all of it).

    ``read(start, stop)`` returns trajectories ``start..stop-1`` as a ``TrajectoryDataset``
    reading only their rows; checksums cover whole arrays and are not verified here (use
    ``load`` for that).

    Attributes:
        path, state_names, observation_names, metadata; ``len(file)`` trajectories,
        ``num_points`` rows.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._file = _open(self.path)
        f = self._file
        if f.attrs.get("format") != FORMAT or any(name not in f for name in ARRAYS):
            self._file.close()
            raise DatasetError(f"{self.path}: streaming reads flowbelief trajectory files "
                               f"only (datasets {list(ARRAYS)}); convert other layouts with "
                               "load + save")
        self.state_names = tuple(json.loads(f.attrs.get("state_names", "[]")))
        self.observation_names = tuple(json.loads(f.attrs.get("observation_names", "[]")))
        self.metadata = json.loads(f.attrs.get("metadata", "{}"))
        self._trajectories = int(f["offsets"].shape[0]) - 1
        self.num_points = int(f["times"].shape[0])

    def __len__(self) -> int:
        return self._trajectories

    def read(self, start: int, stop: int) -> TrajectoryDataset:
        """Trajectories ``start <= m < stop`` (clipped to the file)."""
        start, stop = max(0, int(start)), min(len(self), int(stop))
        if stop <= start:
            raise IndexError(f"empty trajectory range [{start}, {stop}) of {len(self)}")
        f = self._file
        offsets = f["offsets"][start:stop + 1]
        a, b = int(offsets[0]), int(offsets[-1])
        try:
            return TrajectoryDataset(
                times=f["times"][a:b], states=f["states"][a:b],
                observations=f["observations"][a:b], offsets=offsets - a,
                state_names=self.state_names, observation_names=self.observation_names,
                metadata=dict(self.metadata))
        except DatasetError as error:
            raise DatasetError(f"{self.path}, trajectories [{start}, {stop}): {error}") from None

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> TrajectoryFile:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        self.close()


def _open(path: Path) -> h5py.File:
    if not path.exists():
        raise DatasetError(f"{path}: no such file")
    try:
        return h5py.File(path, "r")
    except OSError as error:
        raise DatasetError(f"{path}: not a readable HDF5 file ({error})") from None


def load(path: str | os.PathLike) -> TrajectoryDataset:
    """Read a dataset written by ``save`` (or a file in the published layout).

    Raises:
        DatasetError: the file is missing, truncated, corrupt or of another layout; the
            message names the file and the problem.
    """
    path = Path(path)
    with _open(path) as f:
        if "position" in f and "time" in f and "times" not in f:
            pass  # published layout, read below outside the handle
        else:
            return _read_own(path, f)
    return load_published(path)


def _read_own(path: Path, f: h5py.File) -> TrajectoryDataset:
    if f.attrs.get("format") != FORMAT:
        raise DatasetError(
            f"{path}: not a flowbelief trajectory file (expected datasets {list(ARRAYS)} "
            f"or the published 'position'/'time' layout; found {sorted(f.keys())})"
        )
    version = int(f.attrs.get("format_version", -1))
    if version != FORMAT_VERSION:
        raise DatasetError(f"{path}: format version {version}, this flowbelief reads "
                           f"{FORMAT_VERSION}")
    arrays = {}
    for name in ARRAYS:
        if name not in f:
            raise DatasetError(f"{path}: dataset '{name}' is missing")
        try:
            arrays[name] = f[name][()]
        except (OSError, RuntimeError) as error:
            raise DatasetError(f"{path}: dataset '{name}' cannot be read ({error})") from None
        expected = f.attrs.get(f"sha256_{name}")
        if expected is not None and _digest(arrays[name]) != expected:
            raise DatasetError(f"{path}: dataset '{name}' is corrupted (checksum mismatch)")
    try:
        return TrajectoryDataset(
            **arrays,
            state_names=json.loads(f.attrs.get("state_names", "[]")),
            observation_names=json.loads(f.attrs.get("observation_names", "[]")),
            metadata=json.loads(f.attrs.get("metadata", "{}")),
        )
    except DatasetError as error:
        raise DatasetError(f"{path}: {error}") from None


def load_published(
    path: str | os.PathLike, obs_sigma: float = 0.0, seed: int = 0
) -> TrajectoryDataset:
    """Read the published layout: ``position`` (2, N) and ``time`` (N,).

    A new trajectory starts wherever time does not increase. The positions become the
    states ``(x, y)``; observations are the positions plus ``N(0, obs_sigma^2)`` noise
    (``obs_sigma = 0``: the positions themselves).
    """
    path = Path(path)
    with _open(path) as f:
        for name in ("position", "time"):
            if name not in f:
                raise DatasetError(
                    f"{path}: published layout needs datasets 'position' and 'time'; "
                    f"found {sorted(f.keys())}"
                )
        try:
            position = np.asarray(f["position"][()], dtype=np.float64)
            time = np.asarray(f["time"][()], dtype=np.float64)
        except (OSError, RuntimeError) as error:
            raise DatasetError(f"{path}: cannot be read ({error})") from None
    if position.ndim != 2 or position.shape[0] != 2 or time.shape != (position.shape[1],):
        raise DatasetError(
            f"{path}: expected 'position' (2, N) and 'time' (N,), got {position.shape} "
            f"and {time.shape}"
        )
    starts = np.concatenate([[0], np.nonzero(np.diff(time) <= 0)[0] + 1, [time.shape[0]]])
    states = position.T.copy()
    obs = states + (np.random.default_rng(seed).normal(0, obs_sigma, states.shape)
                    if obs_sigma else 0.0)
    try:
        return TrajectoryDataset(
            times=time, states=states, observations=obs, offsets=starts,
            state_names=("x", "y"), observation_names=("obs_x", "obs_y"),
            metadata={"source": str(path), "layout": "published", "obs_sigma": obs_sigma},
        )
    except DatasetError as error:
        raise DatasetError(f"{path}: {error}") from None


def save_published(
    dataset: TrajectoryDataset, path: str | os.PathLike, positions: str = "true"
) -> Path:
    """Write the published layout (``position`` (2, N), ``time`` (N,)) atomically.

    The layout marks trajectories only by non-increasing time, so empty trajectories
    vanish and two adjacent trajectories whose times happen to keep increasing merge
    when read back; ``save`` keeps the exact structure.

    Args:
        positions: ``"true"`` for the true positions, ``"observed"`` for the observations.
    """
    if positions not in ("true", "observed"):
        raise ValueError(f"positions must be 'true' or 'observed', got {positions!r}")
    data = dataset.positions() if positions == "true" else dataset.observations[:, :2]
    path = Path(path)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.create_dataset("position", data=data.T, chunks=True, compression="gzip")
        f.create_dataset("time", data=dataset.times, chunks=True, compression="gzip")
    return path
