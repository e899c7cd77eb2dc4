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
           trajectory_names (JSON: the source's id of each trajectory, may be empty),
           sha256 of every array and of the other attributes (detects corrupted files)

Every writer (``save``, ``save_published``, ``TrajectoryWriter``) seals the file: its
512-byte HDF5 user block holds the SHA-256 of the rest, checked before the HDF5 library
touches the file (libhdf5 can hang or crash on corrupted metadata), so a truncated or
bit-flipped file is reported, never read.

``TrajectoryWriter`` writes the same layout block by block (memory bounded by one block) and
``TrajectoryFile`` reads any range of trajectories without loading the rest: together they
handle files larger than memory. Both keep the checksums: the writer hashes the arrays as
they are appended and seals the finished file (one more read of it), and opening a
``TrajectoryFile`` verifies the seal (one read of the whole file, at disk speed).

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
ATTRS = ("format", "format_version", "state_names", "observation_names", "metadata",
         "trajectory_names")
USERBLOCK = 512  # bytes before the HDF5 data; holds the seal
SEAL = b"flowbelief sha256 "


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
        trajectory_names: ``(M,)`` optional name of each trajectory (e.g. the id it had in
            an imported file); empty when the trajectories are just numbered.
    """

    times: np.ndarray
    states: np.ndarray
    observations: np.ndarray
    offsets: np.ndarray
    state_names: Sequence[str] = ()
    observation_names: Sequence[str] = ()
    metadata: dict = field(default_factory=dict)
    trajectory_names: Sequence[str] = ()

    def __post_init__(self) -> None:
        for name in ("times", "states", "observations", "offsets"):
            setattr(self, name, _numeric(getattr(self, name), name, integer=name == "offsets"))
        for name in ("state_names", "observation_names"):
            names = getattr(self, name)
            if isinstance(names, str) or not hasattr(names, "__iter__") or \
                    not all(isinstance(n, str) for n in names):
                raise DatasetError(f"{name} must be a sequence of strings, got {names!r}")
            setattr(self, name, tuple(names))
        if not isinstance(self.metadata, dict):
            raise DatasetError(f"metadata must be a dict, got {type(self.metadata).__name__}")
        self.trajectory_names = tuple(str(n) for n in self.trajectory_names)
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
        if len(self.trajectory_names) not in (0, o.shape[0] - 1):
            raise DatasetError(f"{len(self.trajectory_names)} trajectory names for "
                               f"{o.shape[0] - 1} trajectories")
        names = list(self.state_names) + list(self.observation_names)
        repeated = sorted({c for c in names if names.count(c) > 1})
        if repeated:
            raise DatasetError(f"column names must be unique across states and observations; "
                               f"{repeated} appear more than once")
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

    def columns(self, *names: str) -> np.ndarray:
        """``(N, len(names))`` the named columns, each a state or an observation column."""
        missing = [n for n in names
                   if n not in self.state_names and n not in self.observation_names]
        if missing:
            raise DatasetError(
                f"columns {missing} not in this dataset (states {list(self.state_names)}, "
                f"observations {list(self.observation_names)})"
            )
        return np.stack([self.states[:, self.state_names.index(n)] if n in self.state_names
                         else self.observations[:, self.observation_names.index(n)]
                         for n in names], axis=1).reshape(self.num_points, len(names))

    def default_target(self) -> tuple[str, ...]:
        """What a task predicts unless told otherwise.

        The maker's choice (``metadata["default_target"]``, set by ``flowbelief.importers``)
        if recorded; else the position ``("x", "y")`` if the states have it (the vehicle
        data); else every state column; else, for data without states, the observations
        themselves (forecasting).
        """
        chosen = self.metadata.get("default_target")
        if chosen:
            return tuple(chosen)
        if {"x", "y"} <= set(self.state_names):
            return ("x", "y")
        if self.states.shape[1]:
            if not self.state_names:
                raise DatasetError("the dataset's states have no names: name a target")
            return tuple(self.state_names)
        if not self.observation_names:
            raise DatasetError("the dataset's observations have no names: name a target")
        return tuple(self.observation_names)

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
            trajectory_names=(tuple(self.trajectory_names[i] for i in idx)
                              if self.trajectory_names else ()),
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


def _numeric(value: object, name: str, integer: bool = False) -> np.ndarray:
    """``value`` as a float64 (or, for offsets, int64) array; DatasetError for non-numbers."""
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as error:
        raise DatasetError(f"{name} must be an array of numbers ({error})") from None
    if array.dtype.kind not in "biuf":
        raise DatasetError(f"{name} must be real numbers, got {array.dtype} values")
    if integer:
        if array.dtype.kind == "f" and not np.all(np.isfinite(array) & (array == np.round(array))):
            raise DatasetError(f"{name} must be integers, got {array}")
        return array.astype(np.int64)
    return array.astype(np.float64)


def concatenate(parts: Sequence[TrajectoryDataset], metadata: dict | None = None
                ) -> TrajectoryDataset:
    """The trajectories of ``parts`` one after the other (same columns in every part).

    Trajectory names are kept when every part has them (none when no part has any).

    Args:
        metadata: the result's metadata (default: the first part's).

    Raises:
        DatasetError: no parts, parts with different columns, or some parts with
            trajectory names and others without.
    """
    if not parts:
        raise DatasetError("nothing to concatenate")
    first = parts[0]
    for part in parts[1:]:
        if (part.state_names, part.observation_names) != (first.state_names,
                                                          first.observation_names):
            raise DatasetError("datasets with different columns cannot be concatenated")
    named = [bool(p.trajectory_names) for p in parts if len(p)]
    if any(named) and not all(named):
        raise DatasetError("some datasets have trajectory names and others not; they cannot "
                           "be concatenated")
    shifts = np.cumsum([0] + [p.num_points for p in parts[:-1]])
    offsets = np.concatenate([[0]] + [p.offsets[1:] + s for p, s in zip(parts, shifts,
                                                                       strict=True)])
    return TrajectoryDataset(
        times=np.concatenate([p.times for p in parts]),
        states=np.concatenate([p.states for p in parts]),
        observations=np.concatenate([p.observations for p in parts]),
        offsets=offsets.astype(np.int64), state_names=first.state_names,
        observation_names=first.observation_names,
        metadata=dict(first.metadata if metadata is None else metadata),
        trajectory_names=[n for p in parts for n in p.trajectory_names])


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


def _attrs_digest(attrs: dict) -> str:
    return hashlib.sha256(json.dumps([str(attrs[k]) for k in ATTRS]).encode()).hexdigest()


def _own_attrs(state_names: Sequence[str], observation_names: Sequence[str], metadata: dict,
               trajectory_names: Sequence[str]) -> dict:
    """The attributes ``ATTRS`` of a flowbelief trajectory file (``save``,
    ``TrajectoryWriter``)."""
    return {"format": FORMAT, "format_version": FORMAT_VERSION,
            "state_names": json.dumps(list(state_names)),
            "observation_names": json.dumps(list(observation_names)),
            "metadata": json.dumps(metadata),
            "trajectory_names": json.dumps(list(trajectory_names))}


def save(dataset: TrajectoryDataset, path: str | os.PathLike) -> Path:
    """Write ``dataset`` to an HDF5 file atomically (chunked, gzip-compressed, checksummed)."""
    path = Path(path)
    attrs = _own_attrs(dataset.state_names, dataset.observation_names, dataset.metadata,
                       dataset.trajectory_names)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w", userblock_size=USERBLOCK) as f:
            f.attrs.update(attrs)
            f.attrs["sha256_attrs"] = _attrs_digest(attrs)
            for name in ARRAYS:
                array = getattr(dataset, name)
                options = {}
                if array.size >= 1024:
                    options = {"chunks": True, "compression": "gzip", "compression_opts": 1,
                               "shuffle": True}
                f.create_dataset(name, data=array, **options)
                f.attrs[f"sha256_{name}"] = _digest(array)
        _seal(tmp)
    return path


def _file_digest(handle: object) -> str:
    handle.seek(USERBLOCK)
    digest = hashlib.sha256()
    for block in iter(lambda: handle.read(1 << 20), b""):
        digest.update(block)
    return digest.hexdigest()


def _seal(path: Path) -> None:
    """Write the SHA-256 of the whole HDF5 file into its user block (which HDF5 ignores)."""
    with open(path, "r+b") as handle:
        digest = _file_digest(handle)
        handle.seek(0)
        handle.write(SEAL + digest.encode() + b"\n")


def _check_seal(path: Path) -> None:
    """Verify a sealed file's SHA-256 *before* HDF5 reads it: libhdf5 can loop forever on
    some corrupted metadata. Files without a seal (other writers) are not checked here."""
    with open(path, "rb") as handle:
        head = handle.read(len(SEAL) + 64)
        if not head.startswith(SEAL):
            return
        if _file_digest(handle) != head[len(SEAL):].decode("ascii", "replace"):
            raise DatasetError(f"{path}: corrupted or truncated (the file's SHA-256 differs "
                               "from the one it was written with)")


CHUNK_ROWS = 16_384  # HDF5 chunk length (rows) of the appendable arrays
VERIFY_ROWS = 1 << 20  # rows per read when TrajectoryFile checks an unsealed file's arrays


class TrajectoryWriter:
    """Write a dataset block by block into one HDF5 file, atomically.

    The arrays are resizable, chunked and compressed; each ``append`` adds trajectories at
    the end (offsets are shifted), the arrays' SHA-256 checksums are updated incrementally
    (the same digests ``save`` stores), and ``close`` writes the attributes with their
    checksum, seals the file (the SHA-256 of the whole file in its user block, as ``save``
    does: this reads the finished file once) and only then moves it onto ``path``. The
    result reads back with ``load`` exactly as if the concatenated dataset had been written
    by ``save``.

    Trajectory names (``TrajectoryDataset.trajectory_names``) are kept when every block has
    them; they are held in memory until ``close`` (one string per trajectory).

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
        try:
            self._file = h5py.File(self._tmp, "w", userblock_size=USERBLOCK)
        except BaseException:
            self._atomic.__exit__(DatasetError, None, None)
            raise
        self._hashes = {name: hashlib.sha256() for name in ARRAYS}
        self._names: tuple[tuple[str, ...], tuple[str, ...]] | None = None
        self._trajectory_names: list[str] = []
        self._named: bool | None = None  # whether the blocks carry trajectory names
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
                if widths[name] == (0,):  # no states (recorded data): chunks need a width
                    self._file.create_dataset(name, shape=(0, 0), maxshape=(None, None),
                                              dtype=dtype, chunks=(CHUNK_ROWS, 1))
                    continue
                self._file.create_dataset(
                    name, shape=(0, *widths[name]), maxshape=(None, *widths[name]),
                    dtype=dtype, chunks=(CHUNK_ROWS, *widths[name]), compression="gzip",
                    compression_opts=1, shuffle=True)
            self._extend("offsets", np.zeros(1, np.int64))
        elif names != self._names:
            raise DatasetError(f"{self.path}: block columns {names} differ from the first "
                               f"block's {self._names}")
        if len(dataset):
            named = bool(dataset.trajectory_names)
            if self._named is None:
                self._named = named
            elif named != self._named:
                raise DatasetError(f"{self.path}: some blocks have trajectory names and "
                                   "others not")
            self._trajectory_names.extend(dataset.trajectory_names)
        self._extend("times", dataset.times)
        self._extend("states", dataset.states)
        self._extend("observations", dataset.observations)
        self._extend("offsets", dataset.offsets[1:] + self.points)
        self.trajectories += len(dataset)
        self.points += dataset.num_points

    def _extend(self, name: str, values: np.ndarray) -> None:
        dtype = np.int64 if name == "offsets" else np.float64
        values = np.ascontiguousarray(values, dtype=dtype)
        target = self._file[name]
        n = target.shape[0]
        target.resize(n + values.shape[0], axis=0)
        if values.size:  # nothing to write for an empty block or zero-width states
            target[n:] = values
        # row-major blocks one after the other: the digest of the whole array, as ``save``
        self._hashes[name].update(values.tobytes())

    def close(self) -> Path:
        """Write the attributes, seal the file and move it onto ``path``."""
        if not self._open:
            return self.path
        if self._names is None:
            self.abort()
            raise DatasetError(f"{self.path}: nothing was written (no block appended)")
        try:
            f = self._file
            attrs = _own_attrs(self._names[0], self._names[1], self.metadata,
                               self._trajectory_names)
            f.attrs.update(attrs)
            f.attrs["sha256_attrs"] = _attrs_digest(attrs)
            for name in ARRAYS:
                f.attrs[f"sha256_{name}"] = self._hashes[name].hexdigest()
            f.close()
            _seal(self._tmp)
        except BaseException:
            self.abort()
            raise
        self._open = False
        self._atomic.__exit__(None, None, None)
        return self.path

    def abort(self) -> None:
        """Drop the temporary file; ``path`` is left untouched."""
        if self._open:
            self._open = False
            try:
                self._file.close()
            finally:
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
    reading only their rows.

    Opening verifies the file as ``load`` does, which reads it once: a sealed file (every
    flowbelief writer seals) by the SHA-256 of the whole file in its user block, checked
    before the HDF5 library opens it; an unsealed one (written before the seal existed) by
    the checksum of every array, read ``VERIFY_ROWS`` rows at a time; and the attributes by
    their checksum. For a file of many gigabytes this costs a full pass over it (reading and
    SHA-256) every time it is opened; a file changed after it was opened is not checked
    again.

    Attributes:
        path, state_names, observation_names, metadata, trajectory_names; ``len(file)``
        trajectories, ``num_points`` rows.

    Raises:
        DatasetError: the file is missing, corrupted, truncated, of another layout or
            version.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        sealed = _sealed(self.path) if self.path.is_file() else False
        self._file = _open(self.path)
        try:
            self._check(sealed)
        except BaseException:
            self._file.close()
            raise

    def _check(self, sealed: bool) -> None:
        f, path = self._file, self.path
        try:
            if f.attrs.get("format") != FORMAT or any(name not in f for name in ARRAYS):
                raise DatasetError(f"{path}: streaming reads flowbelief trajectory files "
                                   f"only (datasets {list(ARRAYS)}); convert other layouts "
                                   "with load + save")
            version = int(f.attrs.get("format_version", -1))
            if version != FORMAT_VERSION:
                raise DatasetError(f"{path}: format version {version}, this flowbelief "
                                   f"reads {FORMAT_VERSION}")
            attrs = {k: f.attrs.get(k, "") for k in ATTRS}
            expected = f.attrs.get("sha256_attrs")  # absent in files written before it
            if expected is not None and _attrs_digest(attrs) != expected:
                raise DatasetError(f"{path}: attributes are corrupted (checksum mismatch)")
            for name in ARRAYS:
                expected = f.attrs.get(f"sha256_{name}")
                if expected is None:
                    raise DatasetError(f"{path}: dataset '{name}' is corrupted (checksum "
                                       "missing)")
                if not sealed and _streamed_digest(f[name]) != expected:
                    raise DatasetError(f"{path}: dataset '{name}' is corrupted (checksum "
                                       "mismatch)")
            self.state_names = tuple(json.loads(attrs["state_names"] or "[]"))
            self.observation_names = tuple(json.loads(attrs["observation_names"] or "[]"))
            self.metadata = json.loads(attrs["metadata"] or "{}")
            self.trajectory_names = tuple(str(n) for n in
                                          json.loads(attrs["trajectory_names"] or "[]"))
            self._trajectories = int(f["offsets"].shape[0]) - 1
            self.num_points = int(f["times"].shape[0])
        except DatasetError:
            raise
        except json.JSONDecodeError as error:
            raise DatasetError(f"{path}: an attribute is not valid JSON ({error})") from None
        except (OSError, RuntimeError, KeyError, TypeError, ValueError) as error:
            raise DatasetError(f"{path}: damaged HDF5 file ({type(error).__name__}: "
                               f"{error})") from None
        if self.trajectory_names and len(self.trajectory_names) != self._trajectories:
            raise DatasetError(f"{path}: {len(self.trajectory_names)} trajectory names for "
                               f"{self._trajectories} trajectories")

    def __len__(self) -> int:
        return self._trajectories

    def template(self) -> TrajectoryDataset:
        """A dataset of no trajectory with the file's columns and metadata (what a task's
        default target is resolved from: ``TaskConfig.resolved(file.template())``)."""
        f = self._file
        return TrajectoryDataset(
            times=np.zeros(0), states=np.zeros((0, f["states"].shape[1])),
            observations=np.zeros((0, f["observations"].shape[1])),
            offsets=np.zeros(1, np.int64), state_names=self.state_names,
            observation_names=self.observation_names, metadata=dict(self.metadata))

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
                metadata=dict(self.metadata),
                trajectory_names=self.trajectory_names[start:stop])
        except DatasetError as error:
            raise DatasetError(f"{self.path}, trajectories [{start}, {stop}): {error}") from None

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> TrajectoryFile:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        self.close()


