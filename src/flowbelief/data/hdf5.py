"""Trajectory datasets in HDF5 files: atomic, compressed, checksummed and sealed.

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

The published layout is in ``flowbelief.data.published``; the container,
``TrajectoryDataset``, in ``flowbelief.data.trajectories``.
"""

from __future__ import annotations

__all__ = [
    "DatasetError",
    "on_failed_write",  # from data.writing: what the callers of save install
    "TrajectoryDataset",
    "TrajectoryFile",
    "TrajectoryWriter",
    "load",
    "save",
]

import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np

from flowbelief.data.published import load_published
from flowbelief.data.seal import (
    MAX_POINTS,
    MAX_STREAMED_POINTS,
    USERBLOCK,
    check_points,
    check_stored,
    checked_dataset,
    is_sealed,
    open_checked,
    seal,
)
from flowbelief.data.trajectories import DatasetError, TrajectoryDataset
from flowbelief.data.writing import close_written, discard, failed_write, on_failed_write
from flowbelief.files import atomic_path

FORMAT = "flowbelief-trajectories"
FORMAT_VERSION = 1
ARRAYS = ("times", "states", "observations", "offsets")
SHAPES = {"times": (None,), "states": (None, None), "observations": (None, None),
          "offsets": (None,)}  # of the arrays (None: any length)
