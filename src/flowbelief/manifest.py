"""Manifests of multi-file outputs: the SHA-256 of every file an output consists of.

A command whose output is several files (``reproduce``, ``benchmark``, ``export``) writes
them first and its manifest last, so a directory without a manifest is unfinished, and a
reader that checks the manifest (``check_manifest``) refuses a mix of files from two
invocations (one killed half-way through) or a file changed since, naming it.
"""

from __future__ import annotations

__all__ = ["ManifestError", "check_manifest", "file_sha256", "manifest_entries"]

import hashlib
import os
from collections.abc import Iterable
from pathlib import Path

CHUNK = 1 << 20


class ManifestError(ValueError):
    """A file listed in a manifest is missing or differs from the one listed."""


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 (hex) of a file's bytes, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(CHUNK), b""):
            digest.update(chunk)
    return digest.hexdigest()


def manifest_entries(directory: str | os.PathLike, names: Iterable[str]) -> dict[str, str]:
    """``{name: sha256}`` of the files ``names`` (paths relative to ``directory``), sorted,
    for a manifest (a JSON file written through ``files.write_json``, or a key of one)."""
    directory = Path(directory)
    return {name: file_sha256(directory / name) for name in sorted(set(names))}


def check_manifest(directory: str | os.PathLike, entries: dict[str, str],
                   what: str = "output") -> None:
    """Check every file of a manifest against its SHA-256.

    Args:
        directory: the folder the manifest's names are relative to.
        entries: ``{name: sha256}``, as ``manifest_entries`` made it.
        what: how the message names the output (e.g. ``"the reproduce run"``).

    Raises:
        ManifestError: a listed file is missing, not a regular file, or differs; the message
            names it and the output.
    """
    directory = Path(directory)
    for name, expected in entries.items():
        path = directory / name
        if not path.is_file():
            raise ManifestError(f"{path}: missing from {what} (listed in its manifest)")
        if file_sha256(path) != expected:
            raise ManifestError(f"{path}: differs from the file {what} wrote (its SHA-256 "
                                "does not match the manifest): a later or interrupted "
                                "invocation mixed files, or it was changed since")