def _streamed_digest(array: h5py.Dataset) -> str:
    """``_digest`` of an HDF5 array, read ``VERIFY_ROWS`` rows at a time."""
    digest = hashlib.sha256()
    for start in range(0, array.shape[0], VERIFY_ROWS):
        digest.update(np.ascontiguousarray(array[start:start + VERIFY_ROWS]).tobytes())
    return digest.hexdigest()


def _sealed(path: Path) -> bool:
    """Whether the file carries flowbelief's seal (``_check_seal`` then verifies it)."""
    with open(path, "rb") as handle:
        return handle.read(len(SEAL)) == SEAL



def _open(path: Path) -> h5py.File:
    if not path.exists():
        raise DatasetError(f"{path}: no such file")
    if not path.is_file():
        raise DatasetError(f"{path}: not a file")
    _check_seal(path)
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
        try:
            published = "position" in f and "time" in f and "times" not in f
            if not published:
                return _read_own(path, f)
        except DatasetError:
            raise
        except (OSError, RuntimeError, KeyError, TypeError, ValueError) as error:
            # a damaged HDF5 structure surfaces as any of these from h5py
            raise DatasetError(f"{path}: damaged HDF5 file ({type(error).__name__}: "
                               f"{error})") from None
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
    attrs = {k: f.attrs.get(k, "") for k in ATTRS}
    expected = f.attrs.get("sha256_attrs")  # absent in files written before it was added
    if expected is not None and _attrs_digest(attrs) != expected:
        raise DatasetError(f"{path}: attributes are corrupted (checksum mismatch)")
    arrays = {}
    for name in ARRAYS:
        if name not in f:
            raise DatasetError(f"{path}: dataset '{name}' is missing")
        try:
            arrays[name] = f[name][()]
        except (OSError, RuntimeError) as error:
            raise DatasetError(f"{path}: dataset '{name}' cannot be read ({error})") from None
        expected = f.attrs.get(f"sha256_{name}")
        if expected is None or _digest(arrays[name]) != expected:
            raise DatasetError(f"{path}: dataset '{name}' is corrupted (checksum "
                               f"{'missing' if expected is None else 'mismatch'})")
    try:
        return TrajectoryDataset(
            **arrays,
            state_names=json.loads(attrs["state_names"] or "[]"),
            observation_names=json.loads(attrs["observation_names"] or "[]"),
            metadata=json.loads(attrs["metadata"] or "{}"),
            trajectory_names=json.loads(attrs["trajectory_names"] or "[]"),
        )
    except DatasetError as error:
        raise DatasetError(f"{path}: {error}") from None
    except json.JSONDecodeError as error:
        raise DatasetError(f"{path}: an attribute is not valid JSON ({error})") from None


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
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w", userblock_size=USERBLOCK) as f:
            f.create_dataset("position", data=data.T, chunks=True, compression="gzip")
            f.create_dataset("time", data=dataset.times, chunks=True, compression="gzip")
        _seal(tmp)
    return path