ATTRS = ("format", "format_version", "state_names", "observation_names", "metadata",
         "trajectory_names")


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
        f = h5py.File(tmp, "w", userblock_size=USERBLOCK)
        kept = []  # the datasets stay open until the file closes (see on_failed_write)
        try:
            f.attrs.update(attrs)
            f.attrs["sha256_attrs"] = _attrs_digest(attrs)
            for name in ARRAYS:
                array = getattr(dataset, name)
                options = {}
                if array.size >= 1024:
                    options = {"chunks": True, "compression": "gzip", "compression_opts": 1,
                               "shuffle": True}
                kept.append(f.create_dataset(name, data=array, **options))
                f.attrs[f"sha256_{name}"] = _digest(array)
            f.flush()  # a failed write surfaces here, not while h5py deallocates
        except (OSError, RuntimeError) as error:
            failed_write(tmp, path, error)
            discard(f)
            raise
        except BaseException:
            discard(f)
            raise
        try:
            close_written(f)
        except (OSError, RuntimeError) as error:
            failed_write(tmp, path, error)
            raise
        seal(tmp)
    return path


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
        self._closed_file = False
        self._datasets: dict = {}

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
                    self._datasets[name] = self._file.create_dataset(
                        name, shape=(0, 0), maxshape=(None, None), dtype=dtype,
                        chunks=(CHUNK_ROWS, 1))
                    continue
                self._datasets[name] = self._file.create_dataset(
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
        try:
            self._extend("times", dataset.times)
            self._extend("states", dataset.states)
            self._extend("observations", dataset.observations)
            self._extend("offsets", dataset.offsets[1:] + self.points)
            self._file.flush()  # a failed write surfaces here, not while h5py deallocates
        except (OSError, RuntimeError) as error:
            failed_write(self._tmp, self.path, error)
            raise
        self.trajectories += len(dataset)
        self.points += dataset.num_points

    def _extend(self, name: str, values: np.ndarray) -> None:
        dtype = np.int64 if name == "offsets" else np.float64
        values = np.ascontiguousarray(values, dtype=dtype)
        target = self._datasets[name]  # kept open: see on_failed_write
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
            close_written(f)
            self._closed_file = True
            seal(self._tmp)
        except BaseException as error:
            if isinstance(error, OSError | RuntimeError):
                failed_write(self._tmp, self.path, error)
            self.abort(error)
            raise
        self._open = False
        self._atomic.__exit__(None, None, None)
        return self.path

    def abort(self, error: BaseException | None = None) -> None:
        """Drop the temporary file; ``path`` is left untouched.

        Raises:
            OutputError: ``error`` was a failed write (it names ``path`` and the cause).
        """
        if self._open:
            self._open = False
            if not self._closed_file:
                discard(self._file)
            self._atomic.__exit__(DatasetError if error is None else type(error), error,
                                  None)

    def __enter__(self) -> TrajectoryWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort(exc)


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
    again. The arrays are checked before anything is read, as ``load`` does, with at most
    ``MAX_STREAMED_POINTS`` points.

    Attributes:
        path, state_names, observation_names, metadata, trajectory_names; ``len(file)``
        trajectories, ``num_points`` rows.

    Raises:
        DatasetError: the file is missing, corrupted, truncated, of another layout or
            version.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        sealed = is_sealed(self.path) if self.path.is_file() else False
        self._file = open_checked(self.path)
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
            digests = _expected_digests(path, f)
            arrays = _checked_arrays(path, f, MAX_STREAMED_POINTS, "block by block")
            for name in ARRAYS:
                if not sealed and _streamed_digest(arrays[name]) != digests[name]:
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
        """Close the file."""
        self._file.close()

    def __enter__(self) -> TrajectoryFile:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        self.close()


def _expected_digests(path: Path, f: h5py.File) -> dict[str, str]:
    """The SHA-256 each array of ``f`` was written with (a cheap check before any read).

    Raises:
        DatasetError: an array's checksum attribute is missing.
    """
    digests = {}
    for name in ARRAYS:
        digests[name] = f.attrs.get(f"sha256_{name}")
        if digests[name] is None:
            raise DatasetError(f"{path}: dataset '{name}' is corrupted (checksum missing)")
    return digests


def _checked_arrays(path: Path, f: h5py.File, bound: int, how: str) -> dict[str, h5py.Dataset]:
    """The arrays of a flowbelief file, checked before any is read (``checked_dataset``):
    consistent rows, at most ``bound`` points and trajectories (read ``how``), and each
    declaring no more than the file stores (``check_stored``)."""
    arrays = {name: checked_dataset(f, path, name, SHAPES[name]) for name in ARRAYS}
    points = arrays["times"].shape[0]
    for name in ("states", "observations"):
        if arrays[name].shape[0] != points:
            raise DatasetError(f"{path}: dataset '{name}' has {arrays[name].shape[0]:,} rows, "
                               f"'times' {points:,}")
    check_points(path, "times", points, bound, how)
    check_points(path, "offsets", arrays["offsets"].shape[0] - 1, bound, how)
    for name, array in arrays.items():
        check_stored(path, name, array)
    return arrays


def _streamed_digest(array: h5py.Dataset) -> str:
    """``_digest`` of an HDF5 array, read ``VERIFY_ROWS`` rows at a time."""
    digest = hashlib.sha256()
    for start in range(0, array.shape[0], VERIFY_ROWS):
        digest.update(np.ascontiguousarray(array[start:start + VERIFY_ROWS]).tobytes())
    return digest.hexdigest()


def load(path: str | os.PathLike) -> TrajectoryDataset:
    """Read a dataset written by ``save`` (or a file in the published layout).

    Before any array is read: its checksum attribute must be present, and each array must be
    a dataset of real numbers stored inside the file (``seal.checked_dataset``), the file at
    most ``MAX_POINTS`` points, each array declaring no more than the file stores
    (``seal.check_stored``).

    Raises:
        DatasetError: the file is missing, truncated, corrupt or of another layout; the
            message names the file and the problem.
    """
    path = Path(path)
    with open_checked(path) as f:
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
    for name in ARRAYS:
        if name not in f:
            raise DatasetError(f"{path}: dataset '{name}' is missing")
    digests = _expected_digests(path, f)
    arrays = {}
    for name, dataset in _checked_arrays(path, f, MAX_POINTS, "into memory").items():
        try:
            arrays[name] = dataset[()]
        except (OSError, RuntimeError) as error:
            raise DatasetError(f"{path}: dataset '{name}' cannot be read ({error})") from None
        if _digest(arrays[name]) != digests[name]:
            raise DatasetError(f"{path}: dataset '{name}' is corrupted (checksum mismatch)")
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
