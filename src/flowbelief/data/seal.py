"""The seal of flowbelief's HDF5 files: the SHA-256 of the whole file in its 512-byte user
block, checked before the HDF5 library touches the file (libhdf5 can hang or crash on
corrupted metadata), so a truncated or bit-flipped file is reported, never read."""

from __future__ import annotations

__all__ = ["SEAL", "USERBLOCK", "check_seal", "file_digest", "fingerprint", "is_sealed",
           "open_checked", "seal"]

import hashlib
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
