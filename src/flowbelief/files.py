"""Atomic, checksummed files: the one place every output of flowbelief is written through.

``atomic_path`` gives a temporary path beside the target that is flushed and renamed onto
it on success, so no reader ever sees a half-written file under an output's name. JSON
files (``write_json``) and torch files (``save_torch``) carry a SHA-256 of their contents
under the key ``sha256``, checked when they are read (``read_json``, ``read_checkpoint``),
so a bit flip is reported instead of silently changing a weight or a score. Only regular
files are written: a device, FIFO, socket, directory or symbolic link at an output path is
refused (``refuse_special``), never replaced; ``check_output`` also refuses, before a
command computes anything, an output that is one of its inputs or that exists without
``--force``.
"""

from __future__ import annotations

__all__ = ["CHECKSUM", "atomic_path", "check_output", "content_digest", "read_checkpoint",
           "read_json", "refuse_special", "save_torch", "special_kind", "write_json"]

import errno
import hashlib
import io
import json
import os
import stat
import tempfile
import warnings
from collections.abc import Iterable
from pathlib import Path

import torch

from flowbelief.errors import OutputError, TrainingError, write_errno, write_reason

CHECKSUM = "sha256"  # the key under which torch and JSON files carry their content digest


def special_kind(path: str | os.PathLike) -> str | None:
    """What is at ``path`` if it is not a regular file (``"a FIFO (named pipe)"``, ``"a
    device"``, ``"a socket"``, ``"a directory"``, ``"a symbolic link"``; a link is not
    followed); None for a regular file or nothing."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return None
    for test, what in ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISDIR, "a directory"),
                       (stat.S_ISCHR, "a device"), (stat.S_ISBLK, "a device"),
                       (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return what
    return None if stat.S_ISREG(mode) else "not a regular file"


def refuse_special(path: str | os.PathLike, allow: tuple[str, ...] = ()) -> None:
    """Refuse an output path where something other than a regular file is: a device, a FIFO,
    a socket, a directory or a symbolic link (flowbelief never writes through a link: an
    atomic rename would replace the link, and following it silently would write elsewhere).
    ``allow``: kinds let through, as ``special_kind`` names them (``("a directory",)``).

    Raises:
        OutputError: naming the path and what is there.
    """
    what = special_kind(path)
    if what is None or what in allow:
        return
    if what == "a symbolic link":
        raise OutputError(f"{path}: is a symbolic link (to {os.readlink(path)}); flowbelief "
                          "does not write through links: give the target's path, or remove "
                          "the link", errno.EEXIST)
    written = "regular files and directories" if "a directory" in allow else "regular files"
    raise OutputError(f"{path}: is {what}; flowbelief writes its outputs only as {written}",
                      errno.EEXIST)


def check_output(path: str | os.PathLike, force: bool = False,
                 inputs: Iterable[tuple[str, str | os.PathLike | None]] = ()) -> None:
    """Check, before anything is computed, that a command may write ``path``: not one of its
    ``inputs`` (``(what, path)`` pairs, compared with ``os.path.samefile``: even with
    ``force``), not a device, FIFO, socket, directory or link, and not an existing file
    unless ``force``.

    Raises:
        OutputError: naming the path and the problem.
    """
    for what, source in inputs:
        if source is not None and os.path.exists(path) and os.path.exists(source) \
                and os.path.samefile(path, source):
            raise OutputError(f"{path}: is the same file as {what} ({source}); choose another "
                              "output (--force never replaces an input)", errno.EEXIST)
    refuse_special(path)
    if not force and os.path.lexists(path):
        raise OutputError(f"{path} exists; pass --force to overwrite it", errno.EEXIST)


class atomic_path:  # noqa: N801 - used like a function: ``with atomic_path(p) as tmp``
    """Context manager giving a temporary path beside ``path``; renamed onto it on success.

    On an exception the temporary file is removed and ``path`` is left untouched. A path
    where a device, FIFO, socket, directory or symbolic link is, is refused
    (``refuse_special``), before the write and again before the rename.
    """

    def __init__(self, path: str | os.PathLike, suffix: str = "") -> None:
        self.path = Path(path)
        self.suffix = suffix or self.path.suffix

    def __enter__(self) -> Path:
        refuse_special(self.path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(
                prefix=f".{self.path.name}.", suffix=".tmp" + self.suffix,
                dir=self.path.parent)
        except OSError as error:
            raise OutputError(f"{self.path}: cannot be written ({write_reason(error)})",
                              error.errno) from None
        os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file normal permissions
        self.tmp = Path(tmp)
        return self.tmp

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            try:
                with open(self.tmp, "rb+") as handle:
                    os.fsync(handle.fileno())
                refuse_special(self.path)  # something may have been put there meanwhile
                os.replace(self.tmp, self.path)
            except OSError as error:
                self.tmp.unlink(missing_ok=True)
                if isinstance(error, OutputError):
                    raise
                raise OutputError(f"{self.path}: cannot be written ({write_reason(error)})",
                                  error.errno) from None
            return
        self.tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError | RuntimeError) and not isinstance(exc, OutputError) and \
                write_errno(exc) is not None:
            # a failed write into the temporary file: name the output and the cause
            raise OutputError(f"{self.path}: cannot be written ({write_reason(exc)})",
                              write_errno(exc)) from exc


def _feed(digest: object, value: object) -> None:
    """Feed ``value`` (nested dicts, lists, tensors, plain scalars) into a hash, canonically."""
    if isinstance(value, torch.Tensor):
        flat = torch.empty(value.numel(), dtype=value.dtype).copy_(value.detach().reshape(-1))
        digest.update(f"T{value.dtype}{tuple(value.shape)}".encode())
        digest.update(flat.view(torch.uint8).numpy().tobytes())
    elif isinstance(value, dict):
        digest.update(f"D{len(value)}".encode())
        for key, item in value.items():
            _feed(digest, key)
            _feed(digest, item)
    elif isinstance(value, list | tuple):
        digest.update(f"{type(value).__name__[0]}{len(value)}".encode())
        for item in value:
            _feed(digest, item)
    else:
        digest.update(f"{type(value).__name__}:{value!r};".encode())


def content_digest(value: object) -> str:
    """SHA-256 (hex) of ``value``: nested dicts, lists, tensors and plain scalars, canonically
    (tensors by dtype, shape and bytes, on any device)."""
    digest = hashlib.sha256()
    _feed(digest, value)
    return digest.hexdigest()


def _content_digest(data: dict) -> str:
    """SHA-256 of a checkpoint's contents (every tensor's bytes, every value), ignoring
    its own ``sha256`` entry."""
    digest = hashlib.sha256()
    _feed(digest, {k: v for k, v in data.items() if k != CHECKSUM})
    return digest.hexdigest()


def write_json(data: dict, path: Path) -> Path:
    """Write ``data`` as indented JSON with a ``sha256`` of its contents, atomically."""
    body = {k: v for k, v in data.items() if k != CHECKSUM}
    digest = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps({**body, CHECKSUM: digest}, indent=2, sort_keys=True) + "\n")
    return path


def read_json(path: Path) -> dict:
    """Read a JSON object written by ``write_json`` and check its ``sha256``.

    Raises:
        ValueError: the file is missing, not JSON, or its contents do not match their
            checksum; the message names the file.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    try:
        data = json.loads(path.read_bytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
    expected = data.pop(CHECKSUM, None)
    if expected is None:
        raise ValueError(f"{path}: corrupted or not written by flowbelief (no sha256 entry)")
    if hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest() != expected:
        raise ValueError(f"{path}: corrupted (its contents do not match their sha256 checksum)")
    return data


def save_torch(data: dict, path: Path) -> Path:
    """``torch.save`` ``data`` with a ``sha256`` of its contents to a temporary file, then
    rename (never a half-written file; ``read_checkpoint`` detects later corruption)."""
    buffer = io.BytesIO()  # torch's own writer reports a full disk as an "enforce fail"
    torch.save({**data, CHECKSUM: _content_digest(data)}, buffer)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buffer.getbuffer())
    return path


def read_checkpoint(path: Path) -> dict:
    """Load a checkpoint with weights-only deserialization (no code runs from the file) and
    verify its ``sha256`` (torch's loader does not check the archive's CRCs).

    Raises:
        TrainingError: the file is missing, truncated, corrupted or not a flowbelief
            checkpoint; the message names the file.
    """
    path = Path(path)
    if not path.exists():
        raise TrainingError(f"{path}: no such checkpoint")
    try:
        with warnings.catch_warnings():  # a damaged file can make torch warn before it fails
            warnings.simplefilter("ignore")
            data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - any unpickling failure means a bad file
        text = str(error).strip().splitlines()
        raise TrainingError(f"{path}: not a readable checkpoint ({type(error).__name__}: "
                            f"{text[0][:200] if text else ''})") from None
    if not isinstance(data, dict) or "format" not in data:
        raise TrainingError(f"{path}: not a flowbelief checkpoint")
    expected = data.pop(CHECKSUM, None)
    if expected is None:
        raise TrainingError(f"{path}: corrupted or not written by flowbelief (no sha256 entry)")
    if _content_digest(data) != expected:
        raise TrainingError(f"{path}: corrupted (its contents do not match their sha256 "
                            "checksum)")
    return data
