"""What every HDF5 writer (``hdf5.save``, ``hdf5.TrajectoryWriter``,
``published.save_published``) does when a write fails: report it to the handler the command
line installs, and keep unclosable h5py files alive."""

from __future__ import annotations

__all__ = ["close_written", "discard", "failed_write", "on_failed_write"]

from collections.abc import Callable
from pathlib import Path

import h5py

from flowbelief.data.trajectories import DatasetError
from flowbelief.errors import OutputError, write_errno, write_reason

_UNCLOSABLE: list = []  # h5py files whose close failed, kept alive: see ``on_failed_write``
_ON_FAILED_WRITE: list = []  # a handler the command line installs (``on_failed_write``)


def on_failed_write(handler: Callable[[OutputError], None] | None) -> None:
    """Call ``handler(error)`` at the moment an HDF5 write fails, before anything else runs
    (the temporary file is already removed). The command line installs one that prints the
    error and ends the process there: once a write has failed, every h5py object of that
    file that is deallocated retries it, prints a traceback, and the file's own
    deallocation can crash the process (h5py issues 914 and 2160). Library callers get the
    ``OutputError`` raised instead."""
    _ON_FAILED_WRITE[:] = [] if handler is None else [handler]


def failed_write(tmp: Path, path: Path, error: BaseException) -> None:
    """Report a failed write of ``path`` (through ``tmp``) to the installed handler."""
    if _ON_FAILED_WRITE and isinstance(error, OSError | RuntimeError) and \
            not isinstance(error, DatasetError):
        tmp.unlink(missing_ok=True)
        _ON_FAILED_WRITE[0](OutputError(f"{path}: cannot be written ({write_reason(error)})",
                                        write_errno(error)))


def discard(f: h5py.File) -> None:
    """Close ``f`` after a failure; a file that cannot be closed is kept alive (h5py would
    crash deallocating it: see ``on_failed_write``)."""
    try:
        f.close()
    except Exception:  # noqa: BLE001 - libhdf5 fails in several ways; all mean unclosable
        _UNCLOSABLE.append(f)


def close_written(f: h5py.File) -> None:
    """Close a file being written; one that cannot be closed is kept alive and the error
    raised."""
    try:
        f.close()
    except BaseException:
        _UNCLOSABLE.append(f)
        raise
