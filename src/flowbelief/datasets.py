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

Both writers seal the file: its 512-byte HDF5 user block holds the SHA-256 of the rest,
checked before the HDF5 library touches the file (libhdf5 can hang or crash on corrupted
metadata), so a truncated or bit-flipped file is reported, never read.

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
    "atomic_path",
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


def save(dataset: TrajectoryDataset, path: str | os.PathLike) -> Path:
    """Write ``dataset`` to an HDF5 file atomically (chunked, gzip-compressed, checksummed)."""
    path = Path(path)
    attrs = {"format": FORMAT, "format_version": FORMAT_VERSION,
             "state_names": json.dumps(list(dataset.state_names)),
             "observation_names": json.dumps(list(dataset.observation_names)),
             "metadata": json.dumps(dataset.metadata),
             "trajectory_names": json.dumps(list(dataset.trajectory_names))}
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
