"""The seal of flowbelief's HDF5 files: the SHA-256 of the whole file in its 512-byte user
block, checked before the HDF5 library touches the file (libhdf5 can hang or crash on
corrupted metadata), so a truncated or bit-flipped file is reported, never read.

And what every reader checks of a dataset before reading it (any HDF5 file, sealed or not:
a seal proves the file unchanged, not harmless): ``checked_dataset`` (a dataset inside the
file, of real numbers, of the expected shape: no group, external link, external storage or
virtual dataset), ``check_points`` (the stated bounds on points per file) and
``check_stored`` (the declared size against the bytes the file really stores).
"""

from __future__ import annotations

__all__ = ["MAX_POINTS", "MAX_RATIO", "MAX_STREAMED_POINTS", "SEAL", "USERBLOCK",
           "check_points", "check_seal", "check_stored", "checked_dataset", "file_digest",
           "fingerprint", "is_sealed", "open_checked", "seal"]

import hashlib
import os
from pathlib import Path
from typing import BinaryIO

import h5py

from flowbelief.data.trajectories import DatasetError

USERBLOCK = 512  # bytes before the HDF5 data; holds the seal
SEAL = b"flowbelief sha256 "


def file_digest(handle: BinaryIO, start: int = USERBLOCK) -> str:
    """SHA-256 of an open file's bytes from ``start`` (by default: after the user block)."""
    handle.seek(start)
    digest = hashlib.sha256()
    for block in iter(lambda: handle.read(1 << 20), b""):
        digest.update(block)
    return digest.hexdigest()


def seal(path: Path) -> None:
    """Write the SHA-256 of the whole HDF5 file into its user block (which HDF5 ignores)."""
    with open(path, "r+b") as handle:
        digest = file_digest(handle)
        handle.seek(0)
        handle.write(SEAL + digest.encode() + b"\n")


def check_seal(path: Path) -> None:
    """Verify a sealed file's SHA-256 *before* HDF5 reads it: libhdf5 can loop forever on
    some corrupted metadata. Files without a seal (other writers) are not checked here."""
    with open(path, "rb") as handle:
        head = handle.read(len(SEAL) + 64)
        if not head.startswith(SEAL):
            return
        if file_digest(handle) != head[len(SEAL):].decode("ascii", "replace"):
            raise DatasetError(f"{path}: corrupted or truncated (the file's SHA-256 differs "
                               "from the one it was written with)")


def fingerprint(path: Path) -> str:
    """``sha256:<hex>`` naming a file's contents: a sealed data file's seal (read from its
    user block: instant), else the SHA-256 of the whole file (one read; any file, a run's
    ``model.pt`` too).

    Raises:
        DatasetError: no such file.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    with open(path, "rb") as handle:
        head = handle.read(len(SEAL) + 64)
        if head.startswith(SEAL):
            return "sha256:" + head[len(SEAL):].decode("ascii", "replace")
        return "sha256:" + file_digest(handle, start=0)


def is_sealed(path: Path) -> bool:
    """Whether the file carries flowbelief's seal (``check_seal`` then verifies it)."""
    with open(path, "rb") as handle:
        return handle.read(len(SEAL)) == SEAL


def open_checked(path: Path) -> h5py.File:
    """Open an HDF5 file for reading, its seal checked first.

    Raises:
        DatasetError: missing, not a file, corrupted or not HDF5; the message names it.
    """
    if not path.exists():
        raise DatasetError(f"{path}: no such file")
    if not path.is_file():
        raise DatasetError(f"{path}: not a file")
    check_seal(path)
    try:
        return h5py.File(path, "r")
    except OSError as error:
        raise DatasetError(f"{path}: not a readable HDF5 file ({error})") from None


MAX_POINTS = 1_000_000_000  # points (rows) of a file read into memory (``load``)
MAX_STREAMED_POINTS = 100_000_000_000  # ... of a file read block by block (``TrajectoryFile``)
MAX_RATIO = 1_100  # declared / stored bytes of a filtered dataset (deflate's limit is 1,032)

