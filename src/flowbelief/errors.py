"""Exceptions shared across layers (the others live beside what raises them:
``validation.InputError``, ``data.trajectories.DatasetError``, ``schema.ConfigError``)."""

__all__ = ["OutputError", "RunError", "TrainingError", "write_errno", "write_reason"]

import errno
import os
import re


class RunError(ValueError):
    """A run directory that cannot be used (missing, unfinished, corrupt, incompatible)."""


class TrainingError(RuntimeError):
    """Training cannot go on (e.g. the loss became NaN); the last good checkpoint is kept."""


class OutputError(OSError):
    """An output could not be written (no space left, a read-only file system, no
    permission, a file-size limit); the message names the output and the cause."""

    def __init__(self, message: str, code: int | None = None) -> None:
        super().__init__(message)
        self.errno = code


_REASONS = {
    errno.ENOSPC: "no space left on the device",
    errno.EROFS: "the file system is read-only",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.EFBIG: "the file would exceed the file-size limit",
    errno.EDQUOT: "the disk quota is exceeded",
}


def write_errno(error: BaseException) -> int | None:
    """The errno of a failed write: the exception's, or the one libhdf5 puts in its message
    (``errno = 28``) when h5py raises something else."""
    code = getattr(error, "errno", None)
    if code:
        return int(code)
    found = re.search(r"errno = (\d+)", str(error))
    return int(found.group(1)) if found else None


def write_reason(error: BaseException) -> str:
    """A short cause for a failed write (``OSError`` errno, else its first line)."""
    code = write_errno(error)
    if code in _REASONS:
        return _REASONS[code]
    if code:
        return os.strerror(code).lower()
    text = str(error).strip().splitlines()
    return text[0][:200] if text else type(error).__name__
