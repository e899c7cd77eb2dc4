"""Manifests of multi-file outputs: the SHA-256 of every file an output consists of.

A command whose output is several files (``reproduce``, ``benchmark eth-ucy``) writes them
first and its ``metrics.json`` last, with their digests under ``"manifest"``; so a
directory without it is unfinished, and a reader that checks the manifest
(``check_manifest``, ``changed_files``) notices a mix of files from two invocations (one
killed half-way through) or a file changed since, naming it. (``export``'s manifest is its
``PREFIX.json``: see ``flowbelief.export``.)
"""

from __future__ import annotations

__all__ = ["ManifestError", "changed_files", "check_manifest", "file_sha256",
           "manifest_entries"]

import hashlib
import os
from collections.abc import Iterable
from pathlib import Path


class ManifestError(ValueError):
    """A file listed in a manifest is missing or differs from the one listed."""


def file_sha256(path: str | os.PathLike) -> str:
    """``sha256:<hex>`` of a file's bytes."""
    with open(path, "rb") as handle:
        return "sha256:" + hashlib.file_digest(handle, "sha256").hexdigest()


def manifest_entries(directory: str | os.PathLike, names: Iterable[str | os.PathLike]
                     ) -> dict[str, str]:
    """``{name: "sha256:<hex>"}`` of the files ``names`` (relative to ``directory``), sorted."""
    directory = Path(directory)
    return {name: file_sha256(directory / name) for name in sorted({str(n) for n in names})}


def changed_files(directory: str | os.PathLike, entries: dict[str, str]) -> dict[str, str]:
    """The files of a manifest that are not as listed: ``{name: what is there now}`` (its
    digest, ``"missing"`` or ``"not a regular file"``), in the manifest's order."""
    directory = Path(directory)
    changed = {}
    for name, expected in entries.items():
        path = directory / name
        if not path.exists():
            changed[name] = "missing"
        elif not path.is_file():
            changed[name] = "not a regular file"
        elif (now := file_sha256(path)) != expected:
            changed[name] = now
    return changed


def check_manifest(directory: str | os.PathLike, entries: dict[str, str],
                   what: str = "output") -> None:
    """Check every file of a manifest against its SHA-256.

    Args:
        directory: the folder the manifest's names are relative to.
        entries: ``{name: "sha256:<hex>"}``, as ``manifest_entries`` made it.
        what: how the message names the output (e.g. ``"the reproduce run in results"``).

    Raises:
        ManifestError: a listed file is missing, not a regular file, or differs; the message
            names the first such file and the output.
    """
    for name, now in changed_files(directory, entries).items():
        path = Path(directory) / name
        if now in ("missing", "not a regular file"):
            raise ManifestError(f"{path}: {now}, but {what} lists it in its manifest")
        raise ManifestError(f"{path}: differs from the file {what} wrote (its SHA-256 does "
                            "not match the manifest's): a later or interrupted invocation "
                            "mixed files, or it was changed since")