_KINDS = {"V": "compound or opaque", "S": "string", "U": "string", "O": "string or reference",
          "c": "complex", "b": "boolean", "m": "time-delta", "M": "date-time"}


def checked_dataset(f: h5py.File, path: Path, name: str,
                    shape: tuple[int | None, ...]) -> h5py.Dataset:
    """The dataset ``name`` of ``f``, checked before anything of it is read: a dataset (not a
    group, not an external link), of real numbers (integers or floats), of ``shape`` (``None``:
    any length), stored inside the file (no external storage, not a virtual dataset).

    Raises:
        DatasetError: naming the file, the dataset and what is wrong.
    """
    where = f"{path}: dataset '{name}'"
    link = f.get(name, getlink=True)
    if isinstance(link, h5py.ExternalLink):
        raise DatasetError(f"{where} is an external link (to {link.filename}); only data "
                           "inside the file is read")
    dataset = f.get(name)
    if dataset is None:
        raise DatasetError(f"{where} is missing")
    if not isinstance(dataset, h5py.Dataset):
        raise DatasetError(f"{where} is a {type(dataset).__name__.lower()}, not a dataset")
    kind = dataset.dtype.kind
    if kind not in "iuf":
        raise DatasetError(f"{where} holds {_KINDS.get(kind, 'non-numeric')} values "
                           f"({dataset.dtype}), not real numbers")
    if len(dataset.shape) != len(shape) or any(
            want is not None and got != want for got, want in zip(dataset.shape, shape,
                                                                  strict=True)):
        expected = ", ".join("N" if want is None else str(want) for want in shape)
        raise DatasetError(f"{where} has shape {dataset.shape}, expected ({expected})")
    if dataset.is_virtual:
        raise DatasetError(f"{where} is a virtual dataset (it maps other files); only data "
                           "stored inside the file is read")
    if dataset.external:
        files = sorted({str(entry[0]) for entry in dataset.external})
        raise DatasetError(f"{where} has external storage (in {', '.join(files)}); only data "
                           "stored inside the file is read")
    return dataset


def check_points(path: Path, name: str, rows: int, bound: int, how: str) -> None:
    """Refuse a file whose dataset ``name`` declares more than ``bound`` rows (read ``how``).

    Raises:
        DatasetError: naming the file, the dataset, its rows and the bound.
    """
    if rows > bound:
        raise DatasetError(f"{path}: dataset '{name}' declares {rows:,} points, more than "
                           f"the {bound:,} a file read {how} may hold")


def check_stored(path: Path, name: str, dataset: h5py.Dataset) -> None:
    """Refuse a dataset that declares more data than the file stores, before reading it.

    The bytes allocated to it (``get_storage_size``) must lie within the file's real size
    and, read back, give its declared size: all of it for a dataset without filters, at most
    ``MAX_RATIO`` times as much for a compressed one (above deflate's limit, 1,032 : 1).
    Unwritten parts of a dataset read as its fill value, costing memory for nothing stored.

    Raises:
        DatasetError: naming the file, the dataset and both sizes.
    """
    declared = dataset.size * dataset.dtype.itemsize
    if declared == 0:
        return
    stored = dataset.id.get_storage_size()
    real = os.path.getsize(path)
    where = f"{path}: dataset '{name}'"
    if stored > real:
        raise DatasetError(f"{where} claims {stored:,} bytes of storage in a file of "
                           f"{real:,} bytes (damaged metadata)")
    filtered = dataset.id.get_create_plist().get_nfilters() > 0
    ratio = MAX_RATIO if filtered else 1
    if declared > ratio * stored:
        rule = (f"a compressed dataset holds at most {MAX_RATIO:,} times the bytes it "
                "stores" if filtered else "an uncompressed dataset stores all its bytes")
        raise DatasetError(f"{where} declares shape {dataset.shape} ({declared:,} bytes) but "
                           f"the file stores only {stored:,} bytes of it ({rule})")
