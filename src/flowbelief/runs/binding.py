"""A run's binding to its data file: where the file is, and that it is still the same file.

A run records its data file's absolute path (``config.toml``), the path relative to the run
directory and the file's fingerprint (``data.json``: the seal's SHA-256, see
``flowbelief.data.seal.fingerprint``). Commands that read the run's own data (``evaluate``
without ``--data``, ``train --resume``) find the file by the absolute path, else by the
run-relative one (a moved project), from any working directory, and refuse a file whose
fingerprint differs from the run's, naming the path and both fingerprints, unless told
that the change is intended.
"""

from __future__ import annotations

__all__ = ["DataMismatch", "absolute", "binding", "check", "locate"]

import dataclasses
import os
from pathlib import Path

from flowbelief.config import RunConfig
from flowbelief.data.seal import fingerprint
from flowbelief.runs.estimator import RunError


class DataMismatch(RunError):
    """The run's data file is not the file the run was trained on."""


def absolute(config: RunConfig) -> RunConfig:
    """``config`` with ``data.path`` (and any separate split files) made absolute (against
    the current directory, where they were given); unchanged without a path."""
    if not config.data.path:
        return config

    def full(path: str) -> str:
        return str(Path(path).expanduser().resolve()) if path else path

    return dataclasses.replace(config, data=dataclasses.replace(
        config.data, path=full(config.data.path), val_path=full(config.data.val_path),
        test_path=full(config.data.test_path)))


def binding(config: RunConfig, run_dir: Path) -> dict:
    """The entries of ``data.json`` that bind a run to ``config.data.path``."""
    path = Path(config.data.path)
    return {"path": str(path), "path_from_run": os.path.relpath(path, Path(run_dir).resolve()),
            "fingerprint": fingerprint(path)}


def locate(run_dir: Path, config: RunConfig, described: dict) -> Path:
    """The run's data file: its absolute path, else the run-relative one (older runs, which
    stored the path as typed: relative to the run directory, then to the current one).

    Raises:
        RunError: no candidate exists; the message says where the path came from and that
            ``--data`` overrides it.
    """
    run_dir = Path(run_dir)
    given = Path(config.data.path)
    candidates = [given] if given.is_absolute() else [run_dir / given, given]
    if described.get("path_from_run"):
        candidates.append(run_dir / described["path_from_run"])
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise RunError(f"{given}: no such file (the path comes from {run_dir / 'config.toml'}; "
                   "--data FILE scores another file, or move the data back)")


def check(run_dir: Path, path: Path, described: dict, accept: bool = False) -> str:
    """Check that ``path`` is the file the run was trained on; its fingerprint.

    Runs from before the binding (no fingerprint in ``data.json``) are not checked.

    Raises:
        DataMismatch: the fingerprints differ and ``accept`` is False.
    """
    now = fingerprint(path)
    then = described.get("fingerprint")
    if then and now != then and not accept:
        raise DataMismatch(
            f"{path}: not the data file {run_dir} was trained on (its fingerprint is {now}, "
            f"the run's {then}); pass --accept-data-change to use it anyway, or --data FILE "
            "to score another file whole")
    return now
