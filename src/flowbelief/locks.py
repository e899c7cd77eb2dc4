"""Exclusive locks on outputs, so that two commands never write one run or one file at once.

``exclusive(path)`` takes an ``fcntl`` lock on a lock file beside ``path``
(``.NAME.lock``) for as long as the ``with`` block runs; a second process asking for the
same path is refused at once with ``InUse``, naming the process that holds it. The kernel
releases the lock when its process ends, however it ends (a stale lock file locks
nothing); the file is removed on a normal release. The process id written into the lock
file is a hint for messages: where it cannot be written (a full disk) the lock is held all
the same, so a command still computes and shows what it can before its own write fails.
A path where a device, a FIFO or a socket is, is refused (nothing is written beside it).
"""

from __future__ import annotations

__all__ = ["InUse", "exclusive", "holder", "release_all"]

import errno
import fcntl
import os
from pathlib import Path

_UNWRITABLE = (errno.EROFS, errno.EACCES, errno.EPERM)
_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)  # a full disk, a quota, a file-size limit
_HELD: list = []  # the locks this process holds (``release_all``)


def release_all() -> None:
    """Release every lock this process holds (before ending it with ``os._exit``)."""
    for lock in list(_HELD):
        lock.__exit__(None, None, None)


def _lock_file(path: Path) -> Path:
    """The lock file of ``path`` (resolved): ``.NAME.lock`` beside it."""
    return path.with_name(f".{path.name}.lock")


def holder(path: str | os.PathLike) -> int | None:
    """The id of a live process that ``path``'s lock file names, else None. A hint for
    status displays: it reads the file and takes no lock, so it never gets in a writer's
    way (a live process may have just released it)."""
    try:
        pid = int(_lock_file(Path(path).resolve()).read_text().strip())
        os.kill(pid, 0)
    except (OSError, ValueError):
        return None
    return pid


def _write_pid(fd: int) -> None:
    """Write this process's id into a held lock file: a hint for ``InUse`` messages and
    ``holder``. On a full disk it stays empty: the lock (``flock``) holds all the same."""
    os.ftruncate(fd, 0)
    try:
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    except OSError as error:
        if error.errno not in _FULL:
            raise


class InUse(RuntimeError):
    """The output is being written by another process."""


class exclusive:  # noqa: N801 - used like a function: ``with exclusive(path):``
    """Hold an exclusive lock on ``path`` (a file or a directory, which need not exist).

    Raises:
        InUse: another process holds it (its id is in the message).
        OutputError: a device, a FIFO or a socket is at ``path``.
    """

    def __init__(self, path: str | os.PathLike, what: str = "") -> None:
        self.given = Path(path)
        path = self.given.resolve()
        self.path = path
        self.lock = _lock_file(path)
        self.what = what or str(path)
        self.fd: int | None = None

    def __enter__(self) -> exclusive:
        from flowbelief.files import refuse_special  # files imports torch: not at --help

        # a run directory or a file may be locked (a link's target is checked as resolved)
        refuse_special(self.given, allow=("a directory", "a symbolic link"))
        refuse_special(self.path, allow=("a directory",))
        try:
            self.lock.parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            if error.errno in _UNWRITABLE + _FULL:
                return self  # nothing can be written there: the command's own writes fail
            raise
        while True:
            try:
                fd = os.open(self.lock, os.O_RDWR | os.O_CREAT, 0o666)
            except OSError as error:
                if error.errno in _UNWRITABLE + _FULL:
                    return self  # as above: no lock needed where no one of us can write
                raise
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                pid = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "?"
                os.close(fd)
                raise InUse(f"{self.what} is in use by process {pid} (another flowbelief "
                            "command is writing it); wait for it to end") from None
            # the file may have been removed (released) between our open and our lock
            try:
                same = os.fstat(fd).st_ino == os.stat(self.lock).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        self.fd = fd
        _write_pid(fd)
        _HELD.append(self)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.fd is not None:
            try:
                self.lock.unlink()  # while still holding it: see __enter__'s inode check
            except FileNotFoundError:
                pass
            os.close(self.fd)
            self.fd = None
            if self in _HELD:
                _HELD.remove(self)
